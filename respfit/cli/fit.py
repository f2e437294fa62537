"""``respfit fit [BUNDLE] [--optimizer NAME] ...``: fit the 15 parameters to the
segmented breathing states."""

from __future__ import annotations

import argparse
from pathlib import Path

from .._workers import usable_cores
from ..optimizers.registry import DEFAULT_OPTIMIZER
from ._common import (add_bundle_argument, add_problem_arguments, given_problem_options, open_bundle, parse_settings,
                      problem_options, say)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "fit",
        help="fit the respiration model's 15 parameters to the segmented states",
        description=(
            "Fit the respiration model of a prepared patient to its segmented breathing states by "
            "minimising the per-organ RMS point-to-surface error, with any registered optimiser "
            "('respfit optimizers' lists them). One optimisation per (state, run); checkpoints after "
            "every generation, so an interrupted fit continues with --resume."
        ),
    )
    add_bundle_argument(p)
    p.add_argument("--optimizer", default=None, metavar="NAME",
                   help=f"registered optimiser (default {DEFAULT_OPTIMIZER}; adaptive-ea is the source's method)")
    p.add_argument("--state", default=None, metavar="NAME|all",
                   help="target state, or 'all' (default: every non-reference state)")
    p.add_argument("--budget", type=int, default=None, metavar="N",
                   help="evaluations per run (default: the optimiser's own, 'respfit optimizers NAME' says it, "
                        "else 20000; with --weights-from and random-search: the evaluations the adaptive-ea "
                        "result used)")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="seed of run 1; run r uses S + r - 1 (default 0)")
    p.add_argument("--runs", type=int, default=None, metavar="R", help="repeats per state (default 1)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="processes evaluating each generation (default: one per core this process may use)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="an optimiser setting (repeatable); 'respfit optimizers NAME' lists them")
    p.add_argument("--weights-from", metavar="FIT.json", default=None,
                   help="the comparison's fairness rules (docs/method.md section 7): the weights an adaptive "
                        "result evolved on each state, and for random-search the evaluations it used")
    add_problem_arguments(p)
    p.add_argument("-o", "--output", metavar="FIT.json", default=None,
                   help="result file (default: fit-<optimizer>.json here)")
    p.add_argument("--csv", metavar="FILE", default=None, help="also write one summary row per run")
    p.add_argument("--resume", action="store_true", help="continue an interrupted fit from its checkpoints, with the options it was started with")
    p.add_argument("--force", action="store_true", help="replace an existing result and its checkpoints")
    return p


def _given_options(args) -> dict:
    """The fit options the user typed (the problem's, the plan's and the optimiser),
    by the names :func:`respfit.fit.resume_fit` takes."""
    given = {"optimizer": args.optimizer, "seed": args.seed, "runs": args.runs, "budget": args.budget,
             "fair_reference": None if args.weights_from is None else str(Path(args.weights_from).resolve())}
    return {**{k: v for k, v in given.items() if v is not None}, **given_problem_options(args)}


def run(args) -> int:

    output = Path(args.output) if args.output is not None else Path(f"fit-{args.optimizer or DEFAULT_OPTIMIZER}.json")
    workers = args.workers if args.workers is not None else usable_cores()
    try:
        if args.resume and args.bundle is None and not args.settings and args.state is None:
            result = _resume(args, output, workers)
        else:
            result = _fit(args, output, workers)
    except KeyboardInterrupt:
        raise InterruptedFit(output) from None
    if args.csv is not None:
        from ..results import write_csv

        write_csv(args.csv, result)
    names = result["objectives"]
    for state, s in result["summary"].items():
        say(f"{state}: {s['runs']} run(s), {s['mean_evaluations']:.0f} evaluations on average")
        for organ in names:
            o = s["organs"][organ]
            spread = f" +- {o['rms_mm_std']:.3f}" if s["runs"] > 1 else ""
            worse = "  WORSE than no motion" if organ in s.get("worse_than_no_motion", ()) else ""
            rigid = "" if o.get("rigid_rms_mm") is None else f", translation {o['rigid_rms_mm']:.3f}"
            say(f"  {organ:<10} E_RMS {o['rms_mm_mean']:.3f}{spread} mm (no motion {o['identity_rms_mm']:.3f}{rigid})"
                f"{worse}")
        if s.get("worse_than_no_motion"):
            say(f"  the fit found no better shape than no motion for {', '.join(s['worse_than_no_motion'])}: "
                "fit again with a larger --budget")
    say(f"result: {output}" + (f", {args.csv}" if args.csv else ""))
    return 0


class InterruptedFit(KeyboardInterrupt):
    """Ctrl-C during a fit: the message says how to continue it."""

    def __init__(self, output: Path):
        super().__init__(f"continue it with: respfit fit -o {output} --resume")


def _check_csv(args, output: Path, protect) -> None:
    from .._io import check_new_output
    from ..errors import InputError

    if args.csv is None:  # checked before the fit, not after it
        return
    if Path(args.csv).resolve() == output.resolve():
        raise InputError(f"--csv {args.csv}: is the result file (-o) itself; give the CSV another name")
    csv_path = check_new_output(args.csv, force=args.force, protect=protect, what="--csv")
    if csv_path.is_dir():
        raise InputError(f"--csv {args.csv}: is a folder; give the name of a CSV file")


def _resume(args, output: Path, workers: int) -> dict:
    """--resume with no bundle, state or settings: the checkpoints' options, checked
    against the ones given."""
    from ..checkpoints import read_header
    from ..fit import resume_fit

    given = _given_options(args)
    _check_csv(args, output, [])
    read_header(output)  # refuses a finished or never-started fit before saying anything
    say(f"continuing {output} with the options it was started with")
    return resume_fit(output, workers=workers, **given)


def _fit(args, output: Path, workers: int) -> dict:
    from ..fit import FitPlan, fit
    from ..optimizers import get_optimizer

    problem = problem_options(args)
    patient = open_bundle(args)
    optimizer = args.optimizer or DEFAULT_OPTIMIZER
    settings = parse_settings(optimizer, args.settings)
    states = None if args.state in (None, "all") else (patient.check_target_state(args.state),)
    _check_csv(args, output, [patient.path] + ([args.weights_from] if args.weights_from else []))
    plan = FitPlan(states=states, runs=1 if args.runs is None else args.runs, seed=0 if args.seed is None else args.seed,
                   budget=args.budget, fair_reference=args.weights_from)
    return fit(patient.path, output=output, problem=problem, optimizer=get_optimizer(optimizer, **settings), plan=plan,
               if_exists="resume" if args.resume else "replace" if args.force else "fail", workers=workers)
