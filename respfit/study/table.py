"""``DIR/runs.csv``: one row per run of a study, from its run files.

Columns, in this order: run_id, patient, state, optimizer (the method's label:
the registered name unless the study file gives ``label``), seed, evaluations,
wall_time_s, stop_reason; then for each organ o in the results' ``objectives``
order: identity_<o>_rms_mm, <o>_rms_mm, <o>_mean_mm, <o>_hausdorff_mm (mm; the
identity is no motion, the others at the best parameters), <o>_violated_fraction
and <o>_max_violation_mm (the model at the best parameters: the share of the
organ's links outside their limits, and the largest residual, mm; empty for an
organ the model reports no links for); then result (the run file's path relative
to DIR). Rows in the plan's order (patients, states, optimisers,
seeds as declared). Written atomically.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from .._io import atomic_write_text

__all__ = ["FIXED_COLUMNS", "ORGAN_COLUMNS", "VIOLATION_COLUMNS", "columns", "row", "write_runs_csv"]

FIXED_COLUMNS = ("run_id", "patient", "state", "optimizer", "seed", "evaluations", "wall_time_s", "stop_reason")


#: The columns of each organ, in order (``{}`` is the organ's name).
ORGAN_COLUMNS = ("identity_{}_rms_mm", "{}_rms_mm", "{}_mean_mm", "{}_hausdorff_mm")
#: Then each organ's link violations at the best parameters (empty when not reported).
VIOLATION_COLUMNS = ("{}_violated_fraction", "{}_max_violation_mm")


def _organ_columns(organ: str) -> list[str]:
    return [c.format(organ) for c in ORGAN_COLUMNS + VIOLATION_COLUMNS]


def _organs(results: list[dict]) -> list[str]:
    """The organs of the results' ``objectives``, in first-seen order."""
    return list(dict.fromkeys(o for r in results for o in r["objectives"]))


def columns(organs: list[str]) -> list[str]:
    return [*FIXED_COLUMNS, *(c for o in organs for c in _organ_columns(o)), "result"]


def row(task, result: dict, organs: list[str]) -> list:
    """The row of one run: ``task`` a :class:`~respfit.study.graph.RunTask`,
    ``result`` its run file (one RUN)."""
    (run,) = result["runs"]
    values = [task.run_id, task.patient, task.state, task.optimizer.label, run["seed"], run["evaluations"],
              run["wall_time_s"], run["stop_reason"]]
    for organ in organs:
        ident, best = run["identity"].get(organ), run["best"].get(organ)
        links = (run.get("diagnostics_at_best") or {}).get(organ) or {}
        values += [None if ident is None else ident["rms_mm"]] + (
            [None] * 3 if best is None else [best["rms_mm"], best["mean_mm"], best["hausdorff_mm"]])
        values += [links.get("violated_fraction"), links.get("max_violation_mm")]
    values.append(task.output.relative_to(task.study_dir).as_posix())
    return values


def write_runs_csv(path: str | Path, tasks: list, results: list[dict]) -> Path:
    """Write runs.csv for ``tasks`` (in order) and their run files' contents."""
    organs = _organs(results)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns(organs))
    for task, result in zip(tasks, results, strict=True):
        writer.writerow(["" if v is None else v for v in row(task, result, organs)])
    text = buf.getvalue()
    path = Path(path)
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return path  # the same table: left as it is (a rerun that did nothing changes nothing)
    return atomic_write_text(path, text)
