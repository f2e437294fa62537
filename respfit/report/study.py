"""A study's report: ``runs.csv`` and ``runs/*.json`` -> figures, statistics.csv, report.html.

The study folder holds ``runs.csv`` (one row per run: run_id, patient, state,
optimizer, seed, evaluations, wall_time_s, stop_reason, then per organ in the
objectives' order ``identity_<organ>_rms_mm``, ``<organ>_rms_mm``, ``<organ>_mean_mm``,
``<organ>_hausdorff_mm``, optionally ``<organ>_violated_fraction`` and
``<organ>_max_violation_mm``, then ``result``: the run's file, relative to the folder) and
the run files (respfit-fit/2 results with one run each). Organ names are read from
the header.

:func:`write_study_report` writes into the folder:

- ``figures/bars_<organ>.png``: one figure per organ (the source's figures 5 and 6):
  per patient and method the mean final E_RMS with the standard deviation over seeds
  as error bar, and the mean evaluations on the right axis. A patient with several
  target states (4D) is averaged over them: the per-state means and the per-state
  standard deviations are each averaged over the states.
- ``figures/convergence_<patient>_<state>.png``: per problem, per organ and method the
  median and interquartile band of the error at the best fitness (``best_rms_mm``)
  against evaluations.
- ``figures/error_maps_<patient>.png`` (the source's figure 7): liver and diaphragm
  with no motion and after the fit, on one colour scale per patient. The state shown
  is the patient's state with the largest no-motion error (summed over organs); the
  run shown is the run of that state, over all methods and seeds, with the lowest
  final E_RMS summed over organs (fitness values of different methods use different
  weights and are not comparable).
- ``figures/sigma_<patient>.png``: per patient, for the methods whose histories
  record the mutation sigma (the adaptive EA and the basic GA), its median and 10-90% band over
  generations (:func:`respfit.report.figures.sigma_figure`).
- ``statistics.csv`` (:func:`respfit.report.statistics.study_statistics`: per
  problem), ``statistics_pooled.csv`` (:func:`respfit.report.statistics.pooled_statistics`:
  over all problems, per organ) and ``report.html`` (:mod:`respfit.report.html`).

The figures and tables are the report's sections (:data:`respfit.report.sections.SECTIONS`):
a new one is one entry there.
"""

from __future__ import annotations

import csv
import datetime as _dt
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .._io import atomic_directory, atomic_write_text
from .markup import slug
from ..errors import InputError, RespfitError
# runs.csv's columns, as the study writes them: the fixed leading ones, each organ's, then result
from ..study.table import FIXED_COLUMNS as RUN_COLUMNS
from ..study.table import ORGAN_COLUMNS, VIOLATION_COLUMNS

log = logging.getLogger("respfit.report")

#: The files a complete report leaves in the study folder, besides figures/ (a study
#: rerun with nothing new keeps its report only when all of them are there).
REPORT_FILES = ("report.html", "statistics.csv", "statistics_pooled.csv")



@dataclass(frozen=True)
class StudyRun:
    """One row of runs.csv. Errors are ``{organ: mm}``; ``result`` is the run file's path."""

    run_id: str
    patient: str
    state: str
    optimizer: str
    seed: int
    evaluations: int
    wall_time_s: float
    stop_reason: str
    identity_rms_mm: dict
    rms_mm: dict
    mean_mm: dict
    hausdorff_mm: dict
    result: Path
    violated_fraction: dict = field(default_factory=dict)   # {organ: share of links}, organs reported only
    max_violation_mm: dict = field(default_factory=dict)    # {organ: mm}

    def total_rms_mm(self) -> float:
        return float(sum(self.rms_mm.values()))


@dataclass
class Study:
    """A study folder read by :func:`read_study`: its organs (objectives order) and runs."""

    directory: Path
    organs: tuple
    runs: list
    _records: dict = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        """The study's name as its ``study.json`` records it (``spec.name``), else the folder's name."""
        import json

        try:
            name = json.loads((self.directory / "study.json").read_text(encoding="utf-8"))["spec"]["name"]
        except (OSError, ValueError, KeyError, TypeError):
            name = None
        return name if isinstance(name, str) and name else self.directory.resolve().name

    @property
    def patients(self) -> list:
        return list(dict.fromkeys(r.patient for r in self.runs))

    @property
    def methods(self) -> list:
        return list(dict.fromkeys(r.optimizer for r in self.runs))

    def states(self, patient: str) -> list:
        return list(dict.fromkeys(r.state for r in self.runs if r.patient == patient))

    def map_run(self, patient: str) -> StudyRun:
        """The run whose error maps stand for ``patient`` (the rule in the module docstring)."""
        runs = [r for r in self.runs if r.patient == patient]
        states = list(dict.fromkeys(r.state for r in runs))
        motion = {s: sum(next(r for r in runs if r.state == s).identity_rms_mm.values()) for s in states}
        state = max(states, key=lambda s: motion[s])
        return min((r for r in runs if r.state == state), key=lambda r: (r.total_rms_mm(), r.run_id))

    def record(self, run: StudyRun) -> dict:
        """The run file's RUN record (read once), with the file's top level under ``"_result"``."""
        if run.run_id not in self._records:
            self._records[run.run_id] = read_run_file(run.result)
        return self._records[run.run_id]


def read_run_file(path: str | os.PathLike) -> dict:
    """The single RUN of a study run file (a respfit-fit/2 result,
    :func:`respfit.results.load_result`), its top level under ``"_result"``."""
    from ..results import load_result

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: run file named in runs.csv is missing; rerun that run or remove its row")
    data = load_result(path)
    if len(data["runs"]) != 1:
        raise InputError(f"{path}: a study run file holds exactly one run; it has {len(data['runs'])}")
    run = dict(data["runs"][0])
    run["_result"] = {k: v for k, v in data.items() if k != "runs"}
    return run


def _number(text: str, kind, where: str, column: str):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise InputError(f"{where}: column {column!r} holds {text!r}, expected a "
                         f"{'whole number' if kind is int else 'number'}") from None
    if kind is float and not math.isfinite(value):
        raise InputError(f"{where}: column {column!r} holds {text!r}, expected a finite number")
    return value


def read_study(study_dir: str | os.PathLike) -> Study:
    """Read ``study_dir/runs.csv`` (see the module docstring); run files are read on demand."""
    directory = Path(study_dir)
    table = directory / "runs.csv"
    if not directory.is_dir():
        raise InputError(f"{directory}: no such study folder (expected a folder with runs.csv and runs/)")
    try:
        with open(table, newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            header = list(reader.fieldnames or [])
            rows = list(reader)
    except FileNotFoundError:
        raise InputError(f"{table}: missing; a study folder holds runs.csv (written by the study run)") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{table}: cannot read it ({exc})") from None
    organs = tuple(m.group(1) for c in header if (m := re.fullmatch(r"identity_(.+)_rms_mm", c)))
    expected = list(RUN_COLUMNS) + [c.format(o) for o in organs for c in ORGAN_COLUMNS] + ["result"]
    missing = [c for c in expected if c not in header]
    if missing or not organs:
        raise InputError(f"{table}: the header lacks {', '.join(missing) or 'identity_<organ>_rms_mm columns'}; "
                         f"expected the columns {', '.join(RUN_COLUMNS)}, then per organ "
                         f"{', '.join(ORGAN_COLUMNS)}, then result")
    runs = []
    for line, row in enumerate(rows, start=2):
        where = f"{table} line {line}"
        if None in row or any(row.get(c) is None for c in expected):
            raise InputError(f"{where}: has {len(row) - (None in row)} fields, the header {len(header)}")

        def per_organ(pattern, row=row, where=where, optional=False):
            if optional:  # columns a table may lack, cells a run may leave empty
                return {o: _number(row[pattern.format(o)], float, where, pattern.format(o)) for o in organs
                        if row.get(pattern.format(o)) not in (None, "")}
            return {o: _number(row[pattern.format(o)], float, where, pattern.format(o)) for o in organs}

        runs.append(StudyRun(
            run_id=row["run_id"], patient=row["patient"], state=row["state"], optimizer=row["optimizer"],
            seed=_number(row["seed"], int, where, "seed"),
            evaluations=_number(row["evaluations"], int, where, "evaluations"),
            wall_time_s=_number(row["wall_time_s"], float, where, "wall_time_s"), stop_reason=row["stop_reason"],
            identity_rms_mm=per_organ("identity_{}_rms_mm"), rms_mm=per_organ("{}_rms_mm"),
            mean_mm=per_organ("{}_mean_mm"), hausdorff_mm=per_organ("{}_hausdorff_mm"),
            violated_fraction=per_organ(VIOLATION_COLUMNS[0], optional=True),
            max_violation_mm=per_organ(VIOLATION_COLUMNS[1], optional=True),
            result=directory / row["result"]))
    if not runs:
        raise InputError(f"{table}: has no runs; run the study first")
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"{table}: run_id {dup!r} appears more than once")
    return Study(directory, organs, runs)


# -- what the figures and tables show --------------------------------------------------

def final_values(study: Study) -> dict:
    """``{(patient, state, organ, method): [final E_RMS mm of each run]}``."""
    out: dict = {}
    for r in study.runs:
        for organ in study.organs:
            out.setdefault((r.patient, r.state, organ, r.optimizer), []).append(r.rms_mm[organ])
    return out


def patient_summary(study: Study) -> dict:
    """Per (patient, method): ``rms_mm`` and ``std_mm`` ``{organ: mm}`` (per state the
    mean and the standard deviation over seeds, ddof=1, 0 for one run; each averaged
    over the patient's states), ``evaluations`` (mean over all its runs), ``runs`` and
    ``states`` (counts), and the model's link violations at the best parameters over
    all its runs: ``violated_fraction`` (median share of links outside their limits)
    and ``max_violation_mm`` (the largest residual), ``{organ: value}`` for the organs
    whose runs report them."""
    out = {}
    for patient in study.patients:
        for method in study.methods:
            runs = [r for r in study.runs if r.patient == patient and r.optimizer == method]
            if not runs:
                continue
            states = list(dict.fromkeys(r.state for r in runs))
            means, stds = {}, {}
            for organ in study.organs:
                m, s = [], []
                for state in states:
                    v = np.array([r.rms_mm[organ] for r in runs if r.state == state])
                    m.append(v.mean())
                    s.append(v.std(ddof=1) if len(v) > 1 else 0.0)
                means[organ], stds[organ] = float(np.mean(m)), float(np.mean(s))
            fractions = {o: [r.violated_fraction[o] for r in runs if o in r.violated_fraction] for o in study.organs}
            largest = {o: [r.max_violation_mm[o] for r in runs if o in r.max_violation_mm] for o in study.organs}
            out[(patient, method)] = {"rms_mm": means, "std_mm": stds, "runs": len(runs), "states": len(states),
                                      "evaluations": float(np.mean([r.evaluations for r in runs])),
                                      "violated_fraction": {o: float(np.median(v)) for o, v in fractions.items() if v},
                                      "max_violation_mm": {o: float(np.max(v)) for o, v in largest.items() if v}}
    return out


def adaptive_methods(study: Study) -> list:
    """The study's methods (labels) whose optimiser class declares ``adaptive_fitness``.
    A method's optimiser is the one its run files record (a label may differ from the
    registered name); its class comes from the registry, or for an optimiser not
    installed here from the capabilities recorded in its run file."""
    from ..optimizers import get_optimizer_class

    out = []
    for method in study.methods:
        run = next(r for r in study.runs if r.optimizer == method)
        recorded = study.record(run)["_result"].get("optimizer", {})
        try:
            adaptive = bool(get_optimizer_class(recorded.get("name", method)).adaptive_fitness)
        except RespfitError:
            caps = recorded.get("capabilities") or {}
            if "adaptive_fitness" not in caps:
                raise InputError(f"optimizer {recorded.get('name', method)!r} of {run.result} is not installed here "
                                 "and its run file does not record its capabilities; install it to report this "
                                 "study") from None
            adaptive = bool(caps["adaptive_fitness"])
        if adaptive:
            out.append(method)
    return out


class _Names:
    """Unique file names in one folder, readable and safe."""

    def __init__(self):
        self.used = set()

    def __call__(self, *parts: str, ext: str = ".png") -> str:
        base = "_".join(slug(p) for p in parts)
        name, k = base + ext, 1
        while name in self.used:
            k += 1
            name = f"{base}-{k}{ext}"
        self.used.add(name)
        return name


def write_study_report(study_dir: str | os.PathLike, *, maps: bool = True,
                       error_maps: Callable[[dict], tuple[dict, dict]] | None = None) -> Path:
    """Write ``figures/``, ``statistics.csv`` and ``report.html`` into the study folder;
    return the path of report.html.

    The figures and tables are those of :data:`respfit.report.sections.SECTIONS`.
    maps : draw the error maps (they rebuild every shown run's problem, which needs
    its bundle). error_maps : ``(run_record, source=...) -> (before, after)`` maps
    (default :func:`respfit.report.run_error_maps`). A patient whose maps cannot be
    drawn (a respfit error, e.g. its bundle is missing or changed) gets a note in the
    report instead, and a warning.
    Earlier report files are replaced only once the new ones are complete.
    """
    from .. import __version__
    from .figures import save_figure
    from .html import study_page
    from . import sections
    from .sections import ReportContext
    from .statistics import POOLED_COLUMNS, STATISTICS_COLUMNS, pooled_statistics, study_statistics

    study = read_study(study_dir)
    directory = study.directory
    organs = study.organs
    adaptive = adaptive_methods(study)
    values = final_values(study)
    identity = {(r.patient, r.state, o): r.identity_rms_mm[o] for r in study.runs for o in organs}
    ctx = ReportContext(study=study, summary=patient_summary(study), statistics=study_statistics(values, adaptive),
                        pooled=pooled_statistics(values, identity, adaptive), adaptive=adaptive, maps=maps,
                        error_maps=error_maps)
    log.info("report: %d runs of %d patient(s), %d method(s) -> %s", len(study.runs), len(study.patients),
             len(study.methods), directory)
    names = _Names()
    with atomic_directory(directory / "figures", force=True, protect=[directory / "runs.csv"]) as tmp:
        figures = {}
        for section in sections.SECTIONS:
            if section.files is not None:  # pages of their own (e.g. 3D views), linked from the report
                figures[section.key] = [("figures/" + href, text) for href, text in section.files(ctx, tmp)]
            if section.figures is None:
                continue
            drawn = figures.setdefault(section.key, [])
            for figure in section.figures(ctx):
                name = names(*figure.name)
                if callable(figure.figure):  # draws itself; returns the rest of its caption
                    caption = figure.caption + (figure.figure(tmp / name) or "")
                else:
                    save_figure(figure.figure, tmp / name)
                    caption = figure.caption
                drawn.append(("figures/" + name, caption))
        stats_text = _csv_text(STATISTICS_COLUMNS, ctx.statistics)
        pooled_text = _csv_text(POOLED_COLUMNS, ctx.pooled)
        page = study_page(name=study.name, date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                          version=__version__, ctx=ctx, figures=figures)
    html, stats_csv, pooled_csv = (directory / name for name in REPORT_FILES)
    atomic_write_text(stats_csv, stats_text)
    atomic_write_text(pooled_csv, pooled_text)
    return atomic_write_text(html, page)  # last: its presence says the report is complete


def _csv_text(columns, rows) -> str:
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _cell(r.get(k, "")) for k in columns})
    return buf.getvalue()


def _cell(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v
