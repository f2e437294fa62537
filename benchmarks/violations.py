"""Link violations at fitted optima, and how the fitted errors move when the sweeps double.

    python benchmarks/violations.py RESULT.json [RESULT.json ...] [--tolerance 0.1]

For every run of the given ``respfit fit`` result files (their bundles must still
exist; ``benchmarks/stress_mutation.py --keep DIR`` and ``benchmarks/recovery.py
--keep DIR`` leave them), at the run's best parameters:

- the share of links (both organs) violated by more than ``--tolerance`` mm, the
  largest violation and the RMS over all links
  (:func:`respfit.model.violations.link_violations`), in mm;
- the E_RMS per organ with the default solver (10 spreading, 16 relaxation sweeps)
  and with both counts doubled (20, 32), and the largest vertex displacement between
  the two simulations: whether the optimum is a property of the model or of where
  the fixed sweep counts stop it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from respfit.model import chainmail as cm
from respfit.model.violations import link_violations
from respfit.patient import load_patient
from respfit.problem import ProblemOptions, RespirationProblem

DOUBLED = {"spread_sweeps": 2 * cm.DEFAULT_SPREAD_SWEEPS, "sweeps": 2 * cm.DEFAULT_SWEEPS}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, nargs="+")
    ap.add_argument("--tolerance", type=float, default=cm.FEASIBLE_TOLERANCE_MM,
                    help="mm: a link violated by at most this counts as within its limits")
    args = ap.parse_args(argv)
    print(f"{'result':<34} {'seed':>4} {'viol %':>6} {'max mm':>7} {'rms mm':>7}  {'E_d':>6} {'E_d x2':>6} "
          f"{'E_l':>6} {'E_l x2':>6} {'max move mm':>11}")
    rows = []
    problems = {}
    for path in args.results:
        res = json.loads(Path(path).read_text())
        patient = load_patient(res["bundle"])
        for r in res["runs"]:
            key = (res["bundle"], r["state"])
            if key not in problems:
                problems[key] = (RespirationProblem(patient, r["state"]),
                                 RespirationProblem(patient, r["state"], options=ProblemOptions(model_settings=DOUBLED)))
            base, doubled = problems[key]
            x = np.array(r["best_vector"])
            sim = base.model.run(x)
            v = link_violations(base.model, x, sim, tolerance_mm=args.tolerance)["all"]
            r1, r2 = base.report(x), doubled.report(x)
            e1 = [r1[o]["rms_mm"] for o in ("diaphragm", "liver")]
            e2 = [r2[o]["rms_mm"] for o in ("diaphragm", "liver")]
            sim2 = doubled.model.run(x)
            move = max(float(np.linalg.norm(sim.surfaces[o] - sim2.surfaces[o], axis=1).max())
                       for o in ("liver", "diaphragm"))
            rows.append((v["violated_fraction"], v["max_mm"], v["rms_mm"], e1, e2, move))
            print(f"{path.name[:34]:<34} {r['seed']:>4} {100 * v['violated_fraction']:6.1f} {v['max_mm']:7.2f} "
                  f"{v['rms_mm']:7.3f}  {e1[0]:6.3f} {e2[0]:6.3f} {e1[1]:6.3f} {e2[1]:6.3f} {move:11.2f}")
    a = np.array([[r[0], r[1], r[2], r[3][0], r[4][0], r[3][1], r[4][1], r[5]] for r in rows])
    med = np.median(a, axis=0)
    print(f"{'median over ' + str(len(rows)) + ' optima':<39} {100 * med[0]:6.1f} {med[1]:7.2f} {med[2]:7.3f}  "
          f"{med[3]:6.3f} {med[4]:6.3f} {med[5]:6.3f} {med[6]:6.3f} {med[7]:11.2f}")
    d = a[:, [4, 6]] - a[:, [3, 5]]
    print(f"E_RMS change on doubling the sweeps (doubled - default), mm: diaphragm median {np.median(d[:, 0]):+.3f} "
          f"(range {d[:, 0].min():+.3f} to {d[:, 0].max():+.3f}), liver median {np.median(d[:, 1]):+.3f} "
          f"(range {d[:, 1].min():+.3f} to {d[:, 1].max():+.3f})")


if __name__ == "__main__":
    main()
