"""Speed and memory of ``respfit prepare`` on a breath-hold pair at the source study's size.

    python benchmarks/prepare.py [--case A] [--scale 1.0] [--repeats 3] [--skip-full] [--cores N] [--phantom DIR]

Generates phantom case A (512 x 512 x 136 voxels, 1.08 x 1.08 x 2.5 mm: liver,
diaphragm, ribs) with ``respfit phantom``, then prints:

1. per stage and organ, the median time over ``--repeats`` runs in this process, with
   ratios against the naive alternative measured in the same run (connected
   components on the whole volume instead of the organ's box; pymeshlab's quadric
   decimation instead of fast-simplification);
2. fTetWild per organ (one run: it dominates, and varies run to run);
3. the whole ``prepare`` with the default worker count of a machine of ``--cores``
   cores (default: the cores this process may use; the count is capped by a memory
   estimate per job, :func:`respfit.prepare.prepare_workers`): wall time and the peak
   resident memory of the process tree, against the estimate.

``--case E`` runs step 3 on the largest source case (ten 512 x 512 x 287 phases),
whose memory must stay under 4 GiB whatever the core count (try ``--cores 32``).
``--phantom DIR`` reuses a phantom folder written by ``respfit phantom`` (case E at
full size takes minutes to write). The peak is also given above the resident memory
of this process before the prepare (the phantom generated in this process stays
partly resident; ``respfit prepare`` starts without it).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _memory import PeakMemory, tree_rss_kib  # noqa: E402

from respfit.imaging import read_labels, scan_inputs  # noqa: E402
from respfit.labelmaps import PRESETS  # noqa: E402
from respfit.meshing import surface as surf  # noqa: E402
from respfit.meshing import tetra  # noqa: E402
from respfit.phantom import make_phantom  # noqa: E402
from respfit._workers import usable_cores  # noqa: E402
from respfit.prepare import (MEMORY_BUDGET_BYTES, WORKER_BASE_BYTES, PrepareSettings,  # noqa: E402
                             job_memory_bytes, prepare, prepare_workers)
from respfit.prepare.jobs import OrganMasks  # noqa: E402


def median_time(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def stage_table(path: Path, repeats: int, settings: PrepareSettings):
    source = scan_inputs([path])[0]
    rows = []
    t_read, labels = median_time(lambda: read_labels(source), repeats)
    rows.append(("read labels (gzip NIfTI)", "all", t_read, None, ""))
    total = t_read
    surfaces = {}
    t_index, masks = median_time(lambda: OrganMasks(labels, PRESETS["respfit"]), repeats)
    rows.append(("organ index + boxes (one pass)", "all", t_index, None, ""))
    total += t_index
    for organ in ("liver", "diaphragm", "ribs"):
        keep = "all" if organ == "ribs" else "largest"
        t_mask, mask = median_time(lambda: masks.mask(organ), repeats)
        t_comp, (mask, _) = median_time(lambda: surf.select_components(
            mask, source.geometry.voxel_volume, keep=keep, min_volume_mm3=settings.min_rib_volume_mm3), repeats)
        t_naive, _ = median_time(lambda: ndi.label(mask, structure=ndi.generate_binary_structure(3, 1)), 1)
        t_mc, (raw, _) = median_time(lambda: surf.marching_cubes_world(mask, source.geometry,
                                                                       sigma_voxels=settings.sigma_voxels), repeats)
        target = settings.rib_target_vertices if organ == "ribs" else settings.target_vertices
        t_dec, dec = median_time(lambda: surf.decimate(raw, target), repeats)

        def meshlab_decimate():
            import pymeshlab
            ms = pymeshlab.MeshSet()
            ms.add_mesh(pymeshlab.Mesh(raw.vertices, raw.faces.astype(np.int32)))
            ms.meshing_decimation_quadric_edge_collapse(targetfacenum=2 * target - 4, preservetopology=True)

        t_ml, _ = median_time(meshlab_decimate, 1)
        t_smooth, sm = median_time(lambda: surf.taubin_smooth(dec, steps=settings.taubin_steps), repeats)
        t_rep, final = median_time(lambda: surf.repair(sm), repeats)
        t_q, _ = median_time(lambda: surf.mesh_quality(final), repeats)
        t_d, _ = median_time(lambda: surf.distance_to_raw(final, raw), repeats)
        rows += [
            ("mask (in its box)", organ, t_mask, None, ""),
            ("connected components (organ box)", organ, t_comp, t_naive / t_comp, "x faster than whole volume"),
            (f"anti-alias + marching cubes ({len(raw.vertices)} v)", organ, t_mc, None, ""),
            (f"decimate to {target} (fast-simplification)", organ, t_dec, t_ml / t_dec, "x faster than pymeshlab QEC"),
            ("Taubin smoothing", organ, t_smooth, None, ""),
            ("repair + orient", organ, t_rep, None, ""),
            ("quality measures", organ, t_q, None, ""),
            ("distance to raw surface (pymeshlab)", organ, t_d, None, ""),
        ]
        total += t_mask + t_comp + t_mc + t_dec + t_smooth + t_rep + t_q + t_d
        surfaces[organ] = final
    return rows, total, surfaces


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="A")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-full", action="store_true", help="skip the whole-prepare run")
    ap.add_argument("--phantom", type=Path, default=None, help="an existing phantom folder to prepare")
    ap.add_argument("--cores", type=int, default=None,
                    help="the whole prepare uses the default worker count of a machine with this many cores")
    args = ap.parse_args(argv)
    settings = PrepareSettings()
    with tempfile.TemporaryDirectory(prefix="respfit-bench-") as tmp:
        tmp = Path(tmp)
        folder = args.phantom
        if folder is None:
            folder = tmp / "phantom"
            t = time.perf_counter()
            ph = make_phantom(folder, case=args.case, scale=args.scale)
            print(f"phantom case {args.case} at scale {args.scale}: {time.perf_counter() - t:.1f} s to write "
                  f"{len(ph.paths)} volumes")
        inputs = sorted(folder.glob("*.nii.gz"), key=lambda p: (p.name != "inhale.nii.gz", p.name))
        reference = inputs[0]
        if args.case in "ABC":
            rows, total, surfaces = stage_table(reference, args.repeats, settings)
            print(f"\nSurfaces of one state ({reference.name}), median of {args.repeats}, one core:")
            print(f"{'stage':<46} {'organ':<10} {'ms':>9}  ratio")
            for stage, organ, sec, ratio, note in rows:
                print(f"{stage:<46} {organ:<10} {sec * 1e3:9.1f}  {'' if ratio is None else f'{ratio:.1f} {note}'}")
            print(f"{'total, one state':<46} {'':<10} {total * 1e3:9.1f}")
            print("\nTetrahedra (one run each, one thread): gmsh on the decimated surface (the default) "
                  "against fTetWild (the 'ftetwild' preset)")
            for organ in ("liver", "diaphragm"):
                edge = settings.tet_edge_mm[organ]
                runs = {
                    "gmsh": lambda: tetra.tetrahedralize_coarse(
                        surfaces[organ], edge_length_mm=edge, boundary_vertices=settings.tet_boundary_vertices[organ]),
                    "fTetWild": lambda: tetra.tetrahedralize(
                        surfaces[organ], edge_length_mm=edge, epsilon=settings.epsilon_for(organ),
                        stop_energy=settings.tet_stop_energy, coarsen=settings.tet_coarsen.get(organ, False)),
                }
                times = {}
                for name, make in runs.items():
                    t = time.perf_counter()
                    mesh = make()
                    times[name] = time.perf_counter() - t
                    t = time.perf_counter()
                    _, outside = tetra.embed(surfaces[organ].vertices, mesh)
                    t_emb = time.perf_counter() - t
                    print(f"  {organ:<10} {name:<9} edge {edge:.0f} mm: {times[name]:6.2f} s, {len(mesh.nodes)} nodes, "
                          f"{len(mesh.tets)} tetrahedra, surface outside p99 {np.percentile(outside, 99):.2f} mm; "
                          f"embedding {t_emb * 1e3:.0f} ms")
                print(f"  {organ:<10} gmsh is {times['fTetWild'] / times['gmsh']:.0f} x faster")
        if not args.skip_full:
            voxels = int(np.prod(scan_inputs([reference])[0].geometry.size))
            workers = prepare_workers(voxels, len(inputs), cores=args.cores)
            estimate = (WORKER_BASE_BYTES + workers * job_memory_bytes(voxels)) / 2**30
            before = tree_rss_kib() / 2**20
            t = time.perf_counter()
            with PeakMemory() as peak:
                prepare(inputs, tmp / "bundle", workers=workers)
            wall = time.perf_counter() - t
            print(f"\nWhole prepare, {len(inputs)} state(s) of {voxels} voxels, {workers} workers (the default with "
                  f"{args.cores or usable_cores()} cores): {wall:.1f} s wall, peak memory {peak.gib:.2f} GiB "
                  f"(process tree; {peak.gib - before:.2f} GiB above this process's {before:.2f} GiB before it; "
                  f"estimate {estimate:.2f} GiB, budget {MEMORY_BUDGET_BYTES / 2**30:.0f} GiB)")


if __name__ == "__main__":
    main()
