"""plugins/respfit-cma: pycma's CMA-ES behind respfit's protocol (skipped unless the
plugin package is installed: pip install ./plugins/respfit-cma)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from respfit.optimizers import FunctionObjective, available_optimizers, get_optimizer, optimize, run

respfit_cma = pytest.importorskip("respfit_cma", reason="plugin not installed: pip install ./plugins/respfit-cma")
cma = pytest.importorskip("cma", reason="pycma is not installed")

from _plugin_runs import killed_and_resumed, objective, same, two_errors  # noqa: E402
from respfit.testing import parametrize_with_checks  # noqa: E402


def test_registered_through_the_entry_point_with_its_capabilities():
    info = {i.name: i for i in available_optimizers(refresh=True)}["cma"]
    assert info.status == "ok" and info.package == "respfit-cma" and info.cls is respfit_cma.CMA
    assert info.capabilities == {"batch": True, "deterministic": False, "multi_objective": False,
                                 "adaptive_fitness": False}
    assert info.fair_comparison == {"fair_fitness": "evolved", "equal_evaluations": False}


@parametrize_with_checks([("cma", {"restarts": 2}), ("cma", {"restart_mode": "bipop", "population_size": 6}),
                          ("cma", {"boundary": "transform"})])
def test_conformance(optimizer, check):
    check(optimizer)


@pytest.mark.parametrize("boundary", ["penalty", "transform"])
def test_the_first_generation_is_pycmas_own_ask_for_the_same_random_stream(boundary):
    d, seed = 5, 3
    opt = get_optimizer("cma", boundary=boundary).setup([(-2.0, 2.0)] * d, rng=np.random.default_rng(seed))
    X = opt.ask()
    rng = np.random.default_rng(seed)
    x0 = rng.random(d)
    from respfit_cma._bounds import BoundPenalty

    handler = cma.BoundTransform if boundary == "transform" else BoundPenalty
    es = cma.CMAEvolutionStrategy(x0, 0.25, {"bounds": [0, 1], "BoundaryHandler": handler, "seed": np.nan,
                                             "verbose": -9, "verb_log": 0,
                                             "randn": lambda *shape: rng.standard_normal(shape)})
    U = np.array(es.ask())
    assert X.shape == (es.sp.popsize, d) == (8, d)
    assert np.array_equal(X, np.clip(-2.0 + U * 4.0, -2.0, 2.0))


def test_a_short_fit_on_a_function_objective():
    res = run(get_optimizer("cma", population_size=10), objective(), budget=1500, seed=0)
    assert res.evaluations <= 1500 and res.front is None
    best_possible = float(WeightedSumCheck.min_on_segment())
    assert res.fitness < best_possible + 1e-3
    assert all(isinstance(r.info["sigma"], float) for r in res.history)
    json.dumps(res.to_dict(), allow_nan=False)


class WeightedSumCheck:
    @staticmethod
    def min_on_segment():
        """0.33 a + 0.67 b is smallest on the segment between the two optima (a line search)."""
        t = np.linspace(0, 1, 20001)[:, None]
        X = 0.3 + t * (-0.4 - 0.3) * np.ones((1, 6))
        F = two_errors(X)
        return (0.33 * F[:, 0] + 0.67 * F[:, 1]).min()


def test_kill_and_resume_gives_the_uninterrupted_result(tmp_path):
    full, resumed = killed_and_resumed(tmp_path, "cma", {"restarts": 3}, budget=1200, seed=7, k=9)
    assert same(full, resumed)


def test_ipop_doubles_the_population_at_each_restart_and_bipop_adds_small_runs():
    f = lambda X: 10 * X.shape[1] + ((X - 1) ** 2 - 10 * np.cos(2 * np.pi * (X - 1))).sum(axis=1)  # noqa: E731
    res = optimize(f, [(-5, 5)] * 4, "cma", budget=8000, seed=1, vectorized=True, restarts=3)
    sizes = {}
    for r in res.history:
        sizes.setdefault(r.info["run"], r.info["popsize"])
    popsize0 = 4 + 3 * np.log(4)  # fmin2 doubles pycma's evaluated default, 8.16, not the 8 it uses
    assert list(sizes.values()) == [int(popsize0 * 2**i) for i in range(len(sizes))] and len(sizes) >= 3
    assert res.stop_reason == "budget" or res.stop_reason.startswith("converged: pycma")
    res = optimize(f, [(-5, 5)] * 4, "cma", budget=8000, seed=1, vectorized=True, restart_mode="bipop")
    regimes = {r.info["regime"] for r in res.history}
    assert {"first", "large", "small"} <= regimes


@pytest.mark.parametrize("tolfun, reached", [(None, 1e-7), (1e-11, 1e-12)])
def test_stops_when_pycma_terminates_and_no_restart_is_left(tolfun, reached):
    """Default tolfun 1e-6, pycma's 1e-11: a run ends once its recent best values span less."""
    settings = {} if tolfun is None else {"tolfun": tolfun}
    res = optimize(lambda X: ((X - 0.1) ** 2).sum(axis=1), [(-1, 1)] * 3, "cma", budget=50_000, seed=0,
                   vectorized=True, restarts=0, **settings)
    assert res.stop_reason.startswith("converged: pycma (tolfun=") and res.evaluations < 50_000
    assert res.fitness < reached


def test_numpy_global_random_state_is_neither_used_nor_disturbed():
    def noisy_global(X):
        np.random.random()  # the objective draws from numpy's global generator
        return ((X - 0.2) ** 2).sum(axis=1)

    np.random.seed(0)
    a = optimize(noisy_global, [(-1, 1)] * 4, "cma", budget=600, seed=5, vectorized=True)
    after_a = np.random.random()
    np.random.seed(123)
    b = optimize(noisy_global, [(-1, 1)] * 4, "cma", budget=600, seed=5, vectorized=True)
    assert np.array_equal(a.x, b.x) and a.history == b.history
    np.random.seed(0)
    for _ in range(a.generations):
        np.random.random()
    assert np.random.random() == after_a  # the run drew nothing else from the global generator


def test_bipop_without_restarts_is_a_settings_error():
    from respfit.errors import SettingsError

    with pytest.raises(SettingsError, match="bipop.*restarts >= 1"):
        get_optimizer("cma", restart_mode="bipop", restarts=0)


def test_penalty_boundary_handling_evaluates_repaired_points_only():
    seen = []
    f = lambda X: seen.append(np.array(X)) or ((X - 1.2) ** 2).sum(axis=1)  # optimum beyond the upper bound  # noqa: E731
    res = optimize(f, [(0, 1)] * 3, "cma", budget=2000, seed=2, vectorized=True, boundary="penalty", sigma0=0.6)
    X = np.concatenate(seen)
    assert X.min() >= 0 and X.max() <= 1 and np.any(X == 1.0)
    assert np.array_equal(res.x, np.ones(3)) and res.fitness == pytest.approx(3 * 0.2**2, rel=1e-12)


def test_respfit_fit_names_it_and_resumes_it(toy_bundle, tmp_path, caplog):
    """`respfit fit --optimizer cma` on the toy bundle: chosen through the registry, given
    the plain weighted sum (it declares no adaptive fitness), its float info() recorded;
    an interrupted fit resumes to the same result."""
    from respfit.fit import FitPlan, fit

    out = tmp_path / "cma.json"
    result = fit(toy_bundle.path, output=out, optimizer=get_optimizer("cma", population_size=6),
                 plan=FitPlan(budget=60, seed=2), workers=1)
    assert result["optimizer"]["name"] == "cma" and result["optimizer"]["capabilities"]["adaptive_fitness"] is False
    (run,) = result["runs"]
    assert run["problem"]["scalarization"]["kind"] == "weighted-sum" and run["front"] is None
    assert all(isinstance(h["info"]["sigma"], float) for h in run["history"])
    assert run["evaluations"] == 60

    from respfit import fit as fit_module

    seen = []

    def stop_after_three(line):
        seen.append(line)
        if len(seen) == 3:
            raise KeyboardInterrupt

    cut = tmp_path / "cut.json"
    defaults = fit_module._Progress.__init__.__defaults__
    fit_module._Progress.__init__.__defaults__ = (0.0, None)  # a progress line every generation
    caplog.set_level("DEBUG", logger="respfit.fit")
    try:
        with pytest.raises(KeyboardInterrupt):
            fit(toy_bundle.path, output=cut, optimizer=get_optimizer("cma", population_size=6),
                plan=FitPlan(budget=60, seed=2), workers=1, progress=stop_after_three)
    finally:
        fit_module._Progress.__init__.__defaults__ = defaults
    # the float info() is in the detailed progress line (respfit -v), with each run's facts
    assert any("sigma" in m and "run_start" in m for m in caplog.messages)
    resumed = fit(toy_bundle.path, output=cut, optimizer=get_optimizer("cma", population_size=6),
                  plan=FitPlan(budget=60, seed=2), if_exists="resume", workers=1)
    assert resumed["runs"][0]["best_vector"] == run["best_vector"]
    assert resumed["runs"][0]["history"] == run["history"]


# -- the run is pycma's fmin2 run ----------------------------------------------------


def on_the_unit_cube(f, d):
    """``f`` (vectorised) as an objective on [0, 1]^d, where respfit's map onto the bounds is the identity."""
    return FunctionObjective(f, [(0.0, 1.0)] * d, vectorized=True)


def _rastrigin_on_the_cube(X):
    Z = 5.0 * (np.atleast_2d(X) - 0.3)
    return 10.0 * Z.shape[1] + (Z**2 - 10.0 * np.cos(2 * np.pi * Z)).sum(axis=1)


@pytest.mark.parametrize("mode, boundary", [("ipop", "penalty"), ("bipop", "penalty"), ("ipop", "transform")])
def test_a_run_evaluates_the_points_fmin2_evaluates_restarts_included(mode, boundary, monkeypatch):
    """On bounds [0, 1]^d (respfit's map is then the identity) and with fmin2 drawing from
    the same generator (its randn option, x0 and, for BIPOP, np.random.uniform), respfit-cma
    evaluates bit for bit the points cma.fmin2 evaluates: the same restarts, populations,
    iteration limits and final means."""
    d, budget, seed = 4, 6000, 3
    seen = []

    def f(X):
        seen.extend(np.array(X))
        return _rastrigin_on_the_cube(X)

    from respfit_cma._bounds import BoundPenalty

    opt = get_optimizer("cma", restart_mode=mode, restarts=6, boundary=boundary, stagnation=0)  # fmin2 has no such rule
    run(opt, on_the_unit_cube(f, d), budget=budget, seed=seed)
    regimes = [r["regime"] for r in opt.runs]
    assert len(regimes) >= 4 and (mode == "ipop" or "small" in regimes)

    rng = np.random.default_rng(seed)
    monkeypatch.setattr(np.random, "uniform", lambda: rng.random())
    theirs = []

    def f_pycma(x):
        theirs.append(np.array(x))
        return float(_rastrigin_on_the_cube(x)[0])

    cma.fmin2(f_pycma, lambda: rng.random(d), 0.25,
              {"bounds": [0, 1], "BoundaryHandler": cma.BoundTransform if boundary == "transform" else BoundPenalty,
               "seed": np.nan, "randn": lambda *shape: rng.standard_normal(shape),
               "tolfun": 1e-6, "maxfevals": budget, "verbose": -9, "verb_log": 0},
              restarts=6, bipop=mode == "bipop")
    assert len(seen) == budget <= len(theirs)
    assert np.array_equal(np.array(seen), np.array(theirs[:budget]))


# -- ill-conditioned functions --------------------------------------------------------


def rotated_ellipsoid(d: int, seed: int = 0):
    """bbob's f10 without its oscillation: sum_i 10^(6 (i-1)/(d-1)) z_i^2, z = R (x - x_opt),
    R a random rotation, x_opt uniform in [-4, 4]^d; its minimum is 0."""
    rng = np.random.default_rng(seed)
    R, _ = np.linalg.qr(rng.standard_normal((d, d)))
    x_opt = rng.uniform(-4, 4, d)
    scales = 10.0 ** (6 * np.arange(d) / (d - 1))

    def f(X):
        Z = (np.atleast_2d(X) - x_opt) @ R.T
        return (scales * Z**2).sum(axis=1)

    return f


def test_pycma_solves_the_rotated_ellipsoid_and_so_does_respfit_cma_within_its_bounds():
    """A condition number of 10^6 in 10-D: pycma's fmin2 (no bounds) reaches 1e-8 in 10,000
    evaluations, and so must respfit-cma within bounds [-5, 5]. With cma.BoundTransform
    (respfit-cma's bound handling before 0.2) seed 14 lets the mean drift beyond the box
    (two coordinates past the transform's invertible range by 5,000 evaluations) and
    crawls, f = 155 after 5,000 and 0.07 after 10,000 evaluations, no termination
    criterion firing; with the penalty it is at 2.4e-9 after 5,000."""
    d, budget = 10, 10_000
    f = rotated_ellipsoid(d)
    es = cma.fmin2(lambda x: float(f(x)[0]), d * [0.0], 2.0,
                   {"seed": 2, "maxfevals": budget, "verbose": -9, "verb_log": 0}, restarts=9)[1]
    assert es.best.f < 1e-8
    for seed in (13, 14):
        res = optimize(f, [(-5, 5)] * d, "cma", budget=budget, seed=seed, vectorized=True)
        assert res.fitness < 1e-8, f"seed {seed}: best {res.fitness:.3g} after {res.evaluations} evaluations"


def test_the_penalty_is_measured_from_the_sampled_point_and_keeps_the_mean_near_the_box():
    """pycma 4's BoundPenalty takes the (already repaired) told point as the unrepaired one,
    so its penalty is 0 and the mean walks off across the flat outside; respfit-cma's
    BoundPenalty measures it from pycma's archive of sampled points."""
    opt = get_optimizer("cma", restarts=0, sigma0=0.5, boundary="penalty")
    penalties = []

    def record(state, rec):
        es = state.optimizer.strategy
        penalties.append(max(es.fit.bndpen))

    f = lambda X: ((X - 1.5) ** 2).sum(axis=1)  # optimum beyond the upper bounds  # noqa: E731
    run(opt, on_the_unit_cube(f, 3), budget=600, seed=4, callbacks=[record])
    assert max(penalties) > 0
    mean = opt.strategy.mean
    assert np.all(mean < 1.1), mean  # pycma's own BoundPenalty: the mean ends beyond 1.5


def test_a_plateau_under_the_penalty_is_a_converged_run_not_pycmas_error():
    """pycma's BoundPenalty raises ValueError ("no feasible solution sampled") when the
    first generations have no fitness spread; here a flat start ends the run as flat."""
    opt = get_optimizer("cma", restarts=1)
    f = lambda X: np.where(X[:, 0] < 2.0, 1.0, 0.0)  # flat over the whole box  # noqa: E731
    res = run(opt, on_the_unit_cube(f, 3), budget=300, seed=0)
    assert res.stop_reason.startswith("converged: pycma (") and len(opt.runs) == 2


# -- restarts on a stagnating fit ------------------------------------------------------


_FIT_LIKE = np.random.default_rng(0)
_FIT_LIKE_AT, _FIT_LIKE_WEIGHTS = _FIT_LIKE.uniform(0.2, 0.8, 15), 10 ** _FIT_LIKE.uniform(0, 2, 15)


def fit_like(X):
    """Like a fit's E_RMS near its best (15 parameters): kinked in eight coordinates,
    stepped in two (a hard set), flat in five; its minimum is 1 plus the steps' offset."""
    a, w = _FIT_LIKE_AT, _FIT_LIKE_WEIGHTS
    return (1.0 + (w[:8] * np.abs(X[:, :8] - a[:8])).sum(axis=1)
            + np.abs(np.round(X[:, 8:10] * 50) / 50 - a[8:10]).sum(axis=1))


def test_a_stagnating_fit_like_objective_restarts_and_each_run_is_recorded():
    """With pycma's tolfun (1e-11) the first run refines this landscape for 8,149 of 20,000
    evaluations and the second never ends; with 1e-6 two runs end within the budget and
    a third starts. Each run's regime, population, start, evaluations, best and stop
    are in ``runs`` and in the generations' info."""
    opt = get_optimizer("cma")
    res = run(opt, on_the_unit_cube(fit_like, 15), budget=20_000, seed=0)
    runs = opt.runs
    ended = [r for r in runs if r["stop"] is not None]
    assert len(ended) >= 2 and all("tolfun" in r["stop"] for r in ended), runs
    assert [r["popsize"] for r in runs] == [int(12.124 * 2**i) for i in range(len(runs))]
    assert [r["regime"] for r in runs] == ["first"] + ["large"] * (len(runs) - 1)
    assert runs[0]["start_evaluation"] == 0
    for before, after in zip(runs, runs[1:]):
        assert after["start_evaluation"] == before["start_evaluation"] + before["evaluations"]
    assert sum(r["evaluations"] for r in runs) == res.evaluations
    assert min(r["best"] for r in runs) == res.fitness
    for rec in res.history:
        r = runs[rec.info["run"]]
        assert rec.info["run_start"] == r["start_evaluation"] and rec.info["regime"] == r["regime"]
        assert rec.info["previous_stop"] == (runs[rec.info["run"] - 1]["stop"] if rec.info["run"] else None)
    assert res.history[-1].info["run_best"] == runs[-1]["best"]


def test_a_run_whose_best_stops_improving_ends_after_stagnation_generations():
    """A rugged objective: the population's fitness keeps its spread (tolfun never fires),
    the run's best only rarely improves; ``stagnation`` generations after the last
    improvement (by more than tolfun) the run ends and the next starts."""
    w = np.random.default_rng(5).standard_normal(5)
    f = lambda X: 1.0 + np.abs(np.sin(400.0 * X @ w))  # noqa: E731
    opt = get_optimizer("cma", stagnation=40)
    res = run(opt, on_the_unit_cube(f, 5), budget=3000, seed=0)
    runs = [r for r in opt.runs if r["stop"] == "stagnation=40"]
    assert len(runs) >= 2
    for r in runs:
        gens = [rec for rec in res.history if rec.info["run_start"] == r["start_evaluation"] and rec.batch > 1]
        bests = np.array([rec.info["run_best"] for rec in gens])
        improved = [i for i in range(1, len(bests)) if bests[i] < bests[:i].min() - 1e-6]
        assert len(gens) - 1 - (improved[-1] if improved else 0) == 40


def test_a_stepped_objective_ends_the_run_on_flat_fitness():
    """Piecewise constant everywhere: the population lands on one step, pycma's
    tolflatfitness ends the run, and the next one starts with twice the population."""
    f = lambda X: (np.floor(X * 8) / 8 - 0.5).__abs__().sum(axis=1)  # noqa: E731
    opt = get_optimizer("cma", restarts=2)
    res = run(opt, on_the_unit_cube(f, 5), budget=5000, seed=1)
    runs = opt.runs
    assert len(runs) == 3 and res.stop_reason.startswith("converged: pycma (")
    assert any("tolflatfitness" in r["stop"] for r in runs), runs


def test_kill_and_resume_across_a_restart_gives_the_uninterrupted_result(tmp_path):
    """Killed while the ended run's final mean waits to be evaluated."""
    res = run(get_optimizer("cma", restarts=3), objective(), budget=2500, seed=7)
    k = next(r.generation for r in res.history if r.batch == 1) - 1  # the generation before a final mean
    full, resumed = killed_and_resumed(tmp_path, "cma", {"restarts": 3}, budget=2500, seed=7, k=k)
    assert same(full, resumed) and {r.info["run"] for r in full.history} == {0, 1}
