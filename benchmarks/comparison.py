"""Optimisers at equal budget on the breath-hold phantoms: final E_RMS per organ and
the evaluations each needs to bring both organs within 2 mm.

    python benchmarks/comparison.py [--cases A B C] [--scale 1] [--seeds 5] [--budget 20000]
        [--optimizers adaptive-ea basic-ga cma nsga2] [--set nsga2:population_size=200]
        [--work DIR] [--workers 1]

Each (case, optimiser, seed) is one seeded ``respfit.fit.fit`` run of the case's
exhale state, written to ``DIR/<case>/<optimizer>-s<seed>.json``; runs already there
are kept, so an interrupted measurement continues where it stopped (``--work`` keeps
them between calls; the default is a folder under the system's temporary directory).
Optimisers that are not installed (the plugins) are skipped with a note. Every run
uses the optimiser's default settings (population 200 for the two GAs; cma: pycma's
12 with IPOP restarts) unless ``--set NAME:KEY=VALUE`` changes one (default: nsga2
with population 200, like the GAs), and stops at the budget or by the optimiser's
own stagnation rule; nsga2's row is its reported compromise (the front member with
the lowest plain weighted sum).

Printed per case and optimiser: runs, mean +- standard deviation (ddof 1) of the final
E_RMS of diaphragm and liver (mm), mean evaluations used, and the median evaluations
at which the best individual first had both organs within 2 mm ("never" counts the
runs that did not get there), with the no-motion errors for scale.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from respfit.cli._common import parse_settings
from respfit.errors import RespfitError
from respfit.fit import FitPlan, fit
from respfit.optimizers import get_optimizer
from respfit.optimizers import get_optimizer_class
from respfit.phantom import make_phantom
from respfit.prepare import prepare
from respfit.results import load_result

THRESHOLD_MM = 2.0


def bundle_for(work: Path, case: str, scale: float) -> Path:
    """The case's prepared bundle (made once)."""
    bundle = work / case / "bundle"
    if not (bundle / "patient.json").is_file():
        make_phantom(work / case / "phantom", case=case, scale=scale, force=True)
        prepare([work / case / "phantom" / "inhale.nii.gz", work / case / "phantom" / "exhale.nii.gz"], bundle,
                force=True)
    return bundle


def evaluations_to_threshold(run: dict) -> int | None:
    for h in run["history"]:
        if all(v <= THRESHOLD_MM for v in h["best_rms_mm"].values()):
            return h["evaluations"]
    return None


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=["A", "B", "C"])
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budget", type=int, default=20_000)
    ap.add_argument("--optimizers", nargs="+", default=["adaptive-ea", "basic-ga", "cma", "nsga2"])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "respfit-bench-comparison")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--set", dest="settings", action="append", default=None, metavar="NAME:KEY=VALUE")
    args = ap.parse_args(argv)
    settings: dict = {}
    for item in args.settings if args.settings is not None else ["nsga2:population_size=200"]:
        name, _, pair = item.partition(":")
        settings.setdefault(name, []).append(pair)
    available = []
    for name in args.optimizers:
        try:
            get_optimizer_class(name)
            available.append(name)
        except RespfitError as exc:
            print(f"skipping {name}: {exc}", file=sys.stderr)
    table = []
    for case in args.cases:
        bundle = bundle_for(args.work / f"scale{args.scale:g}", case, args.scale)
        for name in available:
            runs = []
            for seed in range(args.seeds):
                out = args.work / f"scale{args.scale:g}" / case / f"{name}-s{seed}.json"
                if not out.is_file():
                    t = time.perf_counter()
                    fit(bundle, output=out,
                        optimizer=get_optimizer(name, **parse_settings(name, settings.get(name, []))),
                        plan=FitPlan(budget=args.budget, seed=seed), if_exists="replace", workers=args.workers)
                    print(f"{case} {name} seed {seed}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
                runs.append(load_result(out)["runs"][0])
            table.append((case, name, runs))
    print(f"\nphantoms at scale {args.scale:g}, budget {args.budget}, {args.seeds} seeds; E_RMS mm (mean +- sd)")
    print(f"{'case':<4} {'optimizer':<12} {'runs':>4} {'diaphragm':>15} {'liver':>15} {'evals':>7} "
          f"{'evals to <=2 mm':>16} {'no motion d / l':>16}")
    for case, name, runs in table:
        cells = []
        for organ in ("diaphragm", "liver"):
            v = [r["best"][organ]["rms_mm"] for r in runs]
            sd = statistics.stdev(v) if len(v) > 1 else 0.0
            cells.append(f"{statistics.mean(v):7.3f} +- {sd:5.3f}")
        reach = [evaluations_to_threshold(r) for r in runs]
        got = [e for e in reach if e is not None]
        reach_text = (f"{statistics.median(got):.0f}" if got else "-") + (f" ({len(reach) - len(got)} never)"
                                                                          if len(got) < len(reach) else "")
        ident = runs[0]["identity"]
        print(f"{case:<4} {name:<12} {len(runs):>4} {cells[0]:>15} {cells[1]:>15} "
              f"{statistics.mean(r['evaluations'] for r in runs):7.0f} {reach_text:>16} "
              f"{ident['diaphragm']['rms_mm']:7.2f} / {ident['liver']['rms_mm']:5.2f}")


if __name__ == "__main__":
    main()
