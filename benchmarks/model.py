"""Speed and well-posedness of the respiration model.

    python benchmarks/model.py [--bundle BUNDLE] [--batch 200] [--repeats 15] [--baseline REV] [--quick]

Without ``--bundle`` a phantom (case A, breath-hold) is made and prepared in a
temporary folder (about a minute): the default 2,000 vertices per organ.

Prints, on one core:
1. one simulation of liver and diaphragm (hand-chosen parameters): per organ, the time
   of each stage of the ChainMail solve (order, placement, spreading, relaxation,
   residual) and of the whole solve; the whole simulation (median / min over repeats)
   for the fast (numba) kernel, the vectorised-numpy backend, and the kernel of the
   ``--baseline`` git revision (before the fixed-count rewrite), with ratios measured
   in this run; the plain reference implementation of tests/test_chainmail.py (one
   organ of the small stand-in patient only: it is pure Python);
2. simulations per second for a batch of ``--batch`` random parameter vectors (fast
   kernel, and the baseline on the same vectors), with the residual link violations
   (the constraints "as met");
3. well-posedness: the largest vertex change when the relaxation sweeps are doubled,
   and against a 16-fold count (the relaxation's solution);
4. ruggedness: each parameter scanned alone around a fitted optimum (basic-ga on the
   plain fitness 0.33 E_diaph + 0.67 E_liver against the exhale state, 3,000
   evaluations, seed 0; fitted separately for the hard and the smooth membership
   settings): the largest jump of the fitness (mm) between neighbouring scan points,
   and the number of jumps > 0.1 mm.
Peak memory (ru_maxrss) at the end. Machine load (other users) is printed too:
timings on a shared machine are upper bounds.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

HAND = dict(liver_compression=0.1, liver_stretch=0.1, liver_shear=0.1, diaphragm_compression=0.2,
            diaphragm_stretch=0.2, diaphragm_shear=0.2, plane_a=0.0, plane_b=0.0, plane_c=1.0, plane_d=-5.0,
            d_ribs=10.0, force_x=2.5, force_y=4.5, force_z=15.0, d_diaph=15.0)


def _timed(fn, repeats):
    fn()  # warm up (numba compile, caches)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(np.min(ts))


def _baseline_kernel(rev: str):
    """The chainmail module of git revision ``rev`` (imported from ``git show``), or None."""
    import importlib.util
    import subprocess

    try:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:respfit/model/chainmail.py"], check=True,
                              capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"   (baseline {rev} not available: {exc})")
        return None
    folder = Path(tempfile.mkdtemp(prefix="respfit-bench-baseline-"))
    path = folder / "chainmail_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("respfit.model._chainmail_baseline", path)
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "respfit.model"
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


class _Kernel:
    """Stands in for respfit.model.chainmail inside respiration.py: the baseline's solve
    with its own default settings (the model's graphs carry every field it reads)."""

    def __init__(self, module):
        self.module = module
        self.opts = module.SolverSettings()

    def solve_unchecked(self, graph, weight, target, lo, hi, rad, _opts):
        return self.module.solve_unchecked(graph, weight, target, lo, hi, rad, self.opts)


def _with_kernel(kernel, fn):
    """Run ``fn()`` with respiration.py's ChainMail module replaced by ``kernel``."""
    from respfit.model import respiration

    saved = respiration.cm
    respiration.cm = kernel
    try:
        return fn()
    finally:
        respiration.cm = saved


def _stage_times(model, p, repeats):
    """Per organ: (n nodes, n links, active links, {stage: min ms}) of one ChainMail solve."""
    from respfit.model import chainmail as cm

    captured = {}

    class Spy:
        def __getattr__(self, name):
            return getattr(cm, name)

        def solve_unchecked(self, graph, weight, target, lo, hi, rad, opts):
            captured[graph.n_nodes] = (graph, weight.copy(), target.copy(), lo, hi, rad)
            return cm.solve_unchecked(graph, weight, target, lo, hi, rad, opts)

    _with_kernel(Spy(), lambda: model.run(p))
    opts = model.settings.solver
    out = {}
    for organ in model.organs:
        g = model.graphs[organ]
        _, w, t, lo, hi, rad = captured[g.n_nodes]
        hard = w >= 1.0
        eps2 = cm.VIOLATION_EPS ** 2
        level, order = cm._levels(g.indptr, g.neighbours, hard)
        act = cm._active_links(g.links, hard)
        ab, P, pos = cm._pack(g.links, g.directions, lo, hi, rad, hard, act)
        x = cm._place(g.rest, g.indptr, g.neighbours, g.link_of, g.sign, pos, P, w, t, hard, order, level,
                      opts.placement_iterations, eps2)
        xs = x.copy()
        cm._spread(xs, ab, P, hard, opts.spread_sweeps, eps2, cm.SPREAD_SOFTNESS_MM ** 2, cm.SPREAD_OMEGA,
                   cm.SPREAD_MOMENTUM, g.indptr, g.link_of, pos)
        deg = np.diff(g.indptr).astype(np.float64)
        kappa = np.zeros(g.n_nodes)
        q = opts.regularisation / (g.lipschitz + opts.regularisation)
        mom = (1.0 - np.sqrt(q)) / (1.0 + np.sqrt(q))
        stages = {
            "order": lambda: cm._levels(g.indptr, g.neighbours, hard),
            "placement": lambda: cm._place(g.rest, g.indptr, g.neighbours, g.link_of, g.sign, pos, P, w, t, hard,
                                           order, level, opts.placement_iterations, eps2),
            "pack": lambda: cm._pack(g.links, g.directions, lo, hi, rad, hard, cm._active_links(g.links, hard)),
            "spreading": lambda: cm._spread(x.copy(), ab, P, hard, opts.spread_sweeps, eps2, cm.SPREAD_SOFTNESS_MM ** 2,
                                            cm.SPREAD_OMEGA, cm.SPREAD_MOMENTUM, g.indptr, g.link_of, pos),
            "relaxation": lambda: cm._relax(xs.copy(), deg, ab, P, hard, kappa, t, opts.sweeps, eps2,
                                            opts.regularisation, g.lipschitz, mom, g.indptr, g.link_of, pos),
            "residual": lambda: cm._residual_numba(xs, g.links, g.directions, lo, hi, rad, hard, eps2),
            "whole solve": lambda: cm.solve_unchecked(g, w, t, lo, hi, rad, opts),
        }
        out[organ] = (g.n_nodes, g.n_links, len(act), {k: _timed(f, repeats)[1] * 1e3 for k, f in stages.items()})
    return out


def _bundle(path: str | None):
    from respfit.patient import load_patient

    if path:
        return load_patient(path)
    from respfit.phantom import make_phantom
    from respfit.prepare import prepare

    tmp = Path(tempfile.mkdtemp(prefix="respfit-bench-model-"))
    print(f"making and preparing phantom A in {tmp} ...", flush=True)
    make_phantom(tmp / "A", case="A")
    return prepare([tmp / "A" / "inhale.nii.gz", tmp / "A" / "exhale.nii.gz"], tmp / "bundle", workers=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", help="a prepared bundle (default: phantom A, prepared now)")
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--baseline", default="313bb0f", help="git revision whose kernel is the 'before' (default: "
                    "313bb0f, the converging 400-capped relaxation)")
    ap.add_argument("--quick", action="store_true", help="smaller batch and scans")
    args = ap.parse_args()
    if args.quick:
        args.batch, args.repeats = min(args.batch, 30), min(args.repeats, 5)

    from respfit.model import chainmail as cm
    from respfit.model.parameters import DEFAULT_SPACE as S
    from respfit.model.parameters import NAMES
    from respfit.model.respiration import RespirationModel

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}")
    patient = _bundle(args.bundle)
    t = time.perf_counter()
    model = RespirationModel.from_patient(patient)
    build = time.perf_counter() - t
    for o in model.organs:
        g = model.graphs[o]
        print(f"{o:>9}: {len(model.surfaces[o].vertices)} surface vertices, {g.n_nodes} nodes, {g.n_links} links")
    print(f"model built in {build:.2f} s (precomputation, once per patient)")
    p = S.from_dict(HAND)

    # 1. one simulation: stages, then fast vs numpy backend vs baseline kernel
    print("\n1. one simulation (liver + diaphragm), hand-chosen parameters")
    print(f"   ChainMail stages, min ms over {args.repeats} repeats (placement {model.settings.solver.placement_iterations} "
          f"passes, spreading {model.settings.solver.spread_sweeps} sweeps, relaxation {model.settings.solver.sweeps} "
          f"sweeps):")
    stages = _stage_times(model, p, args.repeats)
    names = list(next(iter(stages.values()))[3])
    print(f"   {'organ':<10} {'nodes':>6} {'links':>6} {'active':>6} " + " ".join(f"{k:>11}" for k in names))
    for organ, (nn, nl, na, t) in stages.items():
        print(f"   {organ:<10} {nn:>6} {nl:>6} {na:>6} " + " ".join(f"{t[k]:>11.3f}" for k in names))
    med_fast, min_fast = _timed(lambda: model.run(p), args.repeats)
    from _chainmail_numpy import NumpyKernel

    med_np, min_np = _with_kernel(NumpyKernel(), lambda: _timed(lambda: model.run(p), max(2, args.repeats // 5)))
    a, b = model.run(p), _with_kernel(NumpyKernel(), lambda: model.run(p))
    diff = max(np.abs(a.surfaces[o] - b.surfaces[o]).max() for o in a.surfaces)
    base = _baseline_kernel(args.baseline)
    print(f"   {'kernel':<34} {'median ms':>10} {'min ms':>10} {'x fast':>8}")
    print(f"   {'numba (fast path)':<34} {med_fast * 1e3:>10.2f} {min_fast * 1e3:>10.2f} {1.0:>8.1f}")
    print(f"   {'numpy (vectorised)':<34} {med_np * 1e3:>10.2f} {min_np * 1e3:>10.2f} {med_np / med_fast:>8.1f}")
    if base is not None:
        kb = _Kernel(base)
        med_b, min_b = _with_kernel(kb, lambda: _timed(lambda: model.run(p), max(3, args.repeats // 3)))
        sim_b = _with_kernel(kb, lambda: model.run(p))
        print(f"   {'baseline ' + args.baseline + ' (numba, converging)':<34} {med_b * 1e3:>10.2f} {min_b * 1e3:>10.2f} "
              f"{med_b / med_fast:>8.1f}")
        change = max(np.abs(a.surfaces[o] - sim_b.surfaces[o]).max() for o in a.surfaces)
        print(f"   largest vertex difference fast vs baseline (the model changed: larger pull, fixed counts): "
              f"{change:.2f} mm")
    print(f"   numba vs numpy: largest vertex difference {diff:.1e} mm")
    for o, d in a.diagnostics.items():
        print(f"   {o}: {d}")

    sys.path.insert(0, str(ROOT / "tests"))
    from test_chainmail import oracle_solve  # the plain reference implementation
    from test_respiration import StandInPatient

    small = StandInPatient()
    mesh = small.tetmesh("diaphragm")
    g = cm.LinkGraph.from_tetmesh(mesh)
    X = mesh.nodes
    weight = np.zeros(len(X))
    top, rim = X[:, 2] > np.percentile(X[:, 2], 85), X[:, 2] < np.percentile(X[:, 2], 10)
    weight[top | rim] = 1.0
    target = X.copy()
    target[top] += [0.0, 3.0, -12.0]
    k = g.n_links
    lim = np.full(k, 0.2)
    t_fast, _ = _timed(lambda: cm.solve(g, weight=weight, target=target, compression=0.2, stretch=0.2, shear=0.2), args.repeats)
    t = time.perf_counter()
    ref = oracle_solve(X, g.links, weight, target, lim, lim, lim, lipschitz=g.lipschitz)
    t_ref = time.perf_counter() - t
    fast = cm.solve(g, weight=weight, target=target, compression=0.2, stretch=0.2, shear=0.2)
    print(f"   reference (pure Python) on the stand-in diaphragm ({g.n_nodes} nodes, {k} links, tendon vs rib conflict): "
          f"{t_ref * 1e3:.0f} ms vs fast {t_fast * 1e3:.2f} ms = {t_ref / t_fast:.0f}x; "
          f"largest difference {np.abs(ref - fast.positions).max():.1e} mm")

    # 2. batch throughput
    print(f"\n2. batch of {args.batch} uniform random parameter vectors")
    rng = np.random.default_rng(0)
    batch = S.from_unit(rng.uniform(size=(args.batch, 15)))
    resid, t0 = [], time.perf_counter()
    for row in batch:
        sim = model.run(row)
        resid.append([sim.diagnostics[o]["residual_mm"] for o in ("diaphragm", "liver")])
    dt = time.perf_counter() - t0
    t0 = time.perf_counter()
    model.simulate_batch(batch)
    dt_batch = time.perf_counter() - t0
    resid = np.array(resid)
    print(f"   fast: {args.batch / dt:.0f} simulations/s on one core ({dt / args.batch * 1e3:.2f} ms each; "
          f"simulate_batch {args.batch / dt_batch:.0f}/s; goal: 1,000/s)")
    if base is not None:
        nb = min(args.batch, 40)
        t0 = time.perf_counter()
        _with_kernel(kb, lambda: [model.run(row) for row in batch[:nb]])
        dtb = (time.perf_counter() - t0) / nb
        print(f"   baseline {args.baseline}: {1 / dtb:.0f} simulations/s ({dtb * 1e3:.1f} ms each, first {nb} vectors): "
              f"fast is {dtb / (dt / args.batch):.1f}x faster")
    print(f"   residual link violation, mm (diaphragm, liver): median {np.round(np.median(resid, 0), 2)}, "
          f"max {np.round(resid.max(0), 2)} (random vectors combine large F with tight limits)")

    # 3. well-posedness on a few vectors
    print("\n3. well-posedness: largest vertex change, mm (nodes and surface vertices)")
    doubled = RespirationModel.from_patient(patient, sweeps=2 * cm.DEFAULT_SWEEPS)
    far = RespirationModel.from_patient(patient, sweeps=16 * cm.DEFAULT_SWEEPS)
    rows = np.vstack([p, batch[:max(4, min(30, args.batch))]])
    for name, other in ((f"sweeps {cm.DEFAULT_SWEEPS} -> {2 * cm.DEFAULT_SWEEPS}", doubled),
                        (f"sweeps {cm.DEFAULT_SWEEPS} -> {16 * cm.DEFAULT_SWEEPS}", far)):
        worst = 0.0
        for row in rows:
            x, y = model.run(row), other.run(row)
            worst = max(worst, max(np.abs(x.nodes[o] - y.nodes[o]).max() for o in x.nodes))
        print(f"   {name:<20} {worst:.2e} over {len(rows)} vectors (tolerance {cm.DOUBLING_TOLERANCE_MM})")

    # 4. ruggedness
    budget = 1000 if args.quick else 3000
    print(f"\n4. ruggedness: each parameter alone, 21 points over +-5% of its range around a fitted optimum "
          f"(basic-ga, {budget} evaluations, seed 0, per membership setting)")
    if "exhale" not in patient.states:
        print("   (skipped: the bundle has no exhale state)")
    else:
        from respfit.optimizers import get_optimizer, run
        from respfit.optimizers.fitness import plain_fitness
        from respfit.problem import ProblemOptions, RespirationProblem

        plain = plain_fitness()  # the fitness the fits below minimise (basic-ga's)

        optima, problems = {}, {}
        for membership in ("hard", "smooth"):
            problem = RespirationProblem(patient, "exhale", options=ProblemOptions(model_settings={"membership": membership}))
            t = time.perf_counter()
            optima[membership] = run(get_optimizer("basic-ga", population_size=100), problem, budget=budget, seed=0).x
            problems[membership] = problem
            e = problem.errors(optima[membership])
            print(f"   {membership:>6}: fitted in {time.perf_counter() - t:.1f} s, E_RMS diaphragm {e[0]:.2f} mm, "
                  f"liver {e[1]:.2f} mm, fitness {plain(e[None])[0]:.2f} mm")
        ident = problems["hard"].identity_errors()
        print(f"   reference (no motion) fitness {plain(ident[None])[0]:.2f} mm")

        names = NAMES if not args.quick else ("plane_d", "d_ribs", "force_z", "d_diaph")
        print(f"   {'parameter':<22} {'hard max jump':>14} {'#>0.1':>6} {'smooth max jump':>16} {'#>0.1':>6}")
        for name in names:
            i = NAMES.index(name)
            span = S.upper[i] - S.lower[i]
            out = []
            for membership in ("hard", "smooth"):
                best = optima[membership]
                rows = np.repeat(best[None], 21, axis=0)
                rows[:, i] = np.clip(best[i] + np.linspace(-0.05, 0.05, 21) * span, S.lower[i], S.upper[i])
                jumps = np.abs(np.diff(plain(problems[membership].evaluate(rows))))
                out.append((jumps.max(), int((jumps > 0.1).sum())))
            print(f"   {name:<22} {out[0][0]:>14.3f} {out[0][1]:>6} {out[1][0]:>16.3f} {out[1][1]:>6}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory (ru_maxrss) {peak:.0f} MiB; load average now {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
