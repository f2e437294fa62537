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


def add_problem_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of :class:`respfit.problem.ProblemOptions`, one per field (each None
    unless given, so that ``--resume`` can tell what was typed)."""
    from ..optimizers.fitness import AdaptiveWeightedSum
    from ..quadrature import RULES

    g = parser.add_argument_group("the problem (respfit.problem.ProblemOptions)")
    g.add_argument("--alpha", type=float, default=None, metavar="A",
                   help="the diaphragm's weight in the fitness alpha E_d + (1 - alpha) E_l (default 0.33, the "
                        "source's; for adaptive-ea the initial weight)")
    g.add_argument("--adaptive-weighting", choices=AdaptiveWeightedSum.RULES, default=None,
                   help="adaptive-ea's fitness weights from the previous best's errors: the source's "
                        "w = alpha / E* (default) or w = alpha * E* (the lagging organ weighs more)")
    g.add_argument("--membership", choices=("hard", "smooth"), default=None,
                   help="model's tendon / rib / attachment sets: the source's hard sets (default) or smooth ramps")
    g.add_argument("--ranges", metavar="FILE", default=None,
                   help="TOML/JSON parameter range overrides ({name: [low, high]}) for the search")
    g.add_argument("--metric-rule", choices=tuple(RULES), default=None,
                   help="quadrature rule of E_RMS over each triangle (default midpoints)")
    g.add_argument("--no-field-of-view", dest="field_of_view", action="store_false", default=None,
                   help="compare the whole simulated surface even where the target organ is cut by its image's "
                        "border (by default that part is left out of E_RMS)")
    g.add_argument("--violation-penalty", type=float, default=None, metavar="L",
                   help="add L times each organ's RMS link violation (mm) to its E_RMS, so the fit prefers "
                        "shapes the model's material limits allow (default 0: the source's plain E_RMS)")


def given_problem_options(args) -> dict:
    """The :class:`respfit.problem.ProblemOptions` fields the user typed (see
    :func:`add_problem_arguments`), by field name."""
    given = {"alpha": args.alpha, "adaptive_rule": args.adaptive_weighting, "metric_rule": args.metric_rule,
             "field_of_view": args.field_of_view, "violation_penalty": args.violation_penalty,
             "model_settings": None if args.membership is None else {"membership": args.membership}}
    if args.ranges is not None:
        from ..model.parameters import ParameterSpace

        given["ranges"] = ParameterSpace.from_file(args.ranges).overrides()
    return {k: v for k, v in given.items() if v is not None}


def problem_options(args):
    """The :class:`respfit.problem.ProblemOptions` of the typed flags (defaults elsewhere)."""
    from ..problem import ProblemOptions

    return ProblemOptions.from_mapping(given_problem_options(args), source="options")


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
