"""Recovery of a known motion: fits on a phantom moved by respfit's own model.

    python benchmarks/recovery.py [--case A] [--scale 0.5] [--seeds 3] [--population 100]
        [--budget 6000] [--optimizer adaptive-ea] [--set KEY=VALUE ...] [--workers 1] [--keep DIR]

The phantom (``motion="model"``, :mod:`respfit.phantom.model_motion`) is the case's
reference state moved by the respiration model at known parameters (truth.json). It
is prepared with the default settings (so the bundle's reference meshes are the ones
the phantom was simulated on) and its exhale state fitted ``--seeds`` times. Prints:

- per run: the final E_RMS per organ, and the E_RMS of the true parameters themselves
  (the floor left by voxelising and re-segmenting the target state);
- the surface displacement error per organ: the RMS over vertices of the distance
  between the surfaces simulated at the fitted and at the true parameters (mm), i.e.
  how far the recovered motion is from the true one, vertex by vertex;
- per parameter: the true value, the fitted mean, the bias and the spread (standard
  deviation over seeds) as fractions of the range's width, and a verdict:
  "recovered" (|bias| and spread under 5% of the range), "spread" (consistent with the
  truth but not pinned down) or "off". Parameters that do not change the simulated
  surfaces (beyond the tolerance of the fit) are not identifiable from them; the plane
  normal's three components are one direction (their common scale is free), so the
  angle between the fitted and the true normal is printed beside them.

Full size: ``--scale 1 --seeds 15 --population 200 --budget 20000``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _work import work_dir

from respfit.cli._common import parse_settings
from respfit.fit import FitPlan, fit
from respfit.optimizers import get_optimizer
from respfit.model.parameters import DEFAULT_SPACE, NAMES, PARAMETERS, near_bounds
from respfit.patient import load_patient
from respfit.phantom import make_phantom
from respfit.prepare import prepare
from respfit.problem import RespirationProblem

RECOVERED = 0.05



def displacement_errors(model, x_fit, x_true) -> dict[str, float]:
    """Per organ: RMS over vertices of |x_fit-surface - x_true-surface| (mm)."""
    a, b = model.simulate(np.asarray(x_fit)), model.simulate(np.asarray(x_true))
    return {o: float(np.sqrt(((a[o] - b[o]) ** 2).sum(axis=1).mean())) for o in ("diaphragm", "liver")}


SENS_STEP = 0.05


def sensitivity(model, x_true) -> np.ndarray:
    """(15,) mm: RMS over both organs' vertices of the surface change when each
    parameter alone moves by SENS_STEP of its range from ``x_true`` (both directions,
    clipped to the range; mean of the two)."""
    base = model.simulate(x_true)
    out = np.zeros(len(NAMES))
    for i in range(len(NAMES)):
        vals = []
        for sign in (-1.0, 1.0):
            x = x_true.copy()
            x[i] = np.clip(x[i] + sign * SENS_STEP * DEFAULT_SPACE.span[i], DEFAULT_SPACE.lower[i],
                           DEFAULT_SPACE.upper[i])
            s = model.simulate(x)
            sq = np.concatenate([((s[o] - base[o]) ** 2).sum(axis=1) for o in ("diaphragm", "liver")])
            vals.append(np.sqrt(sq.mean()))
        out[i] = np.mean(vals)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="A")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--population", type=int, default=100)
    ap.add_argument("--budget", type=int, default=6000)
    ap.add_argument("--optimizer", default="adaptive-ea")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="keep the phantom, bundle and result in this folder")
    ap.add_argument("--floor-only", action="store_true",
                    help="no fit: only the E_RMS of the true parameters (what voxelising the targets leaves)")
    args = ap.parse_args(argv)
    settings = parse_settings(args.optimizer, args.settings)
    settings.setdefault("population_size", args.population)
    with work_dir(args.keep, "respfit-bench-recovery-") as root:
        t0 = time.perf_counter()
        ph = make_phantom(root / "phantom", case=args.case, scale=args.scale, motion="model", force=True)
        truth = ph.truth
        x_true = np.array([truth["motion"]["parameters"][n]["value"] for n in NAMES])
        bundle = prepare([ph.paths["inhale"], ph.paths["exhale"]], root / "bundle", workers=1, force=True)
        same_mesh = all(truth["motion"]["reference_mesh"][o]["vertices"] == len(bundle.surface("inhale", o).vertices)
                        for o in ("liver", "diaphragm"))
        print(f"phantom {args.case} at scale {args.scale:g}, motion model; prepared in {time.perf_counter() - t0:.0f} s; "
              f"bundle reference meshes {'identical in size to' if same_mesh else 'DIFFERENT from'} the phantom's")
        if args.floor_only:
            problem = RespirationProblem(load_patient(bundle.path), "exhale")
            floor, ident = problem.report(x_true), problem.identity_report()
            print(f"E_RMS of the true parameters: diaphragm {floor['diaphragm']['rms_mm']:.3f} mm, liver "
                  f"{floor['liver']['rms_mm']:.3f} mm; identity: diaphragm {ident['diaphragm']['rms_mm']:.3f}, "
                  f"liver {ident['liver']['rms_mm']:.3f}; grid spacing {truth['grid']['spacing']} mm")
            return
        print(f"{args.optimizer} {settings}, budget {args.budget}, seeds 0..{args.seeds - 1}, workers {args.workers}",
              flush=True)
        res = fit(bundle.path, output=root / "fit.json", optimizer=get_optimizer(args.optimizer, **settings),
                  plan=FitPlan(budget=args.budget, seed=0, runs=args.seeds, states=["exhale"]), if_exists="replace",
                  workers=args.workers)
        problem = RespirationProblem(load_patient(bundle.path), "exhale")
        floor = problem.report(x_true)  # organ -> errors
        print(f"\nE_RMS of the true parameters (voxelisation floor): diaphragm {floor['diaphragm']['rms_mm']:.3f} mm, "
              f"liver {floor['liver']['rms_mm']:.3f} mm; identity: diaphragm "
              f"{res['runs'][0]['identity']['diaphragm']['rms_mm']:.3f}, liver {res['runs'][0]['identity']['liver']['rms_mm']:.3f}")
        print(f"{'seed':>4} {'evals':>6} {'E_d mm':>7} {'E_l mm':>7} {'disp_d mm':>9} {'disp_l mm':>9}  near bounds")
        fitted, disp = [], []
        for r in res["runs"]:
            x = np.array(r["best_vector"])
            fitted.append(x)
            d = displacement_errors(problem.model, x, x_true)
            disp.append(d)
            near = ", ".join(f"{h['name']}:{h['bound']}" for h in near_bounds(x)) or "-"
            print(f"{r['seed']:>4} {r['evaluations']:>6} {r['best']['diaphragm']['rms_mm']:7.3f} "
                  f"{r['best']['liver']['rms_mm']:7.3f} {d['diaphragm']:9.3f} {d['liver']:9.3f}  {near}")
        dd = np.array([d["diaphragm"] for d in disp])
        dl = np.array([d["liver"] for d in disp])
        print(f"mean  {'':>6} {'':>7} {'':>7} {dd.mean():9.3f} {dl.mean():9.3f}")
        X = np.array(fitted)
        span = DEFAULT_SPACE.span
        bias = (X.mean(axis=0) - x_true) / span
        spread = X.std(axis=0, ddof=1) / span if len(X) > 1 else np.zeros(len(NAMES))
        sens = sensitivity(problem.model, x_true)
        print(f"\n{'parameter':<22} {'unit':<24} {'true':>8} {'fit mean':>9} {'bias/range':>10} {'spread/range':>12} "
              f"{'sens mm':>8}  verdict")
        for i, (n, q) in enumerate(zip(NAMES, PARAMETERS)):
            verdict = ("recovered" if abs(bias[i]) < RECOVERED and spread[i] < RECOVERED else
                       "spread" if abs(bias[i]) < 2 * max(spread[i], RECOVERED) else "off")
            print(f"{n:<22} {q.unit:<24} {x_true[i]:8.3f} {X[:, i].mean():9.3f} {bias[i]:10.3f} {spread[i]:12.3f} "
                  f"{sens[i]:8.3f}  {verdict}")
        print(f"sens mm: RMS vertex displacement (both organs) when the parameter alone moves by {SENS_STEP:.0%} of its "
              "range's width from the truth (mean of the two directions, inside the range): near 0 = not identifiable "
              "from the surfaces there")
        n_true = x_true[6:9] / np.linalg.norm(x_true[6:9])
        n_fit = X[:, 6:9] / np.linalg.norm(X[:, 6:9], axis=1, keepdims=True)
        angles = np.degrees(np.arccos(np.clip(n_fit @ n_true, -1.0, 1.0)))
        print(f"plane normal (a, b, c) is a direction (its length does not matter): angle between fitted and true "
              f"normal {angles.mean():.1f} deg mean, {angles.min():.1f} to {angles.max():.1f} deg")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
