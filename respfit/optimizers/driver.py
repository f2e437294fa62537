"""The driver: runs any optimiser's ask/tell loop with a budget, stopping rules,
callbacks, checkpoints and an exact evaluation count.

The objective is any object with

- ``bounds``: ``(d, 2)`` lower/upper per dimension (in the objective's units);
- ``evaluate(X)``: ``X`` ``(n, d)`` float64 -> ``F`` ``(n, k)`` float64, one row of
  objective values per candidate (the whole population at once, so the objective
  can evaluate a batch in parallel);
- optionally ``n_objectives`` (k, default 1), ``scalarization`` (see
  :mod:`respfit.optimizers.fitness`; required when k > 1) and ``name``.

The respiration fitting problem provides these; :class:`FunctionObjective` wraps a
plain Python function. A sketch of the shape it takes::

    class FittingProblem:
        bounds = ...                 # (15, 2), the model's parameter ranges
        n_objectives = 2             # columns: E_RMS diaphragm, E_RMS liver (mm)
        name = "patient-3/exhale"
        def __init__(self, ..., scalarization):
            # adaptive-ea: AdaptiveWeightedSum(alpha=0.33)   (docs/method.md section 5)
            # basic-ga:    plain_fitness(0.33)
            # others:      WeightedSum(adaptive_result.weights)   (section 7)
            self.scalarization = scalarization
        def evaluate(self, X):       # (n, 15) -> (n, 2), may use every core
            ...

Nothing in the driver depends on which optimiser runs: the adaptive weighting of
docs/method.md section 5 travels inside the scalarisation, which the optimiser owns.
"""

from __future__ import annotations

import logging
import os
import pickle
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, NamedTuple, Sequence

import numpy as np

from .._validation import is_whole_number, whole_number
from ..errors import InputError, RespfitError
from .base import Optimizer, as_bounds, normalise_info

__all__ = [
    "FunctionObjective",
    "FrontPoint",
    "GenerationRecord",
    "OptimizeResult",
    "RunState",
    "Stagnation",
    "Checkpoint",
    "LogProgress",
    "run",
    "resume",
    "load_checkpoint",
]

log = logging.getLogger("respfit.optimizers")


# ----------------------------------------------------------------------------- objectives


class FunctionObjective:
    """A Python function as an objective.

    func : ``f(x)`` with ``x`` ``(d,)`` returning a float or ``k`` floats, or, with
        ``vectorized=True``, ``f(X)`` with ``X`` ``(n, d)`` returning ``(n,)`` or ``(n, k)``.
    bounds : ``(d, 2)`` (lower, upper) per dimension.
    n_objectives : k; default 1 (then a scalarisation is not needed).
    scalarization : see :mod:`respfit.optimizers.fitness`; None for k = 1.
    name : used in messages; default the function's qualified name.
    """

    def __init__(self, func: Callable, bounds, *, vectorized: bool = False, n_objectives: int = 1,
                 scalarization=None, name: str | None = None):
        if not callable(func):
            raise InputError(f"objective: expected a callable, got {type(func).__name__}")
        self.func = func
        self.bounds = as_bounds(bounds)
        self.vectorized = bool(vectorized)
        self.n_objectives = int(n_objectives)
        self.scalarization = scalarization
        self.name = name or getattr(func, "__qualname__", None) or repr(func)

    def evaluate(self, X: np.ndarray) -> np.ndarray:
        """``X`` ``(n, d)`` -> ``(n, k)`` float64 (shape checked by the optimiser)."""
        if self.vectorized:
            F = np.asarray(self.func(X), dtype=np.float64)
            return F.reshape(-1, 1) if (self.n_objectives == 1 and F.ndim == 1) else F
        rows = []
        for x in X:
            v = np.asarray(self.func(x), dtype=np.float64).reshape(-1)
            if v.size != self.n_objectives:
                raise InputError(
                    f"objective {self.name!r} returned {v.size} value(s) for one candidate; expected "
                    f"{self.n_objectives} (set n_objectives=... to match)"
                )
            rows.append(v)
        return np.stack(rows) if rows else np.zeros((0, self.n_objectives))

    def __repr__(self) -> str:
        return f"FunctionObjective({self.name}, d={self.bounds.shape[0]}, k={self.n_objectives})"


def _objective_name(objective) -> str:
    return str(getattr(objective, "name", None) or type(objective).__name__)


# ----------------------------------------------------------------------------- records


def _tolist(a):
    return None if a is None else [float(v) for v in np.asarray(a).reshape(-1)]


@dataclass(frozen=True)
class GenerationRecord:
    """One generation of a run (one ask/tell).

    generation : 1 for the first batch. evaluations : cumulative count after it.
    batch : evaluations in this generation. best_fitness : the best so far, under
    the weights current after this generation. best_x : ``(d,)`` in the bounds'
    units. best_objectives : ``(k,)`` its objective row. weights : the
    scalarisation's weights after this generation. info : the optimiser's
    statistics (for the EA: operator counts, sigma min/mean/max of its mutations),
    always in the form :func:`~respfit.optimizers.base.normalise_info` returns.
    best_each : ``(k,)`` each objective's lowest value over every row told so far
    (column by column, so the entries may come from different candidates).
    """

    generation: int
    evaluations: int
    batch: int
    best_fitness: float
    best_x: tuple
    best_objectives: tuple
    weights: tuple | None
    info: dict
    best_each: tuple = ()

    def to_dict(self) -> dict:
        return {"generation": self.generation, "evaluations": self.evaluations, "batch": self.batch,
                "best_fitness": self.best_fitness, "best_x": list(self.best_x),
                "best_objectives": list(self.best_objectives),
                "weights": None if self.weights is None else list(self.weights), "info": dict(self.info),
                "best_each": list(self.best_each)}


class FrontPoint(NamedTuple):
    """One member of a multi-objective result's front: ``x`` ``(d,)`` in the bounds'
    units and its objective row ``objectives`` ``(k,)``; unpacks as ``x, objectives``."""

    x: np.ndarray
    objectives: np.ndarray


@dataclass(frozen=True)
class OptimizeResult:
    """The outcome of a run.

    x : ``(d,)`` best point, bounds' units. objectives : ``(k,)`` its row. fitness :
    under the final weights. weights : the final weights (the *evolved* weights of
    an adaptive-ea run, docs/method.md section 7). evaluations : exact count, never
    above the budget. stop_reason : "budget", "stagnation: ...", "target",
    "converged: ...", "max_generations", "callback". front : for a
    ``multi_objective`` optimiser, its final non-dominated set as a tuple of
    :class:`FrontPoint` ``(x (d,), objectives (k,))``, the compromise ``x``
    among them; None otherwise. compromise_rule : how
    ``x`` relates to the front (multi-objective only), else None. timing : seconds
    spent in the objective and in total (not part of the deterministic result).
    """

    optimizer: str
    settings: dict
    x: np.ndarray
    objectives: np.ndarray
    fitness: float
    weights: tuple | None
    evaluations: int
    generations: int
    budget: int
    stop_reason: str
    seed: Any
    objective: str
    history: tuple
    front: tuple | None = None
    compromise_rule: str | None = None
    timing: dict = field(default_factory=dict, compare=False)

    def to_dict(self) -> dict:
        return {"optimizer": self.optimizer, "settings": self.settings, "x": _tolist(self.x),
                "objectives": _tolist(self.objectives), "fitness": self.fitness,
                "weights": None if self.weights is None else list(self.weights),
                "evaluations": self.evaluations, "generations": self.generations, "budget": self.budget,
                "stop_reason": self.stop_reason, "seed": self.seed, "objective": self.objective,
                "history": [r.to_dict() for r in self.history],
                "front": None if self.front is None else [{"x": _tolist(x), "objectives": _tolist(f)}
                                                          for x, f in self.front],
                "compromise_rule": self.compromise_rule, "timing": dict(self.timing)}


# ----------------------------------------------------------------------------- stopping rules


class Stagnation:
    """Stop after ``generations`` generations in a row whose best fitness did not
    improve by more than ``rtol * |previous best| + atol``.

    The previous best's objective row is re-scored with the current weights before
    comparing, so the rule is meaningful when an adaptive scalarisation changes the
    fitness scale between generations.
    """

    def __init__(self, generations: int, *, rtol: float = 1e-6, atol: float = 0.0):
        if int(generations) < 1:
            raise InputError(f"Stagnation: generations must be >= 1; got {generations}")
        self.generations = int(generations)
        self.rtol, self.atol = float(rtol), float(atol)
        self.count = 0
        self._ref = None

    def update(self, record: GenerationRecord, scalarization) -> None:
        row = np.asarray(record.best_objectives, dtype=np.float64)
        if self._ref is None:
            self._ref = row
            return
        ref = float(scalarization(self._ref[None, :])[0])
        if record.best_fitness < ref - self.rtol * abs(ref) - self.atol:
            self.count, self._ref = 0, row
        else:
            self.count += 1

    def reason(self) -> str | None:
        if self.count >= self.generations:
            return f"stagnation: no improvement beyond rtol={self.rtol:g}, atol={self.atol:g} in {self.generations} generations"
        return None


# ----------------------------------------------------------------------------- state


@dataclass
class RunState:
    """Everything a run needs to continue: picklable, written by :class:`Checkpoint`.

    The objective is not part of it (it may hold a large patient model); give it
    again to :func:`resume`.
    """

    optimizer: Optimizer
    budget: int
    seed: Any
    objective: str
    target: float | None = None
    max_generations: int | None = None
    stagnation: Stagnation | None = None
    history: list = field(default_factory=list)
    stop_reason: str | None = None
    #: seconds the run has taken so far, in total and in the objective, over every
    #: session (a resumed run counts the time before its interruption too)
    elapsed_s: float = 0.0
    objective_s: float = 0.0

    @property
    def evaluations(self) -> int:
        return self.optimizer.evaluations


# ----------------------------------------------------------------------------- callbacks


class Checkpoint:
    """Callback: pickle the run state to ``path`` (atomically) every ``every`` generations,
    and no more often than every ``min_interval_s`` seconds (the first generation is
    always written).

    The state holds the whole history, so it grows with the run: writing it after each
    of the thousands of one-evaluation steps of Nelder-Mead or Powell made the run
    quadratic in its length (measured: 60% of a 2,000-evaluation Powell run). A resume
    from an older checkpoint repeats at most ``min_interval_s`` of work and ends with
    the same result, since the run is deterministic from any of its checkpoints.
    """

    def __init__(self, path: str | os.PathLike, *, every: int = 1, min_interval_s: float = 0.0):
        self.path = os.fspath(path)
        self.every = max(1, int(every))
        self.min_interval_s = max(0.0, float(min_interval_s))
        self._last: float | None = None

    def __call__(self, state: RunState, record: GenerationRecord) -> None:
        if record.generation % self.every != 0:
            return
        now = time.monotonic()
        if self._last is not None and now - self._last < self.min_interval_s:
            return
        from .._io import atomic_write_bytes

        atomic_write_bytes(self.path, pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
        self._last = time.monotonic()


class LogProgress:
    """Callback: log one line (logger ``respfit.optimizers``, INFO) every ``every`` generations."""

    def __init__(self, *, every: int = 10, logger: logging.Logger | None = None):
        self.every = max(1, int(every))
        self.logger = logger or log

    def __call__(self, state: RunState, record: GenerationRecord) -> None:
        if record.generation % self.every == 0:
            self.logger.info("%s gen %d: %d/%d evaluations (%.0f%%), best fitness %.6g",
                             state.optimizer.label(), record.generation, record.evaluations, state.budget,
                             100.0 * record.evaluations / state.budget, record.best_fitness)


def load_checkpoint(path: str | os.PathLike) -> RunState:
    """Read a :class:`RunState` written by :class:`Checkpoint` (a pickle: trusted files only)."""
    try:
        with open(path, "rb") as handle:
            state = pickle.load(handle)
    except FileNotFoundError:
        raise InputError(f"checkpoint {os.fspath(path)!r} does not exist") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise InputError(f"checkpoint {os.fspath(path)!r} cannot be read ({exc}); expected a file written by respfit's Checkpoint") from None
    if not isinstance(state, RunState):
        raise InputError(f"checkpoint {os.fspath(path)!r} holds a {type(state).__name__}, not a RunState")
    return state


# ----------------------------------------------------------------------------- run


def _budget(budget) -> int:
    return whole_number("budget", budget, meaning="evaluations")


def run(optimizer: Optimizer, objective, *, budget: int, seed=None, stagnation: Stagnation | int | None = None,
        target: float | None = None, max_generations: int | None = None,
        callbacks: Sequence[Callable] = ()) -> OptimizeResult:
    """Run ``optimizer`` (an instance, not set up) on ``objective`` until a stopping rule.

    budget : maximum evaluations (never exceeded: the last generation is cut short).
    seed : int, None or a numpy Generator; the run's only randomness
        (``numpy.random.default_rng(seed)``).
    stagnation : a :class:`Stagnation` rule, or a number of generations for one.
        (Optimisers may also stop themselves, e.g. adaptive-ea's own stagnation
        setting or scipy's convergence.)
    target : stop once the best fitness is at or below this value.
    max_generations : stop after this many generations.
    callbacks : ``callback(state, record)`` after every generation (progress,
        logging, :class:`Checkpoint`); a truthy return value stops the run.

    Returns an :class:`OptimizeResult`; the optimiser is closed at the end.
    """
    budget = _budget(budget)
    if not isinstance(optimizer, Optimizer):
        raise InputError(f"run: optimizer must be an Optimizer instance (see get_optimizer); got {type(optimizer).__name__}")
    if not hasattr(objective, "evaluate") or not hasattr(objective, "bounds"):
        raise InputError(f"run: objective {objective!r} needs .bounds (d, 2) and .evaluate(X) -> (n, k); "
                         "wrap a function with FunctionObjective")
    if not (seed is None or isinstance(seed, np.random.Generator)
            or (is_whole_number(seed) and seed >= 0)):
        raise InputError(f"seed: got {seed!r}; expected a whole number >= 0, None, or a numpy Generator")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if is_whole_number(stagnation):
        stagnation = Stagnation(int(stagnation))
    elif stagnation is not None and not isinstance(stagnation, Stagnation):
        raise InputError(f"stagnation: got {stagnation!r}; expected a number of generations or a Stagnation rule")
    if target is not None:
        try:
            target = float(target)
        except (TypeError, ValueError):
            raise InputError(f"target: got {target!r}; expected a fitness value (a number) or None") from None
    if max_generations is not None:
        max_generations = whole_number("max_generations", max_generations, meaning="or None")
    callbacks = tuple(callbacks)
    for cb in callbacks:
        if not callable(cb):
            raise InputError(f"callbacks: got {cb!r}; each must be a function callback(state, record)")
    name = _objective_name(objective)
    optimizer.setup(objective.bounds, rng=rng, n_objectives=int(getattr(objective, "n_objectives", 1)),
                    scalarization=getattr(objective, "scalarization", None), budget=budget, objective_name=name)
    state = RunState(optimizer=optimizer, budget=budget,
                     seed=(int(seed) if isinstance(seed, (int, np.integer)) else None if seed is None else "generator"),
                     objective=name, target=target,
                     max_generations=max_generations, stagnation=stagnation)
    return _drive(state, objective, callbacks)


def resume(state: RunState | str | os.PathLike, objective, *, callbacks: Sequence[Callable] = ()) -> OptimizeResult:
    """Continue a run from a :class:`RunState` (or a checkpoint file) to the result an
    uninterrupted run would have given, bit for bit.

    The objective must be the one the run started with (same name and bounds).
    The state is used as it is (load it again to resume twice from one checkpoint).
    """
    if not isinstance(state, RunState):
        state = load_checkpoint(state)
    name = _objective_name(objective)
    if name != state.objective or not np.array_equal(as_bounds(objective.bounds), state.optimizer.bounds):
        raise InputError(
            f"resume: the checkpoint was made with objective {state.objective!r} and bounds "
            f"{state.optimizer.bounds.tolist()}; got objective {name!r} with bounds "
            f"{as_bounds(objective.bounds).tolist()}"
        )
    if state.stop_reason == "callback":
        state.stop_reason = None
    return _drive(state, objective, callbacks)


def _stop_reason(state: RunState) -> str | None:
    opt = state.optimizer
    if opt.evaluations >= state.budget:
        return "budget"
    if opt.stop_reason is not None:
        return opt.stop_reason
    last = state.history[-1] if state.history else None
    if last is not None and state.target is not None and last.best_fitness <= state.target:
        return "target"
    if state.max_generations is not None and len(state.history) >= state.max_generations:
        return "max_generations"
    if state.stagnation is not None:
        return state.stagnation.reason()
    return None


def _drive(state: RunState, objective, callbacks: Iterable[Callable]) -> OptimizeResult:
    opt = state.optimizer
    callbacks = tuple(callbacks)
    t_start = time.perf_counter()
    t_obj = 0.0
    before_s, before_obj_s = state.elapsed_s, state.objective_s  # earlier sessions of a resumed run
    try:
        while state.stop_reason is None:
            reason = _stop_reason(state)
            if reason is not None:
                state.stop_reason = reason
                break
            X = opt.ask(max_n=state.budget - opt.evaluations)
            t0 = time.perf_counter()
            F = objective.evaluate(X)
            t_obj += time.perf_counter() - t0
            before = opt.evaluations
            opt.tell(X, F)
            if opt.evaluations - before != X.shape[0] or opt.evaluations > state.budget:  # pragma: no cover
                raise RespfitError(f"{opt.label()}: evaluation count out of step ({before} + {X.shape[0]} != {opt.evaluations})")
            best = opt.best
            w = getattr(opt.scalarization, "weights", None)
            column_min = np.asarray(F, dtype=np.float64).reshape(X.shape[0], -1).min(axis=0)
            if state.history and state.history[-1].best_each:
                column_min = np.minimum(np.asarray(state.history[-1].best_each), column_min)
            record = GenerationRecord(
                generation=len(state.history) + 1, evaluations=opt.evaluations, batch=int(X.shape[0]),
                best_fitness=float(best.fitness), best_x=tuple(float(v) for v in best.x),
                best_objectives=tuple(float(v) for v in best.objectives),
                weights=None if w is None else tuple(float(v) for v in np.asarray(w).reshape(-1)),
                info=normalise_info(opt.info(), owner=opt.label()),
                best_each=tuple(float(v) for v in column_min))
            state.history.append(record)
            if state.stagnation is not None:
                state.stagnation.update(record, opt.scalarization)
            state.elapsed_s = before_s + (time.perf_counter() - t_start)
            state.objective_s = before_obj_s + t_obj
            stop = False
            for callback in callbacks:
                stop = bool(callback(state, record)) or stop
            if stop:
                state.stop_reason = "callback"
    except BaseException:
        opt.close()  # a failed run cannot go on from here; resume from a checkpoint
        raise
    best = opt.best
    if best is None:
        opt.close()
        raise RespfitError(f"{opt.label()}: the run stopped ({state.stop_reason}) before any evaluation")
    members = opt.front()
    if state.stop_reason != "callback":
        opt.close()
    front = None if members is None else tuple(FrontPoint(c.x, c.objectives) for c in members)
    compromise = None if members is None else (
        f"the evaluated candidate with the lowest fitness under {opt.scalarization!r}")
    w = getattr(opt.scalarization, "weights", None)
    return OptimizeResult(
        optimizer=opt.label(), settings=dict(opt.settings), x=best.x, objectives=best.objectives,
        fitness=float(best.fitness), weights=None if w is None else tuple(float(v) for v in np.asarray(w).reshape(-1)),
        evaluations=opt.evaluations, generations=len(state.history), budget=state.budget,
        stop_reason=state.stop_reason, seed=state.seed, objective=state.objective,
        history=tuple(state.history), front=front, compromise_rule=compromise,
        timing={"objective": before_obj_s + t_obj, "total": before_s + (time.perf_counter() - t_start)})
