"""respfit.phantom: anatomy, motion, files, determinism and errors of the synthetic patients.

Every test runs on scaled-down grids (a few hundred thousand to a few million voxels);
the full-size figures are in benchmarks/phantom.py.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import scipy.ndimage as ndi
import SimpleITK as sitk

from respfit.cli import main as cli_main
from respfit.errors import InputError, OutputExistsError
from respfit.labelmaps import RESPFIT_LABELS, TOTALSEGMENTATOR_LABELS
from respfit.phantom import CASES, FOUR_D_FILE, Phantom, make_phantom, phantom_volumes

LIVER = RESPFIT_LABELS["liver"][0]
DIAPHRAGM = RESPFIT_LABELS["diaphragm"][0]
RIBS = RESPFIT_LABELS["ribs"][0]
LUNGS = RESPFIT_LABELS["lung_bases"][0]

#: Per case, a scale whose slices are at most ~5 mm (thin ribs stay resolved) and
#: whose grid stays small.
RESOLVED_SCALE = {"A": 0.5, "B": 1.0, "C": 0.4, "D": 0.4, "E": 0.2}


@pytest.fixture(scope="module")
def volumes_by_case():
    """Each case at a resolving scale, two states (inhale and exhale, a = 0 and 1)."""
    out = {}
    for case, scale in RESOLVED_SCALE.items():
        phases = None if CASES[case].kind == "breath-hold" else 2
        out[case] = phantom_volumes(case=case, scale=scale, phases=phases)
    return out


def _world_centroid(mask: np.ndarray, grid) -> np.ndarray:
    k, j, i = np.nonzero(mask)
    idx = np.stack([i, j, k], axis=1).mean(axis=0)
    return np.asarray(grid.origin) + idx * np.asarray(grid.spacing)


def _components(mask: np.ndarray) -> int:
    return ndi.label(mask)[1]  # 6-connectivity


# ---- anatomy ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", list(RESOLVED_SCALE))
def test_organ_volumes_are_believable(volumes_by_case, case):
    pv = volumes_by_case[case]
    truth = pv.truth
    assert 1200 <= truth["reference_volumes_ml"]["liver"] <= 1800
    for state in pv.states:
        vol = truth["per_state"][state]["volumes_ml"]
        assert 1200 <= vol["liver"] <= 1800, (state, vol)
        # A ~5 mm sheet over a ~0.05 m^2 dome; coarse grids thicken it to two voxels
        # (test_diaphragm_is_a_5mm_sheet checks the thickness on a fine grid).
        assert 150 <= vol["diaphragm"] <= 1000, (state, vol)
        assert 100 <= vol["ribs"] <= 500, (state, vol)
        assert vol["lung_bases"] > 500
        # Volumes in truth.json are the voxel counts of the written volume.
        v = pv.volumes[state]
        voxel_ml = float(np.prod(pv.grid.spacing)) / 1000
        assert vol["liver"] == pytest.approx((v == LIVER).sum() * voxel_ml, abs=1e-4)


@pytest.mark.parametrize("case", list(RESOLVED_SCALE))
def test_connected_components(volumes_by_case, case):
    pv = volumes_by_case[case]
    for state in pv.states:
        v = pv.volumes[state]
        assert _components(v == LIVER) == 1
        assert _components(v == DIAPHRAGM) == 1
        assert _components(v == RIBS) == 12      # ribs 7-12, left and right, each its own tube
        assert _components(v == LUNGS) == 2      # right and left lung base


def test_diaphragm_is_a_5mm_sheet():
    """On a fine grid the sheet's volume / (half its surface area) is its ~5 mm thickness."""
    from skimage.measure import marching_cubes, mesh_surface_area

    ph = Phantom(case="E", scale=0.5, phases=2)
    mask = ph.label_volume("phase00") == DIAPHRAGM
    verts, faces, _, _ = marching_cubes(np.pad(mask, 1).astype(np.float32), 0.5, spacing=ph.grid.spacing[::-1])
    area = mesh_surface_area(verts, faces)
    thickness = mask.sum() * np.prod(ph.grid.spacing) / (area / 2)
    assert 4.0 < thickness < 6.5, thickness


def test_five_cases_are_five_patients(volumes_by_case):
    """Every pair of cases differs by at least 5% in some anatomical or motion feature."""
    feats = {}
    for c, pv in volumes_by_case.items():
        t = pv.truth
        apex = t["per_state"][pv.states[0]]["landmarks"]["diaphragm_dome_apex"]["position_mm"][2] - t["table_mm"][2]
        feats[c] = np.array([t["reference_volumes_ml"]["liver"], t["anatomy"]["ax"], t["anatomy"]["ay"], apex,
                             t["motion"]["parameters"]["si"]])
    cases = sorted(feats)
    for i, a in enumerate(cases):
        for b in cases[i + 1:]:
            rel = np.abs(feats[a] - feats[b]) / np.abs(feats[a])
            assert rel.max() > 0.05, (a, b, feats[a], feats[b])


def test_liver_dome_lies_just_under_the_diaphragm(volumes_by_case):
    pv = volumes_by_case["A"]
    v = pv.volumes["inhale"]
    liver, sheet = v == LIVER, v == DIAPHRAGM
    assert not (liver & sheet).any()
    # Over the liver's top, the voxel above the highest liver voxel of a column is sheet.
    top = liver.shape[0] - 1 - np.argmax(liver[::-1], axis=0)   # highest liver slice per column
    has = liver.any(axis=0)
    cols = np.argwhere(has)
    above = v[np.minimum(top[has] + 1, v.shape[0] - 1), cols[:, 0], cols[:, 1]]
    # The liver's dome (the top of its right lobe) touches the sheet; lower down, its
    # sides leave the sheet (a gap, as at the bare area).
    highest = top[has] >= np.percentile(top[has], 75)
    assert (above[highest] == DIAPHRAGM).mean() > 0.75
    assert (above[highest] == LUNGS).sum() == 0


def test_ribs_surround_the_rim(volumes_by_case):
    """Diaphragm voxels near the ribs exist, and are a minority: D_ribs is meaningful."""
    pv = volumes_by_case["E"]
    v = pv.volumes["phase00"]
    dist = ndi.distance_transform_edt(v != RIBS, sampling=pv.grid.spacing[::-1])
    d = dist[v == DIAPHRAGM]
    assert d.min() < 8.0
    assert 0.05 < (d < 20.0).mean() < 0.5
    assert (d > 60.0).any()       # the dome is far from any rib


# ---- motion ----------------------------------------------------------------------------

@pytest.mark.parametrize("case", list(RESOLVED_SCALE))
def test_motion_amplitudes_in_the_source_ranges(volumes_by_case, case):
    pv = volumes_by_case[case]
    exhale = pv.states[-1]
    marks = pv.truth["per_state"][exhale]["landmarks"]
    assert pv.truth["per_state"][exhale]["amplitude"] == 1.0
    dome = marks["diaphragm_dome_apex"]["displacement_mm"]
    liver = marks["liver_centroid"]["displacement_mm"]
    assert 10 <= dome[2] <= 20                     # exhale: dome higher (+z)
    assert 10 <= liver[2] <= 20
    assert 2 <= liver[1] <= 5                      # posterior (+y) at exhale
    assert 1 <= abs(liver[0]) <= 3
    for name, mark in pv.truth["per_state"][pv.states[0]]["landmarks"].items():
        assert mark["displacement_mm"] == [0.0, 0.0, 0.0], name


@pytest.mark.parametrize("case", ["A", "E"])
def test_voxels_move_as_the_truth_says(volumes_by_case, case):
    """The liver mask's centroid shift matches the truth; the ribs do not move."""
    pv = volumes_by_case[case]
    inhale, exhale = (pv.volumes[s] for s in (pv.states[0], pv.states[-1]))
    shift = _world_centroid(exhale == LIVER, pv.grid) - _world_centroid(inhale == LIVER, pv.grid)
    truth = np.array(pv.truth["per_state"][pv.states[-1]]["landmarks"]["liver_centroid"]["displacement_mm"])
    assert np.abs(shift - truth).max() < 1.0, (shift, truth)
    apex_shift = []
    for v in (inhale, exhale):
        k = np.nonzero((v == DIAPHRAGM).any(axis=(1, 2)))[0].max()
        apex_shift.append(k * pv.grid.spacing[2])
    true_dome = pv.truth["per_state"][pv.states[-1]]["landmarks"]["diaphragm_dome_apex"]["displacement_mm"][2]
    assert abs((apex_shift[1] - apex_shift[0]) - true_dome) <= pv.grid.spacing[2]
    assert np.array_equal(inhale == RIBS, exhale == RIBS)


def test_4d_cycle_dwells_near_exhale():
    ph = Phantom(case="D", scale=0.1)
    assert ph.states == tuple(f"phase{k:02d}" for k in range(10))
    a = np.array(ph.amplitudes)
    assert a[0] == 0.0 and a[5] == pytest.approx(1.0)
    assert np.allclose(a[1:5], a[9:5:-1])           # symmetric cycle
    assert np.all(np.diff(a[:6]) > 0)
    assert (a > 0.5).sum() > (a < 0.5).sum()          # longer near exhale than inhale


# ---- files -----------------------------------------------------------------------------

def _lps_from_nibabel(img) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    affine = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine    # nibabel is RAS, SimpleITK LPS
    m = affine[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    return affine[:3, 3], spacing, m / spacing


def test_files_read_identically_by_simpleitk_and_nibabel(tmp_path):
    res = make_phantom(tmp_path / "d", case="D", scale=0.12, phases=3, seed=4)
    truth = json.loads((tmp_path / "d" / "truth.json").read_text())
    assert truth == res.truth
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["phase00.nii.gz", "phase01.nii.gz",
                                                                  "phase02.nii.gz", "truth.json"]
    grid = truth["grid"]
    for state in truth["states"]:
        path = res.paths[state]
        s_img = sitk.ReadImage(str(path))
        n_img = nib.load(str(path))
        assert s_img.GetPixelID() == sitk.sitkUInt8
        assert n_img.get_data_dtype() == np.uint8
        origin, spacing, direction = _lps_from_nibabel(n_img)
        np.testing.assert_allclose(s_img.GetOrigin(), grid["origin"], atol=1e-4)
        np.testing.assert_allclose(origin, grid["origin"], atol=1e-3)
        np.testing.assert_allclose(s_img.GetSpacing(), grid["spacing"], rtol=1e-6)
        np.testing.assert_allclose(spacing, grid["spacing"], rtol=1e-5)
        np.testing.assert_allclose(np.reshape(s_img.GetDirection(), (3, 3)), np.eye(3), atol=1e-9)
        np.testing.assert_allclose(direction, np.eye(3), atol=1e-6)
        assert list(s_img.GetSize()) == grid["size"] == list(n_img.shape)
        a = sitk.GetArrayFromImage(s_img)
        b = np.asarray(n_img.dataobj)
        assert np.array_equal(a, b.transpose(2, 1, 0))
        assert set(np.unique(a)) == {0, LIVER, DIAPHRAGM, RIBS, LUNGS}


def test_4d_file_holds_the_same_phases(tmp_path):
    per_phase = make_phantom(tmp_path / "p", case="E", scale=0.08, phases=3)
    four = make_phantom(tmp_path / "f", case="E", scale=0.08, phases=3, four_d=True)
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == [FOUR_D_FILE, "truth.json"]
    img = sitk.ReadImage(str(tmp_path / "f" / FOUR_D_FILE))
    assert img.GetDimension() == 4 and img.GetSize()[3] == 3
    arr = sitk.GetArrayFromImage(img)
    n_img = nib.load(str(tmp_path / "f" / FOUR_D_FILE))
    assert n_img.shape[3] == 3
    for k, state in enumerate(per_phase.truth["states"]):
        phase = sitk.GetArrayFromImage(sitk.ReadImage(str(per_phase.paths[state])))
        assert np.array_equal(arr[k], phase)
        assert np.array_equal(np.asarray(n_img.dataobj)[..., k].transpose(2, 1, 0), phase)
    np.testing.assert_allclose(img.GetOrigin()[:3], four.truth["grid"]["origin"], atol=1e-4)
    assert four.truth["per_state"] == per_phase.truth["per_state"]


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kwargs = dict(case="B", scale=0.15, label_noise=0.05)
    make_phantom(tmp_path / "a", seed=3, **kwargs)
    make_phantom(tmp_path / "b", seed=3, **kwargs)
    make_phantom(tmp_path / "c", seed=4, **kwargs)
    names = ["exhale.nii.gz", "inhale.nii.gz", "truth.json"]
    for name in names:
        a = (tmp_path / "a" / name).read_bytes()
        assert a == (tmp_path / "b" / name).read_bytes(), name
        assert a != (tmp_path / "c" / name).read_bytes(), name


def test_seed_changes_the_patient_without_noise():
    a = phantom_volumes(case="C", scale=0.1, seed=0)
    b = phantom_volumes(case="C", scale=0.1, seed=1)
    assert a.truth["anatomy"] != b.truth["anatomy"]
    assert not np.array_equal(a.volumes["inhale"], b.volumes["inhale"])
    assert a.truth["grid"] == b.truth["grid"]       # the scanner grid is the case's, not the seed's


def test_label_noise_flips_only_boundary_voxels():
    clean = Phantom(case="A", scale=0.25)
    noisy = Phantom(case="A", scale=0.25, label_noise=0.3, seed=0)
    c, n = clean.label_volume("inhale"), noisy.label_volume("inhale")
    changed = c != n
    pad = np.pad(c, 1, mode="edge")
    s = c.shape
    neighbours = [pad[1 + dz:1 + dz + s[0], 1 + dy:1 + dy + s[1], 1 + dx:1 + dx + s[2]]
                  for dz, dy, dx in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
    boundary = np.any([nb != c for nb in neighbours], axis=0)
    assert changed.any()
    assert not (changed & ~boundary).any()
    # Each flipped voxel took the label of one of its 6-neighbours.
    took = np.any([nb == n for nb in neighbours], axis=0)
    assert took[changed].all()
    frac = changed.sum() / boundary.sum()
    assert abs(frac - 0.3) < 0.02     # each boundary voxel is flipped with probability 0.3


def test_totalsegmentator_labels_have_no_diaphragm():
    rf = phantom_volumes(case="E", scale=0.15, phases=2)
    ts = phantom_volumes(case="E", scale=0.15, phases=2, label_map="totalsegmentator")
    a, b = rf.volumes["phase00"], ts.volumes["phase00"]
    values = set(np.unique(b).tolist())
    ribs = set(TOTALSEGMENTATOR_LABELS["ribs"])
    assert values & ribs and len(values & ribs) == 12
    assert values - ribs == {0, 5, 11, 14, 1, 6}          # liver, lower lobes, spleen, stomach
    assert np.array_equal(a == LIVER, b == 5)
    assert np.array_equal(a == LUNGS, np.isin(b, (11, 14)))
    assert np.array_equal(a == RIBS, np.isin(b, list(ribs)))
    assert not np.isin(b[a == DIAPHRAGM], [5, 11, 14]).any()  # the sheet is unlabelled
    # Right lower lobe (14) on the patient's right (-x), left (11) on the left.
    k, j, i = np.nonzero(b == 14)
    assert (ts.grid.origin[0] + i.mean() * ts.grid.spacing[0]) < ts.truth["table_mm"][0]
    for rib in ts.truth["ribs"]:
        assert rib["label"] == (92 if rib["side"] == "left" else 104) + rib["number"] - 1
    assert ts.truth["label_map"]["organs"]["abdomen"] == [1, 6]
    assert "diaphragm" not in ts.truth["label_map"]["organs"]


def test_scale_keeps_field_of_view():
    full = Phantom(case="A", scale=1.0)
    quarter = Phantom(case="A", scale=0.25)
    assert full.grid.size == (512, 512, 136)
    assert full.grid.spacing == (1.08, 1.08, 2.5)
    assert quarter.grid.size == (128, 128, 34)
    fov = lambda g: np.array(g.size) * np.array(g.spacing)  # noqa: E731
    np.testing.assert_allclose(fov(full.grid), fov(quarter.grid))
    centre = lambda g: np.array(g.origin) + 0.5 * (np.array(g.size) - 1) * np.array(g.spacing)  # noqa: E731
    np.testing.assert_allclose(centre(full.grid), centre(quarter.grid), atol=1e-3)


def test_tiny_scale_and_in_memory_images():
    pv = phantom_volumes(case="e", scale=0.01)          # case names are case-insensitive
    assert pv.truth["case"] == "E" and len(pv.states) == 10
    assert pv.grid.size == (5, 5, 4)                     # at least 4 voxels along every axis
    img = pv.image("phase03")
    assert img.GetSize() == pv.grid.size
    np.testing.assert_allclose(img.GetOrigin(), pv.grid.origin)
    np.testing.assert_allclose(img.GetSpacing(), pv.grid.spacing)
    assert np.array_equal(sitk.GetArrayFromImage(img), pv.volumes["phase03"])


# ---- errors ----------------------------------------------------------------------------

BAD_OPTIONS = [
    (dict(case="F"), "phantom case: got 'F'; expected one of A, B, C, D, E"),
    (dict(scale=0.0), "phantom scale: expected a number in (0, 1]"),
    (dict(scale=-0.5), "phantom scale: expected a number in (0, 1]"),
    (dict(scale=1.5), "phantom scale: expected a number in (0, 1]"),
    (dict(phases=1), "phantom phases: expected a whole number in [2, "),
    (dict(label_noise=1.0), "phantom label noise: expected a number in [0, 1)"),
    (dict(label_noise=-0.1), "phantom label noise: expected a number in [0, 1)"),
    (dict(motion="chainmail"), "expected one of analytic, model"),
    (dict(label_map="nnunet"), "expected one of respfit, totalsegmentator"),
    (dict(seed=-1), "phantom seed: expected a whole number >= 0, got -1"),
    (dict(four_d=True), "breath-hold pair"),
]

CLI_FLAGS = {"case": "--case", "scale": "--scale", "phases": "--phases", "label_noise": "--label-noise",
             "motion": "--motion", "label_map": "--label-map", "seed": "--seed", "four_d": "--4d"}


@pytest.mark.parametrize("options, message", BAD_OPTIONS)
def test_bad_options_are_clear_library_errors(tmp_path, options, message):
    with pytest.raises(InputError, match=re.escape(message)):
        make_phantom(tmp_path / "x", **options)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("options, message", BAD_OPTIONS)
def test_bad_options_exit_2_on_the_command_line(tmp_path, capsys, options, message):
    (key, value), = options.items()
    argv = ["phantom", "-o", str(tmp_path / "x"), CLI_FLAGS[key]] + ([] if value is True else [str(value)])
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("respfit phantom: error: ") and message in err
    assert not (tmp_path / "x").exists()


def test_existing_output_needs_force(tmp_path):
    make_phantom(tmp_path / "o", case="A", scale=0.05)
    with pytest.raises(OutputExistsError):
        make_phantom(tmp_path / "o", case="A", scale=0.05)
    res = make_phantom(tmp_path / "o", case="A", scale=0.05, seed=2, force=True)
    assert res.truth["seed"] == 2


def test_cli_writes_a_phantom(tmp_path):
    out = tmp_path / "cli"
    assert cli_main(["-q", "phantom", "-o", str(out), "--case", "C", "--scale", "0.08", "--seed", "5",
                     "--label-map", "totalsegmentator"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["case"] == "C" and truth["seed"] == 5 and truth["label_map"]["name"] == "totalsegmentator"
    assert truth["files"] == {"inhale": "inhale.nii.gz", "exhale": "exhale.nii.gz"}
    assert Path(out / "exhale.nii.gz").is_file()


# ---- into a bundle ---------------------------------------------------------------------

def _volume_centroid(surface) -> np.ndarray:
    """Centroid (world mm) of the solid a closed, outward surface bounds (divergence theorem)."""
    tri = surface.vertices[surface.faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    six_v = np.einsum("ij,ij->i", a, np.cross(b, c))
    return ((a + b + c) * six_v[:, None]).sum(axis=0) / (4.0 * six_v.sum())


@pytest.mark.slow
def test_prepare_turns_a_phantom_into_a_valid_bundle(tmp_path):
    from respfit.patient import load_patient
    from respfit.prepare import prepare

    res = make_phantom(tmp_path / "ph", case="A", scale=0.4)
    patient = prepare([res.paths["inhale"], res.paths["exhale"]], tmp_path / "bundle")
    patient = load_patient(tmp_path / "bundle")
    assert patient.states == ("inhale", "exhale") and patient.reference == "inhale"
    assert {"liver", "diaphragm", "ribs"} <= set(patient.organs)
    truth = res.truth
    for state in patient.states:
        liver = patient.surface(state, "liver")
        assert liver.volume / 1000 == pytest.approx(truth["per_state"][state]["volumes_ml"]["liver"], rel=0.05)
    moved = _volume_centroid(patient.surface("exhale", "liver")) - _volume_centroid(patient.surface("inhale", "liver"))
    expected = truth["per_state"]["exhale"]["landmarks"]["liver_centroid"]["displacement_mm"]
    np.testing.assert_allclose(moved, expected, atol=1.0)
    top = [patient.surface(s, "diaphragm").vertices[:, 2].max() for s in patient.states]
    dome = truth["per_state"]["exhale"]["landmarks"]["diaphragm_dome_apex"]["displacement_mm"][2]
    assert top[1] - top[0] == pytest.approx(dome, abs=truth["grid"]["spacing"][2])   # within a slice
    ribs = [patient.surface(s, "ribs").vertices for s in patient.states]
    np.testing.assert_allclose(ribs[0].mean(axis=0), ribs[1].mean(axis=0), atol=0.1)   # the ribs do not move
    assert patient.tetmesh("liver").tets.shape[0] > 1000


@pytest.mark.slow
@pytest.mark.parametrize("case, scale", [("B", 1.0), ("C", 0.4), ("D", 0.4)])
def test_prepare_turns_every_case_into_a_valid_bundle(tmp_path, case, scale):
    """B at its native 5 mm slices (coarser, its sheet and ribs are too few slices)."""
    from respfit.prepare import prepare

    res = make_phantom(tmp_path / "ph", case=case, scale=scale, phases=None if case in "ABC" else 2)
    states = res.truth["states"]
    patient = prepare([res.paths[s] for s in states], tmp_path / "bundle")
    assert patient.states == tuple(states) and patient.reference == states[0]
    for state in states:
        for organ in ("liver", "diaphragm", "ribs"):
            info = patient.mesh_info(state, organ)
            assert info["closed"] and info["manifold"], (state, organ, info)
        liver = patient.surface(state, "liver")
        assert liver.volume / 1000 == pytest.approx(res.truth["per_state"][state]["volumes_ml"]["liver"], rel=0.05)


@pytest.mark.slow
def test_prepare_reads_a_4d_totalsegmentator_phantom_and_derives_the_diaphragm(tmp_path):
    from respfit.prepare import prepare

    res = make_phantom(tmp_path / "ph", case="E", scale=0.25, phases=2, four_d=True, label_map="totalsegmentator")
    patient = prepare([res.paths["phase00"]], tmp_path / "bundle", labels="totalsegmentator")
    assert patient.states == ("phase00", "phase01")
    sheet = patient.surface("phase00", "diaphragm")
    # The derived sheet lies between the lung bases and the liver: under the true dome apex.
    apex = np.array(res.truth["per_state"]["phase00"]["landmarks"]["diaphragm_dome_apex"]["position_mm"])
    assert np.linalg.norm(sheet.vertices - apex, axis=1).min() < 10.0
    liver = patient.surface("phase00", "liver")
    assert liver.volume / 1000 == pytest.approx(res.truth["per_state"]["phase00"]["volumes_ml"]["liver"], rel=0.05)


# ---- motion "model": states made by respfit's own respiration model --------------------


def _box_mesh(lo, hi, angle_deg=0.0):
    """A closed box surface (8 vertices, 12 outward triangles), rotated about z by angle."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    c, s_ = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    centre = (lo + hi) / 2
    return (corners - centre) @ rot.T + centre, faces, rot, centre


@pytest.mark.parametrize("angle", [0.0, 30.0])
def test_surface_mask_of_a_box_is_exact(angle):
    from respfit.phantom.model_motion import surface_mask
    from respfit.phantom.voxelise import Grid

    grid = Grid(size=(30, 25, 20), spacing=(1.0, 1.5, 2.0), origin=(-10.0, -12.0, -15.0))
    lo, hi = np.array([-6.3, -7.7, -9.1]), np.array([9.2, 11.4, 13.3])
    vertices, faces, rot, centre = _box_mesh(lo, hi, angle)
    mask = surface_mask(vertices, faces, grid)
    k, j, i = np.meshgrid(*(np.arange(n) for n in grid.shape_zyx), indexing="ij")
    pts = np.stack([grid.origin[0] + i * grid.spacing[0], grid.origin[1] + j * grid.spacing[1],
                    grid.origin[2] + k * grid.spacing[2]], axis=-1)
    local = (pts - centre) @ rot + centre  # back into the unrotated box's frame
    inside = np.all((local > lo) & (local < hi), axis=-1)
    margin = np.min(np.abs(np.concatenate([local - lo, hi - local], axis=-1)), axis=-1)
    clear = margin > 1e-6
    assert inside.sum() > 1000
    assert np.array_equal(mask[clear], inside[clear])


def test_model_motion_needs_its_own_parameters(tmp_path):
    with pytest.raises(InputError, match="true parameters of motion 'model'"):
        Phantom(case="A", scale=0.25, model_params={"liver_stretch": 0.1})
    with pytest.raises(InputError, match="missing"):
        Phantom(case="A", scale=0.5, motion="model", model_params={"liver_stretch": 0.1})
    from respfit.phantom.model_motion import default_true_parameters

    values = default_true_parameters(CASES["A"].motion)
    values["d_ribs"] = 45.0
    with pytest.raises(InputError, match=r"d_ribs = 45 mm .*outside \[0, 30\]"):
        Phantom(case="A", scale=0.5, motion="model", model_params=values)
    p = tmp_path / "p.json"
    p.write_text('{"parameters": {}}')
    assert cli_main(["phantom", "-o", str(tmp_path / "x"), "--params", str(p)]) == 2


@pytest.mark.slow
def test_model_motion_phantom_is_the_model_at_the_true_parameters(tmp_path, capsys):
    from respfit.model.parameters import DEFAULT_SPACE, NAMES, save_params
    from respfit.phantom.model_motion import default_true_parameters

    values = default_true_parameters(CASES["A"].motion)
    values["force_z"] = 12.0
    save_params(tmp_path / "true.json", DEFAULT_SPACE.from_dict(values))
    out = tmp_path / "ph"
    assert cli_main(["phantom", "-o", str(out), "--case", "A", "--scale", "0.5", "--motion", "model",
                     "--params", str(tmp_path / "true.json")]) == 0
    # the model's reference bundle holds one state on purpose: no warning about it
    assert "one breathing state only" not in capsys.readouterr().err
    truth = json.loads((out / "truth.json").read_text())
    m = truth["motion"]
    assert m["model"] == "model" and set(m["parameters"]) == set(NAMES)
    x = np.array([m["parameters"][n]["value"] for n in NAMES])
    assert x == pytest.approx(DEFAULT_SPACE.from_dict(values), abs=1e-6)
    assert [m["parameters"][n]["unit_cube"] for n in NAMES] == pytest.approx(DEFAULT_SPACE.to_unit(x), abs=1e-6)
    assert m["parameters"]["force_z"]["unit"] == "mm"
    assert m["state_parameters"]["exhale"]["force_z"] == 12.0 and m["state_parameters"]["inhale"]["force_z"] == 0.0
    inhale = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "inhale.nii.gz")))
    exhale = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "exhale.nii.gz")))
    # the reference is the analytic phantom's reference, voxel for voxel
    analytic = Phantom(case="A", scale=0.5).label_volume("inhale")
    assert np.array_equal(inhale, analytic)
    ribs = RESPFIT_LABELS["ribs"][0]
    assert np.array_equal(inhale == ribs, exhale == ribs)  # ribs unchanged
    for organ in ("liver", "diaphragm"):
        label = RESPFIT_LABELS[organ][0]
        assert ndi.label(exhale == label)[1] == 1
    # the dome apex is a tendon point: it moves by F, and its voxels moved up by about 12 mm
    apex = truth["per_state"]["exhale"]["landmarks"]["diaphragm_dome_apex"]["displacement_mm"]
    assert apex == pytest.approx([values["force_x"], values["force_y"], 12.0], abs=1e-6)
    dia = RESPFIT_LABELS["diaphragm"][0]
    top = [np.flatnonzero((v == dia).any(axis=(1, 2))).max() for v in (inhale, exhale)]
    dz = (top[1] - top[0]) * truth["grid"]["spacing"][2]
    assert 12.0 - truth["grid"]["spacing"][2] <= dz <= 12.0 + truth["grid"]["spacing"][2]


@pytest.mark.slow
def test_a_fit_recovers_the_motion_of_a_model_phantom(tmp_path):
    """Fit a phantom moved by the model itself (scale 0.5, 3,000 evaluations): both
    organs come well below the no-motion error, the recovered motion is closer to the
    true one than half its size, vertex by vertex (surfaces simulated at the fitted and
    at the true parameters), and the tendon displacement F is recovered to 5% of its
    range. Measured: E_RMS diaphragm 3.07, liver 1.33 mm (identity 7.40, 7.28; the true
    parameters score 0.77, 0.42: the search does not reach them at this budget);
    displacement error 5.7 and 3.1 mm against true motions of 12.9 and 12.2 mm RMS.
    benchmarks/recovery.py measures it per parameter over seeds."""
    from respfit.fit import FitPlan, fit
    from respfit.optimizers import get_optimizer
    from respfit.model.parameters import DEFAULT_SPACE, INDEX, NAMES
    from respfit.patient import load_patient
    from respfit.prepare import prepare
    from respfit.problem import RespirationProblem

    ph = make_phantom(tmp_path / "ph", case="A", scale=0.5, motion="model")
    x_true = np.array([ph.truth["motion"]["parameters"][n]["value"] for n in NAMES])
    bundle = prepare([ph.paths["inhale"], ph.paths["exhale"]], tmp_path / "bundle", workers=1)
    res = fit(bundle.path, output=tmp_path / "fit.json", optimizer=get_optimizer("adaptive-ea", population_size=60),
              plan=FitPlan(budget=3000, seed=0))
    run = res["runs"][0]
    x = np.array(run["best_vector"])
    problem = RespirationProblem(load_patient(bundle.path), "exhale")
    floor = problem.report(x_true)
    fitted = problem.model.simulate(x)
    true = problem.model.simulate(x_true)
    for organ in ("diaphragm", "liver"):
        e, e0 = run["best"][organ]["rms_mm"], run["identity"][organ]["rms_mm"]
        assert floor[organ]["rms_mm"] < 0.15 * e0  # the true parameters nearly reach the target
        assert e < 0.5 * e0
        rest = problem.model.surfaces[organ].vertices
        motion_rms = np.sqrt(((true[organ] - rest) ** 2).sum(axis=1).mean())
        error_rms = np.sqrt(((fitted[organ] - true[organ]) ** 2).sum(axis=1).mean())
        assert error_rms < 0.5 * motion_rms
    for name in ("force_x", "force_y", "force_z"):
        i = INDEX[name]
        assert abs(x[i] - x_true[i]) < 0.05 * DEFAULT_SPACE.span[i]
