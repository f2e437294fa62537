"""Time, peak memory and file sizes of ``respfit export`` on a phantom fit.

    python benchmarks/export.py [--case A] [--scale 1] [--phases N] [--budget 400]
        [--spacing 2 4] [--frames 0] [--repeats 3] [--keep DIR]

Makes the phantom (``--phases`` for a 4D case), prepares it, fits every state briefly
(the motion's accuracy does not change the cost of exporting it), then runs ``respfit
export`` in a fresh process per repeat on the reference grid and on each ``--spacing``
(mm), and prints per grid: voxels, the median wall time, its ratio to the reference
grid's in this run, the peak resident memory of the export process, the files' total
size, and from ``export.json`` the inversion error and Dice / HD95 per state and organ.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _memory import PeakMemory
from _work import work_dir


def _respfit(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "respfit", "-q", *args], check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="A")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--phases", type=int, default=None, help="4D phases (case D, E; default: the case's)")
    ap.add_argument("--budget", type=int, default=400)
    ap.add_argument("--spacing", type=float, nargs="*", default=[2.0, 4.0])
    ap.add_argument("--frames", type=int, default=0, help="also export N frames over the cycle (reference grid)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()
    with work_dir(args.keep, "respfit-bench-export-") as work:
        phantom = work / "phantom"
        extra = ["--phases", str(args.phases)] if args.phases else []
        _respfit("phantom", "--case", args.case, "--scale", str(args.scale), "-o", str(phantom), "--force", *extra)
        labels = sorted(p for p in phantom.glob("*.nii.gz"))
        order = ["inhale", "exhale"] if (phantom / "inhale.nii.gz").exists() else None
        if order:
            labels = [phantom / f"{s}.nii.gz" for s in order]
        _respfit("prepare", *map(str, labels), "-o", str(work / "bundle"), "--force")
        fit = work / "fit.json"
        _respfit("fit", str(work / "bundle"), "--budget", str(args.budget), "-o", str(fit), "--force")
        configs = [("reference", [])] + [(f"{s:g} mm", ["--spacing", f"{s:g}"]) for s in args.spacing]
        if args.frames:
            configs.append((f"reference, {args.frames} frames", ["--frames", str(args.frames)]))
        rows, summaries = [], {}
        for label, options in configs:
            times, peaks = [], []
            for r in range(args.repeats):
                out = work / f"export-{len(rows)}"
                with PeakMemory() as peak:
                    t0 = time.perf_counter()
                    _respfit("export", str(fit), "-o", str(out), "--force", *options)
                    times.append(time.perf_counter() - t0)
                peaks.append(peak.gib)
            summary = json.loads((out / "export.json").read_text())
            summaries[label] = summary
            rows.append((label, summary["grid"], statistics.median(times), max(peaks), summary["total_bytes"]))
        base = rows[0][2]
        print(f"respfit export, phantom {args.case} at scale {args.scale:g}: {args.repeats} runs per grid, "
              "medians; peak memory of the export process tree")
        print(f"{'grid':<26} {'voxels':>16} {'time s':>8} {'ratio':>6} {'peak GiB':>9} {'files MB':>9}")
        for label, grid, t, peak, size in rows:
            voxels = "x".join(map(str, grid["size"]))
            print(f"{label:<26} {voxels:>16} {t:8.2f} {t / base:6.2f} {peak:9.2f} {size / 2**20:9.1f}")
        print()
        print(f"{'grid':<12} {'state':<10} {'organ':<10} {'inversion p95':>13} {'Dice none':>9} {'warped':>7} "
              f"{'HD95 none':>9} {'warped':>7}  (mm)")
        for label, summary in summaries.items():
            for state, e in summary["states"].items():
                for organ, o in (e.get("overlap") or {}).items():
                    if organ == "skipped":
                        continue
                    print(f"{label[:12]:<12} {state:<10} {organ:<10} {e['inversion_error']['p95_mm']:13.3f} "
                          f"{o['no_motion']['dice']:9.3f} {o['warped']['dice']:7.3f} "
                          f"{o['no_motion']['hd95_mm']:9.2f} {o['warped']['hd95_mm']:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
