"""Model-motion phantoms with drawn true parameters (respfit.phantom.draws), as a study
file declares them (phantom = { motion = "model", draw = K } or params = "FILE"), and a
problem's variant under other model settings (what a staged fit's stages evaluate on)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from respfit.errors import InputError
from respfit.model.parameters import DEFAULT_SPACE, INDEX, NAMES, save_params
from respfit.phantom.draws import DRAW_RANGES, MAX_TILT_DEG, draw_true_parameters
from respfit.study import load_study


def test_a_draw_is_one_set_per_seed_inside_the_ranges_away_from_their_bounds():
    draws = [draw_true_parameters(k) for k in range(40)]
    assert draws[3] == draw_true_parameters(3) and draws[3] != draws[4]
    for d in draws:
        assert list(d) == list(NAMES)
        p = DEFAULT_SPACE.from_dict(d)
        u = DEFAULT_SPACE.to_unit(p)
        assert np.all((u >= 0.02) & (u <= 0.98)), d
        for n, (lo, hi) in DRAW_RANGES.items():
            assert lo <= d[n] <= hi
        n = np.array([d["plane_a"], d["plane_b"], d["plane_c"]])
        assert np.degrees(np.arccos(n[2] / np.linalg.norm(n))) <= MAX_TILT_DEG + 0.01
    spread = np.array([[d[n] for n in NAMES] for d in draws]).std(axis=0)
    assert np.all(spread > 0)
    with pytest.raises(InputError, match="whole number >= 0"):
        draw_true_parameters(-1)


STUDY = """
budget = 10
[[patients]]
name = "A-d3"
phantom = {{ case = "A", scale = 0.35, {phantom} }}
[[optimizers]]
name = "basic-ga"
"""


def _study(tmp_path, phantom: str):
    p = tmp_path / "s.toml"
    p.write_text(STUDY.format(phantom=phantom))
    return load_study(p)


def test_a_study_phantom_with_a_draw_carries_the_drawn_parameters(tmp_path):
    spec = _study(tmp_path, 'motion = "model", draw = 3')
    ph = spec.patients[0].phantom
    assert ph["motion"] == "model" and ph["model_params"] == draw_true_parameters(3) and "draw" not in ph
    assert spec.digest() != _study(tmp_path, 'motion = "model", draw = 4').digest()


def test_a_study_phantom_reads_true_parameters_from_a_file(tmp_path):
    x = DEFAULT_SPACE.from_dict(draw_true_parameters(7))
    save_params(tmp_path / "truth.json", x)
    ph = _study(tmp_path, 'motion = "model", params = "truth.json"').patients[0].phantom
    assert np.allclose(DEFAULT_SPACE.from_dict(ph["model_params"]), x)


@pytest.mark.parametrize("phantom, key, message", [
    ('draw = 3', "patients[0].phantom.draw", 'true parameters are for motion = "model"'),
    ('motion = "model", draw = 3, params = "x.json"', "patients[0].phantom", "not both"),
    ('motion = "modle"', "patients[0].phantom.motion", "expected one of analytic, model"),
    ('motion = "model", draw = -2', "patients[0].phantom.draw", "whole number >= 0"),
    ('motion = "model", params = "missing.json"', "patients[0].phantom.params", "does not exist"),
])
def test_bad_phantom_motions_name_the_key(tmp_path, phantom, key, message):
    with pytest.raises(InputError, match="s.toml: " + key.replace("[", r"\[").replace("]", r"\]") + ": .*" + message):
        _study(tmp_path, phantom)


def test_the_recovery_pipelines_are_valid_study_files():
    from pathlib import Path

    pipelines = Path(__file__).resolve().parents[1] / "pipelines"
    for name in ("recovery.toml", "recovery-full.toml"):
        spec = load_study(pipelines / name)
        assert all(p.phantom["motion"] == "model" and "model_params" in p.phantom for p in spec.patients)
        assert "staged-cma" in [o.name for o in spec.optimizers]


def test_a_problem_with_other_model_settings_is_the_problem_built_with_them(toy_bundle):
    from respfit.patient import load_patient
    from respfit.problem import ProblemOptions, RespirationProblem

    patient = load_patient(toy_bundle.path)
    hard = RespirationProblem(patient, "exhale")
    smooth = RespirationProblem(patient, "exhale",
                                options=ProblemOptions(model_settings={"membership": "smooth", "ramp_mm": 3.0}))
    variant = hard.with_model_settings({"membership": "smooth", "ramp_mm": 3.0})
    x = DEFAULT_SPACE.from_unit(np.random.default_rng(1).random((6, 15)))
    x[:, INDEX["d_diaph"]] = 20.0
    assert np.array_equal(variant.evaluate(x), smooth.evaluate(x))
    assert variant.spec == smooth.spec and variant.spec.key == smooth.spec.key
    assert hard.model.settings.membership == "hard" and not np.array_equal(hard.evaluate(x), variant.evaluate(x))
    back = variant.with_model_settings({"membership": "hard"})
    assert np.array_equal(back.evaluate(x), hard.evaluate(x))
    json.dumps(variant.spec.to_dict())
    # built from its spec (as a worker process does), the variant shares the hard
    # problem's targets, metrics and model geometry instead of rebuilding them
    from respfit.problem import build_problem

    rebuilt = build_problem(variant.spec)
    assert np.array_equal(rebuilt.evaluate(x), variant.evaluate(x))
    assert rebuilt.metrics is hard.metrics and rebuilt.model.graphs is hard.model.graphs
    assert rebuilt.model.settings.membership == "smooth" and hard.model.settings.membership == "hard"
