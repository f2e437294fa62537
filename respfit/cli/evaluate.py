"""``respfit evaluate [BUNDLE] [--params P.json] [--state NAME] [-o DIR]``: per-organ
errors of a parameter set (or of no motion) against a target state, and error maps."""

from __future__ import annotations

import argparse

from ._common import add_bundle_argument, open_bundle


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "evaluate",
        help="errors of a parameter set against a target state, and error-map meshes",
        description=(
            "Simulate the target state with the given parameters and print per-organ E_RMS, mean and "
            "Hausdorff distance (mm) against the segmented target; write error-map meshes (PLY with the "
            "per-vertex distance as a scalar and as colours, blue = 0 to red = the maximum). Without "
            "--params, the reference state itself is measured against the target (the 'before' map)."
        ),
    )
    add_bundle_argument(p)
    p.add_argument("--params", metavar="P.json|FIT.json", default=None,
                   help="parameters by name (as 'respfit simulate' reads them), or a fit result: its best "
                        "run of the state, measured on the problem it was fitted on (model settings, ranges, rule)")
    p.add_argument("--run", type=int, default=None, metavar="K",
                   help="with a fit result: run K (0-based) instead of the state's best run (the lowest "
                        "final E_RMS summed over organs)")
    p.add_argument("--state", metavar="NAME", default=None,
                   help="target state (default: the only non-reference state)")
    p.add_argument("-o", "--output", metavar="DIR", default=None,
                   help="folder for the error maps (default: ./errors-<state>)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    return p


def pick_state(patient, state: str | None) -> str:
    """The named state, or the bundle's only target state."""
    from ..errors import InputError

    if state is not None:
        return patient.check_state(state)
    targets = patient.target_states
    if len(targets) == 1:
        return targets[0]
    if not targets:
        raise InputError(f"bundle {patient.path} has only the reference state {patient.reference!r}; "
                         "there is nothing to compare it with (prepare it with a second state)")
    raise InputError(f"bundle {patient.path} has several target states; choose one with --state: {', '.join(targets)}")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from .._io import atomic_directory, atomic_write_json, check_new_output
    from ..errors import InputError
    from ..model.parameters import load_params
    from ..problem import RespirationProblem
    from ..report import write_error_map
    from ..show import fov_text
    from ._common import is_fit_result, problem_from_result, say

    from_result = args.params is not None and is_fit_result(args.params)
    if args.run is not None and not from_result:
        raise InputError("--run chooses a run of a fit result; give the result with --params FIT.json")
    if from_result:
        problem, params, record = problem_from_result(args.params, state=args.state, run=args.run, bundle=args.bundle)
        patient, state = problem.patient, problem.state
        label = f"run {record['run']} (seed {record['seed']}) of {args.params}"
    else:
        patient = open_bundle(args)
        state = pick_state(patient, args.state)
        problem = RespirationProblem(patient, state)
        params = None if args.params is None else load_params(args.params, space=problem.space)
        label = f"parameters {args.params}" if args.params else f"no motion (reference {patient.reference!r})"
    out = Path(args.output) if args.output else Path(f"errors-{state}")
    protect = [patient.path] + ([args.params] if args.params else [])
    check_new_output(out, force=args.force, protect=protect)  # before the work
    report = problem.report(params) if params is not None else problem.identity_report()
    say(f"{state}: {label}")
    say(f"  {'organ':<10} {'E_RMS mm':>9} {'mean mm':>9} {'Hausdorff mm':>13}   {'left out':>8}")
    for organ in problem.objective_names:
        r = report[organ]
        say(f"  {organ:<10} {r['rms_mm']:9.3f} {r['mean_mm']:9.3f} {r['hausdorff_mm']:13.3f}   {fov_text(r)}")
    maps = problem.error_surfaces(params)
    vmax = max(float(np.nanmax(d, initial=0.0)) for _, d in maps.values())
    with atomic_directory(out, force=args.force, protect=protect) as tmp:
        for organ, (surface, distances) in maps.items():
            write_error_map(tmp / f"{organ}.ply", surface, distances, vmax=vmax)
        atomic_write_json(tmp / "errors.json", {"bundle": str(patient.path), "state": state, "params": args.params,
                                                "problem": problem.spec.to_dict(),
                                                "colour_scale_max_mm": vmax, "errors": report})
    say(f"error maps (blue 0 mm to red {vmax:.1f} mm"
        + ("; grey: left out by the field-of-view rule" if any(np.isnan(d).any() for _, d in maps.values()) else "")
        + "): " + ", ".join(f"{out}/{o}.ply" for o in maps))
    return 0
