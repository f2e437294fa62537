"""Reading the user's files with clear errors, and atomic writes: an interrupted or
failed step never leaves a half-written file.

Files are written to a temporary sibling and renamed into place (``os.replace`` is
atomic on POSIX within one file system). Folders are built under a temporary
sibling name and renamed as a whole once complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator

from .errors import InputError, OutputExistsError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; return the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented, key-sorted JSON (a trailing newline) atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def check_output(path: str | os.PathLike, *, protect: Iterable[str | os.PathLike] = (), what: str = "output") -> Path:
    """``path`` as a Path, if it can be written: a real name (not ``.`` or ``..``), no
    file where a parent folder must be, and neither one of the ``protect`` paths (the
    command's inputs) nor inside or around one. Raises InputError otherwise."""
    path = Path(path)
    resolved = path.resolve()
    if path.name in ("", ".", "..") or resolved == Path(resolved.anchor):
        raise InputError(f"{what} {str(path)!r}: give a new name for it, not '.', '..' or a root")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{what} {str(path)!r}: {str(parent)!r} is a file, not a folder; choose another path")
            check_writable(parent, path, what=what)
            break
    for other in protect:
        o = Path(other).resolve()
        if resolved == o or o.is_relative_to(resolved) or resolved.is_relative_to(o):
            raise InputError(f"{what} {str(path)!r} is, holds or lies inside the input {str(other)!r}; "
                             "write it somewhere else (--force never replaces an input)")
    return path


def check_writable(folder: Path, path: Path, *, what: str = "output") -> None:
    """An InputError unless a file can be made in ``folder`` (where ``path`` or its
    staging sibling will be written): refused before any work, not after it."""
    from .errors import describe_os_error

    try:
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as exc:
        exc.filename = str(folder)
        raise InputError(f"{what} {str(path)!r}: cannot write there: {describe_os_error(exc)}") from None


def check_new_output(path: str | os.PathLike, *, force: bool = False,
                     protect: Iterable[str | os.PathLike] = (), what: str = "output") -> Path:
    """:func:`check_output`, and an existing ``path`` is an OutputExistsError unless
    ``force``: for commands to call before their work, not after it."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(
            f"{what} {str(path)!r} already exists; choose another path or pass --force to replace it"
        )
    return check_output(path, protect=protect, what=what)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, *, force: bool = False,
                     protect: Iterable[str | os.PathLike] = ()) -> Iterator[Path]:
    """Build a folder under a temporary name; move it to ``path`` only on success.

    Yields the temporary folder to write into. If the block raises (or is
    interrupted), the temporary folder is removed and ``path`` is untouched. An
    existing ``path`` is an :class:`OutputExistsError` unless ``force`` is true, in
    which case it is replaced only after the new folder is complete. ``protect``:
    the command's inputs, which ``path`` must not be, hold or lie inside
    (:func:`check_output`).
    """
    path = check_new_output(path, force=force, protect=protect)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial"))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:  # --force over a file: rmtree would leave it behind
                old.unlink()
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_user_text(path: str | os.PathLike, *, what: str, hint: str, missing_hint: str = "") -> str:
    """The UTF-8 text of a file the user named, or one InputError naming it: a folder
    (``hint`` says what to give instead), a missing file (``missing_hint`` may add how
    to get one), an unreadable one, or one that is not text."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; {hint}")
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what}{missing_hint}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: is not a text file; {hint}") from None
