"""Optimisers behind one ask/tell interface, found through the ``respfit.optimizers``
entry-point group, and a driver that runs them with budgets, stopping rules,
callbacks and checkpoints.

Quick use on any Python function with bounds::

    from respfit.optimizers import optimize
    res = optimize(lambda x: ((x - 1) ** 2).sum(), [(-5, 5)] * 15,
                   optimizer="adaptive-ea", budget=20_000, seed=0)
    res.x, res.fitness, res.evaluations

Built-ins: ``adaptive-ea`` (docs/method.md section 6), ``basic-ga``, ``random-search``,
``nelder-mead``, ``powell`` (section 7). Plugins in this repository:
``cma`` (plugins/respfit-cma, pycma's CMA-ES) and ``nsga2`` (plugins/respfit-pymoo,
pymoo's NSGA-II). See docs/plugins.md to add one.
"""

from __future__ import annotations

from typing import Callable, Sequence

from ..errors import SettingsError
from .base import Candidate, Optimizer, OptimizerError, Setting, as_bounds, normalise_info, validate_settings
from .driver import (
    Checkpoint,
    FrontPoint,
    FunctionObjective,
    GenerationRecord,
    LogProgress,
    OptimizeResult,
    RunState,
    Stagnation,
    load_checkpoint,
    resume,
    run,
)
from .fitness import DEFAULT_ALPHA, AdaptiveWeightedSum, WeightedSum, plain_fitness
from .registry import DEFAULT_OPTIMIZER, GROUP, OptimizerInfo, available_optimizers, get_optimizer, get_optimizer_class

__all__ = [
    "optimize",
    "Optimizer",
    "Setting",
    "Candidate",
    "OptimizerError",
    "SettingsError",
    "validate_settings",
    "normalise_info",
    "as_bounds",
    "get_optimizer",
    "DEFAULT_OPTIMIZER",
    "get_optimizer_class",
    "available_optimizers",
    "OptimizerInfo",
    "GROUP",
    "run",
    "resume",
    "load_checkpoint",
    "RunState",
    "OptimizeResult",
    "GenerationRecord",
    "FunctionObjective",
    "FrontPoint",
    "Stagnation",
    "Checkpoint",
    "LogProgress",
    "WeightedSum",
    "AdaptiveWeightedSum",
    "plain_fitness",
    "DEFAULT_ALPHA",
]


def optimize(func: Callable, bounds, optimizer: str | type | Optimizer = "adaptive-ea", *, budget: int,
             seed=None, vectorized: bool = False, n_objectives: int = 1, scalarization=None,
             stagnation: Stagnation | int | None = None, target: float | None = None,
             max_generations: int | None = None, callbacks: Sequence[Callable] = (),
             name: str | None = None, **settings) -> OptimizeResult:
    """Minimise ``func`` over the box ``bounds`` with a registered optimiser.

    func : ``f(x)``, ``x`` ``(d,)`` float64, returning a float (or ``n_objectives``
        floats); with ``vectorized=True``, ``f(X)``, ``X`` ``(n, d)``, returning
        ``(n,)`` or ``(n, n_objectives)``: the whole population in one call.
    bounds : ``(d, 2)`` (lower, upper) per dimension, or a scipy ``Bounds``.
    optimizer : a registered name (``respfit optimizers``), an Optimizer class, or
        an instance (then give no ``settings``).
    budget : maximum number of evaluations (never exceeded).
    seed : int or None (``numpy.random.default_rng(seed)``): one seed, one result.
    scalarization : required when ``n_objectives > 1``: ``WeightedSum(weights)``
        or ``AdaptiveWeightedSum(alpha=...)`` (adaptive-ea only).
    stagnation, target, max_generations, callbacks : see :func:`run`.
    settings : the optimiser's settings (``respfit optimizers NAME`` lists them).

    Returns an :class:`OptimizeResult` (``x``, ``fitness``, ``objectives``,
    ``evaluations``, ``history``, ...).
    """
    if isinstance(optimizer, Optimizer):
        if settings:
            raise OptimizerError(f"optimize: settings {sorted(settings)} given with an optimizer instance; set them on the instance")
        opt = optimizer
    elif isinstance(optimizer, type) and issubclass(optimizer, Optimizer):
        opt = optimizer(**settings)
    else:
        opt = get_optimizer(optimizer, **settings)
    objective = FunctionObjective(func, bounds, vectorized=vectorized, n_objectives=n_objectives,
                                  scalarization=scalarization, name=name)
    return run(opt, objective, budget=budget, seed=seed, stagnation=stagnation, target=target,
               max_generations=max_generations, callbacks=callbacks)
