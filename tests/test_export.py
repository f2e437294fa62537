"""respfit export: displacement fields (NIfTI), glTF, ParaView, Dice and HD95, on a real
small fit of a phantom; the fields read back with SimpleITK as a user reads them."""

from __future__ import annotations

import json
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from export_fixtures import phantom_fit  # noqa: F401 - a fixture
from respfit.cli import main
from respfit.export.fields import default_band_mm, output_grid, sample, state_fields
from respfit.export.motion import fitted_motion, frame_weights
from respfit.export.nifti import write_boxed
from respfit.export.overlap import dice, hd95
from respfit.imaging import ImageGeometry
from respfit.meshing.tetra import embed


def _transform(path) -> sitk.DisplacementFieldTransform:
    return sitk.DisplacementFieldTransform(sitk.Cast(sitk.ReadImage(str(path)), sitk.sitkVectorFloat64))


@pytest.fixture(scope="module")
def exported(phantom_fit):
    folder, fit = phantom_fit
    out = folder / "fit-export"
    assert main(["-q", "export", str(fit), "-o", str(out)]) == 0
    return folder, fit, out, json.loads((out / "export.json").read_text())


# --- the pieces ------------------------------------------------------------------------

def test_streamed_nifti_is_what_simpleitk_reads_and_writes(tmp_path):
    direction = (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # oblique axes: the affine is exercised
    grid = ImageGeometry((9, 7, 6), (1.5, 2.0, 3.0), (10.0, -20.0, 30.0), direction)
    box = np.random.default_rng(0).normal(size=(3, 3, 2, 4)).astype(np.float32)  # components first
    write_boxed(tmp_path / "f.nii.gz", grid, (2, 1, 1), box)
    image = sitk.ReadImage(str(tmp_path / "f.nii.gz"))
    assert image.GetNumberOfComponentsPerPixel() == 3
    assert image.GetSize() == grid.size
    assert np.allclose(image.GetSpacing(), grid.spacing) and np.allclose(image.GetOrigin(), grid.origin)
    assert np.allclose(image.GetDirection(), direction, atol=1e-6)
    full = np.zeros((6, 7, 9, 3), np.float32)
    full[1:4, 1:3, 2:6] = np.moveaxis(box, 0, -1)
    assert np.array_equal(sitk.GetArrayFromImage(image), full)
    # the components as SimpleITK itself writes and reads a vector image (LPS, unchanged)
    ref = sitk.GetImageFromArray(full, isVector=True)
    ref.SetSpacing(grid.spacing), ref.SetOrigin(grid.origin), ref.SetDirection(direction)
    sitk.WriteImage(ref, str(tmp_path / "ref.nii.gz"))
    assert np.array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "ref.nii.gz"))), full)
    # the same field gives the same bytes (no time in the gzip header)
    write_boxed(tmp_path / "g.nii.gz", grid, (2, 1, 1), box)
    assert (tmp_path / "f.nii.gz").read_bytes() == (tmp_path / "g.nii.gz").read_bytes()


def test_frame_weights_pass_through_the_states_and_loop():
    times = [0.2, 0.5, 0.7]
    t, w = frame_weights(times, 10)
    assert t.tolist() == [k / 10 for k in range(10)]
    assert np.allclose(w[0], 0.0)  # the reference at t = 0
    assert np.allclose(w[5], [0, 1, 0]) and np.allclose(w[7], [0, 0, 1]) and np.allclose(w[2], [1, 0, 0])
    _, fine = frame_weights(times, 1000)
    assert np.abs(np.diff(fine, axis=0)).max() < 0.02  # smooth, and no jump where the cycle closes
    assert np.abs(fine[-1] - fine[0]).max() < 0.02


def test_dice_and_hd95_of_known_masks():
    a = np.zeros((20, 20, 20), bool)
    a[5:15, 5:15, 5:15] = True
    b = np.roll(a, 2, axis=2)
    assert dice(a, a) == 1.0 and hd95(a, a, (1.0, 1.0, 1.0)) == 0.0
    assert dice(a, b) == pytest.approx(0.8)
    assert hd95(a, b, (1.0, 1.0, 3.0)) == pytest.approx(6.0)  # two voxels of 3 mm along x
    assert hd95(a, np.zeros_like(a), (1.0, 1.0, 1.0)) is None


def test_a_motion_the_grid_resolves_moves_the_surfaces_to_within_0_1_mm(phantom_fit, tmp_path):
    """An affine motion of the model's nodes: its field is affine, so trilinear
    interpolation is exact and the written forward field, read by SimpleITK, moves
    every reference surface vertex where the model's embedding moves it."""
    folder, fit = phantom_fit
    motion = fitted_motion(fit)
    a = np.array([[1.02, 0.01, 0.0], [0.0, 0.97, 0.03], [0.02, 0.0, 1.05]])
    b = np.array([1.5, -2.0, 9.0])
    moved = {o: motion.rest_nodes[o] @ a.T + b for o in motion.organs}
    grid = motion.patient.geometry
    band = default_band_mm(grid, motion.outside_mm())
    fields = state_fields(grid, motion.organs, motion.rest_nodes, moved, motion.tets, band_mm=band)
    write_boxed(tmp_path / "fwd.nii.gz", grid, fields.forward.lo, fields.forward.values)
    write_boxed(tmp_path / "bwd.nii.gz", grid, fields.backward.lo, fields.backward.values)
    forward, backward = _transform(tmp_path / "fwd.nii.gz"), _transform(tmp_path / "bwd.nii.gz")
    for organ in motion.organs:
        emb, mesh = motion.embeddings[organ], motion.patient.tetmesh(organ)
        want = emb.apply(mesh, moved[organ])  # how the model moves the prepared surface
        rest = motion.surfaces[organ].vertices
        got = np.array([forward.TransformPoint(tuple(p)) for p in rest])
        assert np.abs(got - want).max() < 0.1
        back = np.array([backward.TransformPoint(tuple(p)) for p in want])  # the state's points come from
        assert np.abs(back - rest).max() < 0.1


# --- the command on a real fit ------------------------------------------------------------

def test_export_writes_every_file_on_the_reference_grid(exported):
    folder, fit, out, summary = exported
    state = "exhale"
    grid = summary["reference_grid"]
    for name in ("displacement_forward", "displacement_backward", "model_mask", "state_mask"):
        image = sitk.ReadImage(str(out / state / f"{name}.nii.gz"))
        assert list(image.GetSize()) == grid["size"]
        assert np.allclose(image.GetSpacing(), grid["spacing"]) and np.allclose(image.GetOrigin(), grid["origin"])
        assert image.GetNumberOfComponentsPerPixel() == (3 if name.startswith("displacement") else 1)
        assert summary["states"][state]["files"][name]["bytes"] == (out / state / f"{name}.nii.gz").stat().st_size
    codes = np.unique(sitk.GetArrayFromImage(sitk.ReadImage(str(out / state / "model_mask.nii.gz"))))
    assert set(codes.tolist()) == {0, 1, 2, 255}  # outside, liver, diaphragm, band
    for key in ("time_s", "peak_memory_gib", "total_bytes"):
        assert summary[key] > 0
    assert (out / "breathing.glb").is_file() and (out / "breathing.pvd").is_file()


def test_inside_the_tetrahedra_the_field_is_the_models_own_motion(exported):
    """At every voxel centre inside the tetrahedra, the written forward field equals the
    node displacements interpolated barycentrically in the tetrahedron holding it
    (found independently, by respfit.meshing.tetra.embed)."""
    folder, fit, out, summary = exported
    motion = fitted_motion(fit)
    state = motion.states[0]
    field = sitk.GetArrayFromImage(sitk.ReadImage(str(out / state.state / "displacement_forward.nii.gz")))
    mask = sitk.GetArrayFromImage(sitk.ReadImage(str(out / state.state / "model_mask.nii.gz")))
    grid = motion.patient.geometry
    for organ, code in (("liver", 1), ("diaphragm", 2)):
        kji = np.argwhere(mask == code)
        assert len(kji) > 50
        points = grid.world_from_index(kji[:, ::-1].astype(float))
        emb, _ = embed(points, motion.patient.tetmesh(organ))
        want = emb.apply(motion.patient.tetmesh(organ), state.nodes[organ]) - points
        got = field[kji[:, 0], kji[:, 1], kji[:, 2]]
        assert np.abs(got - want).max() < 1e-3


def test_the_forward_field_moves_the_surfaces_as_reported(exported):
    """The surface check of export.json is what SimpleITK's transform of the file gives."""
    folder, fit, out, summary = exported
    motion = fitted_motion(fit)
    state = motion.states[0]
    forward = _transform(out / state.state / "displacement_forward.nii.gz")
    for organ in motion.organs:
        rest = motion.surfaces[organ].vertices
        got = np.array([forward.TransformPoint(tuple(p)) for p in rest])
        err = np.linalg.norm(got - state.vertices[organ], axis=1)
        check = summary["states"][state.state]["surface_check"][organ]
        assert check["rms_mm"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))), abs=1e-4)
        # most of the surface is reproduced to a fraction of a voxel; the rest is the
        # trilinear interpolation of a piecewise-linear motion across tetrahedra
        assert np.median(err) < 0.1
        assert check["p95_mm"] < min(motion.patient.geometry.spacing)


def test_the_backward_field_warps_the_labels_as_simpleitk_does(exported):
    """SimpleITK's Resample through the whole written backward field gives the warped
    labels whose Dice export.json reports, and they match the state better than no motion."""
    folder, fit, out, summary = exported
    reference = sitk.ReadImage(str(folder / "phantom" / "inhale.nii.gz"))
    target = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "phantom" / "exhale.nii.gz")))
    warped = sitk.GetArrayFromImage(sitk.Resample(reference, reference, _transform(out / "exhale" / "displacement_backward.nii.gz"),
                                                  sitk.sitkNearestNeighbor, 0))
    overlap = summary["states"]["exhale"]["overlap"]
    for organ, label in (("liver", 1), ("diaphragm", 2)):
        assert dice(warped == label, target == label) == pytest.approx(overlap[organ]["warped"]["dice"], abs=1e-9)
        assert overlap[organ]["warped"]["dice"] > overlap[organ]["no_motion"]["dice"]
        assert overlap[organ]["warped"]["hd95_mm"] <= overlap[organ]["no_motion"]["hd95_mm"]
    inversion = summary["states"]["exhale"]["inversion_error"]
    assert inversion["voxels"] > 100 and inversion["p95_mm"] < min(summary["reference_grid"]["spacing"])


def test_glb_reads_back_with_one_morph_target_per_state_and_a_looping_animation(exported):
    import pygltflib
    import trimesh

    folder, fit, out, summary = exported
    gltf = pygltflib.GLTF2.load(str(out / "breathing.glb"))
    assert gltf.asset.version == "2.0"
    assert [m.name for m in gltf.meshes] == ["diaphragm", "diaphragm error", "liver", "liver error"]
    for mesh in gltf.meshes:
        assert mesh.extras["targetNames"] == ["exhale"]
        assert len(mesh.primitives[0].targets) == 1
    (animation,) = gltf.animations
    times = gltf.accessors[animation.samplers[0].input]
    assert times.min == [0.0] and times.max == [4.0]  # reference at both ends: it loops
    assert len(animation.channels) == 4
    scene = trimesh.load(str(out / "breathing.glb"))
    assert len(scene.geometry) == 4


def test_glb_passes_the_khronos_validator(exported):
    validator = _gltf_validator()
    folder, fit, out, summary = exported
    script = ("const v = require(process.argv[1]); const fs = require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2]))).then(r => "
              "console.log(JSON.stringify(r.issues)));")
    done = subprocess.run(["node", "-e", script, str(validator), str(out / "breathing.glb")], capture_output=True,
                          text=True, timeout=120, check=True)
    issues = json.loads(done.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def _gltf_validator() -> Path:
    """The npm package gltf-validator: ``$RESPFIT_NODE_MODULES`` or ``.ci/node_modules``."""
    import os

    roots = [os.environ.get("RESPFIT_NODE_MODULES"), Path(__file__).resolve().parents[1] / ".ci" / "node_modules"]
    for root in roots:
        if root and (Path(root) / "gltf-validator" / "package.json").is_file() and shutil.which("node"):
            return Path(root) / "gltf-validator"
    pytest.skip("the glTF validator is not installed (npm install gltf-validator into .ci/node_modules, as .ci/run "
                "does, or set RESPFIT_NODE_MODULES)")


def test_pvd_lists_the_pieces_meshio_reads(exported):
    import meshio

    folder, fit, out, summary = exported
    datasets = ET.parse(out / "breathing.pvd").getroot().find("Collection").findall("DataSet")
    assert {float(d.get("timestep")) for d in datasets} == {0.0, 0.5}
    assert len(datasets) == 2 * 4  # two steps, surface and tetrahedra of two organs
    piece = next(d for d in datasets if d.get("name") == "liver_surface" and float(d.get("timestep")) == 0.5)
    mesh = meshio.read(out / piece.get("file"))
    assert set(mesh.point_data) == {"displacement_mm", "error_mm"}
    assert np.abs(mesh.point_data["displacement_mm"]).max() > 1.0


@pytest.mark.slow
def test_export_frames_and_a_coarse_grid(phantom_fit, tmp_path):
    folder, fit = phantom_fit
    out = tmp_path / "frames"
    assert main(["-q", "export", str(fit), "-o", str(out), "--frames", "4", "--spacing", "8", "--no-overlap"]) == 0
    summary = json.loads((out / "export.json").read_text())
    assert summary["grid"]["spacing"] == [8.0, 8.0, 8.0]
    assert [f["t"] for f in summary["frames"]] == [0.0, 0.25, 0.5, 0.75]
    assert summary["frames"][2]["weights"] == pytest.approx({"exhale": 1.0})
    for f in range(4):
        assert (out / "frames" / f"frame_{f:03d}" / "displacement_forward.nii.gz").is_file()
    # the frame at the state is the state's field
    a = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "frames" / "frame_002" / "displacement_forward.nii.gz")))
    b = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "exhale" / "displacement_forward.nii.gz")))
    assert np.allclose(a, b, atol=1e-4)
    assert len(ET.parse(out / "breathing_frames.pvd").getroot().find("Collection").findall("DataSet")) == 4 * 4


@pytest.mark.slow
def test_smooth_extension_fills_outside_the_model_and_keeps_it_inside(phantom_fit, tmp_path):
    folder, fit = phantom_fit
    out = tmp_path / "smooth"
    assert main(["-q", "export", str(fit), "-o", str(out), "--extend", "smooth", "--spacing", "6", "--no-overlap"]) == 0
    plain = tmp_path / "plain"
    assert main(["-q", "export", str(fit), "-o", str(plain), "--spacing", "6", "--no-overlap"]) == 0
    read = lambda p: sitk.GetArrayFromImage(sitk.ReadImage(str(p / "exhale" / "displacement_forward.nii.gz")))  # noqa: E731
    mask = sitk.GetArrayFromImage(sitk.ReadImage(str(plain / "exhale" / "model_mask.nii.gz"))) > 0
    smooth, zero = read(out), read(plain)
    assert np.array_equal(smooth[mask], zero[mask])
    assert np.abs(zero[~mask]).max() == 0.0 and np.abs(smooth[~mask]).max() > 1.0


@pytest.mark.slow
def test_missing_labels_skip_the_overlap_with_the_reason(phantom_fit, tmp_path):
    folder, fit = phantom_fit
    labels = folder / "phantom" / "exhale.nii.gz"
    moved = folder / "exhale-moved.nii.gz"
    labels.rename(moved)
    try:
        assert main(["-q", "export", str(fit), "-o", str(tmp_path / "x"), "--spacing", "8"]) == 0
    finally:
        moved.rename(labels)
    overlap = json.loads((tmp_path / "x" / "export.json").read_text())["states"]["exhale"]["overlap"]
    assert "exhale.nii.gz" in overlap["skipped"] and "is not there" in overlap["skipped"]


def test_bad_input_is_one_line_and_writes_nothing(phantom_fit, tmp_path, capsys):
    folder, fit = phantom_fit
    assert main(["export", str(fit), "-o", str(tmp_path / "a"), "--state", "phase07"]) == 2
    err = capsys.readouterr().err
    assert "--state phase07" in err and "exhale" in err and "Traceback" not in err
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    assert main(["export", str(fit), "-o", str(tmp_path / "b")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["export", str(fit), "-o", str(tmp_path / "c"), "--frames", "1"]) == 2
    assert "--frames" in capsys.readouterr().err


def test_labels_without_a_diaphragm_have_it_derived_for_the_overlap(tmp_path):
    """TotalSegmentator-style labels (no diaphragm class): the warped-label overlap
    derives the diaphragm as prepare does, on prepare's own grid."""
    ph, bundle, fit = tmp_path / "ph", tmp_path / "bundle", tmp_path / "fit.json"
    assert main(["-q", "phantom", "--scale", "0.25", "--label-map", "totalsegmentator", "-o", str(ph)]) == 0
    assert main(["-q", "prepare", str(ph / "inhale.nii.gz"), str(ph / "exhale.nii.gz"), "-o", str(bundle),
                 "--workers", "1", "--diaphragm-max-gap", "25"]) == 0  # the quarter-scale grid leaves a wider gap
    assert main(["-q", "fit", str(bundle), "--budget", "60", "--workers", "1", "-o", str(fit),
                 "--set", "population_size=20"]) == 0
    assert main(["-q", "export", str(fit), "-o", str(tmp_path / "x"), "--spacing", "6"]) == 0
    overlap = json.loads((tmp_path / "x" / "export.json").read_text())["states"]["exhale"]["overlap"]
    assert "skipped" not in overlap, overlap
    assert 0 < overlap["diaphragm"]["no_motion"]["dice"] < 1 and 0 < overlap["diaphragm"]["warped"]["dice"] <= 1
