"""The fitting problem (respfit.problem) and `respfit evaluate`."""

from __future__ import annotations

import json

import meshio
import numpy as np
import pytest

from respfit.cli import main
from respfit.errors import BundleError, InputError, SettingsError
from respfit.metrics import SurfaceMetric
from respfit.model.parameters import DEFAULT_SPACE, INDEX, save_params
from respfit.optimizers.fitness import AdaptiveWeightedSum, WeightedSum
from respfit.optimizers import get_optimizer_class
from respfit.optimizers.scalarization import alpha_weights, make_scalarization, scalarization_spec
from respfit.problem import ProblemOptions, ProblemSpec, RespirationProblem, build_problem


def scalarization_for(name, **kw):
    return make_scalarization(scalarization_spec(get_optimizer_class(name), ("diaphragm", "liver"),
                                                 alpha_name="diaphragm", **kw), ("diaphragm", "liver"))


@pytest.fixture(scope="module")
def problem(toy_bundle):
    return RespirationProblem(toy_bundle, "exhale")


def zero_motion():
    p = DEFAULT_SPACE.from_unit(np.full(15, 0.5))
    p[[INDEX["force_x"], INDEX["force_y"], INDEX["force_z"]]] = 0.0
    return p


def test_evaluate_returns_per_organ_errors(problem):
    X = DEFAULT_SPACE.from_unit(np.random.default_rng(0).random((5, 15)))
    F = problem.evaluate(X)
    assert F.shape == (5, 2) and np.isfinite(F).all() and (F >= 0).all()
    np.testing.assert_array_equal(F[2], problem.errors(X[2]))  # a row does not depend on its batch
    assert problem.evaluations >= 5


def test_identity_errors_are_the_reference_against_the_target(problem, toy_bundle):
    ident = problem.identity_errors()
    for k, organ in enumerate(("diaphragm", "liver")):
        ref = toy_bundle.surface("inhale", organ)
        direct = SurfaceMetric(ref.faces, toy_bundle.surface("exhale", organ)).rms(ref.vertices)
        assert ident[k] == pytest.approx(direct, rel=1e-12)
    assert ident[0] > 2.0  # the toy's dome moves 8 mm: no motion is a poor fit
    # no displacement leaves the geometry as it is: the identity errors again
    np.testing.assert_allclose(problem.errors(zero_motion()), ident, rtol=1e-9, atol=1e-9)


def test_lifting_the_dome_beats_no_motion(problem):
    p = zero_motion()
    p[INDEX["force_z"]] = 8.0
    p[INDEX["d_ribs"]] = 0.0  # nothing held by the ribs
    p[[INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]]] = (0.0, 0.0, 1.0)
    p[INDEX["plane_d"]] = 60.0  # every diaphragm node on the tendon side: a rigid lift
    e = problem.errors(p)
    assert e[0] < 0.5 * problem.identity_errors()[0]


def test_spec_round_trips_and_rebuilds_the_same_problem(toy_bundle, problem):
    spec = problem.spec
    assert spec.objectives == ("diaphragm", "liver") == problem.objective_names
    assert spec.bundle_manifest_sha256 == toy_bundle.manifest_sha256
    data = json.loads(json.dumps(spec.to_dict()))  # plain JSON
    again = ProblemSpec.from_dict(data)
    assert again == spec and again.key == spec.key
    rebuilt = build_problem(data)
    X = DEFAULT_SPACE.from_unit(np.random.default_rng(3).random((3, 15)))
    np.testing.assert_array_equal(rebuilt.evaluate(X), problem.evaluate(X))
    smooth = RespirationProblem(toy_bundle, "exhale", options=ProblemOptions(model_settings={"membership": "smooth"}),
                                scalarization={"kind": "weighted-sum", "weights": {"diaphragm": 0.5, "liver": 0.5}})
    back = build_problem(smooth.spec.to_dict())
    assert back.model.settings.membership == "smooth" and list(back.scalarization.weights) == [0.5, 0.5]
    assert back.spec.key != spec.key


def test_a_spec_refuses_a_changed_bundle_and_bad_keys(problem):
    data = problem.spec.to_dict()
    with pytest.raises(BundleError, match="manifest changed"):
        build_problem({**data, "bundle_manifest_sha256": "0" * 64})
    with pytest.raises(InputError, match="unknown problem spec key.*colour"):
        ProblemSpec.from_dict({**data, "colour": "red"})
    with pytest.raises(InputError, match="format"):
        ProblemSpec.from_dict({**data, "format": "respfit-problem/9"})


def test_bad_states_and_inputs(toy_bundle, problem):
    with pytest.raises(BundleError, match="no state 'phase05'.*inhale, exhale"):
        RespirationProblem(toy_bundle, "phase05")
    with pytest.raises(InputError, match="'inhale' is the reference.*exhale"):
        RespirationProblem(toy_bundle, "inhale")
    with pytest.raises(InputError, match=r"expected an \(n, 15\) array.*\(3, 14\)"):
        problem.evaluate(np.zeros((3, 14)))
    X = DEFAULT_SPACE.from_unit(np.full((20, 15), 0.5))
    X[17, 4] = np.nan
    with pytest.raises(InputError, match=r"is nan \(row 17\); parameters must be finite"):
        problem.evaluate(X)
    X[17, 4] = 0.5
    X[13, 0] = 5.0  # the row is named, not the row within a worker's chunk
    with pytest.raises(InputError, match=r"liver_compression = 5 .*\(row 13\) outside"):
        problem.evaluate(X)
    with pytest.raises(InputError, match="real numbers, got complex"):
        problem.evaluate(X.astype(complex))
    with pytest.raises(InputError, match="evaluator"):
        RespirationProblem(toy_bundle, "exhale", evaluator=3)


def test_fairness_rules_choose_the_fitness():
    assert isinstance(scalarization_for("adaptive-ea"), AdaptiveWeightedSum)
    fixed = scalarization_for("nelder-mead", weights=[0.2, 0.8])
    assert isinstance(fixed, WeightedSum) and np.allclose(fixed.weights, [0.2, 0.8])
    plain = scalarization_for("basic-ga")
    assert np.allclose(plain.weights, [0.33, 0.67])
    with pytest.raises(SettingsError, match="adaptive-ea evolves its own weights"):
        scalarization_for("adaptive-ea", weights=[0.5, 0.5])
    by_name = scalarization_for("powell", weights={"liver": 0.7, "diaphragm": 0.3})
    assert list(by_name.weights) == [0.3, 0.7]  # keyed by organ, in the objectives' order
    with pytest.raises(SettingsError, match="missing liver"):
        scalarization_for("powell", weights={"diaphragm": 1.0})
    assert alpha_weights(0.4, ("diaphragm", "liver", "kidney"), "diaphragm") == {"diaphragm": 0.4, "liver": 0.3,
                                                                                "kidney": 0.3}


def test_the_scalarization_follows_the_declared_capability_not_the_name():
    from respfit.optimizers.evolutionary import BasicGA

    class Adaptive(BasicGA):  # a plugin's optimiser under another name
        name = "my-adaptive"
        adaptive_fitness = True

    spec = ProblemOptions().scalarization(Adaptive)
    assert spec["kind"] == "adaptive" and spec["base_weights"] == {"diaphragm": 0.33, "liver": 1 - 0.33}
    assert ProblemOptions().scalarization(BasicGA)["kind"] == "weighted-sum"


def test_evaluate_command_writes_error_maps(toy_bundle, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", str(toy_bundle.path)]) == 0
    out = capsys.readouterr().out
    assert "exhale: no motion" in out and "diaphragm" in out and "liver" in out
    summary = json.loads((tmp_path / "errors-exhale" / "errors.json").read_text())
    for organ in ("diaphragm", "liver"):
        mesh = meshio.read(tmp_path / "errors-exhale" / f"{organ}.ply")
        d = mesh.point_data["distance_mm"]
        assert len(d) == len(toy_bundle.surface("inhale", organ).vertices)
        assert d.max() <= summary["colour_scale_max_mm"] + 1e-9
        red, blue = mesh.point_data["red"], mesh.point_data["blue"]
        worst, best = int(np.argmax(d)), int(np.argmin(d))
        assert red[worst] > blue[worst] and blue[best] > red[best]
        assert summary["errors"][organ]["hausdorff_mm"] >= d.max() - 1e-9
    # with parameters, into a named folder
    p = zero_motion()
    save_params(tmp_path / "p.json", p)
    assert main(["evaluate", str(toy_bundle.path), "--params", str(tmp_path / "p.json"), "-o", "maps"]) == 0
    with_params = json.loads((tmp_path / "maps" / "errors.json").read_text())
    assert with_params["errors"]["liver"]["rms_mm"] == pytest.approx(summary["errors"]["liver"]["rms_mm"], rel=1e-9)
    # an existing output and a bad state are clear errors
    assert main(["evaluate", str(toy_bundle.path), "-o", "maps"]) == 2
    assert main(["evaluate", str(toy_bundle.path), "--state", "phase9"]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "no state 'phase9'; its states are inhale, exhale" in err


def test_adaptive_weighting_rules():
    inverse = scalarization_for("adaptive-ea")
    proportional = scalarization_for("adaptive-ea", adaptive_rule="proportional")
    best = np.array([2.0, 4.0])  # the liver lags
    w_inv = inverse.weights_for(best)
    w_pro = proportional.weights_for(best)
    np.testing.assert_allclose(w_inv, np.array([0.33 / 2, 0.67 / 4]) / (0.33 / 2 + 0.67 / 4))
    np.testing.assert_allclose(w_pro, np.array([0.33 * 2, 0.67 * 4]) / (0.33 * 2 + 0.67 * 4))
    assert w_pro[1] > 0.67 > w_inv[1]  # proportional pushes the lagging organ, inverse relaxes it
    with pytest.raises(SettingsError, match="adaptive weighting rule"):
        scalarization_for("adaptive-ea", adaptive_rule="squared")


def test_a_violation_penalty_adds_each_organs_link_violation(toy_bundle, problem):
    from respfit.model.violations import link_residuals

    p = zero_motion()
    p[INDEX["force_z"]] = 15.0  # a tendon pushed hard against the rib-fixed rim, rigid links: conflicts
    for organ in ("liver", "diaphragm"):
        for limit in ("compression", "stretch", "shear"):
            p[INDEX[f"{organ}_{limit}"]] = 0.0
    plain = problem.errors(p)
    penalised = RespirationProblem(toy_bundle, "exhale", options=ProblemOptions(violation_penalty=0.5))
    residuals = link_residuals(penalised.model, p)
    rms = [float(np.sqrt(np.mean(residuals[o] ** 2))) for o in ("diaphragm", "liver")]
    np.testing.assert_allclose(penalised.errors(p), plain + 0.5 * np.array(rms), rtol=1e-12)
    assert max(rms) > 0
    assert build_problem(penalised.spec.to_dict()).violation_penalty == 0.5
    worst = ("diaphragm", "liver")[int(np.argmax(rms))]
    report = penalised.report(p)  # the errors themselves stay plain E_RMS
    assert [report[o]["rms_mm"] for o in ("diaphragm", "liver")] == pytest.approx(list(plain), rel=1e-12)
    d = report[worst]["diagnostics"]
    assert d["rms_violation_mm"] == pytest.approx(max(rms)) and d["max_violation_mm"] >= max(rms)
    assert 0 <= d["violated_fraction"] <= 1 and d["links"] == len(residuals[worst])
    with pytest.raises(SettingsError, match="violation_penalty"):
        ProblemOptions(violation_penalty=-1)
    for bad in (float("inf"), -0.5, True, "1"):  # one rule for the spec read back from a result, too
        with pytest.raises(InputError, match="violation_penalty: expected a number >= 0"):
            ProblemSpec.from_dict({**penalised.spec.to_dict(), "violation_penalty": bad})
