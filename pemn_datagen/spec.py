"""Moved to ``pemn_datagen.config``."""

from .config.spec import *  # noqa: F403
