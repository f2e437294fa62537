"""Wall time of a whole adaptive-ea fit of one breath-hold state, on 1 and 2 workers.

    python benchmarks/fit.py [--scale 0.5] [--budget 40000] [--population 200] [--workers 1 2]

Phantom case A (``--scale`` shrinks the grid only: the surfaces keep ~2,000
vertices per organ), prepared once; then ``respfit fit`` with the source's settings
(population 200, run to stagnation: adaptive-ea's stagnation rule, with ``--budget``
as a cap) on each worker count. Prints wall time, evaluations, time per evaluation,
the speed-up of 2 workers over 1 (same seed, so the same evaluations: the result is
checked to be identical), and the peak memory of the process tree.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory  # noqa: E402

from respfit.fit import FitPlan, fit
from respfit.optimizers import get_optimizer  # noqa: E402
from respfit.phantom import make_phantom  # noqa: E402
from respfit.prepare import prepare  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--budget", type=int, default=40000)
    ap.add_argument("--population", type=int, default=200)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="respfit-bench-fit-") as tmp:
        tmp = Path(tmp)
        make_phantom(tmp / "ph", case="A", scale=args.scale)
        patient = prepare([tmp / "ph" / "inhale.nii.gz", tmp / "ph" / "exhale.nii.gz"], tmp / "bundle", workers=2)
        sizes = {o: patient.tetmesh(o).nodes.shape[0] for o in patient.tet_organs}
        print(f"bundle: phantom A at scale {args.scale}; tetrahedral nodes {sizes}")
        rows, first = [], None
        for w in args.workers:
            t = time.perf_counter()
            with PeakMemory() as peak:
                res = fit(patient.path, output=tmp / f"fit-{w}.json",
                          optimizer=get_optimizer("adaptive-ea", population_size=args.population),
                          plan=FitPlan(budget=args.budget, seed=0), workers=w)
            wall = time.perf_counter() - t
            run = res["runs"][0]
            if first is None:
                first = run
            same = run["best_vector"] == first["best_vector"] and run["evaluations"] == first["evaluations"]
            rows.append((w, wall, run["evaluations"], run["stop_reason"], peak.gib, same,
                         run["best"]["diaphragm"]["rms_mm"], run["best"]["liver"]["rms_mm"]))
        base = rows[0][1] / rows[0][2]
        print(f"{'workers':>7} {'wall s':>8} {'evals':>7} {'ms/eval':>8} {'speed-up':>9} {'peak GiB':>9} "
              f"{'same result':>11}  {'E_d mm':>7} {'E_l mm':>7}  stop")
        for w, wall, ev, stop, gib, same, ed, el in rows:
            print(f"{w:>7} {wall:8.1f} {ev:>7} {wall / ev * 1e3:8.2f} {base / (wall / ev):9.2f} {gib:9.2f} "
                  f"{str(same):>11}  {ed:7.3f} {el:7.3f}  {stop}")


if __name__ == "__main__":
    main()
