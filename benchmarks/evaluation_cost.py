"""The cost of one fitting evaluation, this tree against a baseline revision, side by side.

    python benchmarks/evaluation_cost.py BUNDLE [--params TRUTH.json] [--baseline 0e24b4b]
        [--points 24] [--rounds 7] [--batch 12] [--startups 3] [--fit-budget 0]

The baseline's ``respfit`` package is exported from git (``git archive``, into a
temporary folder) and both versions run at once, each in its own worker process,
driven in alternation: round r times baseline then this tree (reversed every other
round), so that other load on the shared machine falls on both alike. Every number is
the worker's CPU time (``time.process_time``), the median over ``--rounds`` of the mean
over one pass through ``--points`` different parameter vectors of a kind: a pass
through varied vectors, not one vector repeated, so that the branch predictor and the
caches see what a fit shows them (repeating one vector makes a ChainMail solve look a
third cheaper than it is). Kinds: ``given`` (the parameters, e.g. a model-motion
phantom's truth, each coordinate jittered by 0.5% of its range), ``5% away`` (5% of the
ranges from them, random signs), ``random`` (uniform in the ranges): a fit's end,
middle and start.

Parts, per evaluation:

- model: ``RespirationModel._run`` (membership sets, both ChainMail solves, the
  embeddings, the liver's attachment targets);
- metric: E_RMS of every organ (quadrature samples and exact distances) on the
  surfaces just simulated (model and metric are timed in one pass, each vector's
  model then its metric, as an evaluation runs them);
- errors(): ``RespirationProblem.errors`` of one vector (model + metric + its own
  Python);
- evaluate: ``RespirationProblem.evaluate`` of batches of ``--batch`` vectors, per
  candidate (the batch check and the loop besides);
- overhead: evaluate less model and metric.

Also: the warm start-up (numba's cache filled; wall time of a fresh process to import
respfit, load the bundle, build the problem and evaluate once; median of
``--startups``), the worker's peak resident memory, and, with ``--fit-budget N``, the
wall and CPU time of ``respfit fit BUNDLE --optimizer cma --budget N --workers 1``
for each version (one after the other, baseline first) with the best E_RMS each found.
E_RMS of both versions on the same vectors are compared too (largest difference, mm).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
KINDS = ("given", "5% away", "random")
PARTS = ("model", "metric", "errors()", "evaluate", "overhead")


# --------------------------------------------------------------------------- worker


def _points(problem, params: Path | None, state: str, n: int):
    """``{kind: (n, 15) array}`` of parameter vectors (seeded, the same in both workers)."""
    import numpy as np

    from respfit.model.parameters import NAMES

    space = problem.space
    if params is None:
        x = space.from_unit(np.full(15, 0.5))
    elif params.name == "truth.json":
        truth = json.loads(params.read_text())
        x = np.array([truth["motion"]["state_parameters"][state][k] for k in NAMES])
    else:
        from respfit.model.parameters import load_params

        x = load_params(params)
    rng = np.random.default_rng(0)
    u = space.to_unit(x)
    given = np.clip(u + 0.005 * rng.uniform(-1, 1, size=(n, 15)), 0, 1)
    near = np.clip(u + 0.05 * rng.choice([-1, 1], size=(n, 15)), 0, 1)
    far = rng.random((n, 15))
    return {k: np.array([space.from_unit(r) for r in U]) for k, U in zip(KINDS, (given, near, far))}


def _pass_ms(fn, items) -> float:
    """CPU ms per item of one pass of ``fn`` over ``items``."""
    t0 = time.process_time()
    for it in items:
        fn(it)
    return 1e3 * (time.process_time() - t0) / len(items)


def _worker(args) -> None:
    t_start = time.perf_counter()
    sys.path.insert(0, str(args.src))
    import numpy as np

    import respfit
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    if not Path(respfit.__file__).resolve().is_relative_to(Path(args.src).resolve()):
        raise SystemExit(f"worker: imported respfit from {respfit.__file__}, not from {args.src}")
    patient = load_patient(args.bundle, verify_hashes=False)
    state = args.state or patient.target_states[0]
    problem = RespirationProblem(patient, state)
    points = _points(problem, args.params, state, args.points)
    problem.errors(points["given"][0])
    startup = time.perf_counter() - t_start
    if args.startup_only:
        print(json.dumps({"startup_s": startup}), flush=True)
        return
    model = problem.model
    organs = problem.objective_names
    errors = {k: [problem.errors(p).tolist() for p in P] for k, P in points.items()}
    batches = {k: [P[i:i + args.batch] for i in range(0, len(P), args.batch)] for k, P in points.items()}
    print(json.dumps({"startup_s": startup, "errors": errors}), flush=True)
    for line in sys.stdin:
        if line.strip() != "round":
            break
        out = {}
        for k in KINDS:
            P = points[k]
            m = q = 0.0
            for x in P:  # model then metric, as an evaluation interleaves them
                t0 = time.process_time()
                surfaces = model._run(x).surfaces
                t1 = time.process_time()
                for o in organs:
                    problem.metrics[o].rms(surfaces[o])
                t2 = time.process_time()
                m += t1 - t0
                q += t2 - t1
            m, q = 1e3 * m / len(P), 1e3 * q / len(P)
            e = _pass_ms(problem.errors, P)
            t0 = time.process_time()
            for X in batches[k]:
                problem.evaluate(X)
            ev = 1e3 * (time.process_time() - t0) / len(P)
            out[k] = {"model": m, "metric": q, "errors()": e, "evaluate": ev, "overhead": ev - m - q}
        out["peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(out), flush=True)


# --------------------------------------------------------------------------- driver


def _export(rev: str, into: Path) -> Path:
    """The ``respfit`` package of git revision ``rev`` exported under ``into``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "respfit"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _spawn(src: Path, args, *extra) -> subprocess.Popen:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--src", str(src), str(args.bundle),
           "--points", str(args.points), "--batch", str(args.batch), *extra]
    if args.params is not None:
        cmd += ["--params", str(args.params)]
    if args.state:
        cmd += ["--state", args.state]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _fit(src: Path, args, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    cmd = [sys.executable, "-m", "respfit", "fit", str(args.bundle), "--optimizer", "cma", "--budget",
           str(args.fit_budget), "--workers", "1", "--seed", "0", "-o", str(out), "-q", "--force"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=out.parent)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = json.loads(out.read_text())
    return {"wall_s": wall, "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
            "best": _best_errors(result)}


def _best_errors(result: dict):
    """The best run's per-organ E_RMS of a fit result, as recorded (for the comparison)."""
    found = []

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("rms_mm", "errors", "best_errors") and isinstance(value, (int, float, list)):
                    found.append((key, value))
                else:
                    walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(result)
    return found[:4]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--params", type=Path, default=None, help="a parameter file or a phantom's truth.json")
    ap.add_argument("--state", default=None)
    ap.add_argument("--baseline", default="0e24b4b", help="git revision of the 'before' (default 0e24b4b)")
    ap.add_argument("--points", type=int, default=24, help="parameter vectors of each kind (default 24)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=12, help="candidates per evaluate() call (default 12)")
    ap.add_argument("--startups", type=int, default=3)
    ap.add_argument("--fit-budget", type=int, default=0, help="also time a cma fit of this budget (0: no)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--startup-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--src", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.bundle = args.bundle.resolve()
    args.params = args.params.resolve() if args.params else None
    if args.worker:
        return _worker(args)

    import numpy as np

    with tempfile.TemporaryDirectory(prefix="respfit-evaluation-cost-") as tmp:
        tmp = Path(tmp)
        (tmp / "baseline").mkdir()
        sources = {"baseline": _export(args.baseline, tmp / "baseline"), "new": ROOT}
        for name, src in sources.items():  # fill numba's cache before anything is timed
            subprocess.run(_spawn(src, args, "--startup-only").args, check=True, capture_output=True)
        workers = {name: _spawn(src, args) for name, src in sources.items()}
        first = {name: json.loads(w.stdout.readline()) for name, w in workers.items()}
        rows = {name: [] for name in workers}
        order = list(workers)
        for r in range(args.rounds):
            for name in (order if r % 2 == 0 else order[::-1]):
                workers[name].stdin.write("round\n")
                workers[name].stdin.flush()
                rows[name].append(json.loads(workers[name].stdout.readline()))
        for w in workers.values():
            w.stdin.close()
            w.wait()
        startups = {name: [] for name in sources}
        for _ in range(args.startups):
            for name, src in sources.items():
                run = subprocess.run(_spawn(src, args, "--startup-only").args, check=True, capture_output=True,
                                     text=True)
                startups[name].append(json.loads(run.stdout)["startup_s"])
        fits = {}
        if args.fit_budget:
            for name, src in sources.items():
                fits[name] = _fit(src, args, tmp / f"fit-{name}.json")

    med = {name: {k: {p: float(np.median([row[k][p] for row in rows[name]])) for p in PARTS} for k in KINDS}
           for name in rows}
    diff = max(float(np.max(np.abs(np.array(first["new"]["errors"][k]) - np.array(first["baseline"]["errors"][k]))))
               for k in KINDS)
    print(f"{args.bundle}: {args.points} vectors of each kind, median of {args.rounds} alternating rounds, "
          f"CPU ms per evaluation; baseline {args.baseline} vs this tree")
    print(f"\n{'part':<12}" + "".join(f"{k + ' base':>14}{'new':>9}{'ratio':>7}" for k in KINDS))
    for p in PARTS:
        cells = ""
        for k in KINDS:
            b, n = med["baseline"][k][p], med["new"][k][p]
            cells += f"{b:14.3f}{n:9.3f}{n / b if b > 0 else float('nan'):7.2f}"
        print(f"{p:<12}" + cells)
    print("\nshares of evaluate (model / metric / overhead):")
    for name in med:
        print(f"  {name:<9}" + "   ".join(
            f"{k}: " + " / ".join(f"{med[name][k][p] / med[name][k]['evaluate']:.0%}" for p in ("model", "metric", "overhead"))
            for k in KINDS))
    print(f"\nlargest |E_RMS new - baseline| over the {3 * args.points} vectors: {diff:.3g} mm")
    for name in sources:
        peak = max(row["peak_mib"] for row in rows[name])
        print(f"{name:<9} warm start-up {np.median(startups[name]):.2f} s (median of {args.startups}: import, bundle, "
              f"problem, one evaluation); worker peak memory {peak:.0f} MiB")
    for name, f in fits.items():
        print(f"{name:<9} fit (cma, budget {args.fit_budget}, 1 worker): wall {f['wall_s']:.1f} s, CPU {f['cpu_s']:.1f} s; "
              f"recorded {f['best']}")
    if len(fits) == 2:
        print(f"fit wall ratio new / baseline: {fits['new']['wall_s'] / fits['baseline']['wall_s']:.2f}")


if __name__ == "__main__":
    main()
