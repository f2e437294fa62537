"""The ``respfit`` command line: argument parsing and error-to-exit-code only.

Each subcommand lives in its own module of this package, with two functions:
``add_parser(subparsers)`` declares its arguments and ``run(args) -> int`` calls the
library. Heavy imports happen inside ``run`` so that ``respfit --help`` is fast.

A :class:`respfit.errors.RespfitError` becomes ``respfit: error: <message>`` on
stderr and exit code 2 (a traceback only with ``--debug``), and so does an
operating-system error on a path (permission, a missing folder, a full disk or quota, a
read-only file system: :func:`respfit.errors.describe_os_error` names the path and what
to do); Ctrl-C exits 130.

Unix habits: progress and notes go to stderr (the ``respfit`` logger), results and
summaries to stdout through :func:`respfit.cli._common.say`, which ``-q`` silences
(the listing ``respfit optimizers`` is asked for is its output, not a summary). When
the reader of stdout goes away (``respfit show x.json | head``) the command ends
quietly with exit code 141, as a tool killed by SIGPIPE does, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from .._version import __version__

#: Subcommand modules, in the order ``respfit --help`` lists them.
COMMANDS = ("demo", "phantom", "prepare", "simulate", "evaluate", "fit", "study", "show", "export", "optimizers")


def _add_common(parser: argparse.ArgumentParser, *, default) -> None:
    """--debug, --verbose and --quiet, accepted before or after the subcommand."""
    parser.add_argument("--debug", action="store_true", default=default, help="show full tracebacks and debug logging")
    parser.add_argument("-v", "--verbose", action="store_true", default=default,
                        help="more detail: the optimiser's statistics in progress lines, wide tables")
    parser.add_argument("-q", "--quiet", action="store_true", default=default,
                        help="only warnings and errors: no progress, no summaries")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="respfit",
        description="Segmented CT to a patient-specific breathing model.",
    )
    parser.add_argument("--version", action="version", version=f"respfit {__version__}")
    _add_common(parser, default=False)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"{__name__}.{name}")
        sub = module.add_parser(subparsers)
        _add_common(sub, default=argparse.SUPPRESS)
        sub.set_defaults(_run=module.run)
    return parser


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


def _configure_logging(*, debug: bool, quiet: bool, verbose: bool = False) -> None:
    level = logging.DEBUG if debug or verbose else logging.WARNING if quiet else logging.INFO
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger("respfit")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


#: Exit code of a command whose stdout was closed by its reader: 128 + SIGPIPE, what
#: a shell reports for a tool that SIGPIPE ended.
EXIT_PIPE_CLOSED = 141


def _stdout_closed() -> bool:
    """Whether stdout is a pipe (or socket) whose reader has gone (poll reports an
    error on it). True when this cannot be told (no poll(), no file descriptor), so
    that a closed pipe never ends in a traceback."""
    try:
        import select

        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        events = poller.poll(0)
    except (AttributeError, OSError, ValueError):
        return True
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in events)


def _discard_stdout() -> None:
    """Point stdout's file descriptor at the null device, so that the interpreter's
    final flush of what is still buffered does not fail a second time."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (AttributeError, OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``respfit`` console script; returns the exit code."""
    try:
        code = _main(argv)
        sys.stdout.flush()  # a closed pipe shows here when the output was still buffered
        return code
    except BrokenPipeError:
        if not _stdout_closed():
            raise  # a broken pipe of something else is a bug worth its traceback
        _discard_stdout()
        return EXIT_PIPE_CLOSED


def _main(argv: list[str] | None) -> int:
    from ..errors import RespfitError, describe_os_error

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    _configure_logging(debug=args.debug, quiet=args.quiet, verbose=args.verbose)
    from . import _common

    _common.QUIET = bool(args.quiet)
    try:
        return int(args._run(args) or 0)
    except RespfitError as exc:
        if args.debug:
            raise
        print(f"respfit {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if args.debug or isinstance(exc, BrokenPipeError):  # a closed stdout: main() ends quietly
            raise
        print(f"respfit {args.command}: error: {describe_os_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        how = f"; {exc}" if str(exc) else ""
        print(f"respfit {args.command}: interrupted{how}", file=sys.stderr)
        return 130
    except SystemError as exc:
        # Ctrl-C while numba compiles surfaces as SystemError("... returned a result
        # with an exception set") caused by the KeyboardInterrupt
        if isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt) and not args.debug:
            print(f"respfit {args.command}: interrupted", file=sys.stderr)
            return 130
        raise


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
