"""What an export format gives the export loop: the scenarios of an episode (:class:`Item`)
and, at the end, the format's index files."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol


class ExportError(Exception):
    """An export that cannot run as asked; the message names the option or path at fault."""


@dataclass
class Item:
    """One scenario: where it goes, how to write it, and its sidecar rows.

    ``write(dest)`` writes the scenario at ``dest`` (a file, or with ``is_dir`` a directory
    that does not exist yet); the export loop passes a temp path and renames it into place.
    """

    scenario_id: str
    path: str  # relative posix path under the export root
    is_dir: bool
    tracks: list[dict]
    write: Callable[[Path], None]
    summary: dict = field(default_factory=dict)  # what the format's index needs (JSON types)


class Format(Protocol):
    name: str

    def options(self) -> dict:
        """The options that shape the scenarios (recorded; a resumed export must match)."""
        ...

    def items(self, scene) -> list[Item]:
        """The scenarios of one episode (a :class:`~.scenes.Scene`)."""
        ...

    def index_files(self, entries: list[dict]) -> list[str]:
        """The relative paths of the index files :meth:`finish` writes."""
        ...

    def finish(self, out: Path, entries: list[dict]) -> None:
        """Write the index files from every scenario's record entry (path, summary)."""
        ...
