"""The adaptive EA's stress-mutation readings against the basic GA, on phantoms.

    python benchmarks/stress_mutation.py [--cases A:0.5 B:0.75] [--seeds 3] [--population 100]
        [--budget 6000] [--readings population fixed quantile rank basic-ga] [--workers 1]
        [--keep DIR]

For each case (``CASE:SCALE``: phantom case and grid scale, analytic motion, seed 0),
the phantom is made (:func:`respfit.phantom.make_phantom`), prepared once
(:func:`respfit.prepare.prepare`, default settings) and fitted (:func:`respfit.fit.fit`,
exhale state) by adaptive-ea with each ``stress_reference`` reading (docs/method.md section
6) and by basic-ga (fixed sigma 0.05, plain fitness), ``--seeds`` runs each (seeds 0,
1, ...), with the same population and budget. Prints per case and reading the final
E_RMS per organ (mean and standard deviation over seeds), the mean evaluations, the
median mutation sigma at generations 2, 10, 25, 50, ... (1 is the random start) (median over the seeds of
each generation's median sigma), and how many runs ended with a parameter within 1%
of its range's width of a bound. ``--keep DIR`` keeps the phantoms, bundles and
result files (benchmarks/violations.py reads them).

Full size (the study): ``--cases A:1 B:1 C:1 --seeds 15 --population 200 --budget 20000``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from _work import work_dir

from respfit.fit import FitPlan, fit
from respfit.optimizers import get_optimizer
from respfit.model.parameters import near_bounds
from respfit.patient import MANIFEST
from respfit.phantom import make_phantom
from respfit.prepare import prepare

READINGS = ("population", "fixed", "quantile", "rank", "basic-ga")
#: History generations (1 is the random initial population, which has no mutation).
GENERATIONS = (2, 10, 25, 50, 100, 200)


def case_arg(text: str) -> tuple[str, float]:
    name, _, scale = text.partition(":")
    try:
        return name.upper(), float(scale or 1.0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CASE:SCALE, e.g. A:0.5") from None


def make_bundle(root: Path, case: str, scale: float) -> Path:
    ph = root / f"phantom-{case}-{scale:g}"
    bundle = root / f"bundle-{case}-{scale:g}"
    if not (bundle / MANIFEST).is_file():  # --keep: an earlier run's bundle is reused
        make_phantom(ph, case=case, scale=scale, force=True)
        prepare([ph / "inhale.nii.gz", ph / "exhale.nii.gz"], bundle, workers=1, force=True)
    return bundle


def fit_reading(bundle: Path, reading: str, args, out: Path) -> dict:
    optimizer = "basic-ga" if reading == "basic-ga" else "adaptive-ea"
    settings = {"population_size": args.population}
    if optimizer == "adaptive-ea":
        settings["stress_reference"] = reading
    return fit(bundle, output=out, optimizer=get_optimizer(optimizer, **settings),
               plan=FitPlan(budget=args.budget, seed=0, runs=args.seeds, states=["exhale"]), if_exists="replace",
               workers=args.workers)


def sigma_medians(runs: list[dict]) -> dict[int, float]:
    """Generation -> median over runs of that generation's median sigma."""
    out = {}
    for g in GENERATIONS:
        vals = []
        for r in runs:
            h = [e for e in r["history"] if e["generation"] == g]
            if h:
                q = (h[0].get("info") or {}).get("sigma_quantiles") or {}  # the optimiser's info, when recorded
                value = q.get("median")
                if value is not None:
                    vals.append(value)
        if vals:
            out[g] = float(np.median(vals))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=case_arg, nargs="+", default=[("A", 0.5), ("B", 0.75)],
                    help="CASE:SCALE pairs (case B at scale 0.5 does not prepare: its ribs are too thin on 10 mm slices)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--population", type=int, default=100)
    ap.add_argument("--budget", type=int, default=6000)
    ap.add_argument("--readings", nargs="+", default=list(READINGS), choices=READINGS)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="keep phantoms, bundles and results in this folder")
    args = ap.parse_args(argv)
    print(f"population {args.population}, budget {args.budget}, seeds 0..{args.seeds - 1}, workers {args.workers}; "
          f"cases {', '.join(f'{c} at scale {s:g}' for c, s in args.cases)}")
    rows = []
    with work_dir(args.keep, "respfit-bench-stress-") as root:
        for case, scale in args.cases:
            bundle = make_bundle(root, case, scale)
            for reading in args.readings:
                t0 = time.perf_counter()
                res = fit_reading(bundle, reading, args, root / f"fit-{case}-{scale:g}-{reading}.json")
                wall = time.perf_counter() - t0
                runs = res["runs"]
                e_d = np.array([r["best"]["diaphragm"]["rms_mm"] for r in runs])
                e_l = np.array([r["best"]["liver"]["rms_mm"] for r in runs])
                near = Counter()
                for r in runs:
                    for hit in near_bounds(r["best_vector"]):
                        near[f"{hit['name']}:{hit['bound']}"] += 1
                rows.append((case, scale, reading, e_d, e_l, np.mean([r["evaluations"] for r in runs]),
                             sigma_medians(runs), near, runs[0]["identity"]))
                print(f"  {case}:{scale:g} {reading}: {wall:.0f} s", file=sys.stderr, flush=True)

    def sd(v):
        return float(v.std(ddof=1)) if len(v) > 1 else 0.0

    gens = [g for g in GENERATIONS if any(g in r[6] for r in rows)]
    print(f"\n{'case':<7} {'reading':<11} {'E_diaph mm':>14} {'E_liver mm':>14} {'evals':>6}  "
          + " ".join(f"{'sig g' + str(g):>9}" for g in gens))
    for case, scale, reading, e_d, e_l, ev, sig, _, ident in rows:
        print(f"{case}:{scale:<5g} {reading:<11} {e_d.mean():7.3f} ±{sd(e_d):5.3f} {e_l.mean():7.3f} ±{sd(e_l):5.3f} "
              f"{ev:6.0f}  " + " ".join(f"{sig[g]:9.4f}" if g in sig else f"{'-':>9}" for g in gens))
    for case, scale in args.cases:
        ident = next(r[8] for r in rows if r[0] == case and r[1] == scale)
        print(f"identity (no motion) {case}:{scale:g}: E_diaph {ident['diaphragm']['rms_mm']:.3f} mm, "
              f"E_liver {ident['liver']['rms_mm']:.3f} mm")
    print("\nruns ending with a parameter within 1% of its range's width of a bound (of "
          f"{args.seeds} per row):")
    for case, scale, reading, *_, near, _ in rows:
        text = ", ".join(f"{k} {v}" for k, v in sorted(near.items())) or "none"
        print(f"  {case}:{scale:g} {reading:<11} {text}")


if __name__ == "__main__":
    main()
