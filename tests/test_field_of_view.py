"""The field-of-view rule: the part of a simulated surface beyond a cut target's
image border is left out of E_RMS, and nothing changes without border contact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from respfit.errors import InputError
from respfit.field_of_view import MARGIN_VOXELS, FieldOfView
from respfit.geometry import Surface
from respfit.imaging import ImageGeometry
from respfit.metrics import SurfaceMetric

from synthetic import oblique_direction, write_labels

IDENTITY = (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)


def sphere(radius=50.0, centre=(0.0, 0.0, 0.0), subdivisions=4) -> Surface:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Surface(np.asarray(mesh.vertices) + np.asarray(centre), np.asarray(mesh.faces, dtype=np.int64))


def test_only_the_touched_faces_clip_at_the_margin():
    grid = ImageGeometry((11, 11, 11), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0), IDENTITY)  # voxel centres 0..20 mm
    top = FieldOfView(grid, ("z_max",))
    z = np.array([[10, 10, 15.9], [10, 10, 16.1], [-50, 70, 0.0]])  # the limit: 20 - 2 voxels = 16 mm
    assert top.inside(z).tolist() == [True, False, True]  # the faces not touched do not clip
    both = FieldOfView(grid, ("x_min", "z_max"), margin_voxels=1.0)
    assert both.inside([[1.9, 0, 0], [2.1, 0, 18.1], [2.1, 0, 17.9]]).tolist() == [False, False, True]


def test_an_oblique_image_clips_along_its_own_planes():
    grid = ImageGeometry((10, 12, 8), (1.5, 1.0, 3.0), (5.0, -4.0, 2.0), oblique_direction(30.0))
    fov = FieldOfView(grid, ("y_max",))
    index = np.random.default_rng(1).uniform(-3, 14, size=(400, 3))
    expected = index[:, 1] <= grid.size[1] - 1 - MARGIN_VOXELS
    assert fov.inside(grid.world_from_index(index)).tolist() == expected.tolist()


def test_bad_faces_or_margins_are_refused():
    grid = ImageGeometry((4, 4, 4), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), IDENTITY)
    with pytest.raises(InputError, match="unknown image face"):
        FieldOfView(grid, ("top",))
    with pytest.raises(InputError, match="margin_voxels must be a number >= 0"):
        FieldOfView(grid, ("z_max",), margin_voxels=-1)
    with pytest.raises(InputError, match="field_of_view: expected a respfit.field_of_view.FieldOfView"):
        SurfaceMetric(sphere().faces, sphere(), field_of_view=("z_max",))


def test_the_metric_leaves_out_the_cap_and_normalises_by_the_area_kept():
    target = sphere(50.0)
    moved = sphere(50.0, centre=(0.0, 0.0, 3.0))
    # voxel centres z = -60 .. 30 mm: the kept part ends 2 voxels (4 mm) lower, at z = 26
    grid = ImageGeometry((61, 61, 46), (2.0, 2.0, 2.0), (-60.0, -60.0, -60.0), IDENTITY)
    fov = FieldOfView(grid, ("z_max",))
    clipped = SurfaceMetric(moved.faces, target, field_of_view=fov)
    whole = SurfaceMetric(moved.faces, target)
    e = clipped.error(moved.vertices)
    # the sphere's cap above z = 26: height 3 + 50 - 26 = 27 mm, area fraction h / 2R (Archimedes)
    assert e.excluded_fraction == pytest.approx(27.0 / 100.0, rel=0.02)
    assert e.area == pytest.approx((1 - e.excluded_fraction) * whole.error(moved.vertices).area, rel=1e-12)
    points, weights, d = whole.sample_distances(moved.vertices)
    keep = fov.inside(points)
    assert e.rms == pytest.approx(np.sqrt((weights[keep] * d[keep] ** 2).sum() / weights[keep].sum()), rel=1e-12)
    assert clipped.rms(moved.vertices) == e.rms
    vd = clipped.vertex_distances(moved.vertices)
    assert np.isnan(vd[moved.vertices[:, 2] > 26.5]).all() and not np.isnan(vd[moved.vertices[:, 2] < 25.5]).any()
    assert whole.error(moved.vertices).excluded_fraction == 0.0


def test_a_surface_wholly_outside_is_measured_whole():
    target = sphere(20.0)
    grid = ImageGeometry((10, 10, 10), (2.0, 2.0, 2.0), (-200.0, -200.0, -200.0), IDENTITY)  # far below
    clipped = SurfaceMetric(target.faces, target, field_of_view=FieldOfView(grid, ("z_max",)))
    e = clipped.error(target.vertices)
    assert e.excluded_fraction == 0.0 and e.rms == pytest.approx(SurfaceMetric(target.faces, target).rms(target.vertices))


# --- end to end: a breathing pair whose target is cut by the top of its image ---------

@pytest.fixture(scope="module")
def cut_and_whole_pair(tmp_path_factory):
    """Phantom A at scale 0.4, and the same pair cropped just above the reference
    (inhale) diaphragm: the exhale liver and dome reach the cropped image's top."""
    from respfit.phantom import phantom_volumes
    from respfit.prepare import prepare

    folder = tmp_path_factory.mktemp("fov")
    pv = phantom_volumes(case="A", scale=0.4)
    g = pv.grid
    inhale, exhale = pv.volumes["inhale"], pv.volumes["exhale"]
    top = int(np.flatnonzero((inhale == 2).any(axis=(1, 2)))[-1]) + 1  # one slice above the inhale sheet
    bundles = {}
    for name, slices in (("cut", top + 1), ("whole", g.size[2])):
        geometry = ImageGeometry((g.size[0], g.size[1], slices), g.spacing, g.origin, g.direction)
        d = folder / name
        d.mkdir()
        write_labels(d / "inhale.nii.gz", inhale[:slices], geometry)
        write_labels(d / "exhale.nii.gz", exhale[:slices], geometry)
        bundles[name] = prepare([d / "inhale.nii.gz", d / "exhale.nii.gz"], d / "bundle", workers=1)
    return folder, bundles


def fit_pair(bundle, out, field_of_view):
    from respfit.fit import FitPlan, fit
    from respfit.optimizers import get_optimizer
    from respfit.problem import ProblemOptions

    return fit(bundle.path, output=out, optimizer=get_optimizer("adaptive-ea", population_size=16),
               plan=FitPlan(budget=160, seed=1), problem=ProblemOptions(field_of_view=field_of_view), workers=1)["runs"][0]


@pytest.mark.slow
def test_a_cut_target_is_fitted_without_an_error_band_and_an_uncut_one_as_before(cut_and_whole_pair):
    from respfit.problem import ProblemOptions, RespirationProblem

    folder, bundles = cut_and_whole_pair
    cut, whole = bundles["cut"], bundles["whole"]
    assert cut.border_faces("exhale", "liver") == ("z_max",) and cut.border_faces("exhale", "diaphragm") == ("z_max",)
    assert cut.border_faces("inhale", "liver") == () and whole.border_faces("exhale", "liver") == ()
    run = fit_pair(cut, folder / "cut.json", True)
    for organ in ("liver", "diaphragm"):  # the fit beats no motion on both organs
        assert run["best"][organ]["rms_mm"] < run["identity"][organ]["rms_mm"]
    assert run["best"]["diaphragm"]["fov_excluded_fraction"] > 0.05
    assert run["problem"]["field_of_view"] is True
    from respfit.results import csv_rows, load_result
    from respfit.show import summary_text

    result = load_result(folder / "cut.json")
    share = f"{100 * run['best']['diaphragm']['fov_excluded_fraction']:7.1f}%"
    assert share in summary_text(result)  # show states the share left out
    assert "diaphragm_fov_excluded_fraction" in csv_rows(result).splitlines()[0]
    # the maps: where the rule keeps the surface, the distances are those an uncut image
    # gives; the rule off, the surface beyond the border measures the closing cap instead
    x = run["best_vector"]
    with_rule = RespirationProblem(cut, "exhale").error_surfaces(x)
    without = RespirationProblem(cut, "exhale", options=ProblemOptions(field_of_view=False)).error_surfaces(x)
    uncut = RespirationProblem(whole, "exhale").error_surfaces(x)
    d, d_off, d_uncut = (m["diaphragm"][1] for m in (with_rule, without, uncut))
    kept = ~np.isnan(d)
    assert 0.5 < kept.mean() < 0.95
    assert np.abs(d[kept] - d_uncut[kept]).max() < 1.5  # no band: within a quarter voxel of uncut at most
    assert np.percentile(np.abs(d[kept] - d_uncut[kept]), 95) < 0.3
    assert np.percentile(np.abs(d_off[~kept] - d_uncut[~kept]), 95) > 5.0  # the band the rule removes
    # an uncut pair: the same result with and without the rule, bit for bit
    on, off = fit_pair(whole, folder / "on.json", True), fit_pair(whole, folder / "off.json", False)
    assert on["best_vector"] == off["best_vector"] and on["history"] == off["history"]
    for organ in ("liver", "diaphragm"):
        assert on["best"][organ] == off["best"][organ] and on["best"][organ]["fov_excluded_fraction"] == 0.0


# --- the scanned region: padding slabs inside the grid, found from the CT ------------

def test_the_scanned_box_of_a_ct_leaves_out_constant_slabs_only():
    from respfit.field_of_view import ScannedBox, scanned_box_of_ct

    ct = np.random.default_rng(0).normal(size=(20, 12, 10)).astype(np.float32)  # (z, y, x)
    ct[:3] = -1000.0  # padding slabs below and above the scanned range
    ct[16:] = -1000.0
    ct[8] = 5.0  # a constant slice between scanned ones stays
    box = scanned_box_of_ct(ct, source="CT ct.nii.gz")
    assert box.index_min == (0, 0, 3) and box.index_max == (9, 11, 15)
    grid = ImageGeometry((10, 12, 20), (1.0, 1.0, 2.0), (0.0, 0.0, 0.0), IDENTITY)
    assert box.inner_faces(grid) == ["z_min", "z_max"] and not box.is_whole(grid)
    assert "z 3-15 of 0-19" in box.source
    assert ScannedBox.from_json(box.to_json()) == box
    top = [[5.0, 5.0, 30.5], [5.0, 5.0, 20.0]]  # index z 15.25: reaches the box's top face; index z 10: inside
    assert box.touched_faces(top, grid) == ["z_max"] and box.touched_faces(top[1:], grid) == []
    fov = FieldOfView(grid, ("z_max",), box=box)  # clips 2 voxels inside the box, not the grid
    assert fov.inside([[5, 5, 25.9], [5, 5, 26.1]]).tolist() == [True, False]


def test_a_world_box_is_the_voxels_whose_centres_it_holds():
    from respfit.field_of_view import scanned_box_of_world

    grid = ImageGeometry((10, 12, 20), (1.0, 1.0, 2.0), (0.0, 0.0, 0.0), IDENTITY)
    box = scanned_box_of_world((-5, -5, 3.5, 100, 100, 30.1), grid)
    assert box.index_min == (0, 0, 2) and box.index_max == (9, 11, 15)
    with pytest.raises(InputError, match="--scanned-box .* holds no voxel of the image"):
        scanned_box_of_world((200, 200, 200, 300, 300, 300), grid)


@pytest.fixture(scope="module")
def padded_pair(tmp_path_factory, cut_and_whole_pair):
    """Phantom A at scale 0.4 on its whole grid, with the labels and a CT of constant
    slabs above the slice where the 'cut' pair's image ends: the scan, not the grid,
    cuts the exhale liver and dome. Prepared with the CT and without it."""
    from respfit.prepare import prepare

    folder, bundles = cut_and_whole_pair
    cut = bundles["cut"]
    slices = cut.geometry.size[2]
    whole = bundles["whole"]
    g = whole.geometry
    d = folder / "padded"
    d.mkdir()
    rng = np.random.default_rng(3)
    files, cts = [], []
    import SimpleITK as sitk

    for state in ("inhale", "exhale"):
        labels = sitk.GetArrayFromImage(sitk.ReadImage(str(folder / "whole" / f"{state}.nii.gz")))
        labels[slices:] = 0  # nothing segmented where nothing was scanned
        files.append(write_labels(d / f"{state}.nii.gz", labels, g))
        ct = rng.normal(40.0, 30.0, size=labels.shape).astype(np.int16)
        ct[slices:] = -1024  # the padding value
        image = sitk.GetImageFromArray(ct)
        image.SetSpacing(g.spacing), image.SetOrigin(g.origin), image.SetDirection(g.direction)
        sitk.WriteImage(image, str(d / f"ct-{state}.nii.gz"))
        cts.append(d / f"ct-{state}.nii.gz")
    with_ct = prepare(files, d / "with-ct", workers=1, ct=cts)
    without = prepare(files, d / "without", workers=1)
    return cut, with_ct, without, slices


def test_an_organ_cut_by_the_scan_is_treated_as_cut_by_the_image_border(padded_pair):
    from respfit.problem import RespirationProblem

    cut, with_ct, without, slices = padded_pair
    box = with_ct.scanned_box("exhale")
    assert box.index_max[2] == slices - 1 and box.index_min == (0, 0, 0) and "CT ct-exhale.nii.gz" in box.source
    assert "z_max" in with_ct.border_faces("exhale", "liver") and without.scanned_box("exhale") is None
    assert with_ct.border_faces("exhale", "liver") == cut.border_faces("exhale", "liver")
    report = RespirationProblem(with_ct, "exhale").identity_report()
    reference = RespirationProblem(cut, "exhale").identity_report()  # the image itself ends there
    unclipped = RespirationProblem(without, "exhale").identity_report()
    for organ in ("diaphragm", "liver"):
        if reference[organ]["fov_excluded_fraction"] > 0:
            assert report[organ]["fov_excluded_fraction"] == pytest.approx(reference[organ]["fov_excluded_fraction"],
                                                                           abs=0.01)
            assert report[organ]["rms_mm"] == pytest.approx(reference[organ]["rms_mm"], rel=0.05)
            assert unclipped[organ]["fov_excluded_fraction"] == 0.0  # without the CT the slab's cut goes unseen


def test_ct_images_must_match_their_labels(padded_pair, tmp_path):
    from respfit.prepare import prepare

    cut, with_ct, _, _ = padded_pair
    folder = Path(with_ct.path).parent
    labels = [folder / "inhale.nii.gz", folder / "exhale.nii.gz"]
    with pytest.raises(InputError, match="--ct: 1 CT image.s. for 2 label input.s.; give one CT per label volume"):
        prepare(labels, tmp_path / "b", ct=[folder / "ct-inhale.nii.gz"])
    with pytest.raises(InputError, match="is not on the grid of its labels"):
        prepare(labels, tmp_path / "b", ct=[Path(cut.path).parent / "inhale.nii.gz"] * 2)
    with pytest.raises(InputError, match="--ct and --scanned-box: give one"):
        prepare(labels, tmp_path / "b", ct=[folder / "ct-inhale.nii.gz"] * 2, scanned_box=(0, 0, 0, 1, 1, 1))
    assert not (tmp_path / "b").exists()
