"""``respfit prepare LABELS... [-o BUNDLE]``: label volumes to a patient bundle."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "prepare",
        help="segmented label volumes -> patient bundle (surfaces and tetrahedra)",
        description=(
            "Turn segmented CT label volumes (one per breathing state, or one 4D file) into a "
            "patient bundle: per-organ surfaces in world mm at about --target-vertices vertices, "
            "and tetrahedra of the reference state for the ChainMail model."
        ),
    )
    p.add_argument("labels", nargs="+", metavar="LABELS",
                   help="label volume per state (NIfTI, NRRD, MHA/MHD, or a DICOM series folder), or one 4D NIfTI")
    p.add_argument("-o", "--output", metavar="BUNDLE", default=None,
                   help="bundle folder to write (default: ./respfit-bundle, which 'respfit fit' finds)")
    p.add_argument("--labels", dest="label_map", metavar="auto|PRESET|FILE", default="auto",
                   help="label map: 'auto' (default: 'respfit' when the values fit it, 'totalsegmentator' when "
                        "they look like its output, else an error), 'respfit' (1 liver, 2 diaphragm, 3 ribs, "
                        "4 lung bases), 'totalsegmentator', or a JSON/TOML file {organ: [values]}")
    p.add_argument("--organs", default="diaphragm,liver,ribs", metavar="LIST",
                   help="comma-separated organs to mesh (default: diaphragm,liver,ribs)")
    p.add_argument("--target-vertices", type=int, default=2000, metavar="N",
                   help="vertices per liver and diaphragm surface (default 2000)")
    p.add_argument("--rib-target-vertices", type=int, default=4000, metavar="N",
                   help="vertices of the whole rib surface (default 4000)")
    p.add_argument("--reference", metavar="STATE", default=None,
                   help="reference (inhale) state name (default: the first input)")
    p.add_argument("--diaphragm-thickness", type=float, default=5.0, metavar="MM",
                   help="thickness of a derived diaphragm, when the labels have none (default 5 mm)")
    p.add_argument("--diaphragm-max-gap", type=float, default=15.0, metavar="MM",
                   help="a derived diaphragm lies only where the lung bases and the abdominal organs come within this "
                        "distance of each other (default 15 mm)")
    p.add_argument("--tetrahedra", choices=("fast", "fine", "ftetwild"), default="fast",
                   help="tetrahedra for the ChainMail model: 'fast' (default; gmsh on the surface decimated to 500 "
                        "vertices, 25 mm inside: about 1 ms per simulation, deterministic), 'fine' (1,000 vertices, "
                        "15 mm), or 'ftetwild' (fTetWild, 25 mm; not deterministic)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes (default: one per core this process may use, no more than the states, "
                        "and no more than fit in 4 GiB by an estimate from the image size; 1 runs everything in "
                        "this process)")
    p.add_argument("--ct", nargs="+", metavar="CT", default=None,
                   help="the CT images the labels were segmented from, one per label volume in the same order (a "
                        "4D CT for a 4D label file): the scanned region of each is found (slabs of one padding "
                        "value left out), and an organ cut by it is treated as cut by the image's border")
    p.add_argument("--scanned-box", nargs=6, type=float, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"), default=None,
                   help="or the scanned region as a box in world mm (LPS), for every state")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    return p


def run(args) -> int:
    from ._common import say

    from ..errors import InputError
    from ..prepare import PrepareSettings, prepare

    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    settings = PrepareSettings.with_tetrahedra(args.tetrahedra, target_vertices=args.target_vertices,
                                               rib_target_vertices=args.rib_target_vertices,
                                               diaphragm_thickness_mm=args.diaphragm_thickness,
                                               diaphragm_max_gap_mm=args.diaphragm_max_gap)
    patient = prepare(args.labels, args.output, labels=args.label_map, organs=args.organs.split(","),
                      reference=args.reference, force=args.force, workers=args.workers, settings=settings,
                      ct=args.ct, scanned_box=args.scanned_box)
    say(f"bundle: {patient.path}  states: {', '.join(patient.states)} (reference {patient.reference})"
          f"  label map: {patient.label_map_name}")
    for state in patient.states:
        box = patient.scanned_box(state)
        if box is not None:
            say(f"  {state:>10} scanned region: {box.source}")
    for state in patient.states:
        for organ in patient.organs:
            info = patient.mesh_info(state, organ)
            if not patient.has_surface(state, organ):
                say(f"  {state:>10} {organ:<10} left out (only the reference state's {organ} are used)")
                continue
            say(f"  {state:>10} {organ:<10} {info['vertices']:6d} vertices  {info['volume_mm3'] / 1000:8.1f} mL"
                  f"  closed={info['closed']} manifold={info['manifold']} genus={info['genus']}"
                  f"  {info['raw_distance']['rms_mm']:.2f} mm RMS from marching cubes")
    for organ, info in patient.manifest["tetrahedra"].items():
        outside = ""
        if "surface_p99_outside_mm" in info:
            outside = (f"; surface vertices outside them: 99% within {info['surface_p99_outside_mm']:.1f} mm,"
                       f" at most {info['surface_max_outside_mm']:.1f} mm")
        missed = "; MISSES the targets (see the warning)" if info.get("meets_targets") is False else ""
        say(f"  tetrahedra {organ:<10} {info['nodes']} nodes, {info['tets']} tetrahedra,"
              f" min dihedral {info['min_dihedral_deg']:.1f} deg{outside}{missed}")
    return 0
