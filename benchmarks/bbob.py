"""COCO bbob: respfit-cma through ``respfit.optimize`` against pycma's own ``cma.fmin2``.

Every bbob function (default all 24, D = 10, instance 1) is run by each method with
each restart mode (IPOP and BIPOP) in the same process pool, with a budget of
``budget_factor * D`` evaluations. A run scores the targets ``f_opt + 10^k``,
k = 2, 1, ..., -8 (11 targets), that the best of its first ``budget`` evaluations
reaches; the table gives the targets reached per function, and the fraction of all
(function, target, run) triples reached. f_opt comes from COCO itself (the
problem's optimum, written by cocoex's ``_best_parameter("print")``, evaluated once).

The methods (all get the same start rule, initial step, population, restarts and
incpopsize: respfit-cma's resolved settings, converted to bbob's units):

- ``respfit-cma``: ``respfit.optimizers.optimize(f, [(-5, 5)] * D, "cma", ...)``:
  pycma on respfit's unit cube, bounds handled as the plugin's ``boundary`` setting
  says;
- ``fmin2``: ``cma.fmin2(f, x0, sigma0 * 10, {"bounds": [-5, 5], "BoundaryHandler":
  the same handler, "tolfun": ..., "tolx": ... * 10, ...}, restarts=..., bipop=...)``:
  pycma's own restart loop in bbob's own coordinates, with the same bound handling
  (respfit-cma's ``BoundPenalty`` for ``boundary="penalty"``: pycma 4's own computes no
  penalty) and tolerances. respfit-cma's ``stagnation`` rule has no fmin2 equivalent;
  on this suite it changes no cell of the table;
- ``fmin2, no bounds`` (``--unbounded``): fmin2 without bounds, as COCO's pycma
  examples run it (bbob's optimum lies in [-4, 4]^D; only the evaluated points may
  leave the box), to show what the bound handling itself costs.

Seeds are fixed (run r of function f uses seed ``1000 * f + r`` on every side), so
the table is reproducible bit for bit; the two sides differ in their random streams.
One run per function is not enough to compare two methods: a single run's fraction
over the 24 functions spread from 0.52 to 0.65 for one method (measured), so the
default is 5 runs per cell, and the summary gives the range of a single run's
fraction and the standard error of the difference.

    python benchmarks/bbob.py [--dimension 10] [--budget-factor 1000] [--functions 1-24]
        [--instance 1] [--runs 5] [--modes ipop,bipop] [--methods respfit-cma,fmin2]
        [--unbounded] [--workers N] [--set key=value ...] [--json FILE]

The default (24 functions x 2 restart modes x 2 methods x 5 runs = 480 runs of
10,000 evaluations) took 8-19 minutes on 2 shared cores (720 runs with --unbounded: 12-16),
peak memory 0.4 GiB; ``--runs 1`` about a fifth of that.

``--set`` passes a respfit-cma setting (e.g. ``--set boundary=penalty``); fmin2 gets
its equivalent. Needs the COCO package ``coco-experiment``, pycma and respfit-cma
(``pip install -e ".[bbob]" ./plugins/respfit-cma``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory  # noqa: E402

TARGET_EXPONENTS = np.arange(2, -9, -1, dtype=float)  # 10^2 ... 10^-8: 11 targets
METHODS = ("respfit-cma", "fmin2")
UNBOUNDED = "fmin2, no bounds"

_SUITES: dict = {}


def problem(fid: int, dimension: int, instance: int):
    """The bbob problem (function ``fid``, ``dimension``, ``instance``) from a suite cached per process."""
    import cocoex

    key = (dimension, instance)
    if key not in _SUITES:
        _SUITES[key] = cocoex.Suite("bbob", f"instances:{instance}", f"dimensions:{dimension}")
    return _SUITES[key].get_problem_by_function_dimension_instance(fid, dimension, instance)


def f_opt(prob) -> float:
    """The problem's optimal value, from COCO's own optimum (written to a file by cocoex)."""
    here = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            prob._best_parameter("print")
            x_opt = np.loadtxt(os.path.join(tmp, "._bbob_problem_best_parameter.txt"))
        finally:
            os.chdir(here)
    return float(prob(x_opt))


class Recorder:
    """The problem as an objective that keeps the best value of its first ``budget`` evaluations
    (fmin2 evaluates each run's final mean too, so it may call it a few times more)."""

    def __init__(self, prob, budget: int):
        self.problem, self.budget = prob, budget
        self.count, self.best = 0, math.inf

    def __call__(self, x) -> float:
        f = float(self.problem(np.asarray(x, dtype=np.float64)))
        self.count += 1
        if self.count <= self.budget and f < self.best:
            self.best = f
        return f

    def batch(self, X):
        return np.array([self(x) for x in X])


#: pycma's own values of the settings an older respfit-cma did not have
PYCMA_DEFAULTS = {"tolfun": 1e-11, "tolx": 1e-11}


def resolved_settings(given: dict) -> dict:
    """respfit-cma's settings with the defaults filled in (the plugin's own table;
    pycma's values for settings the installed plugin does not have)."""
    from respfit.optimizers import get_optimizer

    return {**PYCMA_DEFAULTS, **get_optimizer("cma", **given).validated_settings()}


def run_respfit(prob, budget: int, seed: int, settings: dict) -> dict:
    from respfit.optimizers import optimize

    rec = Recorder(prob, budget)
    bounds = np.stack([prob.lower_bounds, prob.upper_bounds], axis=1)
    res = optimize(rec.batch, bounds, "cma", budget=budget, seed=seed, vectorized=True, **settings)
    runs = res.history[-1].info["run"] + 1 if res.history else 0
    return {"best": rec.best, "runs": int(runs), "evaluations": rec.count}


def run_fmin2(prob, budget: int, seed: int, settings: dict, *, bounded: bool) -> dict:
    import cma

    rec = Recorder(prob, budget)
    lo, hi = prob.lower_bounds, prob.upper_bounds
    rng = np.random.default_rng(seed)
    if settings["start"] == "center":
        x0 = list((lo + hi) / 2)
    else:
        def x0():
            return lo + rng.random(lo.size) * (hi - lo)
    options = {"maxfevals": budget, "seed": seed + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0}
    if bounded:
        options["bounds"] = [lo.tolist(), hi.tolist()]
        options["BoundaryHandler"] = cma.BoundTransform if settings["boundary"] == "transform" else penalty_handler()
    options["tolfun"] = settings["tolfun"]
    options["tolx"] = settings["tolx"] * float(hi[0] - lo[0])
    if settings["population_size"] is not None:
        options["popsize"] = settings["population_size"]
    es = cma.fmin2(rec, x0, settings["sigma0"] * float(hi[0] - lo[0]), options,
                   restarts={"maxrestarts": settings["restarts"], "maxfevals": budget},
                   incpopsize=settings["incpopsize"], bipop=settings["restart_mode"] == "bipop")[1]
    return {"best": rec.best, "runs": len(es.all_stoppings) - 1, "evaluations": rec.count}


def penalty_handler():
    """The plugin's BoundPenalty (pycma's, with the penalty pycma 4 computes as 0 measured
    again); pycma's own, if the installed plugin has none."""
    try:
        from respfit_cma._bounds import BoundPenalty
    except ImportError:
        import cma

        return cma.BoundPenalty
    return BoundPenalty


def run_task(task: tuple) -> tuple:
    """One (function, method, mode, run): the number of targets reached and the run's facts."""
    fid, method, mode, r, dimension, instance, budget, given = task
    prob = problem(fid, dimension, instance)
    fopt = f_opt(prob)
    settings = dict(given, restart_mode=mode)
    seed = 1000 * fid + r
    t0 = time.perf_counter()
    if method == "respfit-cma":
        out = run_respfit(prob, budget, seed, settings)
    else:
        out = run_fmin2(prob, budget, seed, resolved_settings(settings), bounded=method != UNBOUNDED)
    out["seconds"] = time.perf_counter() - t0
    out["reached"] = int(np.sum(out["best"] - fopt <= 10.0 ** TARGET_EXPONENTS))
    out["delta_f"] = float(out["best"] - fopt)
    return task[:4], out


def parse_functions(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def parse_setting(text: str):
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"--set {text!r}: expected key=value, e.g. boundary=penalty")
    try:
        value = json.loads(value)
    except json.JSONDecodeError:
        pass
    return key, value


def boundary_text(settings: dict) -> str:
    return {"transform": "cma.BoundTransform", "penalty": "BoundPenalty"}[settings["boundary"]]


def fraction_per_run(results: dict, fids, method: str, mode: str, runs: int) -> list[float]:
    """The fraction of (function, target) pairs reached by run r of every function, per r."""
    n_t = len(TARGET_EXPONENTS)
    return [sum(results[(fid, method, mode, r)]["reached"] for fid in fids) / (n_t * len(fids)) for r in range(runs)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dimension", type=int, default=10)
    parser.add_argument("--budget-factor", type=int, default=1000)
    parser.add_argument("--functions", default="1-24", help="bbob function numbers, e.g. 1-24 or 10,11,12")
    parser.add_argument("--instance", type=int, default=1)
    parser.add_argument("--runs", type=int, default=5, help="runs per function, method and restart mode")
    parser.add_argument("--modes", default="ipop,bipop", help="restart modes, comma separated")
    parser.add_argument("--methods", default=",".join(METHODS), help="methods, comma separated: "
                        + ", ".join(METHODS))
    parser.add_argument("--unbounded", action="store_true", help=f"also run {UNBOUNDED!r}")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: one per core)")
    parser.add_argument("--set", dest="settings", action="append", type=parse_setting, default=[],
                        metavar="KEY=VALUE", help="a respfit-cma setting (fmin2 gets its equivalent)")
    parser.add_argument("--json", help="also write every run's facts to this file")
    args = parser.parse_args()

    import cma
    import respfit_cma

    d, budget = args.dimension, args.budget_factor * args.dimension
    given = dict(args.settings)
    settings = resolved_settings(given)
    modes = args.modes.split(",")
    methods = tuple(args.methods.split(",")) + ((UNBOUNDED,) if args.unbounded else ())
    fids = parse_functions(args.functions)
    tasks = [(fid, method, mode, r, d, args.instance, budget, given)
             for fid in fids for mode in modes for method in methods for r in range(args.runs)]
    results: dict = {}
    t0 = time.perf_counter()
    with PeakMemory() as peak, ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for i, (key, out) in enumerate(pool.map(run_task, tasks), 1):
            results[key] = out
            if key[1:] == (methods[-1], modes[-1], args.runs - 1):
                print(f"  f{key[0]} done ({i}/{len(tasks)} runs, {time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - t0

    n_t = len(TARGET_EXPONENTS)
    print()
    print(f"COCO bbob, D = {d}, instance {args.instance}, budget {args.budget_factor} x D = {budget} "
          f"evaluations, {args.runs} run(s) per cell (seeds 1000 f + r): targets f_opt + 10^k, k = 2..-8, "
          f"reached (of {n_t * args.runs} per cell)")
    print(f"respfit-cma {respfit_cma.__version__}, pycma {cma.__version__}; settings: "
          f"{json.dumps({k: v for k, v in settings.items() if k != 'restart_mode'})}")
    print("fmin2 gets the same start rule, sigma0 (x 10), population, restarts, incpopsize, tolfun and tolx "
          "(x 10); it has no equivalent of respfit-cma's stagnation setting")
    print(f"bounds [-5, 5]^D: respfit-cma maps them onto [0, 1]^D and gives pycma bounds=[0, 1] with "
          f"{boundary_text(settings)}; fmin2 gets bounds=[-5, 5] with {boundary_text(settings)}"
          + (f"; {UNBOUNDED!r} has no bounds (its points may leave [-5, 5]^D, where bbob is defined too)" if args.unbounded else ""))
    cols = [(mode, m) for mode in modes for m in methods]
    width = max(12, *(len(m) + 2 for m in methods))
    print(f"{'':>9s}" + "".join(f"{mode:>{width * len(methods)}s}" for mode in modes))
    print(f"{'function':>9s}" + "".join(f"{m:>{width}s}" for _, m in cols))
    print("-" * (9 + width * len(cols)))
    for fid in fids:
        row = "".join(f"{sum(results[(fid, m, mode, r)]['reached'] for r in range(args.runs)):>{width}d}"
                      for mode, m in cols)
        print(f"{'f' + str(fid):>9s}" + row)
    print("-" * (9 + width * len(cols)))
    per_run = {c: fraction_per_run(results, fids, c[1], c[0], args.runs) for c in cols}
    print(f"{'fraction':>9s}" + "".join(f"{statistics.fmean(per_run[c]):>{width}.3f}" for c in cols))
    if args.runs > 1:
        print(f"{'one run':>9s}" + "".join(f"{f'{min(per_run[c]):.2f}-{max(per_run[c]):.2f}':>{width}s}"
                                           for c in cols) + "   (range of a single run's fraction)")
    print()
    for mode in modes if {"fmin2", "respfit-cma"} <= set(methods) else ():
        a, b = per_run[(mode, "respfit-cma")], per_run[(mode, "fmin2")]
        diff = statistics.fmean(a) - statistics.fmean(b)
        se = math.sqrt((statistics.variance(a) + statistics.variance(b)) / args.runs) if args.runs > 1 else math.nan
        print(f"{mode}: respfit-cma {statistics.fmean(a):.3f}, fmin2 {statistics.fmean(b):.3f}, difference "
              f"{diff:+.3f} (standard error {se:.3f}); within 0.02: {'yes' if abs(diff) <= 0.02 else 'NO'}")
    for m in methods:
        secs = sorted(o["seconds"] for k, o in results.items() if k[1] == m)
        print(f"median seconds per run, {m}: {statistics.median(secs):.2f}")
    print(f"wall time {wall:.0f} s with {args.workers} worker(s); peak memory {peak.gib:.2f} GiB (all processes)")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump([{"function": k[0], "method": k[1], "mode": k[2], "run": k[3], **v}
                       for k, v in sorted(results.items())], handle, indent=1)


if __name__ == "__main__":
    main()
