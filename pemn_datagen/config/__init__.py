"""The spec: pydantic models of ``specs/*.yaml`` (frozen, ``extra="forbid"``, every size
bounded), loading with ``--set`` overrides, and the spec hash."""

from .spec import *  # noqa: F403
from .spec import __all__  # noqa: F401
