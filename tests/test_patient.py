"""The patient bundle: states without the ribs, the field of view, the label map."""

from __future__ import annotations

import json
import shutil

import pytest

from respfit.errors import BundleError
from respfit.patient import load_patient
from respfit.prepare import prepare

from synthetic import SMALL, toy_patient, write_labels


@pytest.fixture(scope="module")
def ribless_exhale(tmp_path_factory):
    """A bundle (ribs only) whose exhale state has no rib labels at all."""
    folder = tmp_path_factory.mktemp("ribless")
    write_labels(folder / "inhale.nii.gz", toy_patient(), SMALL)
    labels = toy_patient(lift_mm=8.0)
    labels[labels == 3] = 0
    write_labels(folder / "exhale.nii.gz", labels, SMALL)
    prepare([folder / "inhale.nii.gz", folder / "exhale.nii.gz"], folder / "bundle", organs=["ribs"], workers=1)
    return folder / "bundle"


def test_another_states_missing_ribs_are_recorded_not_required(ribless_exhale):
    p = load_patient(ribless_exhale)
    assert p.has_surface("inhale", "ribs") and not p.has_surface("exhale", "ribs")
    assert len(p.surface("inhale", "ribs").vertices) == p.mesh_info("inhale", "ribs")["vertices"]
    with pytest.raises(BundleError, match=r"no ribs surface in state 'exhale' \(only the reference state's ribs are "
                                          r"required\): .*exhale.nii.gz \(state 'exhale'\): no voxel carries the ribs"):
        p.surface("exhale", "ribs")
    assert any("ribs in state 'exhale' left out" in w for w in p.warnings)
    assert p.manifest["reference_only_organs"] == ["ribs"]


def test_a_reference_state_without_its_ribs_is_a_damaged_bundle(ribless_exhale, tmp_path):
    copy = tmp_path / "b"
    shutil.copytree(ribless_exhale, copy)
    manifest = json.loads((copy / "patient.json").read_text())
    manifest["reference_only_organs"] = []
    (copy / "patient.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"records no ribs surface in state 'exhale'"):
        load_patient(copy)
    manifest["reference_only_organs"] = "ribs"
    (copy / "patient.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"'reference_only_organs' is not a list of organ names"):
        load_patient(copy)


def test_the_field_of_view_and_the_label_map_are_recorded(ribless_exhale):
    p = load_patient(ribless_exhale)
    assert p.label_map_name == "respfit"
    assert p.manifest["label_map"]["requested"] == "auto" and "respfit label" in p.manifest["label_map"]["reason"]
    for state in p.states:
        assert p.image_geometry(state) == SMALL
        box = p.manifest["field_of_view"][state]["extent"]["voxel_centres_box_mm"]
        assert box["min"] == list(SMALL.origin)
        assert box["max"] == [o + (n - 1) * d for o, n, d in zip(SMALL.origin, SMALL.size, SMALL.spacing)]
        assert p.border_faces(state, "ribs") == ()  # the toy's ribs lie inside the image


def test_a_bundle_without_a_format_version_says_so(toy_bundle, tmp_path):
    copy = tmp_path / "old"
    shutil.copytree(toy_bundle.path, copy)
    manifest = json.loads((copy / "patient.json").read_text())
    del manifest["format_version"]
    (copy / "patient.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="records no format version .an early respfit's., and this respfit reads version 1; prepare"):
        load_patient(copy, verify_hashes=False)
