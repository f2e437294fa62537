"""What the fitness looks like around a known truth: slices and pairs, hard vs smooth.

    python benchmarks/landscape.py pipelines/recovery.toml -o DIR --patient A-d1 [--state exhale]
        [--figures docs/figures/landscape] [--ramp 4] [--points 61] [--grid 41]

The patient must be a model-motion phantom of the study (prepared under
``DIR/patients/NAME/``, e.g. by ``benchmarks/fit_recovery.py``), so the true
parameters are known. Figures (PNG) in ``--figures``:

- ``slices.png``: the plain fitness 0.33 E_d + 0.67 E_l (mm) along each of the 15
  parameters across its whole range, the others at the truth; hard membership (solid)
  and smooth with ``--ramp`` mm (dashed); the truth marked.
- ``slices_fine.png``: the same for the six parameters of the membership sets (plane
  normal, d, D_ribs, D_diaph), over +-2% of the range around the truth, 201 points:
  the steps of the hard sets.
- ``pairs.png``: the fitness on a grid over a few pairs of parameters, the others at
  the truth, hard and smooth side by side (log colour scale, truth marked).

With ``--runs RUNS.jsonl`` (benchmarks/fit_recovery.py's record), also the fitness along
the straight line in the unit cube from the truth (t = 0) to the end point of the
patient's failed run with the largest summed excess (t = 1), hard and smooth: how wide
the truth's funnel is and what lies between it and the point the fit stopped at.

Printed per parameter: the fitness range along its slice, the number of local minima
along the whole-range slice (hard / smooth), and on the fine slice the share of steps
between neighbouring points where the hard fitness does not change at all (a
plateau) and the largest jump (mm).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

FINE = ("plane_a", "plane_b", "plane_c", "plane_d", "d_ribs", "d_diaph")
PAIRS = (("plane_d", "d_ribs"), ("plane_a", "plane_b"), ("plane_d", "force_z"), ("d_diaph", "liver_stretch"))


def _fitness(problem, X):
    F = problem.errors_of_rows(X)
    return 0.33 * F[:, 0] + 0.67 * F[:, 1], F


def _local_minima(y) -> int:
    """Strict local minima of a 1-D sequence, plateaus counted once."""
    y = np.asarray(y)
    keep = np.concatenate([[True], np.diff(y) != 0])
    z = y[keep]
    if len(z) < 3:
        return int(len(z) > 0)
    inner = (z[1:-1] < z[:-2]) & (z[1:-1] < z[2:])
    return int(inner.sum() + (z[0] < z[1]) + (z[-1] < z[-2]))


def main(argv=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from respfit.model.parameters import DEFAULT_SPACE, INDEX, NAMES, PARAMETERS
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", type=Path)
    ap.add_argument("-o", "--output", type=Path, required=True, help="the study's working folder")
    ap.add_argument("--patient", required=True)
    ap.add_argument("--state", default=None, help="default: the patient's first target state")
    ap.add_argument("--figures", type=Path, default=Path("landscape"))
    ap.add_argument("--ramp", type=float, default=4.0, help="the smooth membership's ramp (mm)")
    ap.add_argument("--points", type=int, default=61)
    ap.add_argument("--grid", type=int, default=41)
    ap.add_argument("--runs", type=Path, default=None, help="fit_recovery's recovery-runs.jsonl: the line to a failed run")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    folder = args.output / "patients" / args.patient
    truth = json.loads((folder / "phantom" / "truth.json").read_text())
    patient = load_patient(folder / "bundle", verify_hashes=False)
    state = args.state or patient.target_states[0]
    x_true = np.array([truth["motion"]["state_parameters"][state][n] for n in NAMES])
    hard = RespirationProblem(patient, state)
    smooth = hard.with_model_settings({"membership": "smooth", "ramp_mm": args.ramp})
    lo, hi = DEFAULT_SPACE.lower, DEFAULT_SPACE.upper
    f_true_h = _fitness(hard, x_true[None, :])[0][0]
    f_true_s = _fitness(smooth, x_true[None, :])[0][0]
    print(f"{args.patient}/{state}: fitness at the truth {f_true_h:.3f} mm (hard), {f_true_s:.3f} mm (smooth, "
          f"ramp {args.ramp:g} mm)")
    args.figures.mkdir(parents=True, exist_ok=True)
    evaluations = 0

    # whole-range slices
    fig, axes = plt.subplots(3, 5, figsize=(17, 9.5))
    rows = {}
    for i, (name, q) in enumerate(zip(NAMES, PARAMETERS)):
        t = np.linspace(lo[i], hi[i], args.points)
        X = np.repeat(x_true[None, :], len(t), axis=0)
        X[:, i] = t
        fh, _ = _fitness(hard, X)
        fs, _ = _fitness(smooth, X)
        evaluations += 2 * len(t)
        rows[name] = {"range_h": (fh.min(), fh.max()), "minima_h": _local_minima(fh), "minima_s": _local_minima(fs)}
        ax = axes.flat[i]
        ax.plot(t, fh, "-", color="C0", label="hard")
        ax.plot(t, fs, "--", color="C1", label=f"smooth {args.ramp:g} mm")
        ax.axvline(x_true[i], color="k", lw=0.8)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(q.unit if q.unit != "fraction of rest length" else "fraction", fontsize=8)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"fitness 0.33 E_d + 0.67 E_l (mm) along each parameter, the others at the truth "
                 f"({args.patient}/{state}; vertical line: truth)", fontsize=11)
    fig.tight_layout()
    fig.savefig(args.figures / "slices.png", dpi=90)
    plt.close(fig)

    # fine slices of the membership parameters
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for k, name in enumerate(FINE):
        i = INDEX[name]
        w = 0.02 * (hi[i] - lo[i])
        t = np.linspace(x_true[i] - w, x_true[i] + w, 201)
        X = np.repeat(x_true[None, :], len(t), axis=0)
        X[:, i] = t
        fh, _ = _fitness(hard, X)
        fs, _ = _fitness(smooth, X)
        evaluations += 2 * len(t)
        d = np.diff(fh)
        rows[name].update(plateau=float(np.mean(d == 0)), jump=float(np.abs(d).max()),
                          minima_fine_h=_local_minima(fh), minima_fine_s=_local_minima(fs))
        ax = axes.flat[k]
        ax.plot(t, fh, "-", color="C0", lw=1, label="hard")
        ax.plot(t, fs, "--", color="C1", lw=1, label=f"smooth {args.ramp:g} mm")
        ax.axvline(x_true[i], color="k", lw=0.8)
        ax.set_title(f"{name} (+-2% of its range)", fontsize=10)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("the same, close to the truth: the hard sets' steps", fontsize=11)
    fig.tight_layout()
    fig.savefig(args.figures / "slices_fine.png", dpi=90)
    plt.close(fig)

    # pairs
    fig, axes = plt.subplots(len(PAIRS), 2, figsize=(9, 4.2 * len(PAIRS)))
    for r, (a, b) in enumerate(PAIRS):
        ia, ib = INDEX[a], INDEX[b]
        ta = np.linspace(lo[ia], hi[ia], args.grid)
        tb = np.linspace(lo[ib], hi[ib], args.grid)
        A, B = np.meshgrid(ta, tb, indexing="xy")
        X = np.repeat(x_true[None, :], A.size, axis=0)
        X[:, ia], X[:, ib] = A.ravel(), B.ravel()
        for c, (problem, title) in enumerate(((hard, "hard"), (smooth, f"smooth {args.ramp:g} mm"))):
            f, _ = _fitness(problem, X)
            evaluations += len(X)
            ax = axes[r, c]
            im = ax.pcolormesh(ta, tb, f.reshape(A.shape), norm=LogNorm(vmin=max(f.min(), 1e-2), vmax=f.max()),
                               shading="nearest", cmap="viridis")
            ax.plot(x_true[ia], x_true[ib], "r+", ms=12, mew=2)
            ax.set_xlabel(a, fontsize=9)
            ax.set_ylabel(b, fontsize=9)
            ax.set_title(f"{title}: min {f.min():.2f} mm", fontsize=9)
            fig.colorbar(im, ax=ax)
    fig.suptitle(f"fitness (mm, log scale) over pairs, the others at the truth (+)", fontsize=11)
    fig.tight_layout()
    fig.savefig(args.figures / "pairs.png", dpi=80)
    plt.close(fig)

    print(f"\n{'parameter':<22} {'fitness range mm':>17} {'minima hard/smooth':>19} {'fine: plateau':>14} "
          f"{'jump mm':>8} {'fine minima h/s':>16}")
    for name in NAMES:
        r = rows[name]
        fine = (f"{r['plateau']:14.2f} {r['jump']:8.3f} {r['minima_fine_h']:>7}/{r['minima_fine_s']:<8}"
                if "plateau" in r else "")
        print(f"{name:<22} {r['range_h'][0]:7.3f}-{r['range_h'][1]:<9.3f} {r['minima_h']:>9}/{r['minima_s']:<9} {fine}")
    if args.runs is not None:
        records = [json.loads(line) for line in args.runs.read_text().splitlines() if line.strip()]
        failed = [r for r in records if r.get("patient") == args.patient and r.get("state") == state
                  and not r.get("success", True)]
        if not failed:
            print(f"\nno failed run of {args.patient}/{state} in {args.runs}")
        else:
            worst = max(failed, key=lambda r: sum(r["excess_mm"]))
            u0, u1 = DEFAULT_SPACE.to_unit(x_true), DEFAULT_SPACE.to_unit(np.asarray(worst["x"]))
            t = np.linspace(-0.1, 1.1, 25)
            X = DEFAULT_SPACE.from_unit(np.clip(u0[None, :] + t[:, None] * (u1 - u0)[None, :], 0.0, 1.0))
            print(f"\nfitness along the line from the truth (t = 0) to the end of {worst['label']} seed "
                  f"{worst['seed']} (t = 1, excess {worst['excess_mm'][0]:+.2f} / {worst['excess_mm'][1]:+.2f} mm; "
                  f"distance {np.linalg.norm(u1 - u0):.2f} in the unit cube):")
            print("t      " + " ".join(f"{v:5.2f}" for v in t))
            for problem, name in ((hard, "hard"), (smooth, f"s{args.ramp:g}")):
                f, _ = _fitness(problem, X)
                evaluations += len(X)
                print(f"{name:<6} " + " ".join(f"{v:5.2f}" for v in f))
    print(f"\n{evaluations} evaluations, {time.perf_counter() - t0:.0f} s; figures in {args.figures}")


if __name__ == "__main__":
    main()
