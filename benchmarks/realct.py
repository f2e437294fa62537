"""``respfit prepare`` on real 4D CT: four patients, three breathing phases each.

    python benchmarks/realct.py [--data DIR] [--cases case_001,...] [--workers N] [--keep DIR]

For each patient of the DIR-Lab corpus (../shared/data/dirlab-4dct: 2 mm labels made by
thresholds; lungs, ribs, a liver proxy; no diaphragm label, so it is derived), prepares
one bundle of the states T00 (end-inhale, the reference), T50 (end-exhale) and T90
(late inhale) with the default settings, and prints:

1. per patient: the wall time and the peak resident memory of the process tree;
2. per patient, state and organ: vertices, genus, RMS and Hausdorff distance to the raw
   marching-cubes surface, the anti-aliasing and decimator used, and what was dropped
   (rib pieces under the noise volume; those kept because they lie near the diaphragm;
   holes of the derived sheet filled);
3. per patient and tetrahedral organ: nodes, the boundary vertices and gmsh algorithm
   that met the targets, the smallest dihedral angle, the 99th percentile and maximum
   distance of the surface outside its tetrahedra, and whether the targets are met.

Skips with a message when the data is absent. One run (prepare is deterministic).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory  # noqa: E402

from respfit.prepare import prepare  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dirlab-4dct"
CASES = ("case_001", "case_002", "case_003", "case_005")
STATES = ("T00", "T50", "T90")


def surface_rows(case: str, manifest: dict) -> list[str]:
    rows = []
    for state in manifest["states"]:
        for organ, info in manifest["meshes"][state].items():
            if not info.get("file"):
                rows.append(f"{case:<9} {state:<4} {organ:<10} left out: {info.get('absent', '')[:60]}")
                continue
            comp = info["components"]
            dropped = f"{comp['dropped']} pieces {comp['dropped_total_mm3']:.0f} mm3"
            if organ == "ribs":
                dropped += f", {comp['kept_near']} small kept near the diaphragm"
            derived = info.get("derived") or {}
            if derived:
                dropped = f"holes filled {derived.get('holes_filled', 0)}, grid {derived.get('grid_spacing_mm', 0):g} mm"
            rows.append(f"{case:<9} {state:<4} {organ:<10} {info['vertices']:6d} {info['genus']!s:>5} "
                        f"{info['raw_distance']['rms_mm']:6.2f} {info['raw_distance']['hausdorff_mm']:6.2f} "
                        f"{info['sigma_voxels']:5.2g} {info['decimation']:<20} {dropped}")
    return rows


def tetra_rows(case: str, manifest: dict) -> list[str]:
    rows = []
    for organ, info in manifest["tetrahedra"].items():
        rows.append(f"{case:<9} {organ:<10} {info['nodes']:6d} {info.get('boundary_vertices', '-')!s:>6} "
                    f"{info.get('algorithm', info['mesher']):<9} {info['min_dihedral_deg']:7.2f} "
                    f"{info['surface_p99_outside_mm']:7.2f} {info['surface_max_outside_mm']:7.2f} "
                    f"{'yes' if info['meets_targets'] else 'NO':>5} {len(info.get('attempts', [])):3d}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--workers", type=int, default=None, help="prepare's worker count (default: its own)")
    ap.add_argument("--keep", type=Path, default=None, help="write the bundles here instead of a temporary folder")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    missing = [c for c in cases if not all((args.data / c / "labels" / f"{s}.nii.gz").is_file() for s in STATES)]
    if missing:
        print(f"real 4D CT not present: {', '.join(str(args.data / c / 'labels') for c in missing)} "
              "(only in the developers' checkout); nothing measured")
        return 0
    timing, surfaces, tets = [], [], []
    with tempfile.TemporaryDirectory(prefix="respfit-realct-") as tmp:
        out = args.keep or Path(tmp)
        for case in cases:
            inputs = [args.data / case / "labels" / f"{s}.nii.gz" for s in STATES]
            t = time.perf_counter()
            with PeakMemory() as peak:
                patient = prepare(inputs, out / case, workers=args.workers, force=True)
            wall = time.perf_counter() - t
            m = patient.manifest
            timing.append(f"{case:<9} {wall:8.1f} {peak.gib:8.2f} "
                          + "  ".join(f"{s} {m['timings_s']['states'][s]:5.1f}" for s in m["states"])
                          + "  " + "  ".join(f"tet {o} {v:5.1f}" for o, v in m["timings_s"]["tetrahedra"].items()))
            surfaces += surface_rows(case, m)
            tets += tetra_rows(case, m)
            print(f"{case}: {wall:.1f} s", flush=True)
    print("\nPrepare per patient (T00 reference, T50, T90; default settings): wall s, peak GiB (process tree), "
          "per job s")
    print(f"{'case':<9} {'wall s':>8} {'peak GiB':>8}  jobs")
    print("\n".join(timing))
    print("\nSurfaces: vertices, genus, RMS and Hausdorff mm to the raw marching cubes, sigma voxels, decimator, dropped")
    print(f"{'case':<9} {'st':<4} {'organ':<10} {'verts':>6} {'genus':>5} {'rms':>6} {'haus':>6} {'sigma':>5} "
          f"{'decimation':<20} dropped")
    print("\n".join(surfaces))
    print("\nTetrahedra of the reference (T00): nodes, boundary vertices, gmsh algorithm, min dihedral deg, "
          "surface outside p99 / max mm, targets met (99% within 2 mm, none beyond 5 mm, dihedral >= 5 deg), attempts")
    print(f"{'case':<9} {'organ':<10} {'nodes':>6} {'bverts':>6} {'algorithm':<9} {'min dih':>7} {'p99 out':>7} "
          f"{'max out':>7} {'met':>5} {'try':>3}")
    print("\n".join(tets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
