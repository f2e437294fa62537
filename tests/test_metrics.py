"""respfit.metrics: E_RMS, mean, Hausdorff and the symmetric error, against closed-form
cases, a dense reference rule and the brute-force distance."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from respfit.errors import InputError, SettingsError
from respfit.geometry import Surface
from respfit.distance import SurfaceDistance
from respfit.quadrature import Quadrature
from respfit.metrics import SurfaceMetric, surface_error, symmetric_error, vertex_distances

from surfaces import ellipsoid, small_blob, plane_grid, brute_distance, liver_like  # noqa: F401 (liver_like is a fixture)


# ---------------------------------------------------------------------------
# E_RMS and friends


def test_flat_surface_above_a_plane_has_every_error_equal_to_the_height():
    target = plane_grid(half=60.0, n=6)
    sim = plane_grid(half=40.0, n=9, z=2.5)
    err = surface_error(sim, target)
    assert err.rms == pytest.approx(2.5, abs=1e-12)
    assert err.mean == pytest.approx(2.5, abs=1e-12)
    assert err.max == pytest.approx(2.5, abs=1e-12)
    assert err.area == pytest.approx(80.0**2, rel=1e-12)


def test_tilted_plane_has_the_analytic_rms():
    """sim: z = 0.05 x + 2 over [-20, 20]^2 above the plane z = 0 (large target).
    d = z; E_RMS^2 = mean over the square of (0.05 x + 2)^2 = 4 + 0.0025 * 400 / 3."""
    target = plane_grid(half=100.0, n=4)
    g = plane_grid(half=20.0, n=8)
    v = g.vertices.copy()
    v[:, 2] = 0.05 * v[:, 0] + 2.0
    err = surface_error(Surface(v, g.faces), target)  # d^2 is quadratic: the 3-point rule is exact
    assert err.rms == pytest.approx(math.sqrt(4 + 0.0025 * 400 / 3), rel=1e-12)
    assert err.mean == pytest.approx(2.0, rel=1e-12)
    assert err.max == pytest.approx(3.0, rel=1e-12)


@pytest.mark.parametrize("amplitude,at_least", [(0.35, 0.2), (1.0, 0.5), (2.0, 1.0), (4.0, 2.0)])
def test_default_rule_is_within_one_percent_of_a_dense_reference(liver_like, amplitude, at_least):
    """docs/method.md section 4 and issue 5: within 1% for surfaces 0.5 mm or more from
    the target; the docstring claims it from 0.1 mm on, checked here at 0.2 mm."""
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=amplitude)
    dense = SurfaceMetric(sim.faces, acc, rule="dunavant6", subdivisions=10).rms(sim.vertices)
    assert dense >= at_least
    rms = SurfaceMetric(sim.faces, acc).rms(sim.vertices)
    assert abs(rms / dense - 1) < 0.01


def test_rms_is_the_weighted_sum_of_sample_distances(liver_like):
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=1.5)
    metric = SurfaceMetric(sim.faces, acc, rule="dunavant6")
    pts, w, d = metric.sample_distances(sim.vertices)
    err = metric.error(sim.vertices)
    assert err.rms == pytest.approx(math.sqrt(np.dot(w, d**2) / w.sum()), rel=1e-12)
    assert err.mean == pytest.approx(np.dot(w, d) / w.sum(), rel=1e-12)
    vd = metric.vertex_distances(sim.vertices)
    assert err.max == max(d.max(), vd.max())
    assert metric.rms(sim.vertices) == err.rms
    np.testing.assert_array_equal(vd, vertex_distances(sim, acc))
    np.testing.assert_allclose(d[::50], brute_distance(pts[::50], target), atol=1e-9)


def test_shared_midpoints_equal_the_per_triangle_sum(liver_like):
    """The default rule merges each edge midpoint of two triangles into one query;
    the result must equal sum over triangles of area/3 * (sum of its 3 midpoint d^2)."""
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=0.7)
    t = sim.vertices[sim.faces]
    mids = np.stack([(t[:, 1] + t[:, 2]) / 2, (t[:, 0] + t[:, 2]) / 2, (t[:, 0] + t[:, 1]) / 2], axis=1)
    d2 = acc.distance(mids.reshape(-1, 3)).reshape(-1, 3) ** 2
    expect = math.sqrt((sim.triangle_areas * d2.mean(axis=1)).sum() / sim.area)
    metric = SurfaceMetric(sim.faces, acc)
    assert metric.quadrature.n_samples == len(sim.faces) * 3 // 2
    assert metric.rms(sim.vertices) == pytest.approx(expect, rel=1e-12)


def test_invariance_to_vertex_and_face_order(liver_like):
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=1.0)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(sim.vertices))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    faces = inv[sim.faces][rng.permutation(len(sim.faces))]
    faces = np.roll(faces, 1, axis=1)  # rotate corners too (orientation kept)
    shuffled = Surface(sim.vertices[perm], faces)
    a = surface_error(sim, acc)
    b = surface_error(shuffled, acc)
    assert b.rms == pytest.approx(a.rms, rel=1e-12)
    assert b.mean == pytest.approx(a.mean, rel=1e-12)
    assert b.max == pytest.approx(a.max, rel=1e-12)
    # and of the target's own vertex order
    tperm = rng.permutation(len(target.vertices))
    tinv = np.empty_like(tperm)
    tinv[tperm] = np.arange(len(tperm))
    t2 = Surface(target.vertices[tperm], tinv[target.faces][::-1])
    assert surface_error(sim, t2).rms == pytest.approx(a.rms, rel=1e-12)


def test_invariance_to_a_rigid_motion_of_both(liver_like):
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=1.0)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(9).random(3))[:3, :3]
    shift = np.array([-120.0, 35.0, 410.0])
    move = lambda s: Surface(s.vertices @ rot.T + shift, s.faces)  # noqa: E731
    a = surface_error(sim, acc)
    b = surface_error(move(sim), move(target))
    for name in ("rms", "mean", "max", "area"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), rel=1e-9)


def test_deterministic(liver_like):
    target, _ = liver_like
    sim = ellipsoid(seed=2, amplitude=1.0)
    a = SurfaceMetric(sim.faces, target).error(sim.vertices)
    b = SurfaceMetric(sim.faces, SurfaceDistance(target)).error(sim.vertices)
    assert a == b


def test_symmetric_error_is_the_larger_direction():
    a = ellipsoid(800, seed=1)
    b = ellipsoid(800, seed=2, amplitude=2.0, axes=(95.0, 75.0, 60.0))
    sym = symmetric_error(a, b)
    assert sym.a_to_b == surface_error(a, b)
    assert sym.b_to_a == surface_error(b, a)
    assert sym.rms == max(sym.a_to_b.rms, sym.b_to_a.rms)
    assert sym.max == max(sym.a_to_b.max, sym.b_to_a.max)
    assert sym.a_to_b.rms != sym.b_to_a.rms  # one-sided really is one-sided


def test_save_and_restore_the_accelerator(tmp_path, liver_like):
    target, acc = liver_like
    np.savez(tmp_path / "acc.npz", **acc.to_arrays())
    with np.load(tmp_path / "acc.npz") as z:
        back = SurfaceDistance.from_arrays(target, dict(z))
    pts = np.random.default_rng(0).uniform(-150, 150, size=(3000, 3))
    np.testing.assert_array_equal(back.distance(pts), acc.distance(pts))
    other = ellipsoid(seed=5)
    with pytest.raises(InputError, match="another target"):
        SurfaceDistance.from_arrays(other, acc.to_arrays())
    broken = dict(acc.to_arrays())
    del broken["stream"]
    with pytest.raises(InputError, match="missing"):
        SurfaceDistance.from_arrays(target, broken)
    # a shifted or rescaled grid once restored silently, with distances off by mm
    for key, change in (("lo", lambda a: a + 5.0), ("h", lambda a: a * 2.0)):
        broken = dict(acc.to_arrays())
        broken[key] = change(broken[key])
        with pytest.raises(InputError, match=r"the grid \(lo, dims, h\)"):
            SurfaceDistance.from_arrays(target, broken)
    broken = dict(acc.to_arrays())
    broken["settings"] = broken["settings"][:3]
    with pytest.raises(InputError, match="malformed 'settings'"):
        SurfaceDistance.from_arrays(target, broken)
    with pytest.raises(SettingsError, match="margin: got 1e\\+09 mm"):
        SurfaceDistance(target, margin=1e9)


def test_metric_survives_pickling_for_process_pools(liver_like):
    import pickle

    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=1.0)
    metric = SurfaceMetric(sim.faces, acc)
    clone = pickle.loads(pickle.dumps(metric))
    assert clone.error(sim.vertices) == metric.error(sim.vertices)
    assert np.shares_memory(clone.distance._stream_f, clone.distance._stream)  # not a second copy


# ---------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize("bad", [np.zeros((5, 2)), np.zeros(3), [[0.0, np.nan, 1.0]], [[np.inf, 0.0, 0.0]], "abc"])
def test_bad_points_are_input_errors(bad):
    acc = SurfaceDistance(small_blob(), margin=1.0)
    with pytest.raises(InputError, match="points"):
        acc.distance(bad)


def test_bad_vertices_are_input_errors():
    s = small_blob()
    metric = SurfaceMetric(s.faces, s)
    v = s.vertices.copy()
    v[7, 1] = np.nan
    with pytest.raises(InputError, match="NaN or inf .*row 7"):
        metric.rms(v)
    with pytest.raises(InputError, match="index vertex"):
        metric.rms(s.vertices[:10])
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        metric.error(s.vertices[:, :2])
    with pytest.raises(InputError, match="zero area"):
        metric.rms(np.zeros_like(s.vertices))
    with pytest.raises(InputError, match="Surface"):
        surface_error(s.vertices, s)
    with pytest.raises(InputError, match="Surface or a SurfaceDistance"):
        SurfaceMetric(s.faces, s.vertices)


def test_bad_settings_list_the_valid_values():
    s = small_blob()
    with pytest.raises(SettingsError, match="expected one of centroid, midpoints, dunavant3"):
        Quadrature(s.faces, rule="dunavant4")
    with pytest.raises(SettingsError, match="subdivisions"):
        Quadrature(s.faces, subdivisions=0)
    with pytest.raises(SettingsError, match="cell_size"):
        SurfaceDistance(s, cell_size=-1)
    with pytest.raises(SettingsError, match="margin"):
        SurfaceDistance(s, margin=float("nan"))
    with pytest.raises(SettingsError, match="valid settings: "):
        SurfaceMetric(s.faces, s, distance_options={"cellsize": 1.0})
    with pytest.raises(TypeError):
        SurfaceDistance(s, 1.0)  # options are keyword-only


def test_surfaces_own_read_only_copies_of_their_arrays():
    # a surface once kept the caller's array: changing it later moved the surface
    # under an accelerator already built for it, and a cached surface could be
    # changed in place, silently corrupting every later fit
    s = small_blob()
    v = np.array(s.vertices)
    surface = Surface(v, s.faces)
    acc = SurfaceDistance(surface, margin=1.0)
    before = acc.distance(v[:5] + 1.0)
    v *= 2.0
    assert not np.shares_memory(surface.vertices, v)
    assert np.array_equal(acc.distance(surface.vertices[:5] + 1.0), before)
    with pytest.raises(ValueError, match="read-only"):
        surface.vertices[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        surface.faces[0, 0] = 1


@pytest.mark.parametrize("faces, message", [
    ([[0, 1, 2.7]], "whole numbers"), ([[0, 1, np.nan]], "whole numbers"), ([["0", "1", "2"]], "whole numbers"),
])
def test_face_indices_must_be_whole_numbers(faces, message):
    with pytest.raises(InputError, match=message):
        Surface(np.eye(3), faces)
    assert np.array_equal(Surface(np.eye(3), [[0.0, 1.0, 2.0]]).faces, [[0, 1, 2]])  # exact floats are fine


def test_hausdorff_ignores_vertices_no_face_uses():
    # a stray vertex 1,700 mm away once made the Hausdorff distance 1,683 mm
    s = small_blob()
    stray = Surface(np.vstack([s.vertices, [[1000.0, 1000.0, 1000.0]]]), s.faces)
    e = surface_error(stray, s)
    assert e.max < 1e-9 and e.max == surface_error(s, s).max


def test_wrong_argument_types_are_clear_errors():
    # each raised TypeError or ValueError from numpy or Python, or was silently accepted
    s = small_blob()
    acc = SurfaceDistance(s, margin=1.0)
    with pytest.raises(InputError, match="got a Surface; pass its faces"):
        SurfaceMetric(s, acc)
    with pytest.raises(InputError, match="faces: expected an .m, 3. array"):
        SurfaceMetric("abc", acc)
    with pytest.raises(SettingsError, match="rule: got \\['midpoints'\\]"):
        SurfaceMetric(s.faces, acc, rule=["midpoints"])
    with pytest.raises(SettingsError, match="distance_options: expected a dict"):
        SurfaceMetric(s.faces, s, distance_options="x")
    with pytest.raises(SettingsError, match="cell_size: expected a number > 0 .mm., got True"):
        SurfaceDistance(s, cell_size=True)
    with pytest.raises(SettingsError, match="only used when target is a Surface"):
        surface_error(s, acc, distance_options={"cell_size": 5.0})
    with pytest.raises(InputError, match="complex"):
        acc.distance(np.zeros((2, 3), complex))

