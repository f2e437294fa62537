"""The staging folder of ``prepare``: who owns it, and what a killed prepare left.

A bundle is written into a staging folder beside its output and renamed into place at
the end (:func:`respfit._io.atomic_directory`). A prepare killed outright (SIGKILL)
leaves its staging folder, with a record of its pid and start time (:data:`OWNER_FILE`),
which the next prepare of the same output removes once that process no longer runs
(:func:`remove_stale_staging`). The phases of a 4D input are written into it as scratch
files for the workers (:func:`split_4d`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ..imaging import StateSource

log = logging.getLogger("respfit.prepare")

#: Name of the record, inside a staging folder, of the prepare that owns it.
OWNER_FILE = ".respfit-owner.json"


def _start_time(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, field 22 of
    /proc/<pid>/stat), so that a reused pid is told apart; None where unavailable."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8")
    except OSError:
        return None
    return stat[stat.rindex(")") + 2:].split()[19]


def owner_record(output: Path) -> dict:
    import socket

    return {"pid": os.getpid(), "start_time": _start_time(os.getpid()), "host": socket.gethostname(),
            "output": str(output.resolve())}


def _owner_running(record: dict) -> bool:
    """Whether the prepare that wrote ``record`` may still run: True unless its pid is
    gone, or now belongs to a process started at another time, on this host."""
    import socket

    if record.get("host") != socket.gethostname():
        return True  # another machine's (a shared folder): cannot tell
    pid = record.get("pid")
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process of that pid: alive
    started = record.get("start_time")
    now = _start_time(pid)
    return not (started is not None and now is not None and now != started)


def remove_stale_staging(output: str | os.PathLike) -> list[Path]:
    """Remove the staging folders (``.NAME.*.partial`` beside ``output``) that a
    prepare of the same output left when it was killed: those whose owner record
    (:data:`OWNER_FILE`: pid, process start time, host, output) names a process that
    no longer runs. Folders without a record, or whose owner runs, are left alone.
    Returns the folders removed."""
    import json
    import shutil

    output = Path(output)
    removed = []
    parent = output.parent if str(output.parent) else Path(".")
    if not parent.is_dir():
        return removed
    for folder in sorted(parent.glob(f".{output.name}.*.partial")):
        try:
            record = json.loads((folder / OWNER_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(record, dict) or folder.is_symlink() or record.get("output") != str(output.resolve()):
            continue
        if _owner_running(record):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            log.info("removed %s, left by a prepare (pid %s) that no longer runs", folder, record.get("pid"))
            removed.append(folder)
    return removed


def split_4d(sources: list[StateSource], staging: Path) -> list[StateSource]:
    """Write each phase of a 4D input as an uncompressed scratch file, reading the 4D
    file once, so that workers neither decompress the whole 4D file each nor receive
    its phases through pipes. The sources keep the user's path and phase (for
    messages) and read the scratch file (``staged``)."""
    if not any(s.phase is not None for s in sources):
        return sources
    import dataclasses

    import SimpleITK as sitk

    from ..imaging import extract_phase, read_file

    scratch = staging / ".scratch"
    scratch.mkdir()
    out, opened = [], {}
    for s in sources:
        if s.phase is None:
            out.append(s)
            continue
        if s.path not in opened:
            opened = {s.path: read_file(s.path)}  # one 4D image in memory at a time
        path = scratch / f"{s.name}.mha"
        sitk.WriteImage(extract_phase(opened[s.path], s.phase), str(path), useCompression=False)
        out.append(dataclasses.replace(s, staged=path))
    return out
