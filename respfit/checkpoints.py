"""The checkpoint folder of a fit: ``<result>.checkpoints/`` beside the result file.

It holds ``header.json`` (every option of the fit, so ``--resume`` alone continues
it), one ``<state>-runNN.pkl`` per run in progress (the optimiser's whole state,
written after a generation, at most every few tenths of a second) and one
``<state>-runNN.result.json`` per finished run. The folder exists only while a fit
is unfinished: the finished result replaces it.

Policy (:meth:`CheckpointStore.open`): a new fit refuses an existing result or an
interrupted fit's checkpoints unless forced; a resumed fit must have the same options
as the interrupted one (:func:`differences` lists every one that differs).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ._io import atomic_write_json
from .errors import InputError

HEADER_FORMAT = "respfit-checkpoints/3"


def checkpoint_dir(output: str | os.PathLike) -> Path:
    """Where the checkpoints of a result file live: ``<output>.checkpoints/``."""
    output = Path(output)
    return output.with_name(output.name + ".checkpoints")


def differences(then: dict, now: dict) -> list[str]:
    """Every option that differs between two headers, as ``name: then -> now`` lines."""
    names = {"bundle_manifest_sha256": "bundle (its manifest)"}
    out = []
    for key in dict.fromkeys(list(then) + list(now)):
        if key in ("format", "bundle", "bundle_path"):  # the same bundle by its manifest, wherever it is
            continue
        a, b = then.get(key), now.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):  # name the entries that differ
            out += [f"{key}.{k}: {a.get(k)!r} then, {b.get(k)!r} now"
                    for k in dict.fromkeys(list(a) + list(b)) if a.get(k) != b.get(k)]
        else:
            out.append(f"{names.get(key, key)}: {a!r} then, {b!r} now")
    return out


def read_header(output: str | os.PathLike) -> dict:
    """The options an interrupted fit of ``output`` was started with; an error says
    whether the fit is finished or was never started."""
    output = Path(output)
    header_file = checkpoint_dir(output) / "header.json"
    if not header_file.is_file():
        if output.is_file():
            raise InputError(f"--resume: {output} is a finished fit (nothing to continue); start a new fit "
                             "with another -o, or replace it with --force")
        raise InputError(f"--resume: no interrupted fit for {output} (expected {header_file}); "
                         "start the fit without --resume")
    try:
        header = json.loads(header_file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"--resume: {header_file} cannot be read ({exc}); start afresh with --force") from None
    if not isinstance(header, dict) or header.get("format") != HEADER_FORMAT:
        raise InputError(f"--resume: {header_file} was written by another respfit version; start afresh with --force")
    return header


class CheckpointStore:
    """The checkpoint folder of one result file (see the module docstring)."""

    def __init__(self, output: str | os.PathLike):
        self.output = Path(output)
        self.dir = checkpoint_dir(self.output)
        self.header_file = self.dir / "header.json"

    def open(self, header: dict, *, resume: bool, force: bool) -> None:
        """Start a new fit (write ``header``) or check that a resumed one has the same
        options (an error lists every difference). Nothing is written when refused."""
        header = {"format": HEADER_FORMAT, **header}
        if resume:
            old = read_header(self.output)
            diffs = differences(old, header)
            if diffs:
                raise InputError(f"--resume: {self.output} was started with other options; resume with the same "
                                 "options (or give none: --resume alone takes them from the checkpoints), "
                                 "or start afresh with --force:\n  " + "\n  ".join(diffs))
            return
        if self.output.exists() and not force:
            raise InputError(f"{self.output} is a finished fit; start a new fit with another -o, or replace it "
                             "with --force")
        if self.dir.exists() and not force:
            raise InputError(f"{self.output}: an interrupted fit has checkpoints in {self.dir}; continue it with "
                             f"'respfit fit -o {self.output} --resume', or pass --force to start afresh")
        self._empty()
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.header_file, header)

    def state_file(self, slug: str) -> Path:
        """The pickled optimiser state of run ``slug`` (in progress)."""
        return self.dir / f"{slug}.pkl"

    def done_file(self, slug: str) -> Path:
        return self.dir / f"{slug}.result.json"

    def finished(self, slug: str) -> dict | None:
        """The record of run ``slug`` if it finished before, else None."""
        f = self.done_file(slug)
        return json.loads(f.read_text(encoding="utf-8")) if f.is_file() else None

    def save_finished(self, slug: str, record: dict) -> None:
        atomic_write_json(self.done_file(slug), record)
        state = self.state_file(slug)
        if state.exists():
            state.unlink()

    def clear(self) -> None:
        """Remove the folder (the result is written)."""
        self._empty()
        if self.dir.is_dir():
            self.dir.rmdir()

    def _empty(self) -> None:
        if self.dir.is_dir():
            for f in self.dir.iterdir():
                f.unlink()
