"""The optimiser protocol: settings tables, ask/tell, capability flags, picklable state.

An optimiser sees a black box (docs/plugins.md, "The protocol"): bounds
``(d, 2)`` (lower, upper per dimension), rows of objective values for the candidates
it asks for, a scalarisation that turns those rows into one fitness per candidate
(:mod:`respfit.optimizers.fitness`), a budget and a seeded
:class:`numpy.random.Generator`. It never imports the model or the metric.

Life cycle::

    opt = AdaptiveEA(population_size=100)      # stores the settings, nothing else
    opt.setup(bounds, rng=np.random.default_rng(0), n_objectives=2,
              scalarization=AdaptiveWeightedSum(alpha=0.33), budget=10_000,
              objective_name="patient-3/exhale")   # validates settings once
    while not done:
        X = opt.ask(max_n=remaining)     # (m, d) float64, in the bounds' units
        F = objective.evaluate(X)        # (m, k) float64
        opt.tell(X, F)                   # one generation
    opt.best                             # Candidate(x, objectives, fitness)

:func:`respfit.optimizers.run` drives this loop with a budget, stopping rules,
callbacks and checkpoints; nothing in it is specific to one optimiser.

Implementations subclass :class:`Optimizer` and override the private hooks
(``_setup``, ``_ask``, ``_tell``, and for optimisers that keep individuals between
generations ``_stored`` and ``_rescore``); the public methods around them check
shapes, finiteness, the budget and the evaluation count, so every optimiser,
built-in or plugin, gets the same checks and the same error messages.

Search space: optimisers work on the unit cube ``[0, 1]^d``, mapped affinely to the
bounds (docs/method.md section 3, "Optimisers work best on a unit cube mapped affinely
to them"): ``x = lower + u * (upper - lower)``. ``_ask`` returns ``u``; ``ask``
returns ``x``.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from .._validation import did_you_mean, is_number, is_whole_number
from ..errors import InputError, RespfitError, SettingsError

__all__ = [
    "Setting",
    "validate_settings",
    "Optimizer",
    "Candidate",
    "as_bounds",
    "normalise_info",
    "OptimizerError",
    "SettingsError",
    "FAIR_FITNESS",
    "UNIT_CUBE_TOL",
]

#: Allowed values of the ``fair_fitness`` flag (see :class:`Optimizer`).
FAIR_FITNESS = ("evolved", "plain")

#: How far outside the unit cube a proposal may lie and still count as rounding at
#: a bound (it is then clipped to the cube); anything further is refused.
UNIT_CUBE_TOL = 1e-12


class OptimizerError(RespfitError):
    """An optimiser was used out of order, or broke its own protocol."""


# ----------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Setting:
    """One row of an optimiser's settings table.

    Attributes
    ----------
    name : the keyword argument.
    type : ``float``, ``int``, ``bool`` or ``str``.
    default : the value used when the setting is not given (None allowed only
        when ``optional``).
    meaning : one line, with units, shown by ``respfit optimizers NAME``.
    low, high : allowed range for numbers (None: unbounded on that side).
    low_open, high_open : whether ``low``/``high`` themselves are excluded.
    choices : allowed values for a ``str`` setting.
    optional : None is an allowed value (its meaning is given in ``meaning``).
    """

    name: str
    type: type
    default: Any
    meaning: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple | None = None
    optional: bool = False

    def type_text(self) -> str:
        """The setting's type in words, with its article: ``an integer``, ``a number``."""
        return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(
            self.type, f"a {self.type.__name__}")

    def range_text(self) -> str:
        """The allowed values as text, e.g. ``[0, 1)`` or ``{center, random}``."""
        if self.choices is not None:
            text = "{" + ", ".join(map(str, self.choices)) + "}"
        elif self.type is bool:
            text = "{true, false}"
        elif self.low is None and self.high is None:
            text = "any"
        else:
            lo = "-inf" if self.low is None else f"{self.low:g}"
            hi = "inf" if self.high is None else f"{self.high:g}"
            text = ("(" if self.low_open or self.low is None else "[") + f"{lo}, {hi}" + (
                ")" if self.high_open or self.high is None else "]")
        return text + (" or none" if self.optional else "")

    def check(self, value, *, owner: str):
        """Return ``value`` converted to the setting's type; SettingsError if not allowed."""
        if value is None:
            if self.optional:
                return None
            raise SettingsError(f"{owner}: setting {self.name!r} cannot be None; expected {self.type.__name__} in {self.range_text()}")

        def bad(why: str):
            return SettingsError(
                f"{owner}: setting {self.name}={value!r} {why}; expected {self.type_text()} in "
                f"{self.range_text()} ({self.meaning})"
            )

        if self.type is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise bad("is not a boolean")
            return bool(value)
        if self.type is int:
            if not is_whole_number(value):
                if is_number(value) and float(value).is_integer():
                    value = int(value)
                else:
                    raise bad("is not an integer")
            value = int(value)
        elif self.type is float:
            if not is_number(value):
                raise bad("is not a number")
            value = float(value)
            if math.isnan(value):
                raise bad("is NaN")
        elif self.type is str:
            if not isinstance(value, str):
                raise bad("is not a string")
        else:  # pragma: no cover - table error
            raise TypeError(f"Setting {self.name}: unsupported type {self.type!r}")
        if self.choices is not None and value not in self.choices:
            raise bad("is not one of the choices")
        if self.type in (int, float):
            if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
                raise bad("is below the allowed range")
            if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
                raise bad("is above the allowed range")
        return value


def validate_settings(table: tuple[Setting, ...], given: Mapping[str, Any], *, owner: str) -> dict[str, Any]:
    """Check ``given`` against ``table``; return every setting's value (defaults filled in).

    An unknown name is a :class:`SettingsError` that lists the valid names (and the
    closest one); a value of the wrong type or out of range names the setting, the
    value and the allowed range.
    """
    names = [s.name for s in table]
    unknown = [k for k in given if k not in names]
    if unknown:
        hints = [f"{k!r}{did_you_mean(k, names)}" for k in unknown]
        raise SettingsError(
            f"{owner}: unknown setting{'s' if len(unknown) > 1 else ''} {', '.join(hints)}; "
            f"valid settings are: {', '.join(names) if names else '(none)'}"
        )
    return {s.name: s.check(given.get(s.name, s.default), owner=owner) for s in table}


# ----------------------------------------------------------------------------- bounds


def as_bounds(bounds, *, what: str = "bounds") -> np.ndarray:
    """Bounds as a ``(d, 2)`` float64 array of (lower, upper) per dimension.

    Accepts a sequence of (lower, upper) pairs, an array of shape ``(d, 2)``, or an
    object with ``lb`` and ``ub`` (:class:`scipy.optimize.Bounds`). Each lower must be
    finite and strictly below its finite upper.
    """
    if hasattr(bounds, "lb") and hasattr(bounds, "ub"):
        lb, ub = np.broadcast_arrays(np.asarray(bounds.lb, float), np.asarray(bounds.ub, float))
        b = np.stack([lb.ravel(), ub.ravel()], axis=1)
    else:
        try:
            b = np.array(bounds, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{what}: cannot be read as numbers ({exc}); expected (lower, upper) per dimension, e.g. [(0, 1), (-5, 5)]") from None
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise InputError(
            f"{what}: got an array of shape {b.shape}; expected (d, 2), one (lower, upper) pair per "
            "dimension, e.g. [(0, 1)] * 15"
        )
    if not np.all(np.isfinite(b)):
        raise InputError(f"{what}: every lower and upper bound must be finite; got {b.tolist()}")
    bad = np.flatnonzero(b[:, 0] >= b[:, 1])
    if bad.size:
        i = int(bad[0])
        raise InputError(f"{what}: dimension {i} has lower {float(b[i, 0])!r} >= upper {float(b[i, 1])!r}; each lower must be below its upper")
    return np.ascontiguousarray(b)


# ----------------------------------------------------------------------------- info


def _info_number(value) -> int | float | None:
    """``value`` as a plain finite int or float; None if it is not a number (bools are not)."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        v = float(value)
        return v if math.isfinite(v) else None
    return None


def normalise_info(info, *, owner: str) -> dict:
    """An optimiser's per-generation statistics (:meth:`Optimizer.info`) as a JSON-ready plain dict.

    Allowed: a mapping from str keys to

    - a finite int or float (numpy scalars included), a str, a bool, or None; or
    - a flat mapping from str keys to finite numbers (ints or floats, not bools),
      e.g. ``{"sigma": {"min": 0.01, "mean": 0.05, "max": 0.2}}``.

    Returns a new dict of plain Python values (numpy scalars converted), keys in
    the given order. Anything else (NaN, a list, an array, a nested mapping of
    mappings, a non-str key) is an :class:`OptimizerError` naming ``owner``, the key
    and the value's type.
    """
    allowed = ("a finite int or float, a str, a bool, None, or a flat mapping of str to finite numbers "
               "(docs/plugins.md, 'info()')")
    if not isinstance(info, Mapping):
        raise OptimizerError(f"{owner}: info() returned a {type(info).__name__}; expected a dict of str keys to {allowed}")
    out: dict = {}
    for key, value in info.items():
        if not isinstance(key, str):
            raise OptimizerError(f"{owner}: info() key {key!r} is a {type(key).__name__}; keys must be str")
        if value is None or isinstance(value, str):
            out[key] = value
        elif isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, numbers.Real):
            v = _info_number(value)
            if v is None:
                raise OptimizerError(f"{owner}: info() key {key!r} has the non-finite value {value!r} "
                                     f"({type(value).__name__}); expected {allowed}")
            out[key] = v
        elif isinstance(value, Mapping):
            inner = {}
            for k2, v2 in value.items():
                if not isinstance(k2, str):
                    raise OptimizerError(f"{owner}: info() key {key!r} holds the key {k2!r} "
                                         f"({type(k2).__name__}); keys must be str")
                n = _info_number(v2)
                if n is None:
                    raise OptimizerError(f"{owner}: info() key {key!r}.{k2!r} has a value of type "
                                         f"{type(v2).__name__} ({v2!r}); a nested mapping may hold only "
                                         "finite numbers (ints or floats)")
                inner[k2] = n
            out[key] = inner
        else:
            raise OptimizerError(f"{owner}: info() key {key!r} has a value of type {type(value).__name__}; "
                                 f"expected {allowed}")
    return out


# ----------------------------------------------------------------------------- protocol


@dataclass(frozen=True, eq=False)
class Candidate:
    """A point and what it scored.

    x : ``(d,)`` float64, in the bounds' units; objectives : ``(k,)`` float64 (one
    objective row); fitness : float, under the weights current when it was read.
    """

    x: np.ndarray
    objectives: np.ndarray
    fitness: float


class Optimizer:
    """Base class of every optimiser (built-in or plugin).

    Class attributes an implementation declares:

    - ``name`` (the registry name, e.g. ``"adaptive-ea"``) and ``summary`` (one line).
    - ``settings_table``: a tuple of :class:`Setting`; the constructor accepts exactly
      these keyword arguments.
    - capability flags: ``batch`` (asks for more than one candidate at a time, so
      a batch can be evaluated in parallel), ``deterministic`` (with its default
      settings the result does not depend on the seed), ``multi_objective`` (uses
      the objective rows themselves, not only the scalar fitness), and
      ``adaptive_fitness`` (accepts a scalarisation whose weights change between
      generations; an optimiser that does not keep stored fitnesses it can
      recompute, or that relies on a fixed function, such as scipy's methods,
      must leave it False, and :meth:`setup` then refuses an adaptive one).
      A ``multi_objective`` optimiser searches the raw objective rows ``F`` (it
      does not rank by the fitness); the base class still tracks the best under
      the scalarisation it is given (the *compromise* rule), and it reports its
      non-dominated set through :meth:`front` (hook ``_front``).
    - flags for the fair comparison of docs/method.md section 7 (what ``respfit fit``
      and the study give an optimiser by default): ``fair_fitness`` is
      ``"evolved"`` (run with fixed weights, the ones an adaptive run evolved on
      the same problem) or ``"plain"`` (the plain alpha-weighted fitness, as the
      basic GA, which measures what the adaptations bring); it does not apply when
      ``adaptive_fitness`` is True (the optimiser then gets the adaptive weighting).
      ``equal_evaluations``: it gets the evaluation count the reference adaptive
      run used rather than the full budget (random search).
    - ``default_budget``: the evaluations per run of a fit that gives no budget
      (None: the source's 20,000, :data:`respfit.fit.DEFAULT_BUDGET`); an optimiser
      with a stopping rule of its own may declare fewer.

    The constructor only stores the settings; :meth:`setup` validates them once
    against the table (and :meth:`_check_settings` for relations between them).
    After ``setup`` the whole object (settings, random generator, population,
    scalarisation) is picklable, and a copy resumes to the same result.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    settings_table: ClassVar[tuple[Setting, ...]] = ()
    batch: ClassVar[bool] = True
    deterministic: ClassVar[bool] = False
    multi_objective: ClassVar[bool] = False
    adaptive_fitness: ClassVar[bool] = False
    fair_fitness: ClassVar[str] = "evolved"
    equal_evaluations: ClassVar[bool] = False
    default_budget: ClassVar[int | None] = None

    def __init__(self, **settings):
        self._given = dict(settings)
        self._ready = False

    # -- settings -------------------------------------------------------------

    @classmethod
    def label(cls) -> str:
        return cls.name or cls.__name__

    def get_settings(self) -> dict[str, Any]:
        """The settings as given to the constructor (not validated)."""
        return dict(self._given)

    def is_deterministic(self) -> bool:
        """Whether, with these settings, the result does not depend on the seed
        (the class flag ``deterministic`` unless a setting changes it)."""
        return bool(self.deterministic)

    def validated_settings(self) -> dict[str, Any]:
        """Every setting's value after validation, defaults filled in."""
        values = validate_settings(self.settings_table, self._given, owner=self.label())
        self._check_settings(values)
        return values

    def _check_settings(self, values: dict[str, Any]) -> None:
        """Relations between settings; raise SettingsError. Override as needed."""

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._given.items())
        return f"{type(self).__name__}({args})"

    # -- life cycle -----------------------------------------------------------

    def setup(self, bounds, *, rng: np.random.Generator, n_objectives: int = 1, scalarization=None,
              budget: int | None = None, objective_name: str = "objective") -> "Optimizer":
        """Validate settings, store the problem's shape and prepare the first generation.

        bounds : ``(d, 2)`` lower/upper per dimension (see :func:`as_bounds`).
        rng : the run's only source of randomness.
        n_objectives : k, the number of columns the objective returns.
        scalarization : turns ``(n, k)`` rows into ``(n,)`` fitness (a copy is kept);
            None means ``WeightedSum([1.0])`` and requires k = 1.
        budget : total evaluations the run may use (informational; the driver
            enforces it through ``ask(max_n=...)``).
        objective_name : used in error messages.
        """
        import copy

        from .fitness import WeightedSum

        if not isinstance(rng, np.random.Generator):
            raise InputError(f"{self.label()}: rng must be a numpy.random.Generator (numpy.random.default_rng(seed)); got {type(rng).__name__}")
        self.settings = self.validated_settings()
        self.bounds = as_bounds(bounds)
        self.dim = int(self.bounds.shape[0])
        self._lower = self.bounds[:, 0].copy()
        self._span = self.bounds[:, 1] - self.bounds[:, 0]
        self.n_objectives = int(n_objectives)
        if self.n_objectives < 1:
            raise InputError(f"{self.label()}: n_objectives must be >= 1; got {n_objectives}")
        if scalarization is None:
            if self.n_objectives != 1:
                raise InputError(
                    f"{self.label()}: objective {objective_name!r} returns {self.n_objectives} values per "
                    "candidate but no scalarization was given; pass one, e.g. "
                    "respfit.optimizers.WeightedSum([0.33, 0.67]) or AdaptiveWeightedSum(alpha=0.33)"
                )
            scalarization = WeightedSum([1.0])
        else:
            scalarization = copy.deepcopy(scalarization)
        k = getattr(scalarization, "n_objectives", self.n_objectives)
        if k != self.n_objectives:
            raise InputError(
                f"{self.label()}: scalarization {scalarization!r} expects {k} objective values per "
                f"candidate but objective {objective_name!r} returns {self.n_objectives}"
            )
        if getattr(scalarization, "adaptive", False) and not self.adaptive_fitness:
            raise SettingsError(
                f"{self.label()}: takes fixed weights, not the adaptive scalarization {scalarization!r} "
                "(docs/method.md section 7: the baselines use fixed weights, e.g. the evolved weights "
                "of an adaptive-ea run: WeightedSum(result.weights); the basic GA uses the plain "
                "fitness: plain_fitness(0.33))"
            )
        self.scalarization = scalarization
        self.budget = None if budget is None else int(budget)
        self.rng = rng
        self.objective_name = str(objective_name)
        self.evaluations = 0
        self.generation = 0
        self._pending = None  # (X, U) of the last ask not yet told
        self._best_u = None
        self._best_F = None
        self._best_fit = math.inf
        self._stop_reason = None
        self._ready = True
        self._setup()
        return self

    def _require_ready(self, what: str) -> None:
        if not getattr(self, "_ready", False):
            raise OptimizerError(f"{self.label()}: {what}() called before setup(bounds, rng=...)")

    def ask(self, max_n: int | None = None) -> np.ndarray:
        """Candidates to evaluate next: ``(m, d)`` float64 in the bounds' units, 1 <= m <= max_n.

        ``max_n`` is how many evaluations remain in the budget; an optimiser may
        return fewer rows than its population (a truncated last generation) but
        never more. Calling ``ask`` twice without ``tell`` returns the same batch.
        """
        self._require_ready("ask")
        if self._pending is not None:
            return self._pending[0]
        if self._stop_reason is not None:
            raise OptimizerError(f"{self.label()}: ask() after the optimiser stopped ({self._stop_reason})")
        if max_n is not None:
            max_n = int(max_n)
            if max_n < 1:
                raise OptimizerError(f"{self.label()}: ask(max_n={max_n}): no evaluations left")
        U = np.asarray(self._ask(max_n), dtype=np.float64)
        if U.ndim != 2 or U.shape[1] != self.dim or U.shape[0] < 1:
            raise OptimizerError(f"{self.label()}: _ask returned shape {U.shape}; expected (m, {self.dim}) with m >= 1")
        if max_n is not None and U.shape[0] > max_n:
            raise OptimizerError(f"{self.label()}: asked for {U.shape[0]} candidates but only {max_n} evaluations remain in the budget")
        if not np.all((U >= 0.0) & (U <= 1.0)):
            outside = np.maximum(-U, U - 1.0)
            r, j = np.unravel_index(int(np.nanargmax(np.where(np.isnan(U), np.inf, outside))), U.shape)
            raise OptimizerError(
                f"{self.label()}: proposed candidates outside the unit cube (bounds): row {r}, dimension "
                f"{j} has u = {float(U[r, j])!r}; _ask must return points of [0, 1]^d")
        X = self._lower + U * self._span
        # Keep exact bounds despite rounding of lower + u * span.
        np.clip(X, self.bounds[:, 0], self.bounds[:, 1], out=X)
        X.setflags(write=False)
        self._pending = (X, U)
        return X

    def tell(self, X: np.ndarray, F) -> None:
        """Report the objective rows ``F`` ``(m, k)`` of the candidates ``X`` of the last ask.

        Checks ``F`` (shape, finiteness), computes the fitness with the
        scalarisation, passes them to the implementation, counts the evaluations,
        then ends the generation: the scalarisation's ``end_generation`` hook may
        change the weights, after which every stored fitness is recomputed from its
        stored objective rows (docs/method.md section 5).
        """
        self._require_ready("tell")
        if self._pending is None:
            raise OptimizerError(f"{self.label()}: tell() without a pending ask()")
        Xp, U = self._pending
        if X is not Xp and not (np.shape(X) == Xp.shape and np.array_equal(X, Xp)):
            raise OptimizerError(f"{self.label()}: tell() got candidates that are not the ones the last ask() returned")
        F = self.check_objectives(F, Xp)
        fit = np.asarray(self.scalarization(F), dtype=np.float64)
        if fit.shape != (F.shape[0],) or not np.all(np.isfinite(fit)):
            raise InputError(
                f"optimizer {self.label()!r}: scalarization {self.scalarization!r} of objective "
                f"{self.objective_name!r} gave fitness of shape {fit.shape} "
                f"{'with non-finite values ' if fit.shape == (F.shape[0],) else ''}for {F.shape[0]} rows; "
                f"expected ({F.shape[0]},) finite values"
            )
        self._pending = None
        self.evaluations += int(F.shape[0])
        self.generation += 1
        i = int(np.argmin(fit))
        if fit[i] < self._best_fit:
            self._best_u, self._best_F, self._best_fit = U[i].copy(), F[i].copy(), float(fit[i])
        self._tell(U, F, fit)
        stored = self._stored()
        if stored is None:
            stored = (U, F, fit)
        if self.scalarization.end_generation(stored[1], stored[2]):
            self._refresh(stored[0], stored[1])

    def check_objectives(self, F, X: np.ndarray) -> np.ndarray:
        """``F`` as a ``(m, k)`` float64 array; InputError naming the optimiser and the objective if not."""
        m, k = X.shape[0], self.n_objectives
        where = f"objective {self.objective_name!r} (called by optimizer {self.label()!r})"
        try:
            F = np.asarray(F, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where} returned values that are not numbers ({exc}); expected a ({m}, {k}) float array") from None
        if F.shape != (m, k):
            if k == 1 and F.shape == (m,):
                F = F.reshape(m, 1)
            else:
                raise InputError(
                    f"{where} returned an array of shape {F.shape} for a batch of {m} candidates; "
                    f"expected ({m}, {k}): one row of {k} objective value{'s' if k > 1 else ''} per candidate"
                )
        finite = np.isfinite(F)
        if not finite.all():
            rows = np.flatnonzero(~finite.all(axis=1))
            r = int(rows[0])
            kind = "NaN" if np.isnan(F[r]).any() else "infinite"
            raise InputError(
                f"{where} returned {kind} values for {rows.size} of {m} candidates (first: row {r}, "
                f"x = {np.array2string(X[r], precision=6, separator=', ')}, values = {F[r].tolist()}); "
                "objective values must be finite: fix the objective, or return a large finite "
                "penalty for invalid candidates"
            )
        return F

    def _refresh(self, stored_U: np.ndarray, stored_F: np.ndarray) -> None:
        """After a weight change: recompute stored fitnesses and the best individual's."""
        new = np.asarray(self.scalarization(stored_F), dtype=np.float64)
        if self._stored() is not None:
            self._rescore(new)
        if self._best_F is not None:
            self._best_fit = float(self.scalarization(self._best_F[None, :])[0])
        i = int(np.argmin(new))
        if new[i] < self._best_fit:
            self._best_u, self._best_F, self._best_fit = stored_U[i].copy(), stored_F[i].copy(), float(new[i])

    @property
    def best(self) -> Candidate | None:
        """The best candidate so far (fitness under the current weights), or None."""
        if self._best_u is None:
            return None
        x = np.clip(self._lower + self._best_u * self._span, self.bounds[:, 0], self.bounds[:, 1])
        return Candidate(x=x, objectives=self._best_F.copy(), fitness=self._best_fit)

    def front(self) -> list[Candidate] | None:
        """The non-dominated set found so far (multi-objective optimisers), else None.

        Each member is a :class:`Candidate` (``x`` in the bounds' units, its
        objective row, its fitness under the current weights), in the order the
        optimiser's ``_front`` hook gives; an empty list before the first tell.

        The compromise (:attr:`best`, the evaluated candidate with the lowest
        fitness) is always a member: no evaluated candidate dominates it (with
        non-negative weights), so when the optimiser's own set lost it, it is
        added and the members it dominates are dropped.
        """
        self._require_ready("front")
        got = self._front()
        if got is None:
            return None
        U, F = (np.asarray(a, dtype=np.float64) for a in got)
        if U.ndim != 2 or U.shape[1] != self.dim or F.shape != (U.shape[0], self.n_objectives):
            raise OptimizerError(f"{self.label()}: _front returned shapes {U.shape} and {F.shape}; expected "
                                 f"(m, {self.dim}) and (m, {self.n_objectives})")
        if self._best_u is not None and not np.any(np.all(U == self._best_u, axis=1)):
            b = self._best_F
            dominated = np.all(b <= F, axis=1) & np.any(b < F, axis=1)
            if not np.any(np.all(F <= b, axis=1) & np.any(F < b, axis=1)):
                U = np.concatenate([U[~dominated], self._best_u[None, :]])
                F = np.concatenate([F[~dominated], b[None, :]])
        if U.shape[0] == 0:
            return []
        fit = np.asarray(self.scalarization(F), dtype=np.float64)
        X = np.clip(self._lower + U * self._span, self.bounds[:, 0], self.bounds[:, 1])
        return [Candidate(x=X[i].copy(), objectives=F[i].copy(), fitness=float(fit[i])) for i in range(U.shape[0])]

    @property
    def stop_reason(self) -> str | None:
        """Why the optimiser itself stopped (converged, stagnated), or None to go on."""
        return self._stop_reason

    def info(self) -> dict[str, Any]:
        """Per-generation statistics for the run history. Override.

        A mapping of str keys to finite numbers, str, bool, None, or flat
        mappings of str to finite numbers (see :func:`normalise_info`, which the
        driver applies to every record).
        """
        return {}

    def close(self) -> None:
        """Release resources (threads); the optimiser cannot be asked again. Override."""

    def model_overrides(self) -> dict | None:
        """Model settings for the batch the last :meth:`ask` returned (a staged
        optimiser's current stage, :mod:`respfit.optimizers.staged`), which the driver
        evaluates on ``objective.with_model_settings(overrides)``; None (the default):
        the objective as given. Override."""
        return None

    # -- hooks for implementations ---------------------------------------------

    def _setup(self) -> None:
        """Prepare state from ``self.settings``, ``self.dim``, ``self.rng``."""

    def _ask(self, max_n: int | None) -> np.ndarray:
        """Return ``(m, d)`` points in the unit cube, ``m <= max_n``."""
        raise NotImplementedError

    def _tell(self, U: np.ndarray, F: np.ndarray, fitness: np.ndarray) -> None:
        """Take the unit-cube points ``U`` ``(m, d)``, rows ``F`` ``(m, k)``, fitness ``(m,)``."""
        raise NotImplementedError

    def _stored(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(U (m, d), F (m, k), fitness (m,))`` of the individuals kept for the next generation.

        None (the default) means the optimiser keeps no fitness values between
        generations; the just-told batch is then passed to the scalarisation hook.

        Called by :meth:`tell` right after each ``_tell`` (and again while the
        stored fitnesses are recomputed after a weight change), so never before
        the first generation has been told; it must describe the state ``_tell``
        just left.
        """
        return None

    def _front(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(U (m, d), F (m, k))``: the non-dominated set so far, for :meth:`front`.

        None (the default): the optimiser has no front (single-objective). A
        ``multi_objective`` optimiser overrides it (``(0, d)``, ``(0, k)`` arrays
        before the first tell).
        """
        return None

    def _rescore(self, fitness: np.ndarray) -> None:
        """Replace the kept individuals' fitness by ``fitness`` ``(m,)`` (new weights),
        in the order of :meth:`_stored`. Required when ``_stored`` is overridden."""
        raise NotImplementedError(f"{self.label()} keeps fitnesses (_stored) but does not implement _rescore")
