"""plugins/respfit-pymoo: pymoo's NSGA-II behind respfit's protocol, multi-objective
(skipped unless the plugin package is installed: pip install ./plugins/respfit-pymoo)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from respfit.optimizers import available_optimizers, get_optimizer, run

respfit_pymoo = pytest.importorskip("respfit_pymoo", reason="plugin not installed: pip install ./plugins/respfit-pymoo")
pytest.importorskip("pymoo", reason="pymoo is not installed")

from _plugin_runs import killed_and_resumed, objective, same, two_errors  # noqa: E402
from respfit.testing import parametrize_with_checks  # noqa: E402


def _dominated(F):
    return np.array([any(np.all(F[j] <= F[i]) and np.any(F[j] < F[i]) for j in range(len(F))) for i in range(len(F))])


def test_registered_through_the_entry_point_with_its_capabilities():
    info = {i.name: i for i in available_optimizers(refresh=True)}["nsga2"]
    assert info.status == "ok" and info.package == "respfit-pymoo" and info.cls is respfit_pymoo.NSGA2
    assert info.capabilities == {"batch": True, "deterministic": False, "multi_objective": True,
                                 "adaptive_fitness": False}
    assert "raw objective rows" in info.default_fitness["fitness"]


@parametrize_with_checks([("nsga2", {"population_size": 40, "offspring": 10})])
def test_conformance(optimizer, check):
    check(optimizer)


def test_a_short_fit_searches_the_raw_objectives_and_reports_front_and_compromise():
    seen = []
    obj = objective()
    f = obj.func
    obj.func = lambda X: seen.append(np.array(X)) or f(X)
    res = run(get_optimizer("nsga2", population_size=40), obj, budget=2000, seed=0)
    assert res.evaluations == 2000 and res.stop_reason == "budget"
    F = np.array([row for _, row in res.front])
    assert len(F) >= 20 and not _dominated(F).any()
    # the front spreads between the two optima instead of collapsing onto one weighted optimum
    assert F[:, 0].max() - F[:, 0].min() > 1.0 and F[:, 1].max() - F[:, 1].min() > 0.3
    # the compromise is the lowest 0.33 a + 0.67 b over everything evaluated
    allF = two_errors(np.concatenate(seen))
    assert res.fitness == float((allF[:, 0] * 0.33 + allF[:, 1] * 0.67).min())
    assert "WeightedSum([0.33, 0.67])" in res.compromise_rule
    out = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert len(out["front"]) == len(res.front) and len(out["front"][0]["x"]) == 6


def test_the_search_ignores_the_weights():
    from respfit.optimizers import FunctionObjective, WeightedSum

    fronts = []
    for w in ([0.33, 0.67], [0.9, 0.1]):
        obj = FunctionObjective(two_errors, [(-1.0, 1.0)] * 6, vectorized=True, n_objectives=2,
                                scalarization=WeightedSum(w), name="two-errors")
        res = run(get_optimizer("nsga2", population_size=20), obj, budget=400, seed=3)
        fronts.append(res.front)
    assert len(fronts[0]) == len(fronts[1])
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(*fronts))


def test_deterministic_for_a_seed():
    a = run(get_optimizer("nsga2", population_size=20), objective(), budget=500, seed=11)
    b = run(get_optimizer("nsga2", population_size=20), objective(), budget=500, seed=11)
    c = run(get_optimizer("nsga2", population_size=20), objective(), budget=500, seed=12)
    assert same(a, b) and not np.array_equal(a.x, c.x)


def test_kill_and_resume_gives_the_uninterrupted_result(tmp_path):
    full, resumed = killed_and_resumed(tmp_path, "nsga2", {"population_size": 30}, budget=900, seed=5, k=11)
    assert same(full, resumed) and full.front is not None


def test_respfit_fit_names_it_and_records_front_and_compromise(toy_bundle, tmp_path):
    """`respfit fit --optimizer nsga2` on the toy bundle: the result holds the front and
    the compromise rule, and the best vector is a member of the front."""
    from respfit.fit import FitPlan, fit

    out = tmp_path / "nsga2.json"
    result = fit(toy_bundle.path, output=out, optimizer=get_optimizer("nsga2", population_size=12),
                 plan=FitPlan(budget=60, seed=2), workers=1)
    assert result["optimizer"]["capabilities"]["multi_objective"] is True
    (run,) = result["runs"]
    assert run["front"] and run["compromise_rule"]
    assert any(m["vector"] == run["best_vector"] for m in run["front"])
    assert set(run["front"][0]["rms_mm"]) == {"diaphragm", "liver"}


def test_a_population_pymoo_can_breed_no_new_child_from_stops_as_converged():
    """pymoo's ask() returns None when duplicate elimination leaves no child (its own
    loop then terminates): the run stops with a reason and keeps its front."""
    def no_children_after_generation_3(state, record):
        if record.generation == 3:
            state.optimizer.algorithm.ask = lambda: None  # what pymoo's GeneticAlgorithm._infill returns then

    res = run(get_optimizer("nsga2", population_size=10), objective(), budget=1000, seed=2,
              callbacks=[no_children_after_generation_3])
    assert res.stop_reason.startswith("converged: pymoo made no new offspring")
    assert res.evaluations == 40 and res.front  # generations 1-4: the one asked before the stop is still run
