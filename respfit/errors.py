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

