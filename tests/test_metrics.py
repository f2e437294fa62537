"""respfit.metrics: exact distances, the quadrature, E_RMS and friends.

References used here are independent of the implementation: a numpy brute force
that projects onto each triangle's plane and clamps onto its edges (not Ericson's
region cascade), MeshLab's Hausdorff filter (pymeshlab), and closed-form cases.
"""

from __future__ import annotations

import math

import fast_simplification
import numpy as np
import pytest
import trimesh

from respfit.errors import InputError, SettingsError
from respfit.geometry import Surface
from respfit.metrics import (
    RULES,
    Quadrature,
    SurfaceDistance,
    SurfaceMetric,
    surface_error,
    symmetric_error,
    vertex_distances,
)

# ---------------------------------------------------------------------------
# test surfaces


def _field(x, rng, k=4):
    """A smooth random displacement field, unit RMS amplitude, wavelengths ~250 mm."""
    out = np.zeros_like(x)
    for _ in range(k):
        kvec = rng.normal(size=3) / 40.0
        out += rng.normal(size=3) * np.sin(x @ kvec + rng.uniform(0, 2 * np.pi))[:, None]
    return out / np.sqrt(k)


def ellipsoid(n_vertices=2000, *, axes=(100.0, 75.0, 60.0), seed=0, amplitude=0.0, subdivisions=5):
    """A liver-sized ellipsoid (world mm), randomly rotated (so two seeds triangulate
    it differently), displaced by ``amplitude`` times a smooth field, decimated to
    about ``n_vertices`` with fast-simplification."""
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    x = (s.vertices @ rot.T) * np.asarray(axes)
    x = x + amplitude * _field(x, rng)
    v, f = fast_simplification.simplify(x, s.faces.astype(np.int32), target_count=2 * n_vertices - 4)
    return Surface(v, f)


def small_blob(seed=0, subdivisions=2, radius=20.0):
    """A perturbed icosphere: small, non-convex in places."""
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = s.vertices * (1.0 + 0.15 * rng.standard_normal((len(s.vertices), 1)))
    return Surface(v, s.faces)


def plane_grid(half=50.0, n=10, z=0.0):
    """A flat square [-half, half]^2 at height z, split into 2 n^2 triangles, normal +z."""
    g = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    v = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return Surface(v, f)


def brute_distance(points, surface):
    """Independent reference: per triangle, the plane distance if the projection is
    inside (barycentrics from the 2x2 normal equations), else the nearest of the
    three clamped edge distances; min over triangles. (n,) mm."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]  # (n, 1, 3)
    t = surface.vertices[surface.faces][None]  # (1, m, 3, 3)
    a, b, c = t[..., 0, :], t[..., 1, :], t[..., 2, :]
    e0, e1, w = b - a, c - a, p - a
    g00 = (e0 * e0).sum(-1)
    g01 = (e0 * e1).sum(-1)
    g11 = (e1 * e1).sum(-1)
    r0 = (w * e0).sum(-1)
    r1 = (w * e1).sum(-1)
    det = g00 * g11 - g01 * g01
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (g11 * r0 - g01 * r1) / det
        u = (g00 * r1 - g01 * r0) / det
    inside = (s >= 0) & (u >= 0) & (s + u <= 1) & (det > 0)
    foot = a + s[..., None] * e0 + u[..., None] * e1
    d_plane = np.where(inside, np.linalg.norm(p - foot, axis=-1), np.inf)

    def seg(q0, q1):
        e = q1 - q0
        ee = (e * e).sum(-1)
        lam = np.clip(((p - q0) * e).sum(-1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        return np.linalg.norm(p - (q0 + lam[..., None] * e), axis=-1)

    with np.errstate(divide="ignore", invalid="ignore"):  # zero-area triangles: edges only
        d = np.fmin(d_plane, np.minimum(seg(a, b), np.minimum(seg(b, c), seg(c, a))))
    return d.min(axis=1)


@pytest.fixture(scope="module")
def liver_like():
    """Target (seed 1) and its accelerator, 4,000 triangles."""
    target = ellipsoid(seed=1)
    return target, SurfaceDistance(target)


# ---------------------------------------------------------------------------
# exact distances


@pytest.mark.parametrize("margin,leaf_size", [(0.0, 32), (5.0, 1), (30.0, 32), (30.0, 4)])
def test_distance_matches_independent_brute_force(margin, leaf_size):
    target = small_blob(seed=3)
    rng = np.random.default_rng(7)
    # near the surface (both sides), far away, and on the vertices themselves
    near = target.vertices[rng.integers(len(target.vertices), size=1500)] + rng.normal(scale=1.5, size=(1500, 3))
    far = rng.normal(scale=60.0, size=(400, 3))
    pts = np.concatenate([near, far, target.vertices])
    acc = SurfaceDistance(target, margin=margin, leaf_size=leaf_size)
    np.testing.assert_allclose(acc.distance(pts), brute_distance(pts, target), rtol=0, atol=1e-9)


def test_hard_points_on_cell_faces_edges_vertices_and_the_surface():
    """Points exactly on the octree's cell boundaries (where a query may fall into
    either cell), on the target's vertices and edges, and within 1e-9 to 1e-3 mm of
    its faces: the candidate lists and the pruning bounds must stay exact there."""
    target = small_blob(seed=5)
    acc = SurfaceDistance(target, margin=8.0, leaf_size=2)  # a deep tree: many cell faces
    rng = np.random.default_rng(11)
    lo, h = acc._lo, acc._h
    on_grid = lo + np.round(rng.uniform(0, 40, size=(1500, 3)) * 16) / 16 * (h / 16)  # multiples of h/256
    on_grid[:500, 1:] = rng.uniform(-25, 25, size=(500, 2))  # on cell faces only
    t = target.vertices[target.faces]
    lam = rng.dirichlet(np.ones(3), size=len(t))
    foot = np.einsum("fk,fkd->fd", lam, t)
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    heights = 10.0 ** rng.uniform(-9, -3, size=(len(t), 1)) * rng.choice([-1, 1], size=(len(t), 1))
    edge_mid = (t[:, 0] + t[:, 1]) / 2
    pts = np.concatenate([on_grid, target.vertices, edge_mid, foot + heights * normal, foot])
    np.testing.assert_allclose(acc.distance(pts), brute_distance(pts, target), rtol=0, atol=1e-9)


def test_degenerate_triangles_are_their_edges():
    """Zero-area triangles (collinear corners, a repeated vertex) in the target give
    the distance to their edges, with no division by zero."""
    s = small_blob(seed=1)
    n = len(s.vertices)
    extra = 30.0 + np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [0, 1, 0], [0, 1, 0], [2, 2, 0]], dtype=float)
    target = Surface(np.vstack([s.vertices, extra]),
                     np.vstack([s.faces, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5], [n + 2, n + 1, n]]]))
    pts = 30.0 + np.random.default_rng(0).uniform(-2, 4, size=(3000, 3))
    d, q, tri = SurfaceDistance(target, margin=5.0).closest(pts)
    np.testing.assert_allclose(d, brute_distance(pts, target), rtol=0, atol=1e-9)
    assert np.isfinite(q).all()


def test_closest_points_lie_on_their_triangle():
    target = small_blob(seed=4)
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=25.0, size=(2000, 3))
    d, q, tri = SurfaceDistance(target, margin=10.0).closest(pts)
    np.testing.assert_allclose(np.linalg.norm(pts - q, axis=1), d, atol=1e-9)
    # q is a convex combination of its triangle's corners
    corners = target.vertices[target.faces[tri]]  # (n, 3, 3)
    m = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=2)  # (n, 3, 2)
    uv, *_ = zip(*(np.linalg.lstsq(m[i], q[i] - corners[i, 0], rcond=None) for i in range(len(q))))
    uv = np.array(uv)
    assert (uv >= -1e-9).all() and (uv.sum(axis=1) <= 1 + 1e-9).all()
    np.testing.assert_allclose(corners[:, 0] + np.einsum("nij,nj->ni", m, uv), q, atol=1e-9)


def test_distance_on_a_larger_mesh_matches_brute_force(liver_like):
    target, acc = liver_like
    rng = np.random.default_rng(2)
    pts = target.vertices[rng.integers(len(target.vertices), size=300)] + rng.normal(scale=3.0, size=(300, 3))
    pts = np.concatenate([pts, rng.uniform(-200, 200, size=(60, 3))])  # some beyond the 30 mm margin
    np.testing.assert_allclose(acc.distance(pts), brute_distance(pts, target), rtol=0, atol=1e-9)


def test_against_meshlab_hausdorff_filter_on_the_same_samples(liver_like):
    pymeshlab = pytest.importorskip("pymeshlab")
    target, acc = liver_like
    sim = ellipsoid(seed=2, amplitude=2.0)
    points, _ = Quadrature(sim.faces, rule="dunavant3").sample(sim.vertices)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points))
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=target.vertices, face_matrix=target.faces))
    # maxdist: MeshLab drops samples beyond it (default half the bbox diagonal)
    res = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, sampleface=False,
                                    samplenum=len(points), maxdist=pymeshlab.PureValue(1e4), savesample=True)
    assert res["n_samples"] == len(points)
    samples = ms.mesh(3)  # "Hausdorff Sample Point", quality = distance
    np.testing.assert_allclose(samples.vertex_matrix(), points, atol=1e-4)  # same order
    ours = acc.distance(points)
    tol = 4 * np.finfo(np.float32).eps * np.abs(target.vertices).max()  # MeshLab computes in float32
    np.testing.assert_allclose(samples.vertex_scalar_array(), ours, rtol=0, atol=tol)
    assert res["max"] == pytest.approx(ours.max(), abs=tol)
    assert res["mean"] == pytest.approx(ours.mean(), abs=tol)
    assert res["RMS"] == pytest.approx(np.sqrt(np.mean(ours**2)), abs=tol)


def test_plane_known_values():
    target = plane_grid(half=50.0, n=7)
    acc = SurfaceDistance(target, margin=5.0)
    rng = np.random.default_rng(0)
    above = np.column_stack([rng.uniform(-49, 49, 500), rng.uniform(-49, 49, 500), rng.uniform(-20, 20, 500)])
    np.testing.assert_allclose(acc.distance(above), np.abs(above[:, 2]), atol=1e-12)
    # beyond an edge and beyond a corner of the square
    side = np.array([[60.0, 10.0, 3.0], [-58.0, -20.0, -4.0], [70.0, 80.0, 5.0], [-53.0, -54.0, 0.0]])
    expect = np.array([math.hypot(10, 3), math.hypot(8, 4), math.sqrt(20**2 + 30**2 + 25), 5.0])
    np.testing.assert_allclose(acc.distance(side), expect, atol=1e-12)


def test_inside_a_convex_polyhedron_distance_is_the_nearest_face_plane():
    s = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    target = Surface(s.vertices, s.faces)
    normals = s.face_normals
    offsets = np.einsum("ij,ij->i", normals, s.vertices[s.faces[:, 0]])
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(3000, 3))
    pts = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(0, 37, size=(3000, 1))
    expect = (offsets[None] - pts @ normals.T).min(axis=1)
    np.testing.assert_allclose(SurfaceDistance(target).distance(pts), expect, atol=1e-9)


def test_concentric_spheres():
    """Points on a true sphere of radius r inside a polyhedral sphere inscribed in
    radius R: R cos(theta) - r <= d <= R - r, theta the largest angle between a
    face's centre direction and its corners (the sagitta)."""
    R, r = 50.0, 45.0
    s = trimesh.creation.icosphere(subdivisions=4, radius=R)
    target = Surface(s.vertices, s.faces)
    tri = s.vertices[s.faces]
    centre_dir = tri.mean(axis=1)
    centre_dir /= np.linalg.norm(centre_dir, axis=1, keepdims=True)
    cos_theta = np.einsum("fkd,fd->fk", tri / R, centre_dir).min()
    rng = np.random.default_rng(6)
    u = rng.normal(size=(5000, 3))
    pts = r * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = SurfaceDistance(target).distance(pts)
    assert (d <= R - r + 1e-9).all()
    assert (d >= R * cos_theta - r - 1e-9).all()
    # and the E_RMS of the inner sphere is the radius difference within the sagitta
    inner = Surface(s.vertices * (r / R), s.faces)
    err = surface_error(inner, target)
    assert R * cos_theta - r - 1e-9 <= err.mean <= err.rms <= err.max <= R - r + 1e-9


# ---------------------------------------------------------------------------
# quadrature


@pytest.mark.parametrize("name", list(RULES))
def test_rules_integrate_polynomials_of_their_degree_exactly(name):
    bary, w, degree = RULES[name].bary, RULES[name].weights, RULES[name].degree
    u, v = bary[:, 1], bary[:, 2]
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            # integral of u^i v^j over the unit triangle (area 1/2) = i! j! / (i + j + 2)!
            exact = math.factorial(i) * math.factorial(j) / math.factorial(i + j + 2)
            assert 0.5 * np.dot(w, u**i * v**j) == pytest.approx(exact, rel=1e-12, abs=1e-15)
    # and not the next degree (the rule is what it claims, not better by accident)
    errs = [abs(0.5 * np.dot(w, u**i * v**(degree + 1 - i))
                - math.factorial(i) * math.factorial(degree + 1 - i) / math.factorial(degree + 3))
            for i in range(degree + 2)]
    assert max(errs) > 1e-10


def test_sample_weights_are_the_area_and_points_lie_on_their_triangles():
    s = small_blob(seed=8)
    n_edges = len(s.faces) * 3 // 2  # closed surface
    for rule, k, n in [("centroid", 1, len(s.faces)), ("dunavant3", 1, 3 * len(s.faces)),
                       ("dunavant6", 3, 54 * len(s.faces)), ("midpoints", 1, n_edges),
                       # sub-triangle edge midpoints: 3 k (k + 1) / 2 per face, those on
                       # the face's own edges (3 k) shared with the neighbour
                       ("midpoints", 2, len(s.faces) * 9 - n_edges * 2)]:
        quad = Quadrature(s.faces, rule=rule, subdivisions=k)
        pts, w = quad.sample(s.vertices)
        assert pts.shape == (n, 3) and quad.n_samples == n
        assert w.sum() == pytest.approx(s.area, rel=1e-12)
        np.testing.assert_allclose(SurfaceDistance(s).distance(pts), 0.0, atol=1e-9)
        assert (quad.bary >= 0).all()


def test_subdivision_integrates_a_kinked_function_better():
    """|x| over a triangle straddling x = 0 (width 2 (x + 1) / 3 at x in [-1, 2]):
    integral 29/9; the error falls with subdivision."""
    s = Surface(np.array([[-1.0, 0, 0], [2.0, -1, 0], [2.0, 1, 0]]), np.array([[0, 1, 2]]))
    errs = []
    for k in (1, 2, 4, 8, 64):
        pts, w = Quadrature(s.faces, rule="dunavant6", subdivisions=k).sample(s.vertices)
        errs.append(abs(np.dot(w, np.abs(pts[:, 0])) - 29 / 9))
    assert errs[0] > errs[1] > errs[2] > errs[3] > errs[4]
    assert errs[4] < 1e-4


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
    """METHOD.md section 4 and issue 5: within 1% for surfaces 0.5 mm or more from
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
    with pytest.raises(SettingsError, match="'midpoints', 'dunavant3'"):
        Quadrature(s.faces, rule="dunavant4")
    with pytest.raises(SettingsError, match="subdivisions"):
        Quadrature(s.faces, subdivisions=0)
    with pytest.raises(SettingsError, match="cell_size"):
        SurfaceDistance(s, cell_size=-1)
    with pytest.raises(SettingsError, match="margin"):
        SurfaceDistance(s, margin=float("nan"))
    with pytest.raises(SettingsError, match="valid names are"):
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
    with pytest.raises(SettingsError, match="cell_size: got True"):
        SurfaceDistance(s, cell_size=True)
    with pytest.raises(SettingsError, match="only used when target is a Surface"):
        surface_error(s, acc, distance_options={"cell_size": 5.0})
    with pytest.raises(InputError, match="complex"):
        acc.distance(np.zeros((2, 3), complex))
