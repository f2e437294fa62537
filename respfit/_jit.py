"""numba's decorator for respfit's kernels, and where their compiled code is cached.

Every kernel of respfit is declared with :func:`kernel`, numba's ``njit`` with
``cache=True`` and the cache in the user's cache folder, so that only the first run on
a machine compiles (about a minute on two cores) and an installed package may be
read-only:

- ``$NUMBA_CACHE_DIR`` when it is set (numba's own setting; respected as is);
- else ``$XDG_CACHE_HOME/respfit/numba`` (default ``~/.cache/respfit/numba``; on macOS
  ``~/Library/Caches/respfit/numba``, on Windows ``%LOCALAPPDATA%\\respfit\\numba``);
- when that folder cannot be written: numba's default places (the package's
  ``__pycache__`` if writable, then numba's user-wide folder), and when none can be
  written the kernels compile in every process without a cache (slow, but correct).

Only respfit's own kernels are redirected: no environment variable is set, so other
numba code in the same process caches where it always did.

This module knows numba and the cache folder only; compiling the kernels of a fit up
front is :mod:`respfit.warmup`.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
from pathlib import Path

log = logging.getLogger("respfit.numba")

#: Every dispatcher made by :func:`kernel`, in declaration order.
KERNELS: list = []


def user_cache_dir() -> Path:
    """``<the platform's user cache folder>/respfit/numba`` (not created)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = str(Path.home() / "Library" / "Caches")
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        # the XDG specification: a relative path is invalid and must be ignored
        base = xdg if os.path.isabs(xdg) else str(Path.home() / ".cache")
    return Path(base) / "respfit" / "numba"


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
        return True
    except OSError:
        return False


_CACHE_DIR: Path | None | bool = False  # False: not decided yet


def cache_dir() -> Path | None:
    """The folder respfit's kernels are cached in: numba's own ``NUMBA_CACHE_DIR`` if set, else
    :func:`user_cache_dir` if it can be written, else None (numba's default places)."""
    global _CACHE_DIR
    if _CACHE_DIR is False:
        from numba.core import config

        given = os.environ.get("NUMBA_CACHE_DIR") or config.CACHE_DIR  # the env or a .numba_config.yaml
        if given:
            _CACHE_DIR = Path(given)
        else:
            folder = user_cache_dir()
            _CACHE_DIR = folder if _writable(folder) else None
            if _CACHE_DIR is None:
                log.debug("numba kernels: %s cannot be written; numba's default cache places are used", folder)
    return _CACHE_DIR


def kernel(**options):
    """``numba.njit(cache=True, **options)`` with the cache in :func:`cache_dir`.

    numba picks a function's cache folder when it is decorated (from
    ``numba.config.CACHE_DIR``), so the folder is set for the decoration only. If no
    folder can be written at all, the kernel is compiled without a cache."""
    import numba
    from numba.core import config

    def decorate(func):
        folder = cache_dir()
        saved = config.CACHE_DIR
        if folder is not None and not saved:
            config.CACHE_DIR = str(folder)
        try:
            dispatcher = numba.njit(cache=True, **options)(func)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            log.debug("numba kernel %s: no writable cache folder, compiled in every process", func.__qualname__)
            dispatcher = numba.njit(cache=False, **options)(func)
        finally:
            config.CACHE_DIR = saved
        if options.get("inline") != "always":  # inlined ones are compiled into their callers
            KERNELS.append(dispatcher)
        return dispatcher

    return decorate


__all__ = ["kernel", "cache_dir", "user_cache_dir", "KERNELS"]
