"""What a fit pays before its first generation, and how much of it a study's worker
pays again for each run of one problem.

    python benchmarks/fit_setup.py [--bundle BUNDLE] [--fits 5] [--scale 0.5]

Without ``--bundle`` phantom A (``--scale``) is made and prepared in a temporary folder.
``--fits`` short fits (one generation of 20 candidates) of the same problem run one
after the other in this process, as a study's worker runs them, first with the
problem rebuilt for every fit (the per-process problem cache emptied:
``respfit.problem.KEEP_CORES = 0``), then with the cache; printed: the median seconds
per fit, the set-up part of it (the fit's wall time minus its runs' own time), and
their ratio, measured in this run. The kernels are compiled (cached) before either.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from respfit import problem as problem_module  # noqa: E402
from respfit.fit import FitPlan, fit  # noqa: E402
from respfit.optimizers import get_optimizer  # noqa: E402
from respfit.phantom import make_phantom  # noqa: E402
from respfit.prepare import prepare  # noqa: E402
from respfit.warmup import warm_up  # noqa: E402


def fits(bundle: Path, folder: Path, n: int) -> list[tuple[float, float]]:
    """(wall, set-up) seconds of ``n`` one-generation fits of the bundle's exhale state."""
    out = []
    for k in range(n):
        t0 = time.perf_counter()
        result = fit(bundle, output=folder / f"fit-{k}.json", optimizer=get_optimizer("random-search", batch_size=20),
                     plan=FitPlan(budget=20, seed=k), workers=1, progress=lambda _line: None)
        wall = time.perf_counter() - t0
        out.append((wall, wall - sum(r["wall_time_s"] for r in result["runs"])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", type=Path, default=None)
    parser.add_argument("--fits", type=int, default=5)
    parser.add_argument("--scale", type=float, default=0.5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="respfit-bench-setup-") as tmp:
        tmp = Path(tmp)
        bundle = args.bundle
        if bundle is None:
            make_phantom(tmp / "ph", case="A", scale=args.scale)
            bundle = prepare([tmp / "ph" / "inhale.nii.gz", tmp / "ph" / "exhale.nii.gz"], tmp / "bundle").path
        warm_up(bundle, "exhale", workers=1)
        kept = problem_module.KEEP_CORES
        rows = []
        for label, keep in (("rebuilt for every fit", 0), ("built once per process", kept)):
            problem_module.KEEP_CORES = keep
            problem_module._CORES.clear()
            (tmp / label.replace(" ", "-")).mkdir()
            times = fits(bundle, tmp / label.replace(" ", "-"), args.fits)
            rows.append((label, statistics.median(w for w, _ in times[1:] or times),
                         statistics.median(s for _, s in times[1:] or times)))
        problem_module.KEEP_CORES = kept
    print(f"bundle {bundle}; {args.fits} one-generation fits of one problem in one process (median of all but "
          "the first)")
    print(f"{'problem':<26} {'s per fit':>10} {'set-up s':>10} {'x first':>8}")
    for label, wall, setup in rows:
        print(f"{label:<26} {wall:>10.3f} {setup:>10.3f} {setup / rows[0][2]:>8.2f}")


if __name__ == "__main__":
    main()
