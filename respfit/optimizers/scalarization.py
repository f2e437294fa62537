"""Which scalarisation a problem is run with: the weighting rules of docs/method.md
sections 5 and 7, as plain, serialisable specs.

A scalarisation *spec* is ``{"kind": "weighted-sum", "weights": {name: w}}`` or
``{"kind": "adaptive", "base_weights": {name: w}, "rule": "inverse" | "proportional"}``,
weights by objective name; :func:`make_scalarization` turns one into the object an
optimiser uses (:mod:`respfit.optimizers.fitness`). :func:`scalarization_spec` chooses
the spec from what an optimiser class declares. The rules name objectives, not organs:
``alpha`` weighs one named objective (the caller says which) and ``1 - alpha`` is
shared by the others.
"""

from __future__ import annotations

from .._validation import choice, number
from ..errors import SettingsError
from .fitness import DEFAULT_ALPHA, AdaptiveWeightedSum, WeightedSum

__all__ = ["SCALARIZATION_KINDS", "alpha_weights", "weights_by_name", "make_scalarization", "scalarization_spec",
           "scalarization_record"]

SCALARIZATION_KINDS = ("weighted-sum", "adaptive")


def alpha_weights(alpha: float, objective_names, alpha_name: str) -> dict[str, float]:
    """The source's plain weights by name: ``alpha`` for objective ``alpha_name``,
    ``1 - alpha`` shared equally by the others (for the diaphragm and the liver:
    alpha E_d + (1 - alpha) E_l, docs/method.md section 5)."""
    alpha = number("alpha", alpha, low=0.0, high=1.0, meaning=f"the {alpha_name}'s weight", error=SettingsError)
    names = list(objective_names)
    if alpha_name not in names:
        raise SettingsError(f"alpha weighs the {alpha_name}'s error, which is not an objective here "
                            f"({', '.join(names)}); give the weights by name instead")
    rest = (1.0 - alpha) / (len(names) - 1) if len(names) > 1 else 0.0
    return {o: (alpha if o == alpha_name else rest) for o in names}


def weights_by_name(weights, objective_names, *, what: str = "weights") -> dict[str, float]:
    """``weights`` given as a mapping name -> weight, or as a sequence in the order of
    ``objective_names``, as a dict in that order (every objective exactly once)."""
    names = list(objective_names)
    if isinstance(weights, dict):
        unknown = sorted(set(weights) - set(names))
        missing = [o for o in names if o not in weights]
        if unknown or missing:
            raise SettingsError(f"{what}: expected one weight per objective ({', '.join(names)}); "
                                + (f"unknown {', '.join(map(str, unknown))}" if unknown else f"missing {', '.join(missing)}"))
        values = [weights[o] for o in names]
    else:
        try:
            values = list(weights)
        except TypeError:
            raise SettingsError(f"{what}: expected a mapping name -> weight or one number per objective "
                                f"({', '.join(names)}), got {weights!r}") from None
        if len(values) != len(names):
            raise SettingsError(f"{what}: got {len(values)} values; expected {len(names)}, one per objective "
                                f"({', '.join(names)})")
    out = {}
    for o, v in zip(names, values):
        out[o] = number(f"{what}: {o}", v, low=0.0, meaning="a weight", error=SettingsError)
    if sum(out.values()) <= 0:
        raise SettingsError(f"{what}: the weights are all zero; at least one objective must count")
    return out


def make_scalarization(spec: dict, objective_names):
    """The scalarisation object of a spec (see the module docstring), its weights in the
    order of ``objective_names``."""
    names = list(objective_names)
    if not isinstance(spec, dict) or spec.get("kind") not in SCALARIZATION_KINDS:
        raise SettingsError(f"scalarization: expected {{'kind': one of {', '.join(SCALARIZATION_KINDS)}, ...}}, got {spec!r}")
    if spec["kind"] == "weighted-sum":
        w = weights_by_name(spec.get("weights"), names, what="scalarization weights")
        return WeightedSum(list(w.values()))
    base = weights_by_name(spec.get("base_weights"), names, what="scalarization base_weights")
    return AdaptiveWeightedSum(list(base.values()), rule=spec.get("rule", "inverse"))


def scalarization_spec(optimizer_cls, objective_names, *, alpha_name: str, alpha: float = DEFAULT_ALPHA,
                       weights=None, adaptive_rule: str = "inverse") -> dict:
    """The scalarisation an optimiser is run with, chosen by what it declares.

    An optimiser that declares ``adaptive_fitness`` evolves its weights: the adaptive
    weighting of docs/method.md section 5, from the plain weights of ``alpha``, with
    the source's ``"inverse"`` rule or the ``"proportional"`` setting. Any other
    optimiser gets fixed weights: ``weights`` when given (the evolved weights of an
    adaptive result, the comparison's fairness rule, docs/method.md section 7), else
    the plain fitness ``alpha E_d + (1 - alpha) E_l``. A multi-objective optimiser
    searches the raw errors; the plain fitness only picks its reported compromise.
    """
    names = list(objective_names)
    if getattr(optimizer_cls, "adaptive_fitness", False):
        if weights is not None:
            raise SettingsError(f"weights: {optimizer_cls.name or optimizer_cls.__name__} evolves its own weights "
                                "(it declares adaptive_fitness); fixed weights are for the other optimisers")
        choice("adaptive weighting rule", adaptive_rule, AdaptiveWeightedSum.RULES, error=SettingsError)
        return {"kind": "adaptive", "base_weights": alpha_weights(alpha, names, alpha_name), "rule": adaptive_rule}
    if weights is not None:
        return {"kind": "weighted-sum", "weights": weights_by_name(weights, names)}
    return {"kind": "weighted-sum", "weights": alpha_weights(alpha, names, alpha_name)}


def scalarization_record(given: dict | None, scal, names) -> dict:
    """The scalarisation entry a problem spec records for the object ``scal`` made from
    the spec ``given`` (None: a default made explicit), weights by name."""
    if given is not None and given.get("kind") == "adaptive":
        return {"kind": "adaptive", "base_weights": dict(zip(names, map(float, scal.base_weights))), "rule": scal.rule}
    return {"kind": "weighted-sum", "weights": dict(zip(names, map(float, scal.weights)))}
