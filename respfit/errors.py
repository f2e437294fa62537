"""Exceptions that respfit raises for bad input or impossible requests.

Library code raises these; only :mod:`respfit.cli` turns them into a one-line
message and exit code 2. Every message names what was received, what was
expected, and what to do about it.
"""

from __future__ import annotations


class RespfitError(Exception):
    """Base class of every error respfit raises on purpose."""


class InputError(RespfitError, ValueError):
    """A file, argument or value given by the user cannot be used."""


class BundleError(RespfitError):
    """A patient bundle is missing, incomplete or fails validation."""


class SettingsError(RespfitError, ValueError):
    """An unknown setting name or a value outside its allowed range."""


class OutputExistsError(RespfitError, FileExistsError):
    """The output path exists and overwriting was not asked for."""


class WorkerError(RespfitError):
    """A worker process of a process pool died (killed, out of memory, or a script
    without a ``__main__`` guard)."""



#: What to do about an operating-system error on a user's path, by errno name.
_OS_ADVICE = {
    "ENOSPC": "the disk is full: free some space, or write somewhere else (-o)",
    "EDQUOT": "your disk quota is used up: free some space, or write somewhere else (-o)",
    "EFBIG": "the file is larger than this file system or this process's file-size limit (ulimit -f) allows; "
             "write somewhere else (-o)",
    "EROFS": "the file system is read-only: write somewhere else (-o)",
    "EACCES": "permission denied: check the folder's permissions, or write somewhere else (-o)",
    "EPERM": "not permitted: check the folder's permissions, or write somewhere else (-o)",
    "ENOENT": "no such file or folder: check the path",
    "ENOTDIR": "a part of the path is a file, not a folder: check the path",
    "EISDIR": "is a folder: give a file's name",
    "EMFILE": "too many open files in this process: raise the limit (ulimit -n) or use fewer workers",
}


def describe_os_error(exc: OSError) -> str:
    """One line for an operating-system error on a path: the path(s), what happened and
    what to do, e.g. ``out/fit.json: No space left on device; the disk is full: ...``."""
    import errno

    name = errno.errorcode.get(exc.errno or 0, "")
    paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
    what = exc.strerror or str(exc) or type(exc).__name__
    advice = _OS_ADVICE.get(name, "check the path and try again")
    return f"{' -> '.join(paths) + ': ' if paths else ''}{what}; {advice}"
