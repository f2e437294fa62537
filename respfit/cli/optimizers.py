"""``respfit optimizers [NAME] [--json]``: the registered optimisers, their packages,
status, capabilities, default fitness and settings (a broken plugin is listed with
its reason)."""

from __future__ import annotations

import argparse

from ..optimizers.registry import DEFAULT_OPTIMIZER


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "optimizers",
        help="list the registered optimisers (built-in and plugins)",
        description="List the optimisers registered in the 'respfit.optimizers' entry-point group: "
        "name, providing package and version, status, capabilities, one-line summary and settings. "
        "With NAME, show that optimiser's capabilities, the fitness it is given by default "
        "and its settings table in full.",
    )
    parser.add_argument("name", nargs="?", metavar="NAME", help="show one optimiser in detail")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return parser


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(header, widths)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def _clip(text: str, width: int) -> str:
    """``text`` cut to ``width`` characters, with an ellipsis where it was cut."""
    text = " ".join(str(text).split())
    return text if len(text) <= width else text[: max(width - 3, 0)].rstrip() + "..."


def _detail(info) -> str:
    out = [f"{info.name}  ({info.package} {info.version}, {info.target})", f"status: {info.status}"]
    if info.reason:
        out.append(f"reason: {info.reason}")
    if info.cls is not None:
        out.append(f"summary: {info.summary}")
        flags = ", ".join(f"{k}={'yes' if v else 'no'}" for k, v in info.capabilities.items())
        out.append(f"capabilities: {flags}")
        fair = info.fair_comparison
        out.append(f"comparison flags: fair_fitness={fair['fair_fitness']}, "
                   f"equal_evaluations={'yes' if fair['equal_evaluations'] else 'no'}")
        text = info.default_fitness
        out.append(f"fitness by default: {text['fitness']}")
        out.append(f"in the fair comparison: {text['comparison']}; evaluations: {text['evaluations']}")
        if info.cls.default_budget is not None:
            out.append(f"evaluations per run by default: {info.cls.default_budget:,} (respfit fit without --budget)")
        if info.settings:
            rows = [[s.name, s.type.__name__, repr(s.default), s.range_text(), s.meaning] for s in info.settings]
            out += ["", _table(rows, ["setting", "type", "default", "allowed", "meaning"])]
        else:
            out.append("settings: none")
    return "\n".join(out)


def _flags(info) -> str:
    """Short capability list for the table, e.g. ``batch,adaptive``; ``-`` when not loaded."""
    if info.cls is None:
        return "-"
    caps = info.capabilities
    short = {"batch": "batch", "deterministic": "det", "adaptive_fitness": "adaptive", "multi_objective": "multi"}
    return ",".join(short[k] for k in ("batch", "deterministic", "adaptive_fitness", "multi_objective") if caps[k]) or "none"


def run(args) -> int:
    import json

    from ..optimizers import available_optimizers, get_optimizer_class

    infos = available_optimizers()
    if args.name:
        chosen = [i for i in infos if i.name == args.name]
        if not chosen:
            get_optimizer_class(args.name)  # raises the registry's one message (close names, plugins)
        infos = tuple(chosen)
    if args.json:
        print(json.dumps([i.to_dict() for i in infos], indent=2, default=str))
    elif args.name:
        print("\n\n".join(_detail(i) for i in infos))
    elif args.verbose:
        rows = [[i.name, f"{i.package} {i.version}", i.status, _flags(i), i.summary if i.status == "ok" else i.reason,
                 ", ".join(s.name for s in i.settings)] for i in infos]
        print(_table(rows, ["name", "package", "status", "capabilities", "summary / reason", "settings"]))
    else:
        rows = [[i.name, f"{i.package} {i.version}", _flags(i) if i.status == "ok" else i.status] for i in infos]
        header = ["name", "package", "capabilities"]
        used = sum(max(len(r[k]) for r in [header, *rows]) + 2 for k in range(3))  # the summary gets what is left
        for row, i in zip(rows, infos):
            row.append(_clip(i.summary if i.status == "ok" else f"not loaded: {i.reason}", max(80 - used, 20)))
        print(_table(rows, header + ["summary"]))
        print("\ncapabilities: batch (asks for many candidates at once), det (result does not\n"
              "depend on the seed), adaptive (given the adaptive weighting; otherwise the plain\n"
              "weighted sum), multi (searches the raw objectives, reports a compromise).\n"
              f"`respfit fit` without --optimizer runs {DEFAULT_OPTIMIZER}. `respfit optimizers NAME`\n"
              "shows one in full; -v lists every summary and setting.")
    return 0 if all(i.status == "ok" for i in infos) or not args.name else 1
