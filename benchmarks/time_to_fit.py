"""Time to a fitted patient: a full-size breath-hold pair, the default fit with its
default stopping rule, beside the source's adaptive-ea, in one run.

    python benchmarks/time_to_fit.py [--bundle BUNDLE [--truth TRUTH.json]] [--workers 2] [--repeats 1]
        [--baseline adaptive-ea] [--no-baseline]

Without ``--bundle`` the model-motion phantom A (full size, seed 1: true parameters
known) is made and prepared in a temporary folder. Each fit is :func:`respfit.fit.fit`
with no optimiser and no budget given (the default fit: ``staged-cma`` and its
``default_budget``), then the baseline with its own defaults, alternating when
``--repeats`` > 1 (medians printed). Printed per method: evaluations, wall time, CPU
seconds of the process tree, E_RMS per organ (and the truth's own, for a phantom), and
the cost of one evaluation split into the model (ChainMail solves and embedding), the
metric (E_RMS of both organs) and the rest (validation, the optimiser, the driver,
the workers' traffic: wall x workers / evaluations minus model and metric). Model and
metric are the median CPU time over 40 parameter vectors 5% of the ranges around the
fit's best and 40 uniform ones, each vector once (a fit never repeats a vector, and
repeating one lets the CPU learn the solve). The kernels are compiled before the first
fit. Peak memory of the process tree beside.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory  # noqa: E402


def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def evaluation_parts(problem, best: np.ndarray, rng) -> tuple[float, float]:
    """Median CPU ms of the model and of the metric per evaluation, over varied vectors."""
    space = problem.space
    u_best = space.to_unit(best[None])[0]
    U = np.vstack([np.clip(u_best + rng.normal(0, 0.05, (40, len(best))), 0, 1), rng.uniform(0, 1, (40, len(best)))])
    model_ms, metric_ms = [], []
    for x in space.from_unit(U):
        t0 = time.process_time()
        surfaces = problem.model.simulate(x)
        t1 = time.process_time()
        for organ in problem.objective_names:
            problem.metrics[organ].rms(surfaces[organ])
        t2 = time.process_time()
        model_ms.append(1e3 * (t1 - t0))
        metric_ms.append(1e3 * (t2 - t1))
    return statistics.median(model_ms), statistics.median(metric_ms)


def one_fit(bundle: Path, out: Path, optimizer: str | None, workers: int) -> dict:
    from respfit.fit import fit

    kw = {} if optimizer is None else {"optimizer": optimizer}
    cpu0, t0 = _cpu_s(), time.perf_counter()
    with PeakMemory() as peak:
        result = fit(bundle, output=out, workers=workers, if_exists="replace", **kw)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    (run,) = result["runs"]
    return {"optimizer": result["optimizer"]["name"], "evaluations": run["evaluations"], "wall_s": wall,
            "cpu_s": cpu, "peak_gib": peak.gib, "rms": {o: v["rms_mm"] for o, v in run["best"].items()},
            "best": np.array(run["best_vector"], dtype=float), "state": run["state"], "stop": run["stop_reason"]}


def main(argv=None) -> int:
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem
    from respfit.warmup import warm_up

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, help="a prepared breath-hold pair (default: phantom A, full size)")
    ap.add_argument("--truth", type=Path, help="with --bundle of a model-motion phantom: its truth.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline", default="adaptive-ea")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="respfit-time-to-fit-"))
    truth = json.loads(args.truth.read_text()) if args.truth else None
    if args.bundle is None:
        from respfit.phantom import make_phantom
        from respfit.prepare import prepare

        make_phantom(work / "phantom", case="A", motion="model", seed=1)
        args.bundle = prepare([work / "phantom" / "inhale.nii.gz", work / "phantom" / "exhale.nii.gz"],
                              work / "bundle").path
        truth = json.loads((work / "phantom" / "truth.json").read_text())
    patient = load_patient(args.bundle)
    state = [s for s in patient.states if s != patient.reference][0]
    warm_up(args.bundle, state, workers=args.workers)
    problem = RespirationProblem(patient, state)
    floor = None
    if truth is not None:
        from respfit.model.parameters import NAMES

        x_true = np.array([truth["motion"]["state_parameters"][state][n] for n in NAMES])
        floor = dict(zip(problem.objective_names, problem.errors(x_true)))

    methods = [None] + ([] if args.no_baseline else [args.baseline])
    runs: dict = {m: [] for m in methods}
    for r in range(args.repeats):
        for m in (methods if r % 2 == 0 else methods[::-1]):
            runs[m].append(one_fit(args.bundle, work / f"fit-{m or 'default'}-{r}.json", m, args.workers))
            print(f"  {runs[m][-1]['optimizer']}: {runs[m][-1]['evaluations']:,} evaluations, "
                  f"{runs[m][-1]['wall_s']:.1f} s", file=sys.stderr, flush=True)

    rng = np.random.default_rng(0)
    print(f"{args.bundle} ({state}), {args.workers} worker(s), {args.repeats} repeat(s); medians")
    if floor:
        print("the truth's own E_RMS: " + ", ".join(f"{o} {v:.3f} mm" for o, v in floor.items()))
    head = ("| fit | evaluations | wall s | CPU s | E_RMS mm (" + " / ".join(problem.objective_names) +
            ") | model ms | metric ms | rest ms | per evaluation ms x workers | peak GiB | stop |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for m, rs in runs.items():
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        model_ms, metric_ms = evaluation_parts(problem, rs[0]["best"], rng)
        per_eval = 1e3 * med("wall_s") * args.workers / med("evaluations")
        rms = " / ".join(f"{statistics.median(r['rms'][o] for r in rs):.3f}" for o in problem.objective_names)
        label = f"{rs[0]['optimizer']}" + (" (default fit)" if m is None else "")
        print(f"| {label} | {med('evaluations'):,.0f} | {med('wall_s'):.1f} | {med('cpu_s'):.1f} | {rms} | "
              f"{model_ms:.2f} | {metric_ms:.2f} | {per_eval - model_ms - metric_ms:.2f} | {per_eval:.2f} | "
              f"{max(r['peak_gib'] for r in rs):.2f} | {rs[0]['stop']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
