"""``respfit export FIT.json [-o DIR] [--state NAME|all]``: the fitted motion as
displacement fields (NIfTI), an animated glTF, a ParaView series, and its accuracy
as Dice and HD95 of warped labels."""

from __future__ import annotations

import argparse


def _spacing(text: str):
    try:
        values = [float(v) for v in text.replace("x", ",").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a spacing in mm (e.g. 2 or 2,2,3), got {text!r}") from None
    if len(values) not in (1, 3):
        raise argparse.ArgumentTypeError(f"expected one spacing or three (x, y, z), got {text!r}")
    return values[0] if len(values) == 1 else tuple(values)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export",
        help="write a fit's motion as displacement fields, glTF and ParaView files, with Dice and HD95",
        description=(
            "Export the best run of each state of a fit result: per state DIR/<state>/displacement_forward.nii.gz "
            "(where each reference point moves), displacement_backward.nii.gz (the inverse: what SimpleITK's "
            "DisplacementFieldTransform and Resample use to warp the reference image or labels into the state), "
            "model_mask.nii.gz and state_mask.nii.gz (where the model defines the motion, in the reference and the "
            "state); DIR/breathing.glb (glTF 2.0: organ surfaces, one morph target per state, a looping animation, "
            "error colours); DIR/breathing.pvd (ParaView time series of the surfaces and tetrahedra); and "
            "DIR/export.json (inversion error, Dice and HD95 of the reference labels warped into each state beside "
            "no motion, times and file sizes). Fields are on the reference CT grid in world LPS mm. "
            "Formats and sign conventions: docs/export.md."
        ),
    )
    p.add_argument("result", metavar="FIT.json", help="result file of 'respfit fit'")
    p.add_argument("-o", "--output", metavar="DIR", default=None,
                   help="output folder (default: <FIT>-export/ beside the result)")
    p.add_argument("--state", metavar="NAME|all", default="all",
                   help="the fitted state to export, or 'all' (default)")
    p.add_argument("--bundle", metavar="BUNDLE", default=None,
                   help="the bundle, if it has moved since the fit (it must be the same bundle)")
    p.add_argument("--spacing", metavar="MM", type=_spacing, default=None,
                   help="output voxel size in mm, one value or x,y,z (default: the reference CT's grid); "
                        "a coarser grid makes smaller, faster fields")
    p.add_argument("--frames", metavar="N", type=int, default=None,
                   help="N frames over one breathing cycle (a periodic cubic spline through the fitted states): "
                        "smooth playback in breathing.glb, breathing_frames.pvd and fields per frame in DIR/frames/")
    p.add_argument("--band-mm", metavar="MM", type=float, default=None,
                   help="band around the tetrahedra where the nearest one's motion is extended (default: how far "
                        "the surfaces lie outside the tetrahedra plus one voxel diagonal; 0: none)")
    p.add_argument("--extend", choices=("none", "smooth"), default="none",
                   help="outside the model: zero (default) or smooth (a Gaussian-weighted mean of the model's "
                        "motion nearby, fading to zero within about three --extend-sigma-mm)")
    p.add_argument("--extend-sigma-mm", metavar="MM", type=float, default=10.0,
                   help="width of the smooth extension's Gaussian, mm (default 10)")
    p.add_argument("--no-fields", action="store_true", help="skip the NIfTI fields (and Dice / HD95)")
    p.add_argument("--no-overlap", action="store_true", help="skip Dice and HD95 of the warped labels")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    return p


def run(args) -> int:
    from pathlib import Path

    from ..export import ExportOptions, export
    from ._common import say

    result = Path(args.result)
    out = Path(args.output) if args.output else result.with_name(result.stem + "-export")
    options = ExportOptions(states=None if args.state == "all" else (args.state,), spacing=args.spacing,
                            band_mm=args.band_mm, extend=args.extend, extend_sigma_mm=args.extend_sigma_mm,
                            frames=args.frames, fields=not args.no_fields,
                            overlap=not (args.no_overlap or args.no_fields))
    summary = export(result, out, options=options, bundle=args.bundle, force=args.force)
    from ..export.summary import summary_text

    say(summary_text(summary))
    say(f"wrote {out}")
    return 0
