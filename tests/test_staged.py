"""The staged fit (respfit.optimizers.staged): CMA-ES stages on model settings that the
driver applies, the best reported on the problem's own model, what ran recorded."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from respfit.errors import SettingsError
from respfit.optimizers import FunctionObjective, WeightedSum, get_optimizer, optimize, resume, run
from respfit.optimizers.staged import NormalAngles, parse_ramps, stage_summary
from respfit.testing import parametrize_with_checks


class ModelObjective:
    """An objective whose model has settings: a smooth variant (``ramp_mm``) is the hard
    function plus a known offset, so which model scored a batch is visible in its values.
    Records the settings every batch was evaluated with."""

    def __init__(self, settings=None, log=None):
        self.settings = dict(settings or {})
        self.log = [] if log is None else log
        self.bounds = np.array([(-1.0, 1.0)] * 4)
        self.n_objectives = 2
        self.scalarization = WeightedSum([0.5, 0.5])
        self.name = "model-objective"

    def with_model_settings(self, overrides):
        return ModelObjective({**self.settings, **overrides}, self.log)

    def evaluate(self, X):
        self.log.append((self.settings.get("membership", "hard"), self.settings.get("ramp_mm"), len(X)))
        base = np.floor(((X - 0.2) ** 2).sum(axis=1) * 50) / 50  # stepped, like the hard sets
        offset = 10.0 if self.settings.get("membership") == "smooth" else 0.0
        return np.stack([base + offset, base + 0.1 + offset], axis=1)


def _set_up_on_four_coordinates(opt):
    """``opt`` set up on the unit square of 4 coordinates and two objectives (where settings
    that depend on the problem's shape are checked)."""
    return opt.setup([(0.0, 1.0)] * 4, rng=np.random.default_rng(0), n_objectives=2,
                     scalarization=WeightedSum([0.5, 0.5]))


def test_ramps_are_read_widest_first_and_bad_ones_are_errors():
    assert parse_ramps("8,2") == (8.0, 2.0) and parse_ramps(" 4 ") == (4.0,)
    assert parse_ramps("none") == () == parse_ramps("")
    with pytest.raises(SettingsError, match="ramps: 'x'"):
        parse_ramps("8,x")
    with pytest.raises(SettingsError, match="must be a number > 0"):
        get_optimizer("staged-cma", ramps="4,0").validated_settings()


def test_stages_run_in_order_on_their_model_settings_and_the_best_is_from_the_own_model():
    log = []
    obj = ModelObjective(log=log)
    res = run(get_optimizer("staged-cma", ramps="8,2", stall_generations=3, stage_budget=0.1, restarts=0, polish_sigma=None),
              obj, budget=3000, seed=1)
    kinds = [k for k, _, _ in log]
    first_hard = kinds.index("hard")
    assert set(kinds[:first_hard]) == {"smooth"} and set(kinds[first_hard:]) == {"hard"}
    ramps = [r for k, r, _ in log if k == "smooth"]
    assert ramps[0] == 8.0 and ramps[-1] == 2.0 and ramps == sorted(ramps, reverse=True)
    assert res.objectives[0] < 10.0  # scored on the own model, not on the offset smooth one
    assert res.stop_reason.startswith("converged: the plan ended")
    stages = [r.info["stage_kind"] for r in res.history]
    assert stages[0] == "smooth" and stages[-1] == "own"
    # every stage but the first scores the previous stage's best again: one extra row
    first_batch_of_stage = [n for (k, r, n), prev in zip(log[1:], log[:-1]) if (k, r) != prev[:2]]
    assert first_batch_of_stage and all(n == res.history[0].batch + 1 for n in first_batch_of_stage)


def test_a_stage_summary_says_what_ran_stage_by_stage():
    from respfit.results import history_entry

    res = run(get_optimizer("staged-cma", ramps="4", stall_generations=3, restarts=1, polish_sigma=None), ModelObjective(),
              budget=4000, seed=2)
    summary = stage_summary([history_entry(r, ("a", "b")) for r in res.history])
    assert [(s["kind"], s["ramp_mm"], s["restart"]) for s in summary][:4] == [
        ("smooth", 4.0, 0), ("own", None, 0), ("smooth", 4.0, 1), ("own", None, 1)]
    assert summary[0]["start_evaluations"] == 0
    assert all(a["end_evaluations"] == b["start_evaluations"] for a, b in zip(summary, summary[1:]))
    assert all(s["ended"] for s in summary[:-1])
    json.dumps(summary)
    other = optimize(lambda x: float((x ** 2).sum()), [(-1, 1)] * 2, "basic-ga", budget=200, seed=0)
    assert stage_summary([history_entry(r, ("a",)) for r in other.history]) == []


def test_restarts_grow_the_population_and_keep_the_best_of_all_plans():
    res = run(get_optimizer("staged-cma", ramps="none", stall_generations=5, restarts=2, population_size=6),
              ModelObjective(), budget=20_000, seed=3)
    pops = {}
    for r in res.history:
        pops.setdefault(r.info["restart"], r.info["popsize"])
    assert pops == {0: 6, 1: 12, 2: 24}
    assert res.fitness == min(r.best_fitness for r in res.history)


def test_several_starts_search_side_by_side_and_the_best_goes_on():
    log = []
    res = run(get_optimizer("staged-cma", ramps="4", starts=3, population_size=6, stall_generations=4, restarts=0),
              ModelObjective(log=log), budget=6000, seed=6)
    first = [r for r in res.history if r.info["stage"] == 1]
    assert first[0].batch == 3 * 6 and first[0].info["searches"] == 3
    assert [r.info["searches"] for r in first] == sorted([r.info["searches"] for r in first], reverse=True)
    assert "searches ended; the best goes on" in first[-1].info["stage_end"]
    later = [r for r in res.history if r.info["stage"] == 2]
    assert later and later[0].batch == 6 + 1 and all(r.info["searches"] == 1 for r in later)


def test_polish_runs_a_small_step_cma_from_the_best_on_the_own_model():
    res = run(get_optimizer("staged-cma", ramps="4", polish_sigma=0.01, stall_generations=4, restarts=0),
              ModelObjective(), budget=5000, seed=4)
    polish = [r for r in res.history if r.info["stage_kind"] == "polish"]
    assert polish and polish[0].info["sigma"] < 0.02


def test_a_plain_function_is_evaluated_as_it_is_and_the_driver_says_so(caplog):
    with caplog.at_level("WARNING", logger="respfit.optimizers"):
        res = optimize(lambda X: ((X - 0.3) ** 2).sum(axis=1), [(-1, 1)] * 5, "staged-cma", budget=3000, seed=0,
                       vectorized=True)
    assert res.fitness < 1e-4
    assert "has none, so they are evaluated on it as it is" in caplog.text


def test_one_seed_one_result_and_a_pickled_run_resumes_to_it():
    full = run(get_optimizer("staged-cma", stall_generations=4, restarts=1), ModelObjective(), budget=2500, seed=5)
    again = run(get_optimizer("staged-cma", stall_generations=4, restarts=1), ModelObjective(), budget=2500, seed=5)
    assert np.array_equal(full.x, again.x) and full.history == again.history
    saved = {}

    def keep(state, record):
        if record.generation == 40:
            saved["state"] = pickle.dumps(state)
            return True

    run(get_optimizer("staged-cma", stall_generations=4, restarts=1), ModelObjective(), budget=2500, seed=5,
        callbacks=[keep])
    resumed = resume(pickle.loads(saved["state"]), ModelObjective())
    assert np.array_equal(resumed.x, full.x) and resumed.history == full.history


def test_normal_angles_map_to_unit_normals_and_back():
    from respfit.model.parameters import DEFAULT_SPACE, INDEX

    chart = NormalAngles(DEFAULT_SPACE.bounds)
    rng = np.random.default_rng(0)
    Z = rng.uniform(0.05, 0.95, size=(200, 14))
    U = chart.to_u(Z)
    X = DEFAULT_SPACE.from_unit(U)
    n = X[:, [INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]]]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.allclose(chart.to_z(U), Z, atol=1e-12)
    up = chart.to_u(np.full((1, 14), 0.5) * [[1, 1.5] + [1] * 12])  # theta = pi/2, phi = pi/2: +z
    assert np.allclose(DEFAULT_SPACE.from_unit(up)[0, [INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]]],
                       [0, 0, 1], atol=1e-12)
    with pytest.raises(SettingsError, match="15 respiration parameters"):
        NormalAngles(np.array([(0.0, 1.0)] * 4))


def test_normal_angles_search_14_dimensions_and_ask_for_15():
    obj = FunctionObjective(lambda X: ((X - 0.25) ** 2).sum(axis=1), [(-1, 1)] * 15, vectorized=True)
    opt = get_optimizer("staged-cma", ramps="none", parametrization="normal-angles", population_size=None)
    res = run(opt, obj, budget=600, seed=0)
    assert res.x.shape == (15,) and res.history[0].info["popsize"] == 4 + int(3 * np.log(14))


@parametrize_with_checks([("staged-cma", {}), ("staged-cma", {"ramps": "none", "polish_sigma": 0.02,
                                                              "population_size": 8})])
def test_conformance(optimizer, check):
    check(optimizer)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_respfit_fit_records_the_stages_and_reports_the_hard_model(toy_bundle, tmp_path, workers):
    """A staged fit through respfit's fit on a real bundle: its smooth stages evaluated
    on the smooth model (in this process or in worker processes, which rebuild each
    stage's problem from its spec), the result's best scored on the problem's own hard
    model, and the run listing its stages."""
    from respfit.fit import FitPlan, fit
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    opt = get_optimizer("staged-cma", ramps="8,2", population_size=6, stall_generations=3, restarts=0)
    result = fit(toy_bundle.path, output=tmp_path / f"staged-{workers}.json", optimizer=opt,
                 plan=FitPlan(budget=240, seed=1), workers=workers)
    (run_,) = result["runs"]
    kinds = [s["kind"] for s in run_["stages"]]
    assert kinds[0] == "smooth" and run_["stages"][0]["ramp_mm"] == 8.0 and "own" in kinds
    assert run_["problem"]["model_settings"] == {}
    hard = RespirationProblem(load_patient(toy_bundle.path), "exhale")
    e = hard.errors(np.array(run_["best_vector"]))
    assert [run_["best"][o]["rms_mm"] for o in hard.objective_names] == pytest.approx(e.tolist(), abs=1e-12)
    assert run_["best_fitness"] == pytest.approx(float(hard.scalarization(e[None, :])[0]), abs=1e-12)


# -- block fits -------------------------------------------------------------------------


def coupled_errors(X):
    """Two errors like the diaphragm's and the liver's: the first depends on coordinates
    0 and 1 only, the second on all four (its optimum moves with the first block's)."""
    a = np.sqrt(((X[:, :2] - [0.3, -0.4]) ** 2).sum(axis=1)) + 0.05
    b = np.sqrt(((X[:, 2:] - X[:, :2] * 0.5 - 0.2) ** 2).sum(axis=1)) + 0.1 * a
    return np.stack([a, b], axis=1)


def test_blocks_are_read_from_the_setting_and_bad_ones_are_errors():
    from respfit.model.parameters import INDEX, NAMES
    from respfit.optimizers.staged import parse_blocks

    dia, liv = parse_blocks("respiration", 15, 2)
    assert (dia.name, dia.column, liv.name, liv.column) == ("diaphragm", 0, "liver", 1)
    # the default, auto: the respiration split on the respiration problem's shape, none elsewhere
    assert [(b.name, b.index.tolist(), b.column) for b in parse_blocks("auto", 15, 2)] == \
        [(b.name, b.index.tolist(), b.column) for b in (dia, liv)]
    assert parse_blocks("auto", 4, 2) == [] and parse_blocks("auto", 15, 1) == []
    assert sorted(NAMES[i] for i in liv.index) == sorted(["liver_compression", "liver_stretch", "liver_shear",
                                                          "d_diaph"])
    assert INDEX["d_ribs"] in dia.index and len(dia.index) == 11
    assert parse_blocks("none", 4, 1) == []
    a, b, rest = parse_blocks("2-3:1; 0,5", 7, 2)
    assert (a.index.tolist(), a.column, b.index.tolist(), b.column) == ([2, 3], 1, [0, 5], None)
    assert (rest.name, rest.index.tolist(), rest.column) == ("rest", [1, 4, 6], None)
    with pytest.raises(SettingsError, match="15 respiration parameters"):
        parse_blocks("respiration", 4, 2)
    with pytest.raises(SettingsError, match="coordinate 7 .* outside 0..3"):
        parse_blocks("0-1;7", 4, 1)
    with pytest.raises(SettingsError, match="column 2 .* outside 0..1"):
        parse_blocks("0-1:2", 4, 2)
    again = parse_blocks("0-1;1-3:0", 4, 1)  # a coordinate searched again in a later block: no rest
    assert [(b.name, b.index.tolist(), b.column) for b in again] == [("block 1", [0, 1], None),
                                                                     ("block 2", [1, 2, 3], 0)]
    with pytest.raises(SettingsError, match="rest has the one coordinate \\[3\\]"):
        parse_blocks("0-2", 4, 1)
    with pytest.raises(SettingsError, match="not a list of coordinates"):
        get_optimizer("staged-cma", blocks="0-x").validated_settings()
    with pytest.raises(SettingsError, match="gives ramps per block"):
        get_optimizer("staged-cma", blocks="none", ramps="8;none").validated_settings()
    with pytest.raises(SettingsError, match="gives 3 lists of ramps for 2 blocks"):
        _set_up_on_four_coordinates(get_optimizer("staged-cma", blocks="0-1:0", ramps="8;4;none"))
    with pytest.raises(SettingsError, match="cannot be combined"):
        get_optimizer("staged-cma", blocks="respiration", parametrization="normal-angles").setup(
            [(0.0, 1.0)] * 15, rng=np.random.default_rng(0), n_objectives=2, scalarization=WeightedSum([0.5, 0.5]))


def test_each_block_moves_only_its_coordinates_on_its_column_and_the_info_names_it():
    seen = []

    def errors(X):
        seen.append(np.array(X))
        return coupled_errors(X)

    obj = FunctionObjective(errors, [(-1, 1)] * 4, n_objectives=2, scalarization=WeightedSum([0.5, 0.5]),
                            vectorized=True)
    res = run(get_optimizer("staged-cma", blocks="0-1:0;2-3:1", ramps="none", restarts=0, polish_sigma=None), obj, budget=3000, seed=0)
    blocks = [r.info["block"] for r in res.history]
    first_b = blocks.index("block 2")
    assert set(blocks[:first_b]) == {"block 1"} and set(blocks[first_b:]) == {"block 2"}
    first = np.vstack(seen[:first_b])
    assert np.ptp(first[:, 2:], axis=0).max() == 0.0 and np.ptp(first[:, :2], axis=0).min() > 0.0
    second = np.vstack(seen[first_b + 1:])  # the first batch of a stage scores the last stage's best again
    assert np.ptp(second[:, :2], axis=0).max() == 0.0 and np.ptp(second[:, 2:], axis=0).min() > 0.0
    # block 1 searched the first column alone: it reached that column's optimum
    assert np.allclose(res.x[:2], [0.3, -0.4], atol=1e-3)
    assert np.allclose(res.x[2:], res.x[:2] * 0.5 + 0.2, atol=1e-3)
    assert res.stop_reason.startswith("converged: the plan ended")


def test_a_restart_whose_first_block_is_no_better_skips_the_later_blocks():
    obj = FunctionObjective(coupled_errors, [(-1, 1)] * 4, n_objectives=2, scalarization=WeightedSum([0.5, 0.5]),
                            vectorized=True)
    res = run(get_optimizer("staged-cma", blocks="0-1:0;2-3:1", ramps="none", restarts=1), obj, budget=6000, seed=1)
    later = [r for r in res.history if r.info["restart"] == 1]
    assert later and {r.info["block"] for r in later} == {"block 1"}
    assert "no better than an earlier plan's block 1 block: restart" in later[-1].info["stage_end"]
    assert res.fitness == min(r.best_fitness for r in res.history)


def test_a_block_fit_with_smooth_stages_and_a_polish_is_reproducible_and_resumes():
    def make():
        return get_optimizer("staged-cma", blocks="0-1:0", ramps="4", polish_sigma=0.02, stall_generations=4,
                             restarts=1)

    full = run(make(), ModelObjective(), budget=3000, seed=7)
    again = run(make(), ModelObjective(), budget=3000, seed=7)
    assert np.array_equal(full.x, again.x) and full.history == again.history
    kinds = [(r.info["stage_kind"], r.info["block"]) for r in full.history]
    order = list(dict.fromkeys(kinds))
    assert order[:5] == [("smooth", "block 1"), ("own", "block 1"), ("smooth", "rest"), ("own", "rest"),
                         ("polish", None)]
    per_block = run(get_optimizer("staged-cma", blocks="0-1:0", ramps="8,2;none", stall_generations=4, restarts=0, polish_sigma=None),
                    ModelObjective(), budget=3000, seed=7)
    ran = [(r.info["stage_kind"], r.info["ramp_mm"], r.info["block"]) for r in per_block.history]
    assert list(dict.fromkeys(ran)) == [("smooth", 8.0, "block 1"), ("smooth", 2.0, "block 1"),
                                        ("own", None, "block 1"), ("own", None, "rest")]
    saved = {}

    def keep(state, record):
        if record.generation == 30:
            saved["state"] = pickle.dumps(state)
            return True

    run(make(), ModelObjective(), budget=3000, seed=7, callbacks=[keep])
    resumed = resume(pickle.loads(saved["state"]), ModelObjective())
    assert np.array_equal(resumed.x, full.x) and resumed.history == full.history


@parametrize_with_checks([("staged-cma", {"blocks": "0-1:0", "ramps": "none", "polish_sigma": 0.05})])
def test_conformance_of_a_block_fit(optimizer, check):
    check(optimizer)


@pytest.mark.slow
def test_a_respiration_block_fit_on_a_real_bundle_keeps_the_diaphragm_apart(toy_bundle):
    """On a real bundle: the diaphragm's E_RMS does not move with the liver block's
    parameters (what the split relies on); the blocks run in order, each generation
    saying which, and the best is scored on the problem's own model."""
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem
    from respfit.optimizers.staged import respiration_blocks

    problem = RespirationProblem(load_patient(toy_bundle.path), "exhale")
    dia, liv = respiration_blocks()
    rng = np.random.default_rng(0)
    U = np.repeat(rng.random((1, 15)), 6, axis=0)
    U[:, liv.index] = rng.random((6, len(liv.index)))
    F = problem.evaluate(problem.space.from_unit(U))
    assert np.all(F[:, 0] == F[0, 0]) and np.ptp(F[:, 1]) > 0.0

    opt = get_optimizer("staged-cma", blocks="respiration", ramps="8;none", population_size=6, stall_generations=3,
                        restarts=0, polish_sigma=0.02)
    res = run(opt, problem, budget=400, seed=2)
    order = list(dict.fromkeys((r.info["stage_kind"], r.info["block"]) for r in res.history))
    assert order[:3] == [("smooth", "diaphragm"), ("own", "diaphragm"), ("own", "liver")]
    liver_rows = [r for r in res.history if r.info["block"] == "liver"]
    assert liver_rows and liver_rows[0].batch == 6 + 1  # its population, and the diaphragm block's best again
    assert res.fitness == min(r.best_fitness for r in res.history)
    assert res.objectives.tolist() == pytest.approx(problem.errors(res.x).tolist(), abs=1e-12)


def _limits_objective(seen):
    """15 coordinates in the unit cube, two columns: the first moves with coordinates
    3-13, the second with 0-2 and 14 (the respiration split's shape); records each batch."""
    def errors(X):
        seen.append(np.array(X))
        return np.stack([((X[:, 3:14] - 0.3) ** 2).sum(axis=1), ((X[:, [0, 1, 2, 14]] - 0.6) ** 2).sum(axis=1)],
                        axis=1)
    return FunctionObjective(errors, [(0, 1)] * 15, n_objectives=2, scalarization=WeightedSum([0.5, 0.5]),
                             vectorized=True)


def test_the_limits_scales_map_the_six_limits_only_and_invert():
    from respfit.model.parameters import INDEX, limit_names
    from respfit.optimizers.staged import LimitsScale, respiration_limits

    limits = respiration_limits()
    assert [INDEX[n] for n in limit_names("liver") + limit_names("diaphragm")] == limits
    W = np.random.default_rng(0).random((50, 15))
    cols = np.arange(15)
    for kind in ("linear", "sqrt", "log"):
        scale = LimitsScale(kind, limits)
        U = scale.to_u(W, cols)
        assert np.array_equal(U[:, 6:], W[:, 6:])
        assert np.allclose(scale.to_w(U, cols), W, atol=1e-12)
        assert scale.to_u(np.array([[0.0, 1.0]]), [3, 4]).tolist() == [[0.0, 1.0]]  # the bounds stay
    assert np.allclose(LimitsScale("sqrt", limits).to_u(W, cols)[:, :6], W[:, :6] ** 2)
    assert LimitsScale("log", limits).to_u(np.array([[0.5]]), [5])[0, 0] == pytest.approx(9 / 99)
    assert LimitsScale("sqrt", limits).to_u(np.array([[0.5]]), [7])[0, 0] == 0.5  # not a limit
    with pytest.raises(SettingsError, match="limits_scale: 'cube' is not one of linear, sqrt, log"):
        LimitsScale("cube", limits)


def test_a_limits_scale_searches_its_cube_and_asks_for_the_problem_s_units():
    """Same seed, same search: the sqrt run asks for the linear run's limits squared,
    the other coordinates unchanged; the result is reported in the problem's units."""
    asked = {}
    for kind in ("linear", "sqrt"):
        asked[kind] = seen = []
        res = run(get_optimizer("staged-cma", ramps="none", limits_scale=kind, restarts=0), _limits_objective(seen),
                  budget=300, seed=4)
        assert res.history[0].info["limits_scale"] == kind
    lin, sq = asked["linear"][0], asked["sqrt"][0]
    assert np.allclose(sq[:, :6], lin[:, :6] ** 2) and np.array_equal(sq[:, 6:], lin[:, 6:])
    with pytest.raises(SettingsError, match="limits_scale 'sqrt' is for the 15 respiration parameters"):
        run(get_optimizer("staged-cma", limits_scale="sqrt"), FunctionObjective(lambda x: float(x @ x), [(-1, 1)] * 4),
            budget=50, seed=0)
    with pytest.raises(SettingsError, match="limits_scale"):
        get_optimizer("staged-cma", limits_scale="quadratic").validated_settings()


def test_limits_start_holds_the_limits_in_blocks_that_do_not_search_them():
    seen = []
    opt = get_optimizer("staged-cma", blocks="6-13:0;3-5:0;0-2,14:1", ramps="none", limits_start=0.5,
                        stall_generations=5, restarts=1)
    res = run(opt, _limits_objective(seen), budget=3000, seed=3)
    blocks = [r.info["block"] for r in res.history]
    first = np.vstack(seen[:blocks.index("block 2")])
    assert np.all(first[:, :6] == 0.5) and np.ptp(first[:, 6:14], axis=0).min() > 0.0
    assert res.history[0].info["limits_start"] == 0.5
    restart = [i for i, r in enumerate(res.history) if r.info["restart"] == 1]
    assert restart and np.all(seen[restart[0]][:, :6] == 0.5)  # every plan starts its limits there
    assert np.allclose(res.x[3:14], 0.3, atol=0.05)
    with pytest.raises(SettingsError, match="limits_start 0.5 sets the material limits .* blocks is none"):
        run(get_optimizer("staged-cma", blocks="none", ramps="8", limits_start=0.5), _limits_objective([]), budget=50,
            seed=0)
    with pytest.raises(SettingsError, match="limits_start"):
        get_optimizer("staged-cma", blocks="respiration", limits_start=1.5).validated_settings()


def test_a_later_block_may_search_coordinates_again_from_the_best_with_its_own_step():
    seen = {}
    for steps in ("none;0.02", "none"):
        seen[steps] = batches = []

        def errors(X, batches=batches):
            batches.append(np.array(X))
            return coupled_errors(X)

        obj = FunctionObjective(errors, [(-1, 1)] * 4, n_objectives=2, scalarization=WeightedSum([0.5, 0.5]),
                                vectorized=True)
        res = run(get_optimizer("staged-cma", blocks="2-3:1;0-3", ramps="none", block_sigma=steps, restarts=0),
                  obj, budget=2000, seed=5)
        blocks = [r.info["block"] for r in res.history]
        second = blocks.index("block 2")
        first_best = res.history[second - 1].best_x
        batch = batches[second]
        assert np.array_equal(batch[0], first_best)  # block 1's best, scored again, is where block 2 starts
        assert np.ptp(batch[1:], axis=0).min() > 0.0  # all four coordinates move in block 2
        if steps == "none;0.02":
            assert res.history[second].info["sigma"] < 0.03
            spread = np.ptp(batch[1:], axis=0).max()
    assert spread < 0.5 * np.ptp(seen["none"][second][1:], axis=0).max()
    with pytest.raises(SettingsError, match="block_sigma 'none;0.1;0.1' gives 3 step\\(s\\) for 2 blocks"):
        _set_up_on_four_coordinates(get_optimizer("staged-cma", blocks="0-1:0", block_sigma="none;0.1;0.1"))
    with pytest.raises(SettingsError, match="block_sigma: '2' in 'none;2' is not a step in \\(0, 1\\]"):
        _set_up_on_four_coordinates(get_optimizer("staged-cma", blocks="0-1:0", block_sigma="none;2"))
    with pytest.raises(SettingsError, match="block_sigma: 'x' in 'none;x' is not a step"):
        get_optimizer("staged-cma", blocks="0-1:0", block_sigma="none;x").validated_settings()
    with pytest.raises(SettingsError, match="gives steps per block, but blocks is none"):
        get_optimizer("staged-cma", block_sigma="0.1").setup(
            [(0.0, 1.0)] * 4, rng=np.random.default_rng(0), n_objectives=1)


@pytest.mark.slow
def test_a_held_limits_block_fit_on_a_real_bundle_holds_then_searches_them(toy_bundle):
    """On a real bundle: the diaphragm's plane, ribs and force first with every limit at
    the start value (the problem is asked for them in its own units: a quarter of rest
    length), then the diaphragm's 11 from there with a smaller step, then the liver."""
    from respfit.model.parameters import INDEX, limit_names
    from respfit.patient import load_patient
    from respfit.problem import RespirationProblem

    problem = RespirationProblem(load_patient(toy_bundle.path), "exhale")
    asked = []

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def with_model_settings(self, overrides):
            return Recording(self.inner.with_model_settings(overrides))

        def evaluate(self, X):
            asked.append(np.array(X))
            return self.inner.evaluate(X)

    opt = get_optimizer("staged-cma", blocks="6-13:0;3-13:0;0-2,14:1", ramps="none", limits_start=0.5,
                        block_sigma="none;0.05;none", population_size=6, stall_generations=3, restarts=0)
    res = run(opt, Recording(problem), budget=300, seed=1)
    blocks = [r.info["block"] for r in res.history]
    assert blocks[0] == "block 1" and "block 2" in blocks
    limits = [INDEX[n] for o in ("liver", "diaphragm") for n in limit_names(o)]
    first = np.vstack(asked[:blocks.index("block 2")])
    assert np.allclose(first[:, limits], 0.25)
    second = np.vstack(asked[blocks.index("block 2") + 1:])
    assert np.ptp(second[:, limits[3:]], axis=0).min() > 0.0
    assert res.history[blocks.index("block 2")].info["sigma"] < 0.06
    assert res.objectives.tolist() == pytest.approx(problem.errors(res.x).tolist(), abs=1e-12)
