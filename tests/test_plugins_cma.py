"""plugins/respfit-cma: pycma's CMA-ES behind respfit's protocol (skipped unless the
plugin package is installed: pip install ./plugins/respfit-cma)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from respfit.optimizers import available_optimizers, get_optimizer, optimize, run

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


@parametrize_with_checks([("cma", {"restarts": 2}), ("cma", {"restart_mode": "bipop", "population_size": 6})])
def test_conformance(optimizer, check):
    check(optimizer)


def test_the_first_generation_is_pycmas_own_ask_for_the_same_random_stream():
    d, seed = 5, 3
    opt = get_optimizer("cma").setup([(-2.0, 2.0)] * d, rng=np.random.default_rng(seed))
    X = opt.ask()
    rng = np.random.default_rng(seed)
    x0 = rng.random(d)
    es = cma.CMAEvolutionStrategy(x0, 0.25, {"bounds": [0, 1], "seed": np.nan, "verbose": -9, "verb_log": 0,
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
    assert list(sizes.values()) == [8 * 2**i for i in range(len(sizes))] and len(sizes) >= 3
    assert res.stop_reason == "budget" or res.stop_reason.startswith("converged: pycma")
    res = optimize(f, [(-5, 5)] * 4, "cma", budget=8000, seed=1, vectorized=True, restart_mode="bipop")
    regimes = {r.info["regime"] for r in res.history}
    assert {"first", "large", "small"} <= regimes


def test_stops_when_pycma_terminates_and_no_restart_is_left():
    res = optimize(lambda X: ((X - 0.1) ** 2).sum(axis=1), [(-1, 1)] * 3, "cma", budget=50_000, seed=0,
                   vectorized=True, restarts=0)
    assert res.stop_reason.startswith("converged: pycma (") and res.evaluations < 50_000
    assert res.fitness < 1e-10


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


def test_respfit_fit_names_it_and_resumes_it(toy_bundle, tmp_path):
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
    try:
        with pytest.raises(KeyboardInterrupt):
            fit(toy_bundle.path, output=cut, optimizer=get_optimizer("cma", population_size=6),
                plan=FitPlan(budget=60, seed=2), workers=1, progress=stop_after_three)
    finally:
        fit_module._Progress.__init__.__defaults__ = defaults
    assert "sigma" in seen[-1]  # the float info() is in the progress line
    resumed = fit(toy_bundle.path, output=cut, optimizer=get_optimizer("cma", population_size=6),
                  plan=FitPlan(budget=60, seed=2), if_exists="resume", workers=1)
    assert resumed["runs"][0]["best_vector"] == run["best_vector"]
    assert resumed["runs"][0]["history"] == run["history"]
