"""Where the time of one evaluation goes: the model's steps, the metric, the overhead.

    python benchmarks/evaluation_profile.py BUNDLE [--state exhale] [--params TRUTH.json]
        [--repeats 200] [--batch 12]

One evaluation of the fitting problem (:meth:`respfit.problem.RespirationProblem.evaluate`)
is timed whole and in its parts, each part called the same way the evaluation calls
it, median over ``--repeats`` calls, at three kinds of point: the given parameters (a
near-perfect fit when they are the truth of a model-motion phantom), points 5% of the
ranges away from them (a fit closing in), and uniform random points (the start of a
search). Parts:

- model: the membership sets (the plane, rib and attachment sets), the diaphragm's
  ChainMail solve, embedding the diaphragm surface, the liver's attachment targets,
  the liver's solve, embedding the liver surface;
- metric: E_RMS of each organ (quadrature samples and exact distances, one compiled
  pass per organ);
- overhead: checking the batch (``space.validate``), the evaluator's loop, and per
  candidate the optimiser's ask and tell (pycma's CMA-ES at its default population
  ``--batch``, through staged-cma) and the driver's record.

Printed as a table in ms and as shares of one evaluation; the times are this
process's CPU time (median), not wall time, so other load on the machine does not
enter them (it does enter the wall time of a fit). Peak memory beside.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _memory import PeakMemory


def _median_ms(fn, repeats: int) -> float:
    """Median CPU time of this process per call (ms): on shared cores the wall time of a
    call measures the load as much as the call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e3 * float(np.median(times))


def parts(problem, x, repeats: int) -> dict[str, float]:
    from respfit.model import chainmail as cm
    from respfit.model.respiration import _attachment_target

    m = problem.model
    p = np.asarray(x, dtype=np.float64)
    opts = m.settings.solver
    out = {}
    out["membership"] = _median_ms(lambda: m._membership(p), repeats)
    weight, target, _, w_a = m._membership(p)
    g = m.graphs["diaphragm"]
    lim_d = m._limits("diaphragm", p)
    out["diaphragm solve"] = _median_ms(lambda: cm.solve_unchecked(g, weight, target, *lim_d, opts), repeats)
    res_d = cm.solve_unchecked(g, weight, target, *lim_d, opts)
    out["diaphragm embed"] = _median_ms(lambda: m._embed("diaphragm", res_d.positions), repeats)
    dia_surface = m._embed("diaphragm", res_d.positions)
    disp = dia_surface - m._driven_rest_surface
    gl = m.graphs["liver"]
    attached = w_a > 0
    out["liver attachment"] = _median_ms(
        lambda: _attachment_target(gl.rest, attached, m._att_vertices, m._att_bary, disp), repeats)
    ltarget = _attachment_target(gl.rest, attached, m._att_vertices, m._att_bary, disp)
    lim_l = m._limits("liver", p)
    wa = np.ascontiguousarray(w_a)
    out["liver solve"] = _median_ms(lambda: cm.solve_unchecked(gl, wa, ltarget, *lim_l, opts), repeats)
    res_l = cm.solve_unchecked(gl, wa, ltarget, *lim_l, opts)
    out["liver embed"] = _median_ms(lambda: m._embed("liver", res_l.positions), repeats)
    out["model (whole run)"] = _median_ms(lambda: m._run(p), repeats)
    sim = m._run(p).surfaces
    for organ in problem.objective_names:
        out[f"metric {organ}"] = _median_ms(lambda o=organ: problem.metrics[o].rms(sim[o]), repeats)
    out["errors() (model + metric)"] = _median_ms(lambda: problem.errors(p), repeats)
    X = p[None, :]
    out["validate (per candidate)"] = _median_ms(lambda: problem.space.validate(X, within_ranges=False), repeats)
    out["evaluate() of one candidate"] = _median_ms(lambda: problem.evaluate(X), repeats)
    return out


def optimiser_overhead(problem, batch: int, repeats: int) -> dict[str, float]:
    """ms of CPU per candidate of staged-cma's ask and tell (pycma) and the driver's
    generation record, on a cheap stand-in objective of the problem's shape (its own
    time subtracted)."""
    from respfit.optimizers import FunctionObjective, WeightedSum, get_optimizer, run

    spent = [0.0]

    def cheap(X):
        t0 = time.process_time()
        F = np.stack([((X - 1) ** 2).sum(axis=1), (X ** 2).sum(axis=1)], axis=1)
        spent[0] += time.process_time() - t0
        return F

    obj = FunctionObjective(cheap, problem.bounds, vectorized=True, n_objectives=2,
                            scalarization=WeightedSum([0.33, 0.67]))
    generations = max(50, repeats)
    t0 = time.process_time()
    res = run(get_optimizer("staged-cma", ramps="none", population_size=batch, restarts=0,
                            stall_generations=10**6), obj, budget=batch * generations, seed=0)
    per = 1e3 * (time.process_time() - t0 - spent[0]) / res.evaluations
    return {"optimiser + driver (per candidate)": per}


def main(argv=None):
    from respfit.model.parameters import DEFAULT_SPACE, load_params
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--state", default=None)
    ap.add_argument("--params", type=Path, default=None, help="a parameter file or a phantom's truth.json")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--batch", type=int, default=12)
    args = ap.parse_args(argv)
    with PeakMemory() as peak:
        t0 = time.perf_counter()
        patient = load_patient(args.bundle, verify_hashes=False)
        state = args.state or patient.target_states[0]
        problem = RespirationProblem(patient, state)
        build = time.perf_counter() - t0
        if args.params is None:
            x = DEFAULT_SPACE.from_unit(np.full(15, 0.5)) + 0
            x[8] = 1.0
        elif args.params.name == "truth.json":
            from respfit.model.parameters import NAMES

            truth = json.loads(args.params.read_text())
            x = np.array([truth["motion"]["state_parameters"][state][n] for n in NAMES])
        else:
            x = load_params(args.params)
        rng = np.random.default_rng(0)
        u = DEFAULT_SPACE.to_unit(x)
        near = DEFAULT_SPACE.from_unit(np.clip(u + 0.05 * rng.choice([-1, 1], size=15), 0, 1))
        far = DEFAULT_SPACE.from_unit(rng.random(15))
        sizes = {o: (problem.model.graphs[o].n_nodes, len(problem.model.surfaces[o].vertices),
                     problem.metrics[o].quadrature.n_samples) for o in problem.objective_names}
        cols = {}
        for label, p in (("given", x), ("5% away", near), ("random", far)):
            cols[label] = parts(problem, p, args.repeats)
            e = problem.errors(p)
            cols[label]["(E_RMS d / l, mm)"] = float(e[0]), float(e[1])
        overhead = optimiser_overhead(problem, args.batch, args.repeats)
    print(f"{args.bundle} / {state}: problem built in {build:.1f} s; " + "; ".join(
        f"{o}: {n} nodes, {v} surface vertices, {s} quadrature samples" for o, (n, v, s) in sizes.items()))
    print(f"\n{'ms (median of ' + str(args.repeats) + ')':<32}" + "".join(f"{k:>16}" for k in cols))
    keys = [k for k in cols["given"] if not k.startswith("(")]
    for k in keys:
        print(f"{k:<32}" + "".join(f"{cols[c][k]:16.3f}" for c in cols))
    print(f"{'E_RMS diaphragm / liver mm':<32}" + "".join(f"{cols[c]['(E_RMS d / l, mm)'][0]:>9.2f} / "
                                                        f"{cols[c]['(E_RMS d / l, mm)'][1]:<4.2f}" for c in cols))
    for k, v in overhead.items():
        print(f"{k:<32}{v:16.3f}")
    print("\nshares of one evaluate() (model steps, metric, the rest), and the optimiser's per candidate:")
    for c in cols:
        whole = cols[c]["evaluate() of one candidate"] + overhead["optimiser + driver (per candidate)"]
        model = cols[c]["model (whole run)"]
        metric = sum(v for k, v in cols[c].items() if k.startswith("metric "))
        rest = whole - model - metric
        print(f"  {c:<8}: model {model:.2f} ms ({model / whole:.0%}), metric {metric:.2f} ms ({metric / whole:.0%}), "
              f"overhead (validation, loop, optimiser, driver) {rest:.2f} ms ({rest / whole:.0%}); total {whole:.2f} ms")
    print(f"peak memory {peak.gib:.2f} GiB")


if __name__ == "__main__":
    main()
