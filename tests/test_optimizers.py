"""The optimiser layer: settings, the adaptive EA's operators (docs/method.md section 6), the
adaptive fitness (section 5), the driver's budget, stopping rules and checkpoints,
errors, and that the conformance suite itself catches broken optimisers."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import scipy.optimize
import scipy.stats

from respfit.errors import InputError, SettingsError
from respfit.optimizers import (
    AdaptiveWeightedSum,
    Checkpoint,
    FunctionObjective,
    Optimizer,
    OptimizerError,
    Setting,
    Stagnation,
    WeightedSum,
    get_optimizer,
    load_checkpoint,
    optimize,
    plain_fitness,
    resume,
    run,
)
from respfit.optimizers.evolutionary import AdaptiveEA, BasicGA, stress_sigma, truncated_normal
from respfit import testing


def sphere(X):
    return ((X - 0.3) ** 2).sum(axis=1)


def two_errors(X):
    """Two non-negative errors with different optima and scales (diaphragm, liver)."""
    d = np.sqrt(((X - 0.5) ** 2).sum(axis=1)) * 4.0 + 0.05
    liver = np.sqrt(((X + 0.5) ** 2).sum(axis=1)) + 0.2
    return np.stack([d, liver], axis=1)


B15 = [(-5.0, 5.0)] * 15


# ----------------------------------------------------------------------------- settings


def test_unknown_setting_lists_the_valid_names_and_suggests_one():
    with pytest.raises(SettingsError) as err:
        get_optimizer("adaptive-ea", popsize=10)
    msg = str(err.value)
    assert "'popsize'" in msg and "did you mean 'population_size'" in msg
    for s in AdaptiveEA.settings_table:
        assert s.name in msg


@pytest.mark.parametrize("settings, words", [
    ({"population_size": 1}, ["population_size=1", "[2, inf)"]),
    ({"sigma_max": -0.1}, ["sigma_max=-0.1", "(0, inf)"]),
    ({"population_size": True}, ["not an integer"]),
    ({"elitism": 1.0}, ["elitism=1.0", "[0, 1)"]),
    ({"mutation": 0.6}, ["add up to 1"]),
    ({"sigma_min": 0.3}, ["sigma_min=0.3 exceeds sigma_max=0.2"]),
    ({"fit_min": 2.0, "fit_max": 1.0}, ["fit_min=2 must be below fit_max=1"]),
    ({"tournament_size": 300}, ["exceeds population_size=200"]),
])
def test_bad_settings_are_errors_that_name_them(settings, words):
    with pytest.raises(SettingsError) as err:
        get_optimizer("adaptive-ea", **settings)
    for w in words:
        assert w in str(err.value)


def test_setting_types_convert_and_check():
    s = Setting("n", int, 3, "count", low=1)
    assert s.check(np.int64(4), owner="x") == 4 and isinstance(s.check(4.0, owner="x"), int)
    with pytest.raises(SettingsError):
        s.check(4.5, owner="x")
    f = Setting("r", float, 0.5, "rate", low=0.0, high=1.0, high_open=True)
    assert f.check(0, owner="x") == 0.0 and isinstance(f.check(0, owner="x"), float)
    with pytest.raises(SettingsError):
        f.check(1.0, owner="x")
    with pytest.raises(SettingsError):
        f.check(float("nan"), owner="x")
    c = Setting("start", str, "center", "where", choices=("center", "random"))
    with pytest.raises(SettingsError, match=r"\{center, random\}"):
        c.check("middle", owner="x")


def test_every_method_table_setting_is_overridable_and_has_its_effect():
    opt = AdaptiveEA(population_size=50, tournament_size=4, elitism=0.1, mutation=0.5, crossover=0.3,
                     new_blood=0.1, sigma_min=0.01, sigma_max=0.1)
    res = run(opt, FunctionObjective(sphere, B15, vectorized=True), budget=500, seed=0)
    assert [r.batch for r in res.history][:3] == [50, 45, 45]  # 10% of 50 kept unchanged
    assert res.history[1].info["tournament_size"] == 4
    sig = res.history[1].info["sigma"]
    assert 0.01 <= sig["min"] <= sig["max"] <= 0.1
    ops = res.history[1].info["operators"]
    assert ops["elitism"] == 5 and ops["mutation"] + ops["crossover"] + ops["new_blood"] == 45


# ----------------------------------------------------------------------------- sigma ramp


def test_sigma_ramp_hits_the_limits_at_the_thresholds_and_is_continuous_and_monotone():
    kw = dict(fit_min=2.0, fit_max=6.0, sigma_min=0.001, sigma_max=0.2)
    assert stress_sigma(2.0, **kw) == 0.001 and stress_sigma(6.0, **kw) == 0.2
    assert stress_sigma(-100.0, **kw) == 0.001 and stress_sigma(1e9, **kw) == 0.2
    assert stress_sigma(4.0, **kw) == pytest.approx((0.001 + 0.2) / 2, rel=1e-12)
    f = np.linspace(0.0, 8.0, 200_001)
    s = stress_sigma(f, **kw)
    assert np.all(np.diff(s) >= 0)
    # Lipschitz bound of the cosine ramp: (sigma_max - sigma_min) * pi / 2 / (fit_max - fit_min)
    assert np.max(np.abs(np.diff(s))) <= (0.2 - 0.001) * math.pi / 2 / 4.0 * (f[1] - f[0]) * (1 + 1e-9)
    # not the printed equation (5) of the source, which gives sigma_max at fit_min
    assert stress_sigma(2.0 + 1e-9, **kw) < 0.01


def test_the_ea_mutates_with_the_ramp_of_its_parents_fitness():
    ea = AdaptiveEA(population_size=100, fit_min=-2.0, fit_max=-1.0, mutation=0.99, crossover=0.0, elitism=0.0,
                    new_blood=0.01)
    # every fitness is above fit_max: every mutation uses sigma_max
    res = run(ea, FunctionObjective(sphere, B15, vectorized=True), budget=400, seed=1)
    for rec in res.history[1:]:
        assert rec.info["sigma"]["min"] == rec.info["sigma"]["max"] == 0.2
    ga = BasicGA(sigma=0.07)
    res = run(ga, FunctionObjective(sphere, B15, vectorized=True), budget=600, seed=1)
    assert all(r.info["sigma"]["min"] == r.info["sigma"]["max"] == 0.07 for r in res.history[1:])


def test_truncated_normal_matches_scipy_truncnorm():
    rng = np.random.default_rng(0)
    for sigma in (0.05, 0.2, 1.0, 5.0):
        k = truncated_normal(rng, np.full(4000, sigma), (4000, 3)).ravel()
        assert k.min() >= -1.0 and k.max() <= 1.0
        ref = scipy.stats.truncnorm(-1 / sigma, 1 / sigma, scale=sigma)
        assert scipy.stats.kstest(k, ref.cdf).pvalue > 1e-3
        assert k.std() == pytest.approx(ref.std(), rel=0.03)


# ----------------------------------------------------------------------------- operators


def test_operator_mix_over_many_generations_is_9_55_35_1_percent():
    res = optimize(lambda X: np.sin(X).sum(axis=1), B15, "adaptive-ea", budget=200 + 182 * 150, seed=3,
                   vectorized=True, stagnation_generations=0)
    totals = dict.fromkeys(("elitism", "mutation", "crossover", "new_blood"), 0)
    for rec in res.history[1:]:
        for k in totals:
            totals[k] += rec.info["operators"][k]
    n = sum(totals.values())
    assert n == 200 * 150
    frac = {k: v / n for k, v in totals.items()}
    assert frac["elitism"] == 0.09
    assert frac["mutation"] == pytest.approx(0.55, abs=0.012)
    assert frac["crossover"] == pytest.approx(0.35, abs=0.012)
    assert frac["new_blood"] == pytest.approx(0.01, abs=0.003)


def test_tournament_size_is_5_percent_of_the_population():
    for n, t in ((200, 10), (100, 5), (40, 2), (10, 1)):
        ea = AdaptiveEA(population_size=n).setup([(0, 1)] * 3, rng=np.random.default_rng(0))
        assert ea.tournament_size == t
    assert AdaptiveEA(tournament_size=7).setup([(0, 1)], rng=np.random.default_rng(0)).tournament_size == 7


@pytest.mark.parametrize("n, t", [(200, 10), (20, 10), (50, 2)])  # rejection and partial-sort paths
def test_tournament_winner_is_the_best_of_t_distinct_individuals(n, t):
    ea = AdaptiveEA(population_size=n, tournament_size=t).setup([(0, 1)] * 2, rng=np.random.default_rng(5))
    ea._fit = np.random.default_rng(1).permutation(n).astype(float)  # fitness = rank
    ranks = ea._fit[ea._tournament(40_000)]
    # minimum of t distinct draws from ranks 0..n-1: P(min >= r) = C(n - r, t) / C(n, t)
    surv = np.array([math.comb(n - x, t) for x in range(n)]) / math.comb(n, t)
    assert ranks.mean() == pytest.approx(surv[1:].sum(), abs=0.03 * n / t)
    assert ranks.max() <= n - t  # at least t - 1 others are worse
    probe = [1, n // 10, n // 4]
    assert np.array([(ranks >= x).mean() for x in probe]) == pytest.approx(surv[probe], abs=0.01)


def test_elites_are_copied_unchanged_and_mutants_stay_within_half_a_range():
    ea = AdaptiveEA(population_size=100).setup([(0.0, 1.0)] * 4, rng=np.random.default_rng(2))
    X = ea.ask()
    ea.tell(X, sphere(X)[:, None])
    X0, F0, fit0 = ea.population
    best = np.argsort(fit0, kind="stable")[:9]
    X1 = ea.ask()
    ea.tell(X1, sphere(X1)[:, None])
    Xn, Fn, _ = ea.population
    assert np.array_equal(Xn[:9], X0[best]) and np.array_equal(Fn[:9], F0[best])
    assert X1.shape == (91, 4) and np.all((X1 >= 0) & (X1 <= 1))


# ----------------------------------------------------------------------------- adaptive fitness


def test_scalarizations():
    F = np.array([[1.0, 2.0], [3.0, 0.5]])
    assert np.array_equal(plain_fitness()(F), 0.33 * F[:, 0] + (1 - 0.33) * F[:, 1])
    assert WeightedSum([0.2, 0.8])(F).tolist() == [0.2 * 1 + 0.8 * 2, 0.2 * 3 + 0.8 * 0.5]
    a = AdaptiveWeightedSum(alpha=0.33)
    assert np.allclose(a.weights, [0.33, 0.67])  # generation 0: plain fitness
    w = a.weights_for([2.0, 0.5])
    raw = np.array([0.33 / 2.0, 0.67 / 0.5])
    assert np.allclose(w, raw / raw.sum()) and w.sum() == pytest.approx(1.0, abs=1e-15)
    assert a.end_generation(F, a(F)) is True  # best row is [3, 0.5] under the plain weights
    raw = np.array([0.33 / 3.0, 0.67 / 0.5])
    assert np.allclose(a.weights, raw / raw.sum(), rtol=1e-14, atol=0)
    assert np.all(np.isfinite(a.weights_for([0.0, 1.0])))  # perfect organ: floored, finite
    with pytest.raises(InputError, match="negative"):
        a.weights_for([-1.0, 1.0])
    with pytest.raises(SettingsError):
        AdaptiveWeightedSum(alpha=1.5)
    with pytest.raises(SettingsError):
        WeightedSum([0.0, 0.0])
    with pytest.raises(InputError, match=r"\(n, 2\)"):
        a(np.zeros((3, 3)))


def test_adaptive_ea_recomputes_stored_fitness_from_the_previous_best_after_each_generation():
    scal = AdaptiveWeightedSum(alpha=0.33)
    ea = AdaptiveEA(population_size=60).setup([(-1, 1)] * 5, rng=np.random.default_rng(4), n_objectives=2,
                                              scalarization=scal)
    assert ea.scalarization is not scal  # the optimiser keeps its own copy
    prev_w = None
    for g in range(8):
        w_before = ea.scalarization.weights
        if g == 0:
            assert np.allclose(w_before, [0.33, 0.67])  # plain fitness in generation 0
        X = ea.ask()
        ea.tell(X, two_errors(X))
        _, F, fit = ea.population
        # the weights now come from the best of the kept population under the previous weights
        best_prev = np.argmin(WeightedSum(w_before)(F))
        expected = np.array([0.33, 1 - 0.33]) / F[best_prev]
        assert np.allclose(ea.scalarization.weights, expected / expected.sum(), rtol=1e-14, atol=0)
        # every stored fitness is recomputed from the stored per-organ errors
        assert np.array_equal(fit, ea.scalarization(F))
        assert ea.best.fitness == fit.min()
        prev_w = ea.scalarization.weights
    assert not np.allclose(prev_w, [0.33, 0.67])
    assert np.allclose(scal.weights, [0.33, 0.67])  # the caller's object is untouched


def test_baselines_refuse_adaptive_weights_and_take_evolved_ones():
    adaptive = optimize(two_errors, [(-1, 1)] * 4, "adaptive-ea", budget=1500, seed=0, vectorized=True,
                        n_objectives=2, scalarization=AdaptiveWeightedSum())
    for name in ("basic-ga", "random-search", "nelder-mead", "powell"):
        with pytest.raises(SettingsError, match="fixed weights|plain"):
            optimize(two_errors, [(-1, 1)] * 4, name, budget=100, seed=0, vectorized=True, n_objectives=2,
                     scalarization=AdaptiveWeightedSum())
        res = optimize(two_errors, [(-1, 1)] * 4, name, budget=adaptive.evaluations, seed=0, vectorized=True,
                       n_objectives=2, scalarization=WeightedSum(adaptive.weights))
        assert res.weights == adaptive.weights
        assert res.evaluations <= adaptive.evaluations


# ----------------------------------------------------------------------------- driver


class _Crash(Exception):
    pass


def test_checkpoint_file_resumes_a_crashed_run_bit_identically(tmp_path):
    obj = FunctionObjective(two_errors, [(-1, 1)] * 6, vectorized=True, n_objectives=2,
                            scalarization=AdaptiveWeightedSum(), name="two-organs")
    full = run(AdaptiveEA(population_size=80), obj, budget=3000, seed=9)

    calls = {"n": 0}

    def crashing(X):
        calls["n"] += 1
        if calls["n"] == 7:
            raise _Crash("power cut")
        return two_errors(X)

    bad = FunctionObjective(crashing, [(-1, 1)] * 6, vectorized=True, n_objectives=2,
                            scalarization=AdaptiveWeightedSum(), name="two-organs")
    path = tmp_path / "run.ckpt"
    with pytest.raises(_Crash):
        run(AdaptiveEA(population_size=80), bad, budget=3000, seed=9, callbacks=[Checkpoint(path)])
    state = load_checkpoint(path)
    assert len(state.history) == 6 and state.evaluations == 80 + 5 * 73
    resumed = resume(path, obj)
    assert np.array_equal(resumed.x, full.x) and resumed.fitness == full.fitness
    assert resumed.history == full.history and resumed.weights == full.weights
    assert resumed.evaluations == full.evaluations and resumed.stop_reason == full.stop_reason
    with pytest.raises(InputError, match="checkpoint was made with objective 'two-organs'"):
        resume(path, FunctionObjective(two_errors, [(-1, 1)] * 6, vectorized=True, n_objectives=2,
                                       scalarization=AdaptiveWeightedSum(), name="other"))


def test_checkpoint_interval_keeps_the_first_and_resumes_from_an_older_one(tmp_path):
    obj = FunctionObjective(two_errors, [(-1, 1)] * 6, vectorized=True, n_objectives=2,
                            scalarization=AdaptiveWeightedSum(), name="two-organs")
    full = run(AdaptiveEA(population_size=80), obj, budget=3000, seed=9)
    path = tmp_path / "run.ckpt"
    writes = []
    throttled = Checkpoint(path, min_interval_s=3600.0)

    def counting(state, record):
        before = path.stat().st_mtime_ns if path.exists() else None
        throttled(state, record)
        writes.append(path.stat().st_mtime_ns != before)

    run(AdaptiveEA(population_size=80), obj, budget=3000, seed=9, callbacks=[counting, lambda s, r: r.generation == 8])
    assert writes[0] and not any(writes[1:])  # only the first generation within the interval
    state = load_checkpoint(path)
    assert len(state.history) == 1
    resumed = resume(path, obj)  # seven generations behind the stop: replays them
    assert np.array_equal(resumed.x, full.x) and resumed.history == full.history


def test_scipy_methods_resume_from_a_checkpoint_by_replay(tmp_path):
    rosen = lambda X: scipy.optimize.rosen(X.T)  # noqa: E731
    for name in ("nelder-mead", "powell"):
        obj = FunctionObjective(rosen, [(-2, 2)] * 8, vectorized=True, name="rosen")
        tight = dict(xtol=1e-12, ftol=1e-14)
        full = run(get_optimizer(name, **tight), obj, budget=1500, seed=0)
        assert full.evaluations > 400
        path = tmp_path / f"{name}.ckpt"
        part = run(get_optimizer(name, **tight), obj, budget=1500, seed=0,
                   callbacks=[Checkpoint(path, every=200), lambda s, r: r.generation == 400])
        assert part.stop_reason == "callback" and load_checkpoint(path).evaluations == 400
        resumed = resume(path, obj)
        assert resumed.history == full.history and np.array_equal(resumed.x, full.x)
        assert resumed.stop_reason == full.stop_reason


@pytest.mark.parametrize("budget", [1, 7, 199, 200, 201, 383, 384])
def test_budget_is_never_exceeded_and_the_last_generation_is_cut(budget):
    calls = []
    res = optimize(lambda X: calls.append(len(X)) or sphere(X), B15, "adaptive-ea", budget=budget, seed=0,
                   vectorized=True)
    assert sum(calls) == res.evaluations == budget and res.stop_reason == "budget"
    assert all(c <= 200 for c in calls)


def test_stopping_rules():
    obj = FunctionObjective(sphere, B15, vectorized=True)
    res = run(AdaptiveEA(stagnation_generations=0), obj, budget=50_000, seed=0, target=1e-2)
    assert res.stop_reason == "target" and res.fitness <= 1e-2 and res.history[-2].best_fitness > 1e-2
    res = run(AdaptiveEA(), obj, budget=50_000, seed=0, max_generations=4)
    assert res.stop_reason == "max_generations" and res.generations == 4 and res.evaluations == 200 + 3 * 182
    flat = FunctionObjective(lambda X: np.ones(len(X)), B15, vectorized=True)
    res = run(AdaptiveEA(stagnation_generations=5), flat, budget=50_000, seed=0)
    assert res.stop_reason.startswith("stagnation") and res.generations == 6
    res = run(get_optimizer("random-search"), flat, budget=50_000, seed=0, stagnation=Stagnation(3))
    assert res.stop_reason.startswith("stagnation") and res.generations == 4
    res = run(get_optimizer("random-search"), obj, budget=1000, seed=0, callbacks=[lambda s, r: r.generation == 2])
    assert res.stop_reason == "callback" and res.evaluations == 400


def test_history_records_what_the_fit_command_needs():
    res = optimize(two_errors, [(-1, 1)] * 3, "adaptive-ea", budget=800, seed=1, vectorized=True,
                   n_objectives=2, scalarization=AdaptiveWeightedSum())
    rec = res.history[2].to_dict()
    assert set(rec) == {"generation", "evaluations", "batch", "best_fitness", "best_x", "best_objectives",
                        "weights", "info", "best_each"}
    assert len(rec["best_x"]) == 3 and len(rec["best_objectives"]) == 2 and len(rec["weights"]) == 2
    assert set(rec["info"]["sigma"]) == {"min", "mean", "max"}
    best = [r.best_objectives for r in res.history]
    assert all(np.isclose(r.best_fitness, np.dot(r.weights, r.best_objectives)) for r in res.history)
    assert best[-1] == tuple(res.objectives)
    import json

    json.dumps(res.to_dict())


# ----------------------------------------------------------------------------- optimize and errors


def test_optimize_on_a_scalar_function_and_other_forms_of_bounds():
    res = optimize(lambda x: float(((x - 1.0) ** 2).sum()), scipy.optimize.Bounds([-3] * 3, [3] * 3),
                   "adaptive-ea", budget=3000, seed=0)
    assert res.fitness < 1e-3 and np.allclose(res.x, 1.0, atol=0.05)
    res = optimize(lambda x: float(((x - 1.0) ** 2).sum()), [(-3, 3)] * 3, AdaptiveEA, budget=400, seed=0,
                   population_size=20)
    assert res.settings["population_size"] == 20
    with pytest.raises(OptimizerError, match="set them on the instance"):
        optimize(sphere, B15, AdaptiveEA(), budget=10, population_size=3)


@pytest.mark.parametrize("bounds, words", [
    ([(0, 1, 2)], "shape (1, 3)"),
    ([(1, 0)], "lower 1.0 >= upper 0.0"),
    ([(0, np.inf)], "finite"),
    ([], "shape"),
])
def test_bad_bounds_are_clear_errors(bounds, words):
    with pytest.raises(InputError) as err:
        optimize(sphere, bounds, "random-search", budget=10, vectorized=True)
    assert words in str(err.value)


@pytest.mark.parametrize("kwargs, words", [
    ({"seed": -1}, "seed: got -1"), ({"seed": 1.5}, "seed: got 1.5"), ({"seed": [1, 2]}, "seed: got [1, 2]"),
    ({"stagnation": True}, "stagnation: got True"), ({"target": "a"}, "target: got 'a'"),
    ({"max_generations": 0}, "max_generations: expected a whole number >= 1 (or None), got 0"), ({"callbacks": [1]}, "callbacks: got 1"),
])
def test_bad_run_arguments_are_clear_errors(kwargs, words):
    # these reached numpy (or failed mid-run); a list seed ran but was recorded as
    # "generator", so its result could not be reproduced from the record
    with pytest.raises(InputError) as err:
        optimize(sphere, B15, "random-search", budget=10, vectorized=True, **kwargs)
    assert words in str(err.value)


def test_nan_and_wrong_shapes_name_the_optimizer_and_the_objective():
    def nan_row(X):
        F = sphere(X)
        F[3] = np.nan
        return F

    with pytest.raises(InputError) as err:
        optimize(nan_row, B15, "basic-ga", budget=1000, vectorized=True, name="patient-7/exhale")
    msg = str(err.value)
    assert "'patient-7/exhale'" in msg and "'basic-ga'" in msg and "NaN" in msg and "row 3" in msg
    with pytest.raises(InputError) as err:
        optimize(lambda X: np.zeros((len(X), 2)), B15, "powell", budget=1000, vectorized=True, name="f2")
    assert "shape (1, 2)" in str(err.value) and "expected (1, 1)" in str(err.value) and "'powell'" in str(err.value)
    with pytest.raises(InputError, match="no scalarization was given"):
        optimize(two_errors, B15, "adaptive-ea", budget=1000, vectorized=True, n_objectives=2)
    with pytest.raises(InputError, match="returned 2 value"):
        optimize(lambda x: [1.0, 2.0], B15, "random-search", budget=10)
    with pytest.raises(InputError, match="budget"):
        optimize(sphere, B15, "random-search", budget=0, vectorized=True)


def test_ask_tell_misuse_is_reported():
    ea = AdaptiveEA()
    with pytest.raises(OptimizerError, match="before setup"):
        ea.ask()
    ea.setup(B15, rng=np.random.default_rng(0))
    X = ea.ask(max_n=50)
    assert X.shape == (50, 15) and ea.ask() is X  # same pending batch
    with pytest.raises(OptimizerError, match="not the ones"):
        ea.tell(X[:10], np.zeros(10))
    with pytest.raises(ValueError):
        X[0, 0] = 1.0  # read-only
    ea.tell(X, sphere(X))
    assert ea.evaluations == 50 and ea.generation == 1
    with pytest.raises(OptimizerError, match="without a pending"):
        ea.tell(X, sphere(X))
    with pytest.raises(InputError, match="numpy.random.Generator"):
        AdaptiveEA().setup(B15, rng=0)


def test_optimizer_is_picklable_mid_run_and_the_copy_continues_identically():
    ea = AdaptiveEA(population_size=40).setup([(-1, 1)] * 4, rng=np.random.default_rng(3), n_objectives=2,
                                              scalarization=AdaptiveWeightedSum())
    for _ in range(3):
        X = ea.ask()
        ea.tell(X, two_errors(X))
    twin = pickle.loads(pickle.dumps(ea))
    for _ in range(5):
        X, Y = ea.ask(), twin.ask()
        assert np.array_equal(X, Y)
        ea.tell(X, two_errors(X))
        twin.tell(Y, two_errors(Y))
    assert np.array_equal(ea.scalarization.weights, twin.scalarization.weights)
    assert np.array_equal(ea.best.x, twin.best.x) and ea.best.fitness == twin.best.fitness


# ----------------------------------------------------------------------------- the suite can fail


class _GlobalRandom(Optimizer):
    name = "global-random"
    summary = "uses numpy's global random state (wrong)"

    def _ask(self, max_n):
        return np.random.random((min(10, max_n or 10), self.dim))

    def _tell(self, U, F, fitness):
        pass


class _Lazy(Optimizer):
    name = "lazy"
    summary = "always proposes the centre"

    def _ask(self, max_n):
        return np.full((min(10, max_n or 10), self.dim), 0.5)

    def _tell(self, U, F, fitness):
        pass


class _Greedy(_Lazy):
    name = "greedy"
    summary = "ignores the remaining budget"
    deterministic = True

    def _ask(self, max_n):
        return self.rng.random((64, self.dim))


class _Unpicklable(_Lazy):
    name = "unpicklable"
    summary = "keeps a lambda in its state"
    deterministic = True

    def _setup(self):
        self._f = lambda u: u


class _NoTable(_Lazy):
    name = "no-table"
    summary = ""


class _IgnoresRescore(AdaptiveEA):
    name = "ignores-rescore"
    summary = "keeps its stale fitnesses when the weights change (wrong)"

    def _rescore(self, fitness):
        pass


class _FakeFront(_Lazy):
    name = "fake-front"
    summary = "multi-objective, but its front is made up (wrong)"
    multi_objective = True

    def _front(self):
        return np.full((2, self.dim), 0.25), np.array([[1.0, 1.0], [2.0, 2.0]])


class _ArrayInfo(_Lazy):
    name = "array-info"
    summary = "reports an array in info() (wrong)"

    def info(self):
        return {"sigmas": np.ones(3)}


@pytest.mark.parametrize("cls, check", [
    (_GlobalRandom, "reproducible"),
    (_Lazy, "improves_on_sphere"),
    (_Lazy, "reproducible"),
    (_Greedy, "budget"),
    (_Unpicklable, "pickle_resume"),
    (_NoTable, "protocol"),
    (_Lazy, "adaptive_scalarization"),
    (_IgnoresRescore, "rescore"),
    (_FakeFront, "front"),
    (_ArrayInfo, "records"),
])
def test_the_conformance_suite_catches_broken_optimizers(cls, check):
    if cls is _Lazy and check == "adaptive_scalarization":
        cls = type("_LazyAdaptive", (_Lazy,), {"adaptive_fitness": True, "name": "lazy-adaptive"})
    with pytest.raises((AssertionError, OptimizerError, pickle.PicklingError, AttributeError, TypeError)):
        testing.CHECKS[check](testing.OptimizerSpec(cls))


def test_respfit_optimize_is_the_public_entry_point():
    import respfit

    res = respfit.optimize(lambda X: np.abs(X - 0.25).sum(axis=1), [(-1, 1)] * 5, "random-search", budget=300,
                           seed=0, vectorized=True)
    assert res.optimizer == "random-search" and res.evaluations == 300 and res.generations == 2


def test_log_progress_callback_reports_evaluations_and_best(caplog):
    import logging

    from respfit.optimizers import LogProgress

    with caplog.at_level(logging.INFO, logger="respfit.optimizers"):
        optimize(sphere, B15, "random-search", budget=1000, seed=0, vectorized=True,
                 callbacks=[LogProgress(every=2)])
    lines = [r.getMessage() for r in caplog.records if r.name == "respfit.optimizers"]
    assert len(lines) == 2 and lines[0].startswith("random-search gen 2: 400/1000 evaluations (40%)")


def test_scipy_method_pickled_between_ask_and_tell_continues():
    rosen = lambda X: scipy.optimize.rosen(X.T)  # noqa: E731
    a = get_optimizer("nelder-mead").setup([(-2, 2)] * 4, rng=np.random.default_rng(0))
    for _ in range(30):
        X = a.ask()
        a.tell(X, rosen(X))
    X = a.ask()
    b = pickle.loads(pickle.dumps(a))  # worker thread not pickled: rebuilt by replay
    for _ in range(50):
        a.tell(X, rosen(X))
        b.tell(X, rosen(X))
        X, Y = a.ask(), b.ask()
        assert np.array_equal(X, Y)
    a.close()
    b.close()


# ----------------------------------------------------------------------------- info, best_each, front


class _FloatInfo(Optimizer):
    """A plugin in the guide's style whose info() is one float (numpy scalar)."""

    name = "float-info"
    summary = "random steps; info() returns a plain float"

    def _setup(self):
        self._sigma = 0.05

    def _ask(self, max_n):
        self._sigma *= 0.9
        return self.rng.random((min(10, max_n or 10), self.dim))

    def _tell(self, U, F, fitness):
        pass

    def info(self):
        return {"sigma": np.float64(self._sigma), "restarts": np.int64(0), "phase": "search",
                "converged": np.bool_(False), "spare": None, "ranks": {"first": np.int32(3)}}


def test_info_a_plugin_may_give_is_normalised_in_every_record_and_survives_resume():
    import json

    from respfit.optimizers import normalise_info

    obj = FunctionObjective(two_errors, [(-1, 1)] * 3, vectorized=True, n_objectives=2,
                            scalarization=WeightedSum([0.33, 0.67]), name="two")
    saved = {}

    def stop(state, record):
        if record.generation == 2:
            saved["blob"] = pickle.dumps(state)
            return True

    part = run(_FloatInfo(), obj, budget=100, seed=0, callbacks=[stop])
    rec = part.history[0]
    assert rec.info == {"sigma": 0.05 * 0.9, "restarts": 0, "phase": "search", "converged": False, "spare": None,
                        "ranks": {"first": 3}}
    assert type(rec.info["sigma"]) is float and type(rec.info["restarts"]) is int
    assert type(rec.info["converged"]) is bool and type(rec.info["ranks"]["first"]) is int
    resumed = resume(pickle.loads(saved["blob"]), obj)
    full = run(_FloatInfo(), obj, budget=100, seed=0)
    assert resumed.history == full.history
    json.dumps(full.to_dict(), allow_nan=False)
    assert normalise_info({}, owner="x") == {}


@pytest.mark.parametrize("info, words", [
    ({"sigma": np.array([0.1, 0.2])}, ["'sigma'", "ndarray"]),
    ({"sigma": [0.1]}, ["'sigma'", "list"]),
    ({"sigma": float("nan")}, ["'sigma'", "non-finite"]),
    ({"sigma": {"min": float("inf")}}, ["'sigma'", "'min'", "float"]),
    ({"sigma": {"min": True}}, ["'sigma'", "'min'", "bool"]),
    ({"ops": {"mutation": {"count": 3}}}, ["'ops'", "'mutation'", "dict"]),
    ({"ops": {"mutation": "many"}}, ["'ops'", "str"]),
    ({3: 1.0}, ["key 3", "int"]),
    ([("sigma", 1.0)], ["list", "dict"]),
    (None, ["NoneType"]),
])
def test_info_outside_the_contract_is_an_error_naming_key_and_type(info, words):
    from respfit.optimizers import normalise_info

    with pytest.raises(OptimizerError) as err:
        normalise_info(info, owner="my-plugin")
    for w in ["my-plugin", *words]:
        assert w in str(err.value)


def test_info_outside_the_contract_stops_the_run_with_that_error():
    class BadInfo(_FloatInfo):
        name = "bad-info"

        def info(self):
            return {"history": [1.0, 2.0]}

    with pytest.raises(OptimizerError, match="bad-info: info\\(\\) key 'history' has a value of type list"):
        optimize(sphere, B15, BadInfo, budget=50, seed=0, vectorized=True)


def test_best_each_is_each_objectives_best_so_far_and_resumes():
    batches = []

    def rec(X):
        batches.append(np.array(X))
        return two_errors(X)

    obj = FunctionObjective(rec, [(-1, 1)] * 3, vectorized=True, n_objectives=2,
                            scalarization=AdaptiveWeightedSum(), name="rec")
    res = run(AdaptiveEA(population_size=30), obj, budget=600, seed=2)
    running = None
    for record, X in zip(res.history, batches):
        F = two_errors(X)
        running = F.min(axis=0) if running is None else np.minimum(running, F.min(axis=0))
        assert record.best_each == tuple(running)
        assert all(b <= o for b, o in zip(record.best_each, record.best_objectives))
    # the best under the weights is not each organ's best: the columns come from different candidates
    assert res.history[-1].best_each != res.history[-1].best_objectives


class _ArchiveSearch(Optimizer):
    """Random search that keeps the non-dominated archive of the raw objective rows."""

    name = "archive-search"
    summary = "uniform samples; keeps the non-dominated archive"
    multi_objective = True

    def _setup(self):
        self._U = np.zeros((0, self.dim))
        self._F = np.zeros((0, self.n_objectives))

    def _ask(self, max_n):
        return self.rng.random((min(20, max_n or 20), self.dim))

    def _tell(self, U, F, fitness):
        U, F = np.concatenate([self._U, U]), np.concatenate([self._F, F])
        keep = [i for i in range(len(F)) if not any(np.all(F[j] <= F[i]) and np.any(F[j] < F[i])
                                                    for j in range(len(F)))]
        self._U, self._F = U[keep], F[keep]

    def _front(self):
        return self._U, self._F


def test_front_of_a_multi_objective_optimizer_is_in_the_result_and_survives_resume(tmp_path):
    obj = FunctionObjective(two_errors, [(-1, 1)] * 3, vectorized=True, n_objectives=2,
                            scalarization=plain_fitness(0.33), name="two")
    full = run(_ArchiveSearch(), obj, budget=400, seed=4)
    assert full.front and len(full.front) > 3
    assert full.compromise_rule.startswith("the evaluated candidate with the lowest fitness under WeightedSum")
    rows = np.array([f for _, f in full.front])
    for x, f in full.front:
        assert np.array_equal(two_errors(x[None])[0], f)
    assert full.fitness == pytest.approx(float(plain_fitness(0.33)(rows).min()), abs=0)
    ckpt = tmp_path / "run.pkl"
    part = run(_ArchiveSearch(), obj, budget=400, seed=4,
               callbacks=[Checkpoint(ckpt), lambda s, r: r.generation == 7])
    assert part.stop_reason == "callback"
    resumed = resume(load_checkpoint(ckpt), obj)
    assert len(resumed.front) == len(full.front)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(resumed.front, full.front))
    assert resumed.to_dict()["front"] == full.to_dict()["front"]
    testing.check_optimizer(_ArchiveSearch)


def test_single_objective_optimizers_have_no_front():
    res = optimize(sphere, B15, "adaptive-ea", budget=300, seed=0, vectorized=True)
    assert res.front is None and res.compromise_rule is None
    opt = get_optimizer("random-search").setup(B15, rng=np.random.default_rng(0))
    assert opt.front() is None


# ----------------------------------------------------------------------------- flags, SettingsError


def test_capability_flags_for_the_fair_comparison():
    from respfit.optimizers.random_search import RandomSearch
    from respfit.optimizers.scipy_methods import NelderMead, Powell

    assert BasicGA.fair_fitness == "plain" and not BasicGA.equal_evaluations
    assert RandomSearch.equal_evaluations and RandomSearch.fair_fitness == "evolved"
    assert AdaptiveEA.fair_fitness == "evolved" and NelderMead.fair_fitness == Powell.fair_fitness == "evolved"
    assert not (AdaptiveEA.equal_evaluations or NelderMead.equal_evaluations or Powell.equal_evaluations)


def test_settings_error_is_importable_from_respfit_optimizers():
    from respfit import errors
    from respfit.optimizers import SettingsError as FromOptimizers

    assert FromOptimizers is errors.SettingsError
    with pytest.raises(FromOptimizers):
        get_optimizer("adaptive-ea", population_size=-1).validated_settings()


# ----------------------------------------------------------------------------- scipy at its own bounds

# A 2-D quadratic on which scipy's bounded Powell proposes u = -2.8e-17 at its 14th
# evaluation (rounding of x0 + alpha * direction at the bound).
_A = np.array([[1.3040000451301372, 0.9470809631292422], [-0.7037352358069926, -1.2654214710460525]])
_T = np.array([1.1317071082430643, -0.4945229996597038])


def _quad(x):
    return float(((_A @ (x - _T)) ** 2).sum())


def test_scipy_itself_steps_a_rounding_error_past_its_bounds_here():
    seen = []
    scipy.optimize.minimize(lambda u: seen.append(u.min()) or _quad(u), np.full(2, 0.5), method="Powell",
                            bounds=[(0, 1)] * 2, options={"xtol": 1e-4, "ftol": 1e-4})
    assert -1e-15 < min(seen) < 0.0


def test_powell_clips_rounding_at_its_bounds_and_runs_to_convergence():
    seen = []
    res = optimize(lambda x: seen.append(np.array(x)) or _quad(x), [(0.0, 1.0)] * 2, "powell", budget=5000,
                   seed=0)
    assert res.stop_reason.startswith("converged: scipy Powell")
    X = np.array(seen)
    assert X.min() >= 0.0 and X.max() <= 1.0 and np.any(X == 0.0)
    # a resume replays scipy's clipped points bit for bit
    obj = FunctionObjective(_quad, [(0.0, 1.0)] * 2, name="quad")
    saved = {}

    def stop(state, record):
        if record.generation == 20:
            saved["blob"] = pickle.dumps(state)
            return True

    run(get_optimizer("powell"), obj, budget=5000, seed=0, callbacks=[stop])
    resumed = resume(pickle.loads(saved["blob"]), obj)
    assert np.array_equal(resumed.x, res.x) and resumed.history == res.history


def test_a_scipy_proposal_really_outside_the_cube_is_still_refused():
    from respfit.optimizers.scipy_methods import Powell

    class Outside(Powell):
        name = "outside"

        @staticmethod
        def _make_minimize(s, x0, dim):
            def minimize(fun):
                fun(x0)
                fun(np.full(dim, -1e-9))
            return minimize

    with pytest.raises(OptimizerError, match="outside the unit cube.*-1e-09"):
        optimize(lambda x: float((x ** 2).sum()), [(0, 1)] * 3, Outside, budget=10, seed=0)
