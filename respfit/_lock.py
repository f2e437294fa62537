"""One writer per output: an exclusive lock that a second respfit process sees.

A fit's result and its checkpoint folder, a study folder and a bundle being prepared
each have a lock file beside them (``.NAME.lock``), locked with the operating system's
advisory file lock (``flock``) for as long as the command writes. A second process that
wants the same output is refused at once with a message naming the process that holds
it (pid, host, command line, start time, read from the lock file). The kernel drops the
lock when its process ends, however it ends (SIGKILL included), so a lock file left
behind by a killed process never blocks: the next process takes it over.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
import sys
from pathlib import Path
from typing import Iterator

from .errors import InputError

__all__ = ["OutputLock", "lock_output", "lock_path"]


def lock_path(output: str | os.PathLike) -> Path:
    """The lock file of ``output``: ``.NAME.lock`` beside it."""
    output = Path(output)
    return output.with_name(f".{output.name}.lock")


def _holder_text(path: Path) -> str:
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        return (f"pid {info['pid']} on {info['host']}, started {info['started']}: "
                f"{' '.join(info.get('argv') or [])}")
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (its lock file does not say which)"


class OutputLock:
    """The lock of one output (see the module docstring). ``what`` names it in the
    message, e.g. "the fit result". Use :func:`lock_output` as a context manager."""

    def __init__(self, output: str | os.PathLike, *, what: str = "output"):
        self.output = Path(output)
        self.path = lock_path(self.output)
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> "OutputLock":
        """Take the lock, or an InputError naming the process that holds it."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(10):  # the holder may remove the file between our open and our lock: open again
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise InputError(f"{self.output}: {self.what} is being written by another respfit process "
                                 f"({_holder_text(self.path)}); wait for it to finish, stop it, or write "
                                 "somewhere else (-o)") from None
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                self._write_holder()
                return self
            os.close(fd)
        raise InputError(f"{self.output}: could not take the lock {self.path}; try again")

    def _write_holder(self) -> None:
        record = {"pid": os.getpid(), "host": socket.gethostname(), "argv": sys.argv,
                  "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
                  "output": str(self.output.resolve())}
        data = (json.dumps(record) + "\n").encode()
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, data, 0)

    def release(self) -> None:
        """Remove the lock file and drop the lock (in that order, so that no one else
        holds a lock on a file that is gone)."""
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False


@contextlib.contextmanager
def lock_output(output: str | os.PathLike, *, what: str = "output") -> Iterator[OutputLock]:
    """Hold the lock of ``output`` for the block (:class:`OutputLock`)."""
    with OutputLock(output, what=what) as lock:
        yield lock
