"""respfit.baseline: the best rigid translation of each organ, the baseline a fit must
beat besides no motion."""

from __future__ import annotations

import numpy as np
import pytest

from respfit.baseline import rigid_translation
from respfit.problem import RespirationProblem
from synthetic import SMALL, toy_patient, write_labels


@pytest.fixture(scope="module")
def shifted_bundle(tmp_path_factory):
    """The toy patient and the same labels moved by whole voxels (6 mm up, 3 mm back):
    the target is exactly a translation of the reference."""
    from respfit.prepare import PrepareSettings, prepare

    folder = tmp_path_factory.mktemp("shifted")
    labels = toy_patient()
    moved = np.roll(np.roll(labels, 2, axis=0), 1, axis=1)  # (z, y, x): +2 slices in z, +1 row in y, 3 mm voxels
    write_labels(folder / "inhale.nii.gz", labels, SMALL)
    write_labels(folder / "exhale.nii.gz", moved, SMALL)
    settings = PrepareSettings(tet_edge_mm={"liver": 15.0, "diaphragm": 8.0})
    return prepare([folder / "inhale.nii.gz", folder / "exhale.nii.gz"], folder / "bundle", workers=1,
                   settings=settings)


def test_a_pure_translation_is_found(shifted_bundle):
    problem = RespirationProblem(shifted_bundle, "exhale")
    rigid = rigid_translation(problem)
    identity = problem.identity_report()
    for organ in problem.objective_names:
        assert rigid[organ]["translation_mm"] == pytest.approx([0.0, 3.0, 6.0], abs=0.3), organ
        assert rigid[organ]["rms_mm"] < 0.1 * identity[organ]["rms_mm"], organ


def test_the_baseline_never_does_worse_than_no_motion_and_is_recorded_by_fit(toy_bundle, tmp_path):
    from respfit.fit import FitPlan, fit

    problem = RespirationProblem(toy_bundle, "exhale")
    rigid = rigid_translation(problem)
    identity = problem.identity_report()
    for organ in problem.objective_names:
        assert rigid[organ]["rms_mm"] <= identity[organ]["rms_mm"] + 1e-9
        assert set(rigid[organ]) == {"translation_mm", "rms_mm", "mean_mm", "hausdorff_mm", "fov_excluded_fraction"}
    assert rigid_translation(problem) == rigid  # deterministic
    result = fit(toy_bundle.path, output=tmp_path / "fit.json", optimizer="random-search",
                 plan=FitPlan(budget=20), workers=1)
    assert result["runs"][0]["rigid_translation"] == rigid
    assert result["summary"]["exhale"]["organs"]["liver"]["rigid_rms_mm"] == rigid["liver"]["rms_mm"]
