"""Fits of real 4D CT: no motion, the best rigid translation and the fitted model, per organ.

    python benchmarks/realct_fit.py BUNDLE [BUNDLE ...] [--optimizer NAME] [--budget N]
        [--set KEY=VALUE ...] [--seed 0] [--workers 1] [--json FILE]

Each BUNDLE is a prepared real patient (e.g. ``respfit prepare T00 T50 T90 --ct ...``
of the DIR-Lab corpus, T00 the reference). Every target state is fitted with the
default fit (or ``--optimizer``; ``--budget`` overrides its default budget) by
:func:`respfit.fit.fit`, one seeded run, and the table gives per patient, state and
organ the E_RMS (mm) with no motion, with the best rigid translation of the organ
(:mod:`respfit.baseline`) and with the fitted model, the ratio fitted / no motion, and
whether the fit meets what a breathing model must: the diaphragm below half its
no-motion E_RMS and below the rigid translation, the liver below no motion. Wall time,
evaluations and peak memory per fit beside.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory  # noqa: E402


def meets(organ: str, fitted: float, identity: float, rigid: float) -> bool:
    """What a fit of real breathing must reach, per organ."""
    if organ == "diaphragm":
        return fitted < 0.5 * identity and fitted < rigid
    return fitted < identity


def main(argv=None) -> int:
    from respfit.cli._common import parse_settings
    from respfit.fit import FitPlan, fit
    from respfit.optimizers import DEFAULT_OPTIMIZER, get_optimizer

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", type=Path)
    ap.add_argument("--optimizer", default=None, help="default: the default fit")
    ap.add_argument("--budget", type=int, default=None, help="default: the default plan's")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                    help="an optimiser setting (repeatable), as respfit fit --set takes it")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    args = ap.parse_args(argv)

    rows, out = [], Path(tempfile.mkdtemp(prefix="respfit-realct-fit-"))
    for bundle in args.bundles:
        kw = {}
        if args.optimizer or args.settings:
            name = args.optimizer or DEFAULT_OPTIMIZER
            kw["optimizer"] = get_optimizer(name, **parse_settings(name, args.settings))
        plan = FitPlan(seed=args.seed) if args.budget is None else FitPlan(seed=args.seed, budget=args.budget)
        start = time.perf_counter()
        with PeakMemory() as peak:
            result = fit(bundle, output=out / f"{bundle.name}.json", plan=plan,
                         workers=args.workers, if_exists="replace", **kw)
        wall = time.perf_counter() - start
        for state, summary in result["summary"].items():
            for organ, s in summary["organs"].items():
                rows.append({"patient": bundle.name, "state": state, "organ": organ,
                             "identity_mm": s["identity_rms_mm"], "rigid_mm": s["rigid_rms_mm"],
                             "fitted_mm": s["rms_mm_mean"], "evaluations": summary["mean_evaluations"],
                             "optimizer": result["optimizer"]["name"], "wall_s": wall, "peak_gib": peak.gib})
        print(f"{bundle.name}: {len(result['summary'])} state(s) fitted in {wall:.0f} s, peak {peak.gib:.2f} GiB",
              file=sys.stderr, flush=True)

    print("| patient | state | organ | no motion mm | rigid mm | fitted mm | fitted / no motion | meets | evaluations |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = meets(r["organ"], r["fitted_mm"], r["identity_mm"], r["rigid_mm"])
        print(f"| {r['patient']} | {r['state']} | {r['organ']} | {r['identity_mm']:.2f} | {r['rigid_mm']:.2f} | "
              f"{r['fitted_mm']:.2f} | {r['fitted_mm'] / r['identity_mm']:.2f} | {'yes' if ok else 'no'} | "
              f"{r['evaluations']:,.0f} |")
    if rows:
        print(f"\noptimizer {rows[0]['optimizer']}, seed {args.seed}, {args.workers} worker(s)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
