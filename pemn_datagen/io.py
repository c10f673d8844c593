"""Files written whole or not at all, and hashes of contents.

Every file the package writes goes to a temp name beside its final one
(``<name>.pemn-tmp-<pid>-<8 hex digits>``, :func:`temp_path`) and is renamed into place, so a
killed process never leaves a file that looks finished; only names of that exact form are
ever cleaned up as temp files. Directories written as a whole (a population job) use the same
temp names. Cache keys and the spec hash are :func:`content_key` of plain data.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "TEMP_MARK",
    "atomic_dir",
    "atomic_output",
    "atomic_write_text",
    "content_key",
    "environ",
    "is_temp",
    "sha256_file",
    "temp_path",
]

TEMP_MARK = ".pemn-tmp-"
_TEMP_NAME = re.compile(r"^.+\.pemn-tmp-\d+-[0-9a-f]{8}$")
_CHUNK = 1 << 20


def temp_path(path: str | os.PathLike[str]) -> Path:
    """A fresh temp name beside ``path`` for an atomic write (a file or a directory):
    ``<name>.pemn-tmp-<pid>-<8 hex digits>``."""
    path = Path(path)
    return path.with_name(f"{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


def is_temp(path: str | os.PathLike[str]) -> bool:
    """A file or directory left behind by an interrupted atomic write (its name has the
    exact form :func:`temp_path` makes)."""
    return _TEMP_NAME.match(Path(path).name) is not None


def _fsync_dir(d: Path) -> None:
    if os.name != "posix":
        return
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], durable: bool = True) -> Iterator[Path]:
    """Yield a temp path beside ``path``; when the block succeeds, the temp file replaces
    ``path`` (fsynced first if ``durable``); when it raises, the temp file is removed. An
    OSError that names no file (a writer's "No space left on device") is raised naming
    ``path``."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
        if durable:
            _fsync_dir(path.parent)
    except OSError as err:
        if err.filename is not None:
            raise
        raise OSError(err.errno, err.strerror or str(err), str(path)) from err
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike[str], text: str, durable: bool = True) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_output(path, durable) as tmp:
        tmp.write_text(text, encoding="utf-8")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def content_key(payload: object, length: int = 12) -> str:
    """The first ``length`` hex digits of the sha256 of ``payload`` as JSON with sorted keys:
    the key of a cached result (a population job, a clone, an ego) and the spec hash."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:length]


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temp directory beside ``path``; when the block succeeds it replaces
    ``path`` (an old one is removed first), when it raises it is removed."""
    path = Path(path)
    tmp = temp_path(path)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def environ(env: dict[str, str]) -> Iterator[None]:
    """``os.environ`` updated with ``env`` inside the block (child processes started in it
    inherit it), restored after."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
