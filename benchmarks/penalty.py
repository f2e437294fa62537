"""What the violation penalty does: fits with and without it, their E_RMS and the links
outside their limits at the best.

    python benchmarks/penalty.py [--case A] [--scale 1] [--optimizer basic-ga] [--budget 6000]
        [--seeds 3] [--penalties 0 0.5 2] [--work DIR] [--workers 2]

Each (penalty, seed) is one seeded ``respfit.fit.fit`` of the case's exhale state with
``violation_penalty`` = the penalty (0 is the source's plain E_RMS), kept in
``DIR/<case>/penalty-<L>-s<seed>.json`` so a rerun only adds what is missing. Printed
per penalty: mean +- standard deviation over seeds of the plain E_RMS per organ at the
best (the penalty is not in these numbers), and of the share of links violated by more
than 0.1 mm, the largest violation and the RMS violation (mm), per organ.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from respfit.fit import FitPlan, fit
from respfit.problem import ProblemOptions
from respfit.phantom import make_phantom
from respfit.prepare import prepare
from respfit.results import load_result


def _cell(values, fmt="7.3f") -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):{fmt}} +- {sd:{fmt}}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="A")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--optimizer", default="basic-ga")
    ap.add_argument("--budget", type=int, default=6000)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--penalties", type=float, nargs="+", default=[0.0, 0.5, 2.0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "respfit-bench-penalty")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    folder = args.work / f"{args.case}-scale{args.scale:g}"
    bundle = folder / "bundle"
    if not (bundle / "patient.json").is_file():
        make_phantom(folder / "phantom", case=args.case, scale=args.scale, force=True)
        prepare([folder / "phantom" / "inhale.nii.gz", folder / "phantom" / "exhale.nii.gz"], bundle, force=True)
    rows = []
    for penalty in args.penalties:
        runs = []
        for seed in range(args.seeds):
            out = folder / f"{args.optimizer}-penalty-{penalty:g}-s{seed}.json"
            if not out.is_file():
                fit(bundle, output=out, optimizer=args.optimizer, plan=FitPlan(budget=args.budget, seed=seed),
                    problem=ProblemOptions(violation_penalty=penalty), if_exists="replace", workers=args.workers)
            runs.append(load_result(out)["runs"][0])
        rows.append((penalty, runs))
    print(f"\nphantom {args.case} at scale {args.scale:g}, {args.optimizer}, budget {args.budget}, {args.seeds} seeds")
    print(f"{'penalty':>7} {'organ':<10} {'E_RMS mm':>17} {'links violated':>17} {'largest mm':>17} {'RMS mm':>17}")
    for penalty, runs in rows:
        for organ in ("diaphragm", "liver"):
            d = [r["diagnostics_at_best"][organ] for r in runs]
            print(f"{penalty:7g} {organ:<10} {_cell([r['best'][organ]['rms_mm'] for r in runs]):>17} "
                  f"{_cell([100 * x['violated_fraction'] for x in d], '6.1f'):>15} % "
                  f"{_cell([x['max_violation_mm'] for x in d]):>17} {_cell([x['rms_violation_mm'] for x in d]):>17}")


if __name__ == "__main__":
    main()
