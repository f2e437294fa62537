"""Conformance checks for respfit optimisers, for plugin authors and for respfit itself.

Run every check on your optimiser with pytest (one test case per check)::

    # tests/test_conformance.py of your plugin package
    from respfit.testing import parametrize_with_checks

    @parametrize_with_checks(["cmaes"])            # registered names, classes,
    def test_conformance(optimizer, check):        # or (class_or_name, settings)
        check(optimizer)

or all at once, outside pytest: ``respfit.testing.check_optimizer("cmaes")``.

Each check raises AssertionError with a sentence saying what was expected. The
checks run small problems (4 to 5 dimensions, budgets of a few thousand
evaluations) so that the whole suite takes seconds per optimiser.

What is checked (``CHECKS``): the class satisfies the protocol and validates its
settings; every candidate lies within the bounds; the budget is never exceeded;
one seed gives one result (and a deterministic optimiser ignores the seed); a run
pickled after a generation resumes to the identical result; the evaluation count
is honest; batches and several objectives are handled; it improves on a convex
function; NaN and wrong-shaped objective values are clear errors; an adaptive
scalarisation is either used correctly or refused; kept fitnesses are really
recomputed when the weights change (a ``_rescore`` that ignores its input fails);
every generation record (its ``info`` above all) goes through the same progress
and record code ``respfit fit`` uses and serialises to JSON; a multi-objective
optimiser reports a non-dominated front, a single-objective one none.

The suite needs pytest only for :func:`parametrize_with_checks`
(``pip install pytest``); :func:`check_optimizer` runs without it.
"""

from __future__ import annotations

import json
import pickle
from typing import Callable

import numpy as np

from .errors import InputError, SettingsError
from .organs import DEFORMED
from .optimizers import (
    AdaptiveWeightedSum,
    FunctionObjective,
    Optimizer,
    WeightedSum,
    get_optimizer_class,
    normalise_info,
    resume,
    run,
)
from .optimizers.registry import check_optimizer_class
from .results import history_entry, progress_text

__all__ = ["CHECKS", "check_optimizer", "parametrize_with_checks", "OptimizerSpec"]


class OptimizerSpec:
    """A way to make fresh instances of one optimiser with fixed settings."""

    def __init__(self, spec, settings: dict | None = None):
        if isinstance(spec, OptimizerSpec):
            spec, settings = spec.cls, {**spec.settings, **(settings or {})}
        elif isinstance(spec, tuple):
            spec, settings = spec[0], {**spec[1], **(settings or {})}
        self.cls = get_optimizer_class(spec) if isinstance(spec, str) else spec
        if not (isinstance(self.cls, type) and issubclass(self.cls, Optimizer)):
            raise TypeError(f"expected a registered name or an Optimizer subclass, got {spec!r}")
        self.settings = dict(settings or {})

    def make(self, **extra) -> Optimizer:
        return self.cls(**{**self.settings, **extra})

    @property
    def label(self) -> str:
        return self.cls.label()

    def __repr__(self) -> str:
        extra = "" if not self.settings else "(" + ", ".join(f"{k}={v!r}" for k, v in self.settings.items()) + ")"
        return self.label + extra


class _Recording:
    """Objective that records every batch it is asked for."""

    def __init__(self, func, bounds, *, k: int = 1, scalarization=None, name: str = "conformance-objective"):
        self.func, self.bounds, self.n_objectives = func, np.asarray(bounds, float), k
        self.scalarization, self.name = scalarization, name
        self.batches: list[np.ndarray] = []

    def evaluate(self, X):
        self.batches.append(np.array(X, copy=True))
        return self.func(np.asarray(X))


_CENTER = np.array([0.3, -0.2, 0.15, 0.4, -0.35])


def _sphere(X):
    return ((X - _CENTER[: X.shape[1]]) ** 2).sum(axis=1)


def _two_errors(X):
    """Two non-negative errors with different optima and scales (like diaphragm, liver in mm)."""
    a = np.sqrt(((X - 0.2) ** 2).sum(axis=1)) * 3.0 + 0.01
    b = np.sqrt(((X + 0.1) ** 2).sum(axis=1)) + 0.02
    return np.stack([a, b], axis=1)


_BOUNDS4 = [(-1.0, 1.0)] * 4


def _same_front(f1, f2) -> bool:
    if f1 is None or f2 is None:
        return f1 is None and f2 is None
    return len(f1) == len(f2) and all(np.array_equal(x1, x2) and np.array_equal(o1, o2)
                                      for (x1, o1), (x2, o2) in zip(f1, f2))


def _same(r1, r2) -> bool:
    return (np.array_equal(r1.x, r2.x) and r1.fitness == r2.fitness and r1.evaluations == r2.evaluations
            and r1.stop_reason == r2.stop_reason and r1.history == r2.history
            and _same_front(r1.front, r2.front))


# ----------------------------------------------------------------------------- checks


def check_protocol(spec: OptimizerSpec) -> None:
    """The class satisfies the registry's protocol; an unknown setting lists the valid names."""
    reason = check_optimizer_class(spec.cls, spec.cls.name)
    assert reason is None, f"{spec.label}: {reason}"
    spec.make().validated_settings()
    try:
        spec.make(no_such_setting_xyz=1).validated_settings()
    except SettingsError as exc:
        for s in spec.cls.settings_table:
            assert s.name in str(exc), f"{spec.label}: the unknown-setting error does not list {s.name!r}: {exc}"
    else:
        raise AssertionError(f"{spec.label}: an unknown setting was accepted")
    for s in spec.cls.settings_table:
        assert s.meaning.strip(), f"{spec.label}: setting {s.name!r} has no meaning text"


def check_respects_bounds(spec: OptimizerSpec) -> None:
    """Every candidate asked for is a (m, d) float64 array inside the bounds."""
    bounds = [(-3.0, 7.0), (100.0, 100.5), (-1e-3, 1e-3), (0.0, 1.0), (-50.0, -40.0)]
    lo, hi = np.array(bounds).T
    centre = lo + 0.93 * (hi - lo)  # near a bound, so that clipping matters
    obj = _Recording(lambda X: (((X - centre) / (hi - lo)) ** 2).sum(axis=1), bounds)
    run(spec.make(), obj, budget=1500, seed=3)
    for X in obj.batches:
        assert X.dtype == np.float64 and X.ndim == 2 and X.shape[1] == 5, f"{spec.label}: asked for an array of shape {X.shape}, dtype {X.dtype}"
        assert np.all(X >= lo) and np.all(X <= hi), f"{spec.label}: a candidate lies outside the bounds"


def check_budget(spec: OptimizerSpec) -> None:
    """The budget is never exceeded, a budget of 1 works, and an unfinished run uses all of it."""
    for budget in (1, 157, 1001):
        obj = _Recording(lambda X: np.cos(7 * X).sum(axis=1) + (X ** 2).sum(axis=1), _BOUNDS4)
        res = run(spec.make(), obj, budget=budget, seed=5)
        used = sum(b.shape[0] for b in obj.batches)
        assert used <= budget, f"{spec.label}: {used} evaluations for a budget of {budget}"
        if res.stop_reason == "budget":
            assert used == budget, f"{spec.label}: stopped for the budget after {used} of {budget} evaluations"


def check_reproducible(spec: OptimizerSpec) -> None:
    """One seed gives one result; a stochastic optimiser uses the seed, a deterministic one ignores it."""
    f = lambda X: _sphere(X) + 0.1 * np.sin(5 * X).sum(axis=1)  # noqa: E731
    r1 = run(spec.make(), FunctionObjective(f, _BOUNDS4, vectorized=True), budget=800, seed=11)
    r2 = run(spec.make(), FunctionObjective(f, _BOUNDS4, vectorized=True), budget=800, seed=11)
    assert _same(r1, r2), f"{spec.label}: two runs with seed 11 differ"
    r3 = run(spec.make(), FunctionObjective(f, _BOUNDS4, vectorized=True), budget=800, seed=12)
    if spec.make().is_deterministic():
        assert _same(r1, r3), f"{spec.label}: declares deterministic=True but seeds 11 and 12 give different results"
    else:
        assert not np.array_equal(r1.x, r3.x), f"{spec.label}: seeds 11 and 12 give the same point; is the seed used?"


def check_pickle_resume(spec: OptimizerSpec) -> None:
    """A run stopped after generation 3, pickled and resumed equals the uninterrupted run."""
    f = lambda X: _sphere(X) + 0.05 * np.cos(9 * X).sum(axis=1)  # noqa: E731
    budget = 1200
    full = run(spec.make(), FunctionObjective(f, _BOUNDS4, vectorized=True, name="f"), budget=budget, seed=21)
    saved = {}

    def stop_at_3(state, record):
        if record.generation == 3:
            saved["blob"] = pickle.dumps(state)
            return True
        return False

    part = run(spec.make(), FunctionObjective(f, _BOUNDS4, vectorized=True, name="f"), budget=budget, seed=21,
               callbacks=[stop_at_3])
    if full.generations <= 3:
        assert _same(part, full) or part.stop_reason == "callback"
        return
    assert part.stop_reason == "callback" and part.generations == 3, f"{spec.label}: the callback did not stop the run"
    state = pickle.loads(saved["blob"])
    state.optimizer = pickle.loads(pickle.dumps(state.optimizer))  # a second round trip
    resumed = resume(state, FunctionObjective(f, _BOUNDS4, vectorized=True, name="f"))
    assert _same(resumed, full), (
        f"{spec.label}: resumed run differs from the uninterrupted one (fitness {resumed.fitness!r} vs "
        f"{full.fitness!r}, evaluations {resumed.evaluations} vs {full.evaluations})")
    resumed_again = resume(pickle.loads(saved["blob"]), FunctionObjective(f, _BOUNDS4, vectorized=True, name="f"))
    assert _same(resumed_again, full), f"{spec.label}: a second resume from the same checkpoint differs"


def check_evaluation_count(spec: OptimizerSpec) -> None:
    """Reported evaluations equal the rows the objective computed, generation by generation."""
    obj = _Recording(_sphere, _BOUNDS4)
    res = run(spec.make(), obj, budget=900, seed=2)
    sizes = [b.shape[0] for b in obj.batches]
    assert res.evaluations == sum(sizes), f"{spec.label}: reports {res.evaluations} evaluations, the objective computed {sum(sizes)}"
    assert [r.batch for r in res.history] == sizes, f"{spec.label}: history batch sizes differ from the objective's calls"
    cum = np.cumsum(sizes).tolist()
    assert [r.evaluations for r in res.history] == cum, f"{spec.label}: cumulative counts in the history are wrong"
    assert res.generations == len(sizes)


def check_batch_and_objectives(spec: OptimizerSpec) -> None:
    """A batch objective with two objective columns and fixed weights works; batch-capable
    optimisers ask for more than one candidate at a time."""
    w = WeightedSum([0.4, 0.6])
    obj = _Recording(_two_errors, _BOUNDS4, k=2, scalarization=w)
    res = run(spec.make(), obj, budget=700, seed=4)
    assert res.objectives.shape == (2,), f"{spec.label}: result objectives have shape {res.objectives.shape}"
    assert np.isclose(res.fitness, 0.4 * res.objectives[0] + 0.6 * res.objectives[1], rtol=1e-12)
    if spec.cls.batch:
        assert max(b.shape[0] for b in obj.batches) > 1, f"{spec.label}: declares batch=True but asked one candidate at a time"
    best_seen = min(float(w(_two_errors(X)).min()) for X in obj.batches)
    assert res.fitness == best_seen, f"{spec.label}: reported best {res.fitness} is not the best evaluated ({best_seen})"


def check_improves_on_sphere(spec: OptimizerSpec) -> None:
    """On a 4-D shifted sphere with 2,000 evaluations, the best is far below a random point's fitness."""
    res = run(spec.make(), FunctionObjective(_sphere, _BOUNDS4, vectorized=True), budget=2000, seed=8)
    u = np.random.default_rng(0).uniform(-1, 1, size=(4000, 4))
    typical = float(_sphere(u).mean())
    assert res.fitness < 0.1 * typical, f"{spec.label}: best fitness {res.fitness:.4g} after 2000 evaluations; a random point scores {typical:.4g}"
    assert res.fitness <= res.history[0].best_fitness


def check_rejects_bad_values(spec: OptimizerSpec) -> None:
    """NaN, infinite or wrong-shaped objective values are InputErrors naming optimiser and objective."""
    def nan_after(X):
        F = _sphere(X)
        F[-1] = np.nan
        return F

    cases = {
        "NaN": nan_after,
        "wrong shape": lambda X: np.zeros((X.shape[0], 3)),
        "too few rows": lambda X: np.zeros(X.shape[0] - 1) if X.shape[0] > 1 else np.zeros(2),
        "infinite": lambda X: np.full(X.shape[0], np.inf),
    }
    for what, f in cases.items():
        obj = _Recording(f, _BOUNDS4, name=f"bad-objective-{what.replace(' ', '-')}")
        try:
            run(spec.make(), obj, budget=300, seed=0)
        except InputError as exc:
            msg = str(exc)
            assert spec.label in msg and obj.name in msg, f"{spec.label}: the error for {what} values does not name the optimiser and the objective: {msg}"
        else:
            raise AssertionError(f"{spec.label}: {what} objective values were accepted")


def check_adaptive_scalarization(spec: OptimizerSpec) -> None:
    """With ``adaptive_fitness``, weights change, sum to one and the result is scored with the
    final weights; without it, an adaptive scalarisation is refused with a SettingsError."""
    scal = AdaptiveWeightedSum(alpha=0.33)
    obj = _Recording(_two_errors, _BOUNDS4, k=2, scalarization=scal)
    if not spec.cls.adaptive_fitness:
        try:
            run(spec.make(), obj, budget=100, seed=0)
        except SettingsError:
            return
        raise AssertionError(f"{spec.label}: declares adaptive_fitness=False but accepted an adaptive scalarization")
    res = run(spec.make(), obj, budget=1500, seed=6)
    weights = [r.weights for r in res.history]
    assert all(abs(sum(w) - 1.0) < 1e-12 for w in weights), f"{spec.label}: adaptive weights do not sum to one"
    assert len(set(weights)) > 1, f"{spec.label}: the adaptive weights never changed"
    assert np.allclose(scal.weights, [0.33, 0.67]), "the objective's own scalarization was modified"
    w = np.array(res.weights)
    assert res.fitness == float(_weighted_row(res.objectives, w)), f"{spec.label}: result fitness is not its objectives under the final weights"


def check_rescore(spec: OptimizerSpec) -> None:
    """An optimiser that keeps fitnesses (``_stored``) holds, after every generation, exactly the
    fitness of its kept objective rows under the current weights: ``_rescore`` must use its input."""
    if spec.cls._stored is Optimizer._stored or not spec.cls.adaptive_fitness:
        return
    scal = AdaptiveWeightedSum(alpha=0.33)
    seen = {"changed": 0, "checked": 0}
    previous = {}

    def compare(state, record):
        opt = state.optimizer
        stored = opt._stored()
        if stored is None:
            return False
        U, F, fit = (np.asarray(a) for a in stored)
        expected = np.asarray(opt.scalarization(F), dtype=np.float64)
        assert fit.shape == expected.shape and np.allclose(fit, expected, rtol=1e-12, atol=0.0), (
            f"{spec.label}: after generation {record.generation} the kept fitnesses are not the kept objective "
            f"rows under the current weights {record.weights} (largest difference "
            f"{float(np.max(np.abs(fit - expected))) if fit.shape == expected.shape else 'shape ' + str(fit.shape)}); "
            "does _rescore(fitness) store the fitness it is given?")
        if previous.get("w") is not None and previous["w"] != record.weights:
            seen["changed"] += 1
        previous["w"] = record.weights
        seen["checked"] += 1
        return False

    obj = _Recording(_two_errors, _BOUNDS4, k=2, scalarization=scal)
    run(spec.make(), obj, budget=1500, seed=7, callbacks=[compare])
    assert seen["checked"] > 1 and seen["changed"] > 0, (
        f"{spec.label}: keeps fitnesses and takes adaptive weights, but in 1,500 evaluations the weights "
        f"changed {seen['changed']} times over {seen['checked']} generations; the check could not run")


def check_records(spec: OptimizerSpec) -> None:
    """Every generation record holds normalised ``info`` and each objective's best so far
    (``best_each``), and goes through respfit fit's record and progress code into JSON."""
    names = DEFORMED
    obj = _Recording(_two_errors, _BOUNDS4, k=2, scalarization=WeightedSum([0.33, 0.67]))
    res = run(spec.make(), obj, budget=600, seed=9)
    running = None
    for record, X in zip(res.history, obj.batches):
        assert normalise_info(record.info, owner=spec.label) == record.info, f"{spec.label}: record info is not normalised"
        F = _two_errors(X)
        running = F.min(axis=0) if running is None else np.minimum(running, F.min(axis=0))
        assert record.best_each == tuple(running.tolist()), (
            f"{spec.label}: generation {record.generation}: best_each {record.best_each} differs from each "
            f"objective's lowest value so far {running.tolist()}")
        text = json.dumps(record.to_dict(), allow_nan=False)
        assert json.loads(text)["info"] == record.info
        entry = history_entry(record, names)  # what respfit fit writes for the generation
        assert json.loads(json.dumps(entry, allow_nan=False))["info"] == record.info
        line = progress_text(record, names)   # and its progress line
        assert isinstance(line, str) and line.strip(), f"{spec.label}: empty progress line"
    json.dumps(res.to_dict(), allow_nan=False)


def _dominates(a, b) -> bool:
    return bool(np.all(a <= b) and np.any(a < b))


def check_front(spec: OptimizerSpec) -> None:
    """A multi-objective optimiser reports a non-empty, mutually non-dominated front of evaluated
    points (rows as the objective gave them); the compromise is no worse than any member under
    the weights; a single-objective one reports no front."""
    w = WeightedSum([0.33, 0.67])
    obj = _Recording(_two_errors, _BOUNDS4, k=2, scalarization=w)
    res = run(spec.make(), obj, budget=1000, seed=13)
    if not spec.cls.multi_objective:
        assert res.front is None, f"{spec.label}: declares multi_objective=False but reported a front"
        return
    assert res.front, f"{spec.label}: declares multi_objective=True but reported no front"
    assert res.compromise_rule, f"{spec.label}: a multi-objective result states no compromise rule"
    seen = np.concatenate(obj.batches)
    rows = np.array([f for _, f in res.front])
    for i, (x, f) in enumerate(res.front):
        assert np.any(np.all(seen == x, axis=1)), f"{spec.label}: front member {i} was never evaluated"
        assert np.array_equal(_two_errors(x[None, :])[0], f), f"{spec.label}: front member {i} has the wrong objective row"
        for j in range(len(rows)):
            assert not _dominates(rows[j], f), f"{spec.label}: front member {j} dominates member {i}"
    assert any(np.array_equal(x, res.x) for x, _ in res.front), f"{spec.label}: the compromise is not a front member"
    assert res.fitness == float(w(rows).min()), f"{spec.label}: a front member has a lower weighted fitness than the compromise"


def _weighted_row(row, w):
    out = row[0] * w[0]
    for j in range(1, w.size):
        out += row[j] * w[j]
    return out


CHECKS: dict[str, Callable[[OptimizerSpec], None]] = {
    "protocol": check_protocol,
    "respects_bounds": check_respects_bounds,
    "budget": check_budget,
    "reproducible": check_reproducible,
    "pickle_resume": check_pickle_resume,
    "evaluation_count": check_evaluation_count,
    "batch_and_objectives": check_batch_and_objectives,
    "improves_on_sphere": check_improves_on_sphere,
    "rejects_bad_values": check_rejects_bad_values,
    "adaptive_scalarization": check_adaptive_scalarization,
    "rescore": check_rescore,
    "records": check_records,
    "front": check_front,
}


def check_optimizer(optimizer, settings: dict | None = None) -> None:
    """Run every check of :data:`CHECKS` on one optimiser (a name, a class, or (either, settings))."""
    spec = OptimizerSpec(optimizer, settings)
    for check in CHECKS.values():
        check(spec)


class _Check:
    def __init__(self, name: str, func):
        self.name, self.func = name, func
        self.__doc__ = func.__doc__

    def __call__(self, spec):
        return self.func(spec if isinstance(spec, OptimizerSpec) else OptimizerSpec(spec))

    def __repr__(self) -> str:
        return self.name


def parametrize_with_checks(optimizers):
    """A ``pytest.mark.parametrize`` over (optimizer, check) pairs, one test case each.

    optimizers : registered names, Optimizer classes, or (name_or_class, settings) pairs.
    The decorated test receives ``optimizer`` (an :class:`OptimizerSpec`) and
    ``check`` (call it with the optimizer).
    """
    import pytest

    params, ids = [], []
    for item in optimizers:
        spec = OptimizerSpec(item)
        for name, func in CHECKS.items():
            params.append((spec, _Check(name, func)))
            ids.append(f"{spec!r}-{name}")
    return pytest.mark.parametrize(("optimizer", "check"), params, ids=ids)
