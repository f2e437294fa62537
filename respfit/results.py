"""The fit result format ("respfit-fit/2", docs/result-format.md): run records,
history entries, per-state summaries, CSV rows, the per-generation progress text, and
reading a result back.

Organs are data: every per-organ value is a mapping keyed by organ name, in the order
of the result's ``objectives`` (the organs the model declares). Units: mm for errors
and distances, seconds for times.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ._io import atomic_write_text
from .errors import InputError

RESULT_FORMAT = "respfit-fit/2"

__all__ = ["RESULT_FORMAT", "worse_than_no_motion", "history_entry", "progress_text", "progress_details", "format_info", "run_record", "summary",
           "csv_rows", "write_csv", "load_result", "best_run", "pick_run", "total_rms_mm", "by_organ"]


def by_organ(values, objective_names) -> dict[str, float]:
    """A ``(k,)`` row as ``{organ: float}`` in the order of ``objective_names``."""
    return {o: float(v) for o, v in zip(objective_names, np.asarray(values, dtype=float).reshape(-1))}


def history_entry(record, objective_names) -> dict:
    """One generation of a run as the result records it (a
    :class:`respfit.optimizers.driver.GenerationRecord` in, a JSON-ready dict out):
    ``best_rms_mm`` each organ's error at the best weighted fitness,
    ``best_so_far_rms_mm`` each organ's lowest error seen so far, ``weights`` the
    scalarisation's weights after the generation (by organ), ``info`` the optimiser's
    statistics as it reported them (numbers, strings, flat mappings of numbers)."""
    each = getattr(record, "best_each", None) or None  # () in records from before the field
    return {
        "generation": int(record.generation), "evaluations": int(record.evaluations),
        "best_fitness": float(record.best_fitness),
        "best_rms_mm": by_organ(record.best_objectives, objective_names),
        "best_so_far_rms_mm": by_organ(record.best_objectives if each is None else each, objective_names),
        "weights": None if record.weights is None else by_organ(record.weights, objective_names),
        "info": dict(record.info or {}),
    }


def _number(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def format_info(info: dict | None) -> str:
    """An optimiser's ``info()`` as short text for a progress line: numbers as they
    are, a mapping with ``min`` and ``max`` as a range (sigma 0.001-0.2), other
    mappings as ``key=value`` lists; strings and booleans as given."""
    parts = []
    for key, value in (info or {}).items():
        if isinstance(value, dict):
            if "min" in value and "max" in value:
                parts.append(f"{key} {_number(value['min'])}-{_number(value['max'])}")
            elif len(value) <= 4:
                parts.append(f"{key} " + " ".join(f"{k}={_number(v)}" for k, v in value.items()))
        elif value is not None:
            parts.append(f"{key} {_number(value)}")
    return ", ".join(parts)


def progress_text(record, objective_names, budget: int | None = None) -> str:
    """The per-generation part of a progress line, short enough for an 80-column
    terminal: evaluations (of ``budget``) and each organ's E_RMS at the best weighted
    fitness, e.g. ``2400/20000 evals, diaphragm 1.23, liver 2.35 mm``. The generation
    and the optimiser's statistics are in :func:`progress_details` (and in the result's
    history)."""
    errors = ", ".join(f"{o} {e:.2f}" for o, e in by_organ(record.best_objectives, objective_names).items())
    count = f"{record.evaluations}" + ("" if budget is None else f"/{budget}")
    return f"{count} evals, {errors} mm"


def progress_details(record) -> str:
    """The generation and the optimiser's statistics (:func:`format_info`) of a record,
    for a detailed progress line (``respfit -v``)."""
    info = format_info(record.info)
    return f"gen {record.generation}" + (f": {info}" if info else "")


def named_params(x) -> dict:
    """Parameter vector ``(15,)`` -> ``{name: {value, unit, symbol}}``."""
    from .model.parameters import PARAMETERS

    return {p.name: {"value": float(v), "unit": p.unit, "symbol": p.symbol}
            for p, v in zip(PARAMETERS, np.asarray(x, dtype=float))}


def run_record(*, state: str, run: int, seed: int, res, problem, identity: dict, wall: float,
               rigid: dict | None = None) -> dict:
    """The record of one finished run: best parameters, per-organ errors at the best,
    with no motion and with the best rigid translation of each organ
    (:func:`respfit.baseline.rigid_translation`), the problem spec, the weights and the
    convergence history."""
    from .model.parameters import near_bounds

    names = problem.objective_names
    best = problem.report(res.x)
    diag = {o: best[o].pop("diagnostics") for o in best}
    front = getattr(res, "front", None)
    return {
        "state": state, "run": int(run), "seed": int(seed), "problem": problem.spec.to_dict(),
        "evaluations": int(res.evaluations), "generations": int(res.generations), "stop_reason": res.stop_reason,
        "wall_time_s": round(wall, 3),
        "objective_time_s": round(float(res.timing.get("objective", 0.0)), 3) if res.timing else None,
        "best_fitness": float(res.fitness), "best_vector": [float(v) for v in res.x],
        "best_params": named_params(res.x),
        "best": best, "identity": identity, "rigid_translation": rigid, "diagnostics_at_best": diag,
        "near_bounds": near_bounds(res.x, problem.space),  # within 1% of a bound: the range, not the data, decided
        "weights_final": None if res.weights is None else by_organ(res.weights, names),
        "history": _monotone(history_entry(r, names) for r in res.history),
        "front": None if front is None else [
            {"vector": [float(v) for v in c.x], "rms_mm": by_organ(c.objectives, names)} for c in front],
        "compromise_rule": None if front is None else _compromise_rule(problem.spec.scalarization),
    }


def _monotone(entries) -> list[dict]:
    """History entries with each organ's best-so-far made a running minimum (optimisers
    whose records carry only the best individual's row give an upper bound per step)."""
    out, low = [], {}
    for e in entries:
        low = {o: min(v, low.get(o, v)) for o, v in e["best_so_far_rms_mm"].items()}
        out.append({**e, "best_so_far_rms_mm": dict(low)})
    return out


def _compromise_rule(scalarization: dict) -> str:
    w = ", ".join(f"{o} {v:.4g}" for o, v in (scalarization.get("weights") or {}).items())
    return f"the member of the front with the lowest weighted sum of E_RMS ({w})"


def worse_than_no_motion(run: dict) -> list[str]:
    """The organs whose final E_RMS in a RUN record is above their no-motion E_RMS: a
    fit that found no better shape than none (usually too small a budget)."""
    return [o for o, b in run["best"].items() if o in run["identity"] and b["rms_mm"] > run["identity"][o]["rms_mm"]]


def summary(runs: list[dict], objective_names) -> dict:
    """Per state: the number of runs, mean evaluations, and per organ the identity
    E_RMS, the best rigid translation's (``rigid_rms_mm``, None in older results) and
    the mean, standard deviation (ddof 1; 0 for one run), min and max over runs of the
    final E_RMS, and ``worse_than_no_motion``: the organs whose mean final E_RMS is
    above their no-motion E_RMS."""
    out = {}
    for state in dict.fromkeys(r["state"] for r in runs):
        rs = [r for r in runs if r["state"] == state]
        organs = {}
        for organ in objective_names:
            v = np.array([r["best"][organ]["rms_mm"] for r in rs])
            rigid = (rs[0].get("rigid_translation") or {}).get(organ)
            organs[organ] = {"identity_rms_mm": rs[0]["identity"][organ]["rms_mm"],
                             "rigid_rms_mm": None if rigid is None else rigid["rms_mm"], "rms_mm_mean": float(v.mean()),
                             "rms_mm_std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                             "rms_mm_min": float(v.min()), "rms_mm_max": float(v.max())}
        out[state] = {"runs": len(rs), "mean_evaluations": float(np.mean([r["evaluations"] for r in rs])),
                      "organs": organs,
                      "worse_than_no_motion": [o for o, v in organs.items() if v["rms_mm_mean"] > v["identity_rms_mm"]]}
    return out


def csv_rows(result: dict) -> str:
    """One CSV summary row per run (with a header line); per-organ columns in the
    result's ``objectives`` order."""
    names = result["objectives"]
    cols = ["state", "run", "seed", "optimizer", "evaluations", "wall_time_s"]
    cols += [f"identity_{o}_rms_mm" for o in names] + [f"{o}_rms_mm" for o in names]
    cols += [f"{o}_hausdorff_mm" for o in names] + [f"{o}_fov_excluded_fraction" for o in names] + ["stop_reason"]
    lines = [",".join(cols)]
    for r in result["runs"]:
        vals = [r["state"], r["run"], r["seed"], result["optimizer"]["name"], r["evaluations"], r["wall_time_s"]]
        vals += [r["identity"][o]["rms_mm"] for o in names] + [r["best"][o]["rms_mm"] for o in names]
        vals += [r["best"][o]["hausdorff_mm"] for o in names]
        vals += [r["best"][o].get("fov_excluded_fraction", 0.0) for o in names] + [r["stop_reason"]]
        lines.append(",".join(f'"{v}"' if isinstance(v, str) and "," in v else str(v) for v in vals))
    return "\n".join(lines) + "\n"


def write_csv(path: str | os.PathLike, result: dict) -> None:
    atomic_write_text(path, csv_rows(result))


def load_result(path: str | os.PathLike) -> dict:
    """A result file written by :func:`respfit.fit.fit`, checked: JSON, this format,
    with complete runs. An error names the file and says what to do."""
    from ._io import read_user_text
    from .checkpoints import checkpoint_dir

    path = Path(path)
    interrupted = checkpoint_dir(path).is_dir()
    text = read_user_text(path, what="result file", hint="give a result file written by 'respfit fit' (fit-*.json)",
                          missing_hint=(f"; {checkpoint_dir(path)} holds an interrupted fit: finish it with "
                                        f"'respfit fit -o {path} --resume'") if interrupted else "")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: is not a respfit result ({exc})") from None
    fmt = data.get("format") if isinstance(data, dict) else None
    if fmt != RESULT_FORMAT:
        old = " (an older respfit's result: fit again with this version)" if str(fmt).startswith("respfit-fit/") else ""
        raise InputError(f"{path}: is not a {RESULT_FORMAT} fit result (format {fmt!r}){old}")
    runs = data.get("runs")
    required = ("state", "run", "seed", "problem", "best_fitness", "best_vector", "best", "identity", "history")
    if not isinstance(runs, list) or not runs or not all(isinstance(r, dict) and all(k in r for k in required) for r in runs) \
            or not isinstance(data.get("bundle"), str) or not isinstance(data.get("optimizer"), dict) \
            or "name" not in data["optimizer"] or not isinstance(data.get("objectives"), list):
        raise InputError(f"{path}: is an incomplete respfit result (it needs runs with {', '.join(required)}, "
                         "and 'bundle', 'optimizer' and 'objectives'); fit again")
    return data


def runs_of_state(result: dict, state: str | None, *, source: str = "result") -> list[dict]:
    """The runs of ``state`` in a result (``state`` None: the result must hold one
    state); an error names ``source`` and the states it holds."""
    states = list(dict.fromkeys(r["state"] for r in result["runs"]))
    if state is None:
        if len(states) > 1:
            raise InputError(f"{source}: it holds several states ({', '.join(states)}); choose one with --state")
        state = states[0]
    runs = [r for r in result["runs"] if r["state"] == state]
    if not runs:
        raise InputError(f"{source}: has no run of state {state!r}; it holds {', '.join(states)}")
    return runs


def total_rms_mm(run: dict) -> float:
    """A run's final E_RMS summed over its organs (mm): what ranks runs against each
    other (their fitnesses may use different weights: an adaptive run's evolve)."""
    total = sum(float(e["rms_mm"]) for e in run["best"].values())
    return total if math.isfinite(total) else math.inf


def best_run(runs) -> dict:
    """The run of ``runs`` (RUN records) with the lowest :func:`total_rms_mm`; ties go
    to the lowest run index."""
    return min(runs, key=lambda r: (total_rms_mm(r), r["run"]))


def pick_run(result: dict, *, state: str | None = None, run: int | None = None, source: str = "result") -> dict:
    """One run record of a result: run ``run`` (0-based) of ``state``, or the state's
    best run (:func:`best_run`). ``state`` may be omitted when the result has one."""
    runs = runs_of_state(result, state, source=source)
    state = runs[0]["state"]
    if run is None:
        return best_run(runs)
    for r in runs:
        if r["run"] == run:
            return r
    raise InputError(f"{source}: state {state!r} has no run {run}; its runs are {', '.join(str(r['run']) for r in runs)}")
