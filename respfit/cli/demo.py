"""``respfit demo [-o DIR]``: phantom -> prepare -> fit -> show, on a fresh install."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo",
        help="the whole pipeline on a built-in phantom patient (about 15 s; the first run about 30 s)",
        description=(
            "Make a scaled-down phantom breath-hold pair, prepare it, fit it with the default fit on a small "
            "budget, and show the result (summary, convergence plot, error maps), all in one folder. "
            "About 15 s on two cores; the first run on a machine also compiles the model's kernels "
            "(about 15 s, once: they are cached in the user's cache folder, ~/.cache/respfit/numba, "
            "or $NUMBA_CACHE_DIR). Other busy processes make it longer."
        ),
    )
    p.add_argument("-o", "--output", metavar="DIR", default="respfit-demo",
                   help="folder for everything the demo writes (default ./respfit-demo)")
    p.add_argument("--budget", type=int, default=None, metavar="N", help="evaluations of the fit (default 1500)")
    p.add_argument("--workers", type=int, default=None, metavar="W", help="processes (default: one per core this process may use)")
    p.add_argument("--force", action="store_true",
                   help="replace the folder even if respfit demo did not make it (a folder an earlier demo made is "
                        "replaced without it)")
    return p


def run(args) -> int:
    from ..demo import DEMO, demo

    from ._common import say

    text, written = demo(args.output, force=args.force, workers=args.workers,
                         budget=args.budget if args.budget is not None else DEMO["budget"])
    say(text)
    for path in written:
        say(f"wrote {path}")
    return 0
