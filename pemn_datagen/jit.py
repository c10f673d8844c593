"""numba's ``njit`` for the package's kernels, with their compiled cache kept out of an
installed package.

numba caches a compiled kernel beside its source (``__pycache__/*.nbi``, ``*.nbc``) when that
folder is writable. In a checkout (an editable install) that is the checkout's own, git-ignored
``__pycache__``. Inside an installed copy it is not: files the installer does not know of
would stay behind when the package is uninstalled and shadow the next install. An installed
package's kernels are therefore cached in a user cache folder, :func:`cache_dir`
(``$XDG_CACHE_HOME/pemn-datagen/numba``, by default ``~/.cache/pemn-datagen/numba``), unless
``NUMBA_CACHE_DIR`` names one. Only the kernels decorated by :func:`njit` are affected: numba
fixes a kernel's cache folder when it decorates it, and ``numba.config.CACHE_DIR`` is set for
that moment alone; other numba code and the process environment are left alone.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numba

__all__ = ["cache_dir", "njit"]

PACKAGE = Path(__file__).resolve().parent


def cache_dir() -> Path | None:
    """The folder of the package's compiled kernels: ``NUMBA_CACHE_DIR``'s, else None in a
    checkout (numba's in-tree ``__pycache__``), else the user cache folder."""
    if numba.config.CACHE_DIR:
        return Path(numba.config.CACHE_DIR)
    if (PACKAGE.parent / "pyproject.toml").is_file():  # a checkout: its own __pycache__
        return None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pemn-datagen" / "numba"


def njit(*args, **kwargs) -> Callable[[Callable], Callable]:
    """``numba.njit(*args, **kwargs)`` as a decorator whose kernel caches in :func:`cache_dir`."""
    decorate = numba.njit(*args, **kwargs)

    def wrap(fn: Callable) -> Callable:
        folder, before = cache_dir(), numba.config.CACHE_DIR
        if folder is None:
            return decorate(fn)
        numba.config.CACHE_DIR = str(folder)
        try:
            return decorate(fn)
        finally:
            numba.config.CACHE_DIR = before

    return wrap
