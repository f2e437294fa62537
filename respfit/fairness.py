"""The fairness rules of the source's comparison (docs/method.md section 7), in one place.

The baselines are compared with the adaptive EA on equal terms: an optimiser that
declares ``fair_fitness = "evolved"`` (Nelder-Mead, Powell, random search) is run with
the weights the adaptive run *evolved* on the same problem, and one that declares
``equal_evaluations = True`` (random search) is given the evaluations that run used.
An optimiser with ``fair_fitness = "plain"`` (the basic GA, which measures what the
two adaptations bring) keeps the plain fitness; adaptive and multi-objective
optimisers keep their own. ``respfit fit --weights-from``, :func:`respfit.fit.fit`
callers and ``respfit study`` all take the terms from :func:`fair_terms`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["FairTerms", "declared_terms", "fair_terms", "reference_runs"]


@dataclass(frozen=True)
class FairTerms:
    """What an optimiser is given in a fair comparison.

    weights : fixed weights by organ (None: the optimiser's own fitness).
    budget : evaluations (None: the study's or the caller's budget).
    reason : one line saying why, for logs and reports.
    """

    weights: dict | None
    budget: int | None
    reason: str


#: An optimiser's fitness in a fair comparison (:func:`declared_terms`): the reference
#: run's evolved weights, the plain fitness, or its own (adaptive or multi-objective).
FITNESS_TERMS = ("evolved", "plain", "own")


def declared_terms(optimizer_cls) -> tuple[str, bool]:
    """``(fitness, equal_evaluations)`` an optimiser class declares for a fair
    comparison: fitness ``"own"`` (adaptive or multi-objective optimisers),
    ``"evolved"`` (the reference run's final weights) or ``"plain"``; and whether it
    is given the reference run's evaluation count (never with its own fitness)."""
    if optimizer_cls.adaptive_fitness or getattr(optimizer_cls, "multi_objective", False):
        return "own", False
    fitness = "evolved" if getattr(optimizer_cls, "fair_fitness", "evolved") == "evolved" else "plain"
    return fitness, bool(getattr(optimizer_cls, "equal_evaluations", False))


def fair_terms(optimizer_cls, reference_runs: list[dict]) -> FairTerms:
    """The terms of ``optimizer_cls`` against reference runs of an adaptive optimiser
    on the same problem (run records of a fit result, one or more: the weights are
    the mean of their final weights, the budget the mean of their evaluations,
    rounded)."""
    if not reference_runs:
        raise InputError("fairness: no reference runs; give the runs of an adaptive optimiser on this problem")
    name = getattr(optimizer_cls, "name", "") or optimizer_cls.__name__
    if optimizer_cls.adaptive_fitness:
        return FairTerms(None, None, f"{name} evolves its own weights")
    if optimizer_cls.multi_objective:
        return FairTerms(None, None, f"{name} searches the errors themselves (multi-objective)")
    fitness, equal = declared_terms(optimizer_cls)
    weights = None
    reason = []
    if fitness == "evolved":
        finals = [r.get("weights_final") for r in reference_runs]
        if not all(isinstance(w, dict) and w for w in finals):
            raise InputError("fairness: a reference run has no final weights ('weights_final'); "
                             "the reference must be a run of an adaptive optimiser")
        organs = list(finals[0])
        weights = {o: float(np.mean([w[o] for w in finals])) for o in organs}
        reason.append("the evolved weights (" + ", ".join(f"{o} {v:.4f}" for o, v in weights.items()) + ")")
    else:
        reason.append("the plain fitness")
    budget = None
    if equal:
        budget = int(round(np.mean([r["evaluations"] for r in reference_runs])))
        reason.append(f"the reference's {budget} evaluations")
    return FairTerms(weights, budget, f"{name} is given " + " and ".join(reason))


def reference_runs(path: str | os.PathLike, state: str | None = None) -> list[dict]:
    """The runs of ``state`` (or of the only state) in an adaptive optimiser's result
    file: the reference of :func:`fair_terms`."""
    from .optimizers import get_optimizer_class
    from .results import load_result, runs_of_state

    data = load_result(path)
    name = data["optimizer"]["name"]
    try:
        adaptive = get_optimizer_class(name).adaptive_fitness
    except Exception:  # noqa: BLE001 - an optimiser no longer installed: trust the record
        adaptive = bool(data["optimizer"].get("capabilities", {}).get("adaptive_fitness"))
    if not adaptive:
        raise InputError(f"--weights-from {path}: is a {name} result; the evolved weights come from an optimiser "
                         "that adapts its fitness (adaptive-ea)")
    return runs_of_state(data, state, source=f"--weights-from {path}")
