"""``respfit simulate``: run the respiration model once and write the surfaces as PLY."""

from __future__ import annotations

import argparse

from ._common import add_bundle_argument, open_bundle


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate",
        help="simulate the liver and diaphragm for one parameter set (PLY output)",
        description="Run the 15-parameter respiration model on a patient bundle's reference "
                    "geometry and write the simulated surfaces as binary PLY (world mm, the "
                    "bundle's frame), with diagnostics.json (sets, residual link violations).",
    )
    add_bundle_argument(p)
    p.add_argument("--params", required=True, metavar="P.json|FIT.json",
                   help="parameter file: {\"parameters\": {name: {\"value\": v, \"unit\": u}}} for all 15 names; "
                        "or a fit result: its best run, simulated with the model settings it was fitted with")
    p.add_argument("--state", metavar="NAME", default=None, help="with a fit result: the state whose run to use")
    p.add_argument("--run", type=int, default=None, metavar="K",
                   help="with a fit result: run K (0-based) instead of the state's best run (the lowest "
                        "final E_RMS summed over organs)")
    p.add_argument("-o", "--output", default="simulated", metavar="OUT",
                   help="output folder for liver.ply, diaphragm.ply, params.json, diagnostics.json (default ./simulated)")
    p.add_argument("--membership", choices=("hard", "smooth"), default="hard",
                   help="tendon / rib / attachment sets: the source's hard sets (default) or ramped weights")
    p.add_argument("--ramp-mm", type=float, default=None, help="ramp width of --membership smooth, mm (default 4)")
    p.add_argument("--ranges", metavar="FILE", help="TOML/JSON range overrides; with it the parameters must lie in the ranges")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    return p


def run(args) -> int:
    import json
    import logging

    from ..errors import InputError
    from .._io import atomic_directory, atomic_write_json, check_new_output
    from ..model.parameters import DEFAULT_SPACE, ParameterSpace, load_params, save_params
    from ..model.respiration import RespirationModel
    from ..patient import write_surface

    log = logging.getLogger("respfit.simulate")
    from ._common import is_fit_result, problem_from_result

    if is_fit_result(args.params):
        if args.membership != "hard" or args.ramp_mm is not None or args.ranges:
            raise InputError("--membership, --ramp-mm and --ranges come from the fit result itself; leave them out")
        problem, params, _ = problem_from_result(args.params, state=args.state, run=args.run, bundle=args.bundle)
        patient, model, space = problem.patient, problem.model, problem.space
        protect = [patient.path, args.params]
        check_new_output(args.output, force=args.force, protect=protect)  # before the work
    else:
        if args.state is not None or args.run is not None:
            raise InputError("--state and --run choose a run of a fit result; --params is a parameter file")
        space = ParameterSpace.from_file(args.ranges) if args.ranges else DEFAULT_SPACE
        params = load_params(args.params, space=space, within_ranges=bool(args.ranges))
        patient = open_bundle(args)
        protect = [patient.path, args.params] + ([args.ranges] if args.ranges else [])
        check_new_output(args.output, force=args.force, protect=protect)  # before the work
        options = {"membership": args.membership}
        if args.ramp_mm is not None:
            if args.membership != "smooth":
                raise InputError("--ramp-mm sets the smooth membership's ramp; add --membership smooth, or leave it out")
            options["ramp_mm"] = args.ramp_mm
        model = RespirationModel.from_patient(patient, space=space, **options)
    sim = model.run(params)
    with atomic_directory(args.output, force=args.force, protect=protect) as out:
        for organ, vertices in sim.surfaces.items():
            write_surface(out / f"{organ}.ply", model.surfaces[organ].with_vertices(vertices))
        save_params(out / "params.json", params, space=space)
        atomic_write_json(out / "diagnostics.json", {
            "bundle": str(patient.path), "bundle_manifest_sha256": patient.manifest_sha256,
            "reference_state": patient.reference, "membership": model.settings.membership,
            "ramp_mm": model.settings.ramp_mm, "diagnostics": sim.diagnostics,
            "frame": "world LPS mm, as the bundle",
        })
    for organ, d in sim.diagnostics.items():
        log.info("%s: %s", organ, json.dumps(d))
    log.info("wrote %s", args.output)
    return 0
