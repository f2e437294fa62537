"""Arguments shared by several subcommands."""

from __future__ import annotations

import argparse
from typing import Any, Sequence

#: Set by ``respfit -q``: results are not printed on stdout either.
QUIET = False


def say(text: str) -> None:
    """Print a line of a command's result on stdout (nothing with ``-q``)."""
    if not QUIET:
        print(text)


def add_bundle_argument(parser: argparse.ArgumentParser) -> None:
    """The optional positional BUNDLE: default ./respfit-bundle, or the only bundle here."""
    parser.add_argument("bundle", nargs="?", default=None, metavar="BUNDLE",
                        help="patient bundle (default: ./respfit-bundle, or the only bundle in this folder)")


def open_bundle(args):
    """Load the bundle named by ``args.bundle``, or find it (and say which one)."""
    from ..patient import find_bundle, load_patient

    if args.bundle is not None:
        return load_patient(args.bundle)
    patient = load_patient(find_bundle())
    say(f"bundle: {patient.path} (states {', '.join(patient.states)}; reference {patient.reference})")
    return patient


def parse_settings(optimizer: str, pairs: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs -> typed optimiser settings, checked against the
    optimiser's settings table (unknown keys and bad values list the valid ones)."""
    from .._validation import did_you_mean
    from ..errors import SettingsError
    from ..optimizers import get_optimizer_class

    cls = get_optimizer_class(optimizer)
    table = {s.name: s for s in cls.settings_table}
    valid = ", ".join(f"{s.name} ({s.type.__name__}, default {s.default})" for s in cls.settings_table) or "(none)"
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key:
            raise SettingsError(f"--set {pair!r}: expected KEY=VALUE, e.g. --set population_size=100; "
                                f"the settings of {optimizer} are: {valid}")
        if key not in table:
            raise SettingsError(f"--set {key}: {optimizer} has no setting {key!r}{did_you_mean(key, table)}; "
                                f"its settings are: {valid}")
        setting = table[key]
        try:
            if text.lower() in ("none", "null") and setting.optional:
                value = None
            elif setting.type is bool:
                if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                value = text.lower() in ("true", "1", "yes")
            else:
                value = setting.type(text)
        except ValueError:
            raise SettingsError(f"--set {key}={text}: expected {setting.type_text()} "
                                f"({setting.range_text()}); {setting.meaning}") from None
        out[key] = value
    cls(**out).validated_settings()  # ranges and relations between settings
    return out


def is_fit_result(path) -> bool:
    """Whether ``path`` is a JSON fit result (rather than a parameter file)."""
    import json
    from pathlib import Path

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and str(data.get("format", "")).startswith("respfit-fit/")


def problem_from_result(path, *, state: str | None, run: int | None, bundle: str | None):
    """The problem a fit result's run was fitted on (rebuilt from its recorded spec,
    ``bundle`` replacing the recorded path if given) and that run's best parameters
    ``(15,)``: the state's best run unless ``run`` (0-based) is given."""
    from dataclasses import replace

    import numpy as np

    from ..problem import ProblemSpec, build_problem
    from ..results import load_result, pick_run

    result = load_result(path)
    record = pick_run(result, state=state, run=run, source=str(path))
    spec = ProblemSpec.from_dict(record["problem"], source=f"{path} run {record['run']}")
    if bundle is not None:
        spec = replace(spec, bundle=str(bundle))
    return build_problem(spec), np.asarray(record["best_vector"], dtype=np.float64), record
