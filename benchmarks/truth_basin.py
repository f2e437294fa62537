"""How close to the truth a local search must start: the truth's basin of attraction.

    python benchmarks/truth_basin.py pipelines/recovery.toml -o DIR [--patients A-d1 ...]
        [--radii 0.05 0.1 0.2 0.35] [--starts 3] [--cap 2000]

For each model-motion patient of the study (prepared under ``DIR/patients/NAME/``, e.g.
by ``benchmarks/fit_recovery.py``) and each radius r, ``--starts`` local CMA-ES runs on
the hard membership (population 12, step r/2, at least 0.02) start at a point at
Euclidean distance r from the truth in the unit cube of the 15 parameters (a random
direction per start, clipped to the cube) and run until the first success (both organs
within 0.1 mm of the truth's own E_RMS), a stall (neither the best nor the median
fitness improved by 0.005 mm in 20 generations), pycma's own stop, or ``--cap``
evaluations. Printed: per patient and radius, the successes and the evaluations each
start used. A random point of the cube lies about 1.6 from the truth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def local_search(problem, floor, u0, sigma, rng, cap):
    """(evaluations at the first success or None, evaluations used)."""
    from respfit.model.parameters import DEFAULT_SPACE
    from respfit.optimizers.cmaes import CMARun

    cma = CMARun(u0, sigma, popsize=12, rng=rng)
    n, best, best_ref, median_ref, stall = 0, np.inf, np.inf, np.inf, 0
    while n < cap:
        Z = cma.ask()
        F = problem.errors_of_rows(DEFAULT_SPACE.from_unit(Z))
        f = problem.scalarization(F)
        cma.tell(f)
        n += len(Z)
        if np.any(np.all(F <= floor + 0.1, axis=1)):
            return n, n
        best = min(best, float(f.min()))
        median, better = float(np.median(f)), False
        if best < best_ref - 0.005:
            best_ref, better = best, True
        if median < median_ref - 0.005:
            median_ref, better = median, True
        stall = 0 if better else stall + 1
        if stall >= 20 or cma.stop():
            break
    return None, n


def main(argv=None):
    from respfit.model.parameters import DEFAULT_SPACE, NAMES
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem
    from respfit.study.spec import load_study

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", type=Path)
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--patients", nargs="*", default=None)
    ap.add_argument("--radii", nargs="*", type=float, default=[0.05, 0.1, 0.2, 0.35])
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--cap", type=int, default=2000)
    args = ap.parse_args(argv)
    spec = load_study(args.study)
    t0 = time.perf_counter()
    print(f"{'patient/state':<18}" + "".join(f"{'r = ' + format(r, 'g'):>26}" for r in args.radii))
    for p in spec.patients:
        if args.patients and p.name not in args.patients:
            continue
        folder = args.output / "patients" / p.name
        truth = json.loads((folder / "phantom" / "truth.json").read_text())
        patient = load_patient(folder / "bundle", verify_hashes=False)
        state = (p.states or patient.target_states)[-1]
        x_true = np.array([truth["motion"]["state_parameters"][state][n] for n in NAMES])
        problem = RespirationProblem(patient, state)
        floor = problem.errors(x_true)
        u_true = DEFAULT_SPACE.to_unit(x_true)
        cells = []
        for r in args.radii:
            runs = []
            for k in range(args.starts):
                rng = np.random.default_rng(100 + k)
                d = rng.standard_normal(len(u_true))
                u0 = np.clip(u_true + r * d / np.linalg.norm(d), 0.0, 1.0)
                runs.append(local_search(problem, floor, u0, max(r / 2, 0.02), rng, args.cap))
            ok = sum(s is not None for s, _ in runs)
            cells.append(f"{ok}/{len(runs)} ({', '.join(str(n) for _, n in runs)})")
        print(f"{p.name + '/' + state:<18}" + "".join(f"{c:>26}" for c in cells), flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
