"""``respfit study PIPELINE.toml [-o DIR] [--scheduler ADDRESS] [--workers N] [--resume]``:
a whole experiment (patients x states x optimisers x seeds) on a Dask cluster."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "study",
        help="run a study file: every (patient, state, optimiser, seed) fit on a Dask cluster",
        description=(
            "Run the study a TOML file declares (patients, target states, optimisers and settings, seeds, "
            "budget, fairness rules; see docs/study.md and pipelines/): each patient is prepared once, then "
            "every run is one seeded fit, a task on a Dask cluster. Results: DIR/runs/<run_id>.json (the "
            "format of 'respfit fit'), DIR/runs.csv, and the report. Finished runs are kept: running the "
            "same study again (or with --resume) does only what is left."
        ),
    )
    p.add_argument("study", metavar="PIPELINE.toml", help="the study file, e.g. pipelines/quick.toml")
    p.add_argument("-o", "--output", metavar="DIR", default=None,
                   help="study folder (default: ./study-<file stem>)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="an existing Dask scheduler (tcp://host:8786, tls://host:8786, or a scheduler file .json); "
                        "default: the study file's [cluster] scheduler, else a local cluster on 127.0.0.1")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local cluster: worker processes (default: one per core this process may use)")
    p.add_argument("--resume", action="store_true",
                   help="continue the study in DIR (an error if DIR holds none); a plain rerun also continues")
    p.add_argument("--tls-ca-file", metavar="PEM", default=None, help="TLS: the certificate authority's certificate")
    p.add_argument("--tls-cert", metavar="PEM", default=None, help="TLS: this client's certificate")
    p.add_argument("--tls-key", metavar="PEM", default=None, help="TLS: this client's private key")
    p.add_argument("--no-report", action="store_true", help="skip the figures, statistics and report.html")
    return p


def run(args) -> int:
    from ._common import say

    from ..study import load_study, run_study, security_from

    spec = load_study(args.study)
    scheduler = args.scheduler or spec.cluster.scheduler
    security = security_from(ca_file=args.tls_ca_file, cert=args.tls_cert, key=args.tls_key, spec=spec)
    result = run_study(spec, args.output, scheduler=scheduler, workers=args.workers, resume=args.resume,
                       security=security, report=not args.no_report)
    say(f"study {spec.name}: {len(result.tasks)} runs ({result.ran} run now, {result.skipped} before) "
          f"in {result.wall_time_s:.0f} s")
    det = spec.deterministic_labels
    if det:
        say(f"deterministic, one run per problem: {', '.join(det)}")
    say(f"table: {result.runs_csv}")
    if result.report is not None:
        say(f"report: {result.report}")
    return 0
