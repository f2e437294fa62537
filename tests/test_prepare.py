"""respfit prepare: surfaces with known answers, the bundle, and every bad input."""

from __future__ import annotations

import gzip
import json
import multiprocessing
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
import SimpleITK as sitk
import trimesh

import respfit
from respfit.cli import main
from respfit.errors import BundleError, InputError, OutputExistsError
from respfit.imaging import ImageGeometry, scan_inputs
from respfit.meshing import surface as surf
from respfit.prepare import PrepareSettings, prepare

from synthetic import SMALL, ellipsoid, oblique_direction, toy_patient, world_grid, write_labels

FAST_TETS = PrepareSettings(tet_edge_mm={"liver": 15.0, "diaphragm": 8.0})


def ellipsoid_area(a, b, c):
    """Surface area of an ellipsoid by numerical integration (exact to ~1e-6)."""
    theta = np.linspace(0, np.pi, 801)
    phi = np.linspace(0, 2 * np.pi, 1601)
    t, f = np.meshgrid(theta, phi, indexing="ij")
    st, ct, sf, cf = np.sin(t), np.cos(t), np.sin(f), np.cos(f)
    integrand = st * np.sqrt((b * c * st * cf) ** 2 + (a * c * st * sf) ** 2 + (a * b * ct) ** 2)
    return float(np.trapezoid(np.trapezoid(integrand, phi, axis=1), theta))


def pipeline(mask, geometry, target=2000):
    raw, _ = surf.marching_cubes_world(mask, geometry)
    return raw, surf.repair(surf.taubin_smooth(surf.decimate(raw, target)))


@pytest.mark.parametrize("spacing", [(1.5, 1.5, 1.5), (1.08, 1.08, 2.5)], ids=["isotropic", "anisotropic"])
def test_ellipsoid_volume_and_area_match_analytic(spacing):
    semi = (70.0, 50.0, 40.0)
    size = tuple(int(np.ceil(2 * (s + 12) / d)) for s, d in zip(semi, spacing))
    origin = tuple(-(n - 1) * d / 2 for n, d in zip(size, spacing))
    geometry = ImageGeometry(size, spacing, origin, (1, 0, 0, 0, 1, 0, 0, 0, 1))
    mask = ellipsoid(world_grid(geometry), (0, 0, 0), semi)
    _, mesh = pipeline(mask, geometry)
    quality = surf.mesh_quality(mesh)
    assert abs(quality["vertices"] - 2000) <= 0.02 * 2000
    assert quality["closed"] and quality["manifold"] and quality["consistently_oriented"] and quality["genus"] == 0
    volume = 4 / 3 * np.pi * np.prod(semi)
    assert quality["volume_mm3"] == pytest.approx(volume, rel=0.02)
    assert quality["area_mm2"] == pytest.approx(ellipsoid_area(*semi), rel=0.02)
    # outward: normals point away from the centre
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert (np.einsum("ij,ij->i", tm.face_normals, tm.triangles_center) > 0).mean() > 0.99


def test_geometry_matches_simpleitk_index_to_physical():
    geometry = ImageGeometry((20, 30, 40), (0.7, 1.1, 2.5), (12.5, -40.0, 300.0), oblique_direction(30))
    image = sitk.Image(list(geometry.size), sitk.sitkUInt8)
    image.SetSpacing(geometry.spacing)
    image.SetOrigin(geometry.origin)
    image.SetDirection(geometry.direction)
    rng = np.random.default_rng(0)
    index = rng.uniform(0, 20, size=(50, 3))
    ours = geometry.world_from_index(index)
    theirs = np.array([image.TransformContinuousIndexToPhysicalPoint(tuple(i)) for i in index])
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_oblique_direction_and_shifted_origin_give_the_world_shape(tmp_path):
    """An ellipsoid defined in world mm, voxelised on an oblique, shifted grid, comes
    back where it is in the world (and outward, though det(direction) < 0 here)."""
    direction = np.asarray(oblique_direction(35)).reshape(3, 3) @ np.diag([1.0, -1.0, 1.0])  # mirrored
    geometry = ImageGeometry((90, 80, 40), (1.2, 1.2, 2.5), (180.0, -60.0, 240.0), tuple(direction.ravel()))
    centre = geometry.world_from_index(np.array([[45.0, 40.0, 20.0]]))[0]
    semi = (30.0, 22.0, 18.0)
    mask = ellipsoid(world_grid(geometry), centre, semi)
    path = write_labels(tmp_path / "oblique.nii.gz", mask.astype(np.uint8) * 3, geometry)
    # SimpleITK reads back the same geometry we wrote.
    assert scan_inputs([path])[0].geometry.difference(geometry) is None
    raw, mesh = pipeline(mask, geometry)
    q = (mesh.vertices - centre) / semi
    radius = np.sqrt((q * q).sum(axis=1))
    assert np.abs(radius - 1).max() < 0.08  # within about a voxel of the world ellipsoid
    assert np.abs(mesh.vertices.mean(axis=0) - centre).max() < 0.5
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * np.prod(semi), rel=0.03)
    assert raw.volume > 0


def test_toy_bundle_is_complete_and_valid(toy_bundle):
    p = respfit.load_patient(toy_bundle.path)
    assert p.states == ("inhale", "exhale") and p.reference == "inhale"
    assert p.organs == ("diaphragm", "liver", "ribs") and p.tet_organs == ("diaphragm", "liver")
    for state in p.states:
        for organ in ("liver", "diaphragm"):
            info = p.mesh_info(state, organ)
            assert abs(info["vertices"] - 2000) <= 40
            assert info["closed"] and info["manifold"] and info["genus"] == 0
            assert info["components"]["kept"] == 1
            assert info["raw_distance"]["rms_mm"] < 1.0
        assert p.mesh_info(state, "ribs")["components"]["kept"] == 4
    # the liver of the toy is 0.9 L; the bundle's surface volume agrees with the voxels
    liver_voxels = (toy_patient() == 1).sum() * SMALL.voxel_volume
    assert p.surface("inhale", "liver").volume == pytest.approx(liver_voxels, rel=0.03)
    # the exhale dome is 8 mm higher
    lift = p.surface("exhale", "diaphragm").vertices[:, 2].max() - p.surface("inhale", "diaphragm").vertices[:, 2].max()
    assert lift == pytest.approx(8.0, abs=1.5)
    manifest = p.manifest
    assert manifest["inputs"][0]["sha256"] and manifest["image"]["spacing"] == [3.0, 3.0, 3.0]
    assert manifest["label_map"]["name"] == "respfit"
    assert set(manifest["libraries"]) >= {"SimpleITK", "pytetwild", "pymeshlab"}


def test_tetrahedra_are_positive_and_embed_the_surface(toy_bundle):
    p = toy_bundle
    for organ in p.tet_organs:
        mesh, emb = p.tetmesh(organ), p.embedding(organ)
        surface = p.surface(p.reference, organ)
        assert (mesh.signed_volumes > 0).all()
        assert mesh.signed_volumes.sum() == pytest.approx(surface.volume, rel=0.02)
        np.testing.assert_allclose(emb.apply(mesh), surface.vertices, atol=1e-9)
        np.testing.assert_allclose(emb.bary.sum(axis=1), 1.0, atol=1e-12)
        assert emb.bary.min() > -0.5  # vertices lie in, or just outside, their tetrahedron
        info = p.manifest["tetrahedra"][organ]
        # the tetrahedra fill the surface decimated to 500 vertices: 99% of the prepared
        # surface lies within a couple of mm of them; at a thin rim (the toy diaphragm's) a
        # few vertices sit several mm outside (their motion is extrapolated)
        assert info["min_dihedral_deg"] > 1.0
        assert info["surface_p99_outside_mm"] < 2.0 and info["surface_max_outside_mm"] < 10.0
        assert info["mesher"] == "gmsh" and info["mesher_note"] is None  # recorded as applied
        assert info["boundary_vertices"] == PrepareSettings().tet_boundary_vertices[organ]


def test_preparing_twice_gives_the_same_bundle_bit_for_bit(toy_pair, toy_bundle, tmp_path):
    # FAST_TETS are the toy bundle's settings (tests/conftest.py)
    again = prepare([toy_pair / "inhale.nii.gz", toy_pair / "exhale.nii.gz"], tmp_path / "again", workers=1,
                    settings=FAST_TETS)
    assert again.manifest["files"] == toy_bundle.manifest["files"]  # sha256 of every surface, mesh and embedding
    assert any(name.startswith("tetra/") for name in again.manifest["files"])


def test_gmsh_failure_falls_back_to_ftetwild_and_says_so(toy_pair, tmp_path, monkeypatch):
    from respfit.meshing import tetra
    from respfit.meshing.surface import MeshingError

    def refuse(surface, **_):
        raise MeshingError("gmsh could not fill the 500-vertex coarse surface: test")

    monkeypatch.setattr(tetra, "tetrahedralize_coarse", refuse)
    p = prepare([toy_pair / "inhale.nii.gz"], tmp_path / "b", organs=["liver"], workers=1, settings=FAST_TETS)
    info = p.manifest["tetrahedra"]["liver"]
    assert info["mesher"] == "ftetwild"
    assert "gmsh failed" in info["mesher_note"] and "not deterministic" in info["mesher_note"]
    assert (p.tetmesh("liver").signed_volumes > 0).all()


def test_tetrahedra_preset_from_the_command_line(toy_pair, tmp_path, capsys):
    out = tmp_path / "fine"
    code = main(["prepare", str(toy_pair / "inhale.nii.gz"), "--organs", "liver", "--tetrahedra", "fine",
                 "-o", str(out), "--workers", "1"])
    assert code == 0
    info = respfit.load_patient(out).manifest["tetrahedra"]["liver"]
    assert (info["mesher"], info["edge_length_mm"], info["boundary_vertices"]) == ("gmsh", 15.0, 1000)
    assert 0.0 <= info["surface_p99_outside_mm"] <= info["surface_max_outside_mm"]
    printed = capsys.readouterr().out
    assert "tetrahedra liver" in printed and "surface vertices outside them: 99% within" in printed
    with pytest.raises(InputError, match="--tetrahedra: got 'coarse', expected one of fast, fine, ftetwild"):
        PrepareSettings.with_tetrahedra("coarse")


def test_coarsening_removes_liver_nodes_and_keeps_the_volume(toy_bundle):
    from respfit.meshing.tetra import tetrahedralize

    surface = toy_bundle.surface(toy_bundle.reference, "liver")
    plain = tetrahedralize(surface, edge_length_mm=25.0, epsilon=5e-3)
    coarse = tetrahedralize(surface, edge_length_mm=25.0, epsilon=5e-3, coarsen=True)
    assert len(coarse.nodes) < 0.9 * len(plain.nodes)
    assert (coarse.signed_volumes > 0).all()
    assert coarse.signed_volumes.sum() == pytest.approx(surface.volume, rel=0.03)
    # the edge length reaches fTetWild (a commented-out argument once left it at its default)
    fine = tetrahedralize(surface, edge_length_mm=8.0, epsilon=5e-3)
    assert len(fine.nodes) > 1.5 * len(plain.nodes)


def test_bundle_validation_catches_damage(toy_bundle, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(toy_bundle.path, copy)
    respfit.load_patient(copy)
    ply = copy / "surfaces" / "exhale" / "liver.ply"
    ply.write_bytes(ply.read_bytes()[:-10])
    with pytest.raises(BundleError, match="liver.ply.*sha256"):
        respfit.load_patient(copy)
    ply.unlink()
    with pytest.raises(BundleError, match="liver.ply: is missing"):
        respfit.load_patient(copy)
    (copy / "patient.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        respfit.load_patient(copy)
    with pytest.raises(BundleError, match="no patient.json"):
        respfit.load_patient(tmp_path)
    with pytest.raises(BundleError, match="has no state 'phase03'.*inhale, exhale"):
        toy_bundle.surface("phase03", "liver")


@pytest.mark.parametrize("edit, entry", [
    (lambda m: m.update(states=3), "'states'"),
    (lambda m: m.update(tetrahedra=["liver"]), "'tetrahedra'"),
    (lambda m: m.update(meshes={}), "'meshes'/'inhale'"),
    (lambda m: m.update(image={}), "'image'"),
    (lambda m: m["files"].update({"/etc/passwd": "0" * 64}), "'files'/'/etc/passwd'"),
    (lambda m: m["files"].update({"../outside.ply": "0" * 64}), "'files'/'../outside.ply'"),
    (lambda m: m["meshes"]["exhale"]["liver"].update(vertices="2000"), "'meshes'/'exhale'/'liver'"),
])
def test_a_malformed_manifest_is_a_bundle_error_naming_the_entry(toy_bundle, tmp_path, edit, entry):
    # these raised TypeError or KeyError, and a listed file could lie outside the bundle
    copy = tmp_path / "copy"
    shutil.copytree(toy_bundle.path, copy)
    manifest = json.loads((copy / "patient.json").read_text())
    edit(manifest)
    (copy / "patient.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=f"entry {re.escape(entry)} is not"):
        respfit.load_patient(copy, verify_hashes=False)


def test_a_surface_with_another_vertex_count_than_recorded_is_refused(toy_bundle, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(toy_bundle.path, copy)
    shutil.copy(copy / "surfaces" / "exhale" / "ribs.ply", copy / "surfaces" / "exhale" / "liver.ply")
    patient = respfit.load_patient(copy, verify_hashes=False)
    with pytest.raises(BundleError, match="liver.ply: has .* vertices, but patient.json records"):
        patient.surface("exhale", "liver")


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
@pytest.mark.parametrize("rel", ["surfaces/exhale/liver.ply", "tetra/liver.vtu", "tetra/liver.embedding.npz"])
def test_a_damaged_mesh_file_is_a_bundle_error_not_an_exit(toy_bundle, tmp_path, rel, damage):
    # read without the hash check (as worker processes do): meshio calls sys.exit on
    # some damaged files, which would end the caller's session
    copy = tmp_path / "copy"
    shutil.copytree(toy_bundle.path, copy)
    data = (copy / rel).read_bytes()
    (copy / rel).write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"PK\x03\x04 no"}[damage])
    with pytest.raises(BundleError, match=f"{rel}: cannot be read .*prepare it again"):
        patient = respfit.load_patient(copy, verify_hashes=False)
        patient.surface("exhale", "liver"), patient.tetmesh("liver"), patient.embedding("liver")


def test_default_output_is_found_without_naming_it(toy_pair, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = main(["prepare", str(toy_pair / "inhale.nii.gz"), "--organs", "ribs"])
    assert code == 0
    assert (tmp_path / "respfit-bundle" / "patient.json").is_file()
    assert respfit.load_patient().path == Path("respfit-bundle")
    out = capsys.readouterr().out
    assert "bundle: respfit-bundle" in out and "ribs" in out


def test_4d_file_gives_one_state_per_phase(tmp_path):
    geometry = ImageGeometry((40, 36, 30), (2.0, 2.0, 2.5), (-40.0, -36.0, -37.5), (1, 0, 0, 0, 1, 0, 0, 0, 1))
    grid = world_grid(geometry)
    phases = [ellipsoid(grid, (0, 0, dz), (25, 20, 18)).astype(np.uint8) * 3 for dz in (0.0, 4.0, 8.0)]
    image = sitk.JoinSeries([sitk.GetImageFromArray(a) for a in phases])
    image.SetSpacing(geometry.spacing + (1.0,))
    image.SetOrigin(geometry.origin + (0.0,))
    sitk.WriteImage(image, str(tmp_path / "cycle.nii.gz"))
    p = prepare([tmp_path / "cycle.nii.gz"], tmp_path / "b", organs=["ribs"], workers=1)
    assert p.states == ("phase00", "phase01", "phase02")
    z = [p.surface(s, "ribs").vertices[:, 2].mean() for s in p.states]
    np.testing.assert_allclose(np.diff(z), [4.0, 4.0], atol=0.3)
    assert p.manifest["state_sources"]["phase02"]["phase"] == 2
    assert not (p.path / ".scratch").exists()


def test_totalsegmentator_style_labels_derive_a_diaphragm(tmp_path):
    labels = toy_patient(diaphragm=False)
    ts = np.zeros_like(labels)
    ts[labels == 1] = 5
    ts[labels == 3] = 100
    ts[labels == 4] = 14
    path = write_labels(tmp_path / "ts.nii.gz", ts, SMALL)
    from respfit.labelmaps import PRESETS
    from respfit.meshing.diaphragm import derive_diaphragm

    lung, liver = ts == 14, ts == 5
    sheet = derive_diaphragm(lung, liver, SMALL, thickness_mm=5.0).label_mask
    true_sheet = toy_patient() == 2
    # the sheet is where the diaphragm was: within a voxel where lung and liver meet across
    # it, within two where they part (the sheet lies midway, and is the full 5 mm thick)
    assert (sheet & ndi.binary_dilation(true_sheet)).sum() > 0.9 * sheet.sum()
    assert (sheet & ndi.binary_dilation(true_sheet, iterations=2)).sum() > 0.99 * sheet.sum()
    # and covers the diaphragm wherever the liver lies under it (within 2 voxels)
    over_liver = true_sheet & ndi.binary_dilation(liver, iterations=3)
    assert (sheet & over_liver).sum() > 0.8 * over_liver.sum()
    assert (sheet & lung).sum() < 0.05 * sheet.sum()
    p = prepare([path], tmp_path / "b", labels="totalsegmentator", organs=["diaphragm"], workers=1,
                settings=FAST_TETS)
    assert p.manifest["meshes"]["ts"]["diaphragm"]["derived"]["thickness_mm"] == 5.0
    assert PRESETS["totalsegmentator"].values("liver") == (5,)


@pytest.mark.shared_data
def test_real_totalsegmentator_example_gives_one_dome_sheet_over_the_liver(totalseg_example, tmp_path):
    p = prepare([totalseg_example / "labels.nii.gz"], tmp_path / "b", labels="totalsegmentator",
                organs=["liver", "diaphragm"], workers=1, settings=FAST_TETS)
    info = p.mesh_info("labels", "diaphragm")
    assert info["derived"] and info["components"]["kept"] == 1 and info["closed"]
    liver = p.surface("labels", "liver").vertices
    sheet = p.surface("labels", "diaphragm").vertices
    # over the top of the liver: above its centroid, within a few mm of its upper surface
    assert sheet[:, 2].min() > liver[:, 2].mean()
    d, _ = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(liver).query(sheet)
    assert np.median(d) < 8.0
    # dome-shaped: the sheet rises toward its middle (quadratic fit curves downward)
    x, y, z = (sheet - sheet.mean(axis=0)).T
    coeffs, *_ = np.linalg.lstsq(np.c_[x * x, y * y, x * y, x, y, np.ones_like(x)], z, rcond=None)
    assert coeffs[0] < 0 and coeffs[1] < 0
    assert any("touches the border" in w for w in p.warnings)  # the scan cuts the liver's top


# --- bad input: a clear error naming the file, exit 2, nothing written ----------------

def run_cli(args, capsys):
    code = main(args)
    return code, capsys.readouterr().err


def test_missing_file(tmp_path, capsys):
    code, err = run_cli(["prepare", str(tmp_path / "nope.nii.gz"), "-o", str(tmp_path / "b")], capsys)
    assert code == 2 and "nope.nii.gz: no such file" in err and "Traceback" not in err
    assert not (tmp_path / "b").exists()


def test_corrupt_nifti(tmp_path, capsys):
    good = write_labels(tmp_path / "good.nii.gz", toy_patient(), SMALL)
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 3])
    code, err = run_cli(["prepare", str(bad), "-o", str(tmp_path / "b")], capsys)
    assert code == 2 and "bad.nii.gz" in err
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(gzip.compress(b"this is not an image"))
    code, err = run_cli(["prepare", str(junk), "-o", str(tmp_path / "b")], capsys)
    assert code == 2 and "junk.nii.gz: cannot be read as an image" in err
    assert not (tmp_path / "b").exists() and not list(tmp_path.glob(".b.*"))


def test_intensity_image_is_refused(tmp_path):
    ct = (toy_patient().astype(np.float32) * 40.0 - 1000.0)
    image = sitk.GetImageFromArray(ct)
    sitk.WriteImage(image, str(tmp_path / "ct.nii.gz"))
    with pytest.raises(InputError, match="ct.nii.gz: holds 32-bit float voxels.*intensity image"):
        prepare([tmp_path / "ct.nii.gz"], tmp_path / "b")
    sitk.WriteImage(sitk.GetImageFromArray(ct.astype(np.int16)), str(tmp_path / "ct16.nii.gz"))
    with pytest.raises(InputError, match="ct16.nii.gz: has negative voxel values"):
        prepare([tmp_path / "ct16.nii.gz"], tmp_path / "b")
    many = np.arange(40 * 40 * 40, dtype=np.uint16).reshape(40, 40, 40)
    sitk.WriteImage(sitk.GetImageFromArray(many), str(tmp_path / "many.nii.gz"))
    with pytest.raises(InputError, match="many.nii.gz: has 64000 distinct values"):
        prepare([tmp_path / "many.nii.gz"], tmp_path / "b")
    assert not (tmp_path / "b").exists()


def test_absent_organ_lists_labels_present_and_map(tmp_path):
    labels = toy_patient()
    labels[labels == 1] = 0
    path = write_labels(tmp_path / "noliver.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match=r"noliver.nii.gz.*liver labels \[1\] of label map 'respfit'; labels present: 2, 3, 4"):
        prepare([path], tmp_path / "b", workers=1)
    assert not (tmp_path / "b").exists()


def test_values_that_fit_no_map_are_refused_with_the_values_found(tmp_path):
    labels = toy_patient()
    labels[labels == 1] = 9
    path = write_labels(tmp_path / "odd.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match=r"odd.nii.gz: the label values present \(2, 3, 4, 9\) fit neither"):
        prepare([path], tmp_path / "b", workers=1)
    with pytest.raises(InputError, match=r"odd.nii.gz: does not fit label map 'respfit'.*largest 9.*present: 2, 3, 4, 9"):
        prepare([path], tmp_path / "b", labels="respfit", workers=1)
    assert not (tmp_path / "b").exists()


def test_no_diaphragm_and_no_lung_bases(tmp_path):
    labels = toy_patient(diaphragm=False)
    labels[labels == 4] = 0
    path = write_labels(tmp_path / "x.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match=r"x.nii.gz.*no diaphragm \(labels \[2\]\) and no lung bases \(labels \[4\]\).*labels present: 1, 3"):
        prepare([path], tmp_path / "b", workers=1)
    only_liver = tmp_path / "map.json"
    only_liver.write_text(json.dumps({"liver": 1, "ribs": [3]}))
    with pytest.raises(InputError, match="has no diaphragm, and no lung bases"):
        prepare([path], tmp_path / "b", labels=only_liver)


def test_tiny_mask(tmp_path):
    labels = toy_patient()
    labels[labels == 1] = 0
    labels[24, 40, 48] = 1
    path = write_labels(tmp_path / "tiny.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match="tiny.nii.gz.*liver mask is tiny"):
        prepare([path], tmp_path / "b", workers=1)


def test_states_on_different_grids(tmp_path):
    a = write_labels(tmp_path / "a.nii.gz", toy_patient(), SMALL)
    shifted = ImageGeometry(SMALL.size, SMALL.spacing, (0.0, 0.0, 0.0), SMALL.direction)
    b = write_labels(tmp_path / "b.nii.gz", toy_patient(), shifted)
    with pytest.raises(InputError, match=r"b.nii.gz \(state 'b'\) is on a different grid.*origin"):
        prepare([a, b], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_existing_output_needs_force(toy_pair, tmp_path, capsys):
    out = tmp_path / "b"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, err = run_cli(["prepare", str(toy_pair / "inhale.nii.gz"), "-o", str(out), "--organs", "ribs"], capsys)
    assert code == 2 and "already exists" in err and "--force" in err
    assert (out / "keep.txt").read_text() == "mine"
    code, _ = run_cli(["prepare", str(toy_pair / "inhale.nii.gz"), "-o", str(out), "--organs", "ribs", "--force"], capsys)
    assert code == 0 and not (out / "keep.txt").exists() and (out / "patient.json").is_file()


def test_failure_in_a_later_state_leaves_nothing(toy_pair, tmp_path):
    labels = toy_patient()
    labels[labels == 3] = 7  # ribs with a value the respfit map (chosen from the reference) lacks
    broken = write_labels(tmp_path / "exhale.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match=r"exhale.nii.gz: does not fit label map 'respfit' \(1 value\(s\) outside"):
        prepare([toy_pair / "inhale.nii.gz", broken], tmp_path / "b", organs=["ribs"], workers=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exhale.nii.gz"]


def test_a_failing_worker_leaves_nothing_while_the_other_still_writes(toy_pair, tmp_path):
    # the exhale job fails at once (no liver), while the inhale job goes on writing its
    # surfaces into the staging folder: the folder was once removed under it, recreated
    # by its next write and left behind
    labels = toy_patient()
    labels[labels == 1] = 0
    broken = write_labels(tmp_path / "exhale.nii.gz", labels, SMALL)
    with pytest.raises(InputError, match="exhale.nii.gz.*liver labels"):
        prepare([toy_pair / "inhale.nii.gz", broken], tmp_path / "b", workers=2)
    for child in multiprocessing.active_children():  # any worker still running: let it finish
        child.join(timeout=120)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exhale.nii.gz"]


def test_a_script_without_a_main_guard_gets_told_how_to_fix_it(toy_pair, tmp_path):
    # spawned workers import the calling script again; without the guard they die
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from respfit.prepare import prepare\n"
        f"prepare([{str(toy_pair / 'inhale.nii.gz')!r}], {str(tmp_path / 'b')!r}, organs=['ribs'], workers=2)\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("respfit.errors.WorkerError: a worker process of prepare died")
    assert "__main__" in last and "workers=1" in last
    assert not (tmp_path / "b").exists()


def test_bad_arguments(toy_pair, tmp_path):
    src = toy_pair / "inhale.nii.gz"
    with pytest.raises(InputError, match="--organs: unknown organ 'lung'"):
        prepare([src], tmp_path / "b", organs=["liver", "lung"])
    with pytest.raises(InputError, match="--reference 'exhale' is not a state.*inhale"):
        prepare([src], tmp_path / "b", reference="exhale")
    with pytest.raises(InputError, match="--labels 'nonsense'"):
        prepare([src], tmp_path / "b", labels="nonsense")
    with pytest.raises(InputError, match="--target-vertices"):
        prepare([src], tmp_path / "b", settings=PrepareSettings(target_vertices=3))
    with pytest.raises(OutputExistsError):
        prepare([src], toy_pair)
    with pytest.raises(InputError, match="envelope epsilon for diaphragm must be 1e-4 to 5e-2, got 0.5"):
        prepare([src], tmp_path / "b", settings=PrepareSettings(tet_epsilon={"liver": 5e-3, "diaphragm": 0.5}))
    with pytest.raises(InputError, match="envelope epsilon: no value for diaphragm"):
        prepare([src], tmp_path / "b", settings=PrepareSettings(tet_epsilon={"liver": 5e-3}))
    with pytest.raises(InputError, match="edge length: no value for liver"):
        prepare([src], tmp_path / "b", settings=PrepareSettings(tet_edge_mm={"diaphragm": 20.0}))
    assert not (tmp_path / "b").exists()


def test_tetrahedra_settings_per_organ_or_one_for_all():
    with pytest.raises(InputError, match="tetrahedra mesher: got 'tetgen', expected one of gmsh, ftetwild"):
        PrepareSettings(tet_mesher="tetgen").validate()
    with pytest.raises(InputError, match="boundary vertices for liver must be 50 to 20000, got 10"):
        PrepareSettings(tet_boundary_vertices={"liver": 10, "diaphragm": 500}).validate()
    per_organ = PrepareSettings()
    assert per_organ.epsilon_for("liver") == 5e-3 and per_organ.epsilon_for("diaphragm") == 4e-3
    shared = PrepareSettings(tet_epsilon=3e-3).validate()
    assert shared.epsilon_for("liver") == shared.epsilon_for("diaphragm") == 3e-3
    shared.check_tetrahedral_organs(["liver", "diaphragm"])  # a single value covers every organ


def test_border_touching_organ_is_a_warning(tmp_path):
    labels = toy_patient()
    labels[:, :, :6][labels[:, :, :6] == 0] = 0
    labels[20:30, 30:50, 0:10] = 3  # a rib piece cut by the image border
    path = write_labels(tmp_path / "edge.nii.gz", labels, SMALL)
    p = prepare([path], tmp_path / "b", organs=["ribs"], workers=1)
    assert p.mesh_info("edge", "ribs")["touches_border"]
    assert any("ribs touches the border" in w for w in p.warnings)
    assert p.mesh_info("edge", "ribs")["closed"]


@pytest.mark.slow
def test_parallel_workers_give_the_same_surfaces(toy_pair, toy_bundle, tmp_path):
    p = prepare([toy_pair / "inhale.nii.gz", toy_pair / "exhale.nii.gz"], tmp_path / "b", workers=2, settings=FAST_TETS)
    for state in p.states:
        for organ in p.organs:
            np.testing.assert_array_equal(p.surface(state, organ).vertices, toy_bundle.surface(state, organ).vertices)


def write_dicom_series(folder: Path, labels: np.ndarray, geometry: ImageGeometry) -> Path:
    """One uint16 DICOM file per slice, one series (SimpleITK's writer)."""
    folder.mkdir()
    image = sitk.GetImageFromArray(labels.astype(np.uint16))
    image.SetSpacing(geometry.spacing)
    image.SetOrigin(geometry.origin)
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(image.GetDepth()):
        s = image[:, :, k]
        for tag, value in (("0020|000e", "1.2.826.0.1.3680043.2.1125.1.1"), ("0020|0013", str(k)),
                           ("0020|0032", "\\".join(map(str, image.TransformIndexToPhysicalPoint((0, 0, k))))),
                           ("0020|0037", "1\\0\\0\\0\\1\\0"), ("0008|0060", "CT"),
                           ("0028|0030", f"{geometry.spacing[1]}\\{geometry.spacing[0]}"),
                           ("0018|0050", str(geometry.spacing[2]))):
            s.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(s)
    return folder


@pytest.mark.parametrize("kind", ["nrrd", "mha", "dicom"])
def test_other_input_formats_give_the_same_surfaces(kind, tmp_path, toy_bundle):
    labels = toy_patient()
    if kind == "dicom":
        path = write_dicom_series(tmp_path / "inhale", labels, SMALL)
    else:
        path = write_labels(tmp_path / f"inhale.{kind}", labels, SMALL)
    p = prepare([path], tmp_path / "b", organs=["ribs"], workers=1)
    assert p.states == ("inhale",)
    np.testing.assert_allclose(p.surface("inhale", "ribs").vertices, toy_bundle.surface("inhale", "ribs").vertices,
                               atol=1e-6)


def test_sibling_nii_is_not_read_instead_of_the_gz(tmp_path):
    labels = toy_patient()
    gz = write_labels(tmp_path / "inhale.nii.gz", labels, SMALL)
    write_labels(tmp_path / "inhale.nii", np.zeros((4, 4, 4), np.uint8),
                 ImageGeometry((4, 4, 4), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), SMALL.direction))
    from respfit.imaging import read_labels

    source = scan_inputs([gz])[0]
    assert source.geometry.size == SMALL.size
    np.testing.assert_array_equal(read_labels(source), labels)


@pytest.mark.parametrize("to_group", [False, True])
def test_ctrl_c_ends_prepare_at_once_and_leaves_nothing(tmp_path, to_group):
    # SIGINT to the main process alone once left it waiting for its workers forever;
    # to the whole group (a terminal's Ctrl-C) every worker printed a traceback
    import signal
    import time

    from respfit.phantom import make_phantom

    make_phantom(tmp_path / "ph", case="A", scale=0.5)
    cli = "import sys; from respfit.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", cli, "prepare", "ph/inhale.nii.gz", "ph/exhale.nii.gz", "-o", "b"],
                            cwd=tmp_path, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".b.*.partial")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)  # until the staging folder exists: the workers are starting
    time.sleep(0.5)  # now they are meshing
    assert proc.poll() is None, "prepare ended before it could be interrupted"
    (os.killpg if to_group else os.kill)(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ph"]


@pytest.mark.parametrize("keep", [0.8, 0.3])
def test_a_truncated_nifti_is_refused_not_read_as_zeros(toy_pair, tmp_path, keep):
    # SimpleITK reads the missing tail of a truncated .nii.gz as zeros: a cut file once
    # gave a bundle with a smaller diaphragm of another genus, and no warning
    data = (toy_pair / "exhale.nii.gz").read_bytes()
    cut = tmp_path / "exhale.nii.gz"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match="exhale.nii.gz: is truncated or corrupt"):
        prepare([toy_pair / "inhale.nii.gz", cut], tmp_path / "b")
    raw = tmp_path / "raw" / "exhale.nii"
    raw.parent.mkdir()
    raw.write_bytes(gzip.decompress(data)[:-1000])
    with pytest.raises(InputError, match=r"exhale.nii: is truncated \(\d+ bytes of the \d+ its header needs\)"):
        prepare([toy_pair / "inhale.nii.gz", raw], tmp_path / "b")
    assert not (tmp_path / "b").exists()


# --- real scans: label maps, organs cut by the image, rib fragments, leftovers -------

def test_totalsegmentator_style_labels_are_detected_with_the_default_map(tmp_path):
    from respfit.phantom import make_phantom

    res = make_phantom(tmp_path / "ph", case="A", scale=0.25, label_map="totalsegmentator")
    p = prepare([res.paths["inhale"], res.paths["exhale"]], tmp_path / "b", organs=["liver", "ribs"], workers=1,
                settings=FAST_TETS)
    assert p.label_map_name == "totalsegmentator"
    assert p.manifest["label_map"]["requested"] == "auto"
    assert "TotalSegmentator output" in p.manifest["label_map"]["reason"]
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(res.paths["inhale"])))
    voxels_ml = (labels == 5).sum() * p.geometry.voxel_volume / 1000
    assert p.surface("inhale", "liver").volume / 1000 == pytest.approx(voxels_ml, rel=0.05)


@pytest.mark.shared_data
def test_the_real_totalsegmentator_example_is_read_with_its_map_by_default(totalseg_example, tmp_path, caplog):
    import logging

    caplog.set_level(logging.INFO, logger="respfit.prepare")
    path = totalseg_example / "labels.nii.gz"
    p = prepare([path], tmp_path / "b", organs=["liver", "ribs"], workers=1, settings=FAST_TETS)
    assert p.label_map_name == "totalsegmentator"
    assert "label map totalsegmentator (chosen by --labels auto: 61 label values up to 117" in caplog.text
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(path)))
    liver_ml = (labels == 5).sum() * 27.0 / 1000  # 3 mm voxels
    assert 800 < liver_ml < 2500  # a sensible liver, not the spleen (label 1)
    assert p.surface("labels", "liver").volume / 1000 == pytest.approx(liver_ml, rel=0.03)
    assert any("one breathing state only" in w for w in p.warnings)
    assert "z_max" in p.border_faces("labels", "liver")  # the scan cuts the liver's top
    with pytest.raises(InputError, match=r"labels.nii.gz: does not fit label map 'respfit'.*"
                                         r"use --labels totalsegmentator"):
        prepare([path], tmp_path / "c", labels="respfit", workers=1)
    assert not (tmp_path / "c").exists()


def test_a_one_state_bundle_is_prepared_with_a_warning(toy_pair, tmp_path, capsys):
    code = main(["prepare", str(toy_pair / "inhale.nii.gz"), "-o", str(tmp_path / "b"), "--organs", "ribs",
                 "--workers", "1"])
    assert code == 0
    assert "'respfit fit' needs a second state" in capsys.readouterr().err


def test_a_failing_4d_phase_is_named_by_the_users_file_and_phase(tmp_path):
    labels = [toy_patient(), toy_patient(lift_mm=4.0), toy_patient(lift_mm=8.0)]
    labels[2][labels[2] == 1] = 0  # phase 2 lost its liver
    image = sitk.JoinSeries([sitk.GetImageFromArray(a) for a in labels])
    image.SetSpacing(SMALL.spacing + (1.0,))
    image.SetOrigin(SMALL.origin + (0.0,))
    path = tmp_path / "ct4d.nii.gz"
    sitk.WriteImage(image, str(path))
    with pytest.raises(InputError) as err:
        prepare([path], tmp_path / "b", organs=["liver"], workers=1, settings=FAST_TETS)
    assert str(err.value).startswith(f"{path} phase 2: no voxel carries the liver labels [1]")
    assert ".partial" not in str(err.value) and ".scratch" not in str(err.value)


def rib_grid() -> ImageGeometry:
    """1 x 1 x 3 mm voxels: in-plane axes are subsampled by 3 for contouring."""
    return ImageGeometry((40, 40, 20), (1.0, 1.0, 3.0), (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))


def rib_pieces(thin: bool, thick: bool = True) -> np.ndarray:
    """(z, y, x) uint8 ribs (3): a thick bar, and a line one voxel across lying between
    the contouring grid's samples (lost on the shared, subsampled grid)."""
    labels = np.zeros((20, 40, 40), np.uint8)
    if thick:
        labels[5:15, 5:15, 5:15] = 3
    if thin:
        labels[:, 28, 28] = 3  # 20 slices x 3 mm^3 = 60 mm^3, over the 50 mm^3 size limit
    return labels


def test_a_rib_piece_too_thin_for_the_shared_grid_is_contoured_on_its_own(tmp_path):
    mask = rib_pieces(thin=True).astype(bool)
    raw, used = surf.marching_cubes_pieces(mask, rib_grid())
    assert used == {"0.8": 1, "0.5 (own grid)": 1}
    assert surf.count_components(raw) == 2
    line = raw.vertices[raw.vertices[:, 0] > 20]
    assert np.allclose(line[:, :2].mean(axis=0), [28.0, 28.0], atol=0.2)  # where the line is
    path = write_labels(tmp_path / "inhale.nii.gz", rib_pieces(thin=True), rib_grid())
    p = prepare([path], tmp_path / "b", organs=["ribs"], workers=1)
    info = p.mesh_info("inhale", "ribs")
    assert info["components"]["kept"] == 2 and info["components"]["dropped"] == 0
    assert info["closed"] and info["manifold"] and info["border_faces"] == ["z_min", "z_max"]  # the line's ends
    assert not any("left out" in w for w in p.warnings)


def test_a_thin_rib_is_contoured_with_less_blur_rather_than_lost():
    labels = np.zeros((20, 40, 40), bool)
    labels[8, 10:30, 10:30] = True  # a plate one slice thick: erased by the default blur
    _, used = surf.marching_cubes_pieces(labels, rib_grid())
    assert used == {"0.5": 1}


def test_only_the_reference_states_ribs_are_required(tmp_path):
    ref = write_labels(tmp_path / "inhale.nii.gz", rib_pieces(thin=False), rib_grid())
    tiny = np.zeros_like(rib_pieces(thin=False))
    tiny[8:10, 20:22, 20:22] = 3  # 24 mm^3: under the size limit
    other = write_labels(tmp_path / "exhale.nii.gz", tiny, rib_grid())
    p = prepare([ref, other], tmp_path / "b", organs=["ribs"], workers=1)
    assert p.has_surface("inhale", "ribs") and not p.has_surface("exhale", "ribs")
    # the reference state with no usable rib left is the error
    thin_only = write_labels(tmp_path / "thin.nii.gz", tiny, rib_grid())
    with pytest.raises(InputError, match=r"thin.nii.gz \(state 'thin'\): every ribs piece is under 50.0 mm\^3"):
        prepare([thin_only, ref], tmp_path / "c", organs=["ribs"], workers=1)
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
@pytest.mark.parametrize("case", list("ABCDE"))
def test_every_phantom_case_prepares_at_a_quarter_scale(case, tmp_path):
    from respfit.phantom import make_phantom

    res = make_phantom(tmp_path / "ph", case=case, scale=0.25)
    states = res.truth["states"]
    p = prepare([res.paths[s] for s in states], tmp_path / "b", workers=2)
    assert p.states == tuple(states) and p.tet_organs == ("diaphragm", "liver")
    assert p.mesh_info(p.reference, "ribs")["closed"]


def test_the_default_worker_count_is_capped_by_memory():
    from respfit.prepare import MEMORY_BUDGET_BYTES, WORKER_BASE_BYTES, prepare_workers, job_memory_bytes

    largest = 512 * 512 * 287  # phantom case E at full size
    for cores in (1, 2, 8, 32, 128):
        n = prepare_workers(largest, 10, cores=cores)
        assert 1 <= n <= cores and WORKER_BASE_BYTES + n * job_memory_bytes(largest) <= MEMORY_BUDGET_BYTES
    assert prepare_workers(largest, 10, cores=32) < 8
    assert prepare_workers(96 * 80 * 48, 10, cores=32) == 10  # small volumes: one worker per job
    assert prepare_workers(96 * 80 * 48, 2, cores=1) == 1


def test_a_later_prepare_removes_what_a_killed_prepare_left(tmp_path):
    import signal
    import time

    from respfit.phantom import make_phantom

    make_phantom(tmp_path / "ph", case="A", scale=0.5)
    cli = "import sys; from respfit.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", cli, "prepare", "ph/inhale.nii.gz", "ph/exhale.nii.gz", "-o", "b"],
                            cwd=tmp_path, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".b.*.partial/.respfit-owner.json")) and time.monotonic() < deadline:
        assert proc.poll() is None, "prepare ended before it could be killed"
        time.sleep(0.05)
    time.sleep(0.5)  # its workers are meshing
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    left = list(tmp_path.glob(".b.*.partial"))
    assert len(left) == 1  # SIGKILL cannot be caught: the staging folder stays
    if sys.platform.startswith("linux"):  # its workers end with it, even those still starting up
        def in_folder():
            out = []
            for proc_dir in Path("/proc").iterdir():
                try:
                    if proc_dir.name.isdigit() and Path(os.readlink(proc_dir / "cwd")) == tmp_path:
                        out.append(int(proc_dir.name))
                except OSError:
                    pass
            return out
        deadline = time.monotonic() + 20
        while in_folder() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not in_folder()
    p = prepare([tmp_path / "ph" / "inhale.nii.gz"], tmp_path / "b", organs=["ribs"], workers=1)
    assert not left[0].exists() and p.path.is_dir()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["b", "ph"]


def test_a_staging_folder_whose_owner_runs_is_left_alone(tmp_path):
    from respfit.prepare.staging import OWNER_FILE, owner_record, remove_stale_staging

    output = tmp_path / "b"

    def staging(name, **change):
        folder = tmp_path / f".b.{name}.partial"
        folder.mkdir()
        (folder / OWNER_FILE).write_text(json.dumps({**owner_record(output), **change}))
        return folder

    live = staging("live")  # this very process
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    gone = staging("gone", pid=dead.pid)
    reused = staging("reused", start_time="1")  # this pid, but another process's start time
    elsewhere = staging("elsewhere", pid=dead.pid, host="another-machine")
    other_output = staging("other", pid=dead.pid, output=str(tmp_path / "b.x"))
    unowned = tmp_path / ".b.unowned.partial"
    unowned.mkdir()
    assert sorted(remove_stale_staging(output)) == sorted([gone, reused])
    assert live.exists() and elsewhere.exists() and other_output.exists() and unowned.exists()
