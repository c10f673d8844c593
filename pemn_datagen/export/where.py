"""``KEY=VALUE`` filter items (the command line's ``--where``) as the mapping that
:class:`~pemn_datagen.data.loaders.Filter` takes: each VALUE is read as YAML, so
``level=[1,3]``, ``alpha=[0,0.4]`` (a closed range; ``[null,0.4]`` is open below),
``alpha=0.2``, ``split=train``, ``policy=[pemn,rule]``, ``outcome=goal``,
``counterfactual=true`` (only the episodes of counterfactual scenes), ``scene_id=L1-test-s000003``
(every pair's episode of that scene)."""

from __future__ import annotations

from collections.abc import Sequence

import yaml

from ..data.loaders import Filter
from .base import ExportError


def parse_where(items: Sequence[str] | None) -> Filter:
    """The filter of ``items``; raises :class:`ExportError` naming the item at fault."""
    where: dict[str, object] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ExportError(f"--where: expected KEY=VALUE, got {item!r}")
        if key in where:
            raise ExportError(f"--where: {key!r} given twice")
        try:
            where[key] = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            first = str(exc).splitlines()[0]
            raise ExportError(f"--where {item!r}: not a YAML value ({first})") from None
        if where[key] is None:  # "policy=" would otherwise filter nothing, silently
            raise ExportError(f"--where {item!r}: no value; give one, e.g. {key}=...")
    try:
        return Filter.of(where)
    except (TypeError, ValueError) as exc:
        raise ExportError(f"--where: {exc}") from None
