"""Exact point-to-surface distances and the surface errors of METHOD.md section 4.

    d(p, G_R) = min over p' in G_R of |p - p'|
    E_RMS(G_S, G_R) = sqrt( (1/area(G_S)) * integral over p in G_S of d(p, G_R)^2 dS )

one-sided (simulated G_S to real G_R) and area-weighted, as in the source. The
integral is a fixed quadrature rule on every triangle of G_S (METHOD.md section 4:
"sample points spread over G_S's triangles with area weights, not vertices alone"),
and every distance is exact (the closest point on a triangle, Ericson's region
method), never interpolated.

Three pieces, each built once and reused for every evaluation of a fit:

- :class:`SurfaceDistance`: an accelerator built once per *target* surface; exact
  distances from any points. An adaptive octree over the target's bounding box plus
  a margin stores, per leaf cell, every triangle that can be nearest to some point of
  the cell (a provably complete list); points outside the box take an exact
  brute-force path.
- :class:`Quadrature`: the barycentric sample points and weights of a rule, built
  once per *simulated-surface connectivity* (the model moves vertices, never faces).
- :class:`SurfaceMetric`: the two together; ``rms(vertices)`` is the per-evaluation
  call of the fitting problem, ``error(vertices)`` gives rms, mean and Hausdorff.

Accuracy of the rules (measured by ``benchmarks/metric.py``): a 2,000-vertex
surface against a differently triangulated 3,996-triangle target, both from a
liver-sized ellipsoid (semi-axes 100, 75, 60 mm), the surface displaced by a smooth
random field; relative error of E_RMS against a dense reference (``dunavant6`` on 100
sub-triangles, 600 points per triangle), by the reference E_RMS:

    E_RMS (mm)      0.039    0.22     0.49     0.99     1.96    3.5 to 14 (shifted)
    midpoints       -1.5%    -0.23%   -0.08%   +0.00%   -0.00%   within 0.005%
    dunavant3      -18.1%    -0.46%   -0.09%   -0.04%   -0.01%   within 0.005%
    centroid        +6.3%    +2.6%    +1.14%   +0.62%   +0.36%   within 0.02%
    dunavant6       +0.00%   -0.01%   -0.01%   -0.00%   +0.00%   within 0.002%
    vertices only   about +110% at 0.04 mm, -1 to -4% from 0.16 to 1.2 mm

0.039 mm is the same ellipsoid triangulated twice: the nearest a fit can come. The
default, ``midpoints`` (queries at the edge midpoints, each shared by two
triangles: 1.5 queries per triangle), is within 1% of the reference from 0.1 mm
on and within 0.25% from 0.2 mm; it underestimates by about 1.5% at a perfect fit.
Near a fit the integrand d^2 has kinks along the target's edges, which low-order
rules resolve poorly; ``dunavant6`` (4 times the queries) is the accurate choice
for reports near a perfect fit.

Frames and units: every point array is (n, 3) float64, world mm (LPS); distances
are mm, areas mm^2.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass

import numpy as np

from . import _distance as _k
from .errors import InputError, SettingsError
from .geometry import Surface

__all__ = [
    "RULES",
    "Rule",
    "Quadrature",
    "SurfaceDistance",
    "SurfaceError",
    "SurfaceMetric",
    "SymmetricError",
    "surface_error",
    "symmetric_error",
    "vertex_distances",
]


# ---------------------------------------------------------------------------
# Quadrature rules on the reference triangle (barycentric points, weights summing to 1)
# Dunavant, "High degree efficient symmetrical Gaussian quadrature rules for the
# triangle", Int. J. Numer. Meth. Eng. 21 (1985), rules of degree 1, 2, 4, 5, 6.


def _orbit3(a: float) -> list[tuple[float, float, float]]:
    b = 1.0 - 2.0 * a
    return [(b, a, a), (a, b, a), (a, a, b)]


def _orbit6(a: float, b: float) -> list[tuple[float, float, float]]:
    c = 1.0 - a - b
    return [(a, b, c), (a, c, b), (b, a, c), (b, c, a), (c, a, b), (c, b, a)]


def _rule(groups) -> tuple[np.ndarray, np.ndarray]:
    points, weights = [], []
    for w, pts in groups:
        points += pts
        weights += [w] * len(pts)
    p = np.array(points, dtype=np.float64)
    p /= p.sum(axis=1, keepdims=True)
    w = np.array(weights, dtype=np.float64)
    return p, w / w.sum()


@dataclass(frozen=True)
class Rule:
    """A quadrature rule on the reference triangle.

    bary : (q, 3) barycentric points; weights : (q,) summing to 1; degree : the
    polynomial degree it integrates exactly. Points on an edge (a zero coordinate)
    or a corner are shared with the neighbouring triangles: each is queried once.
    """

    bary: np.ndarray
    weights: np.ndarray
    degree: int


def _make(groups, degree: int) -> Rule:
    p, w = _rule(groups)
    p.setflags(write=False)
    w.setflags(write=False)
    return Rule(p, w, degree)


#: The rules, by name. "midpoints": the three edge midpoints, weight 1/3 each
#: (degree 2); a midpoint is shared by the two triangles of its edge, so a closed
#: surface costs 1.5 queries per triangle. "dunavantN": Dunavant's interior N-point
#: rules. "centroid": the one-point rule.
RULES: dict[str, Rule] = {
    "centroid": _make([(1.0, [(1 / 3, 1 / 3, 1 / 3)])], 1),
    "midpoints": _make([(1 / 3, [(0.0, 0.5, 0.5), (0.5, 0.0, 0.5), (0.5, 0.5, 0.0)])], 2),
    "dunavant3": _make([(1 / 3, _orbit3(1 / 6))], 2),
    "dunavant6": _make([
        (0.223381589678011, _orbit3(0.445948490915965)),
        (0.109951743655322, _orbit3(0.091576213509771)),
    ], 4),
    "dunavant7": _make([
        (0.225, [(1 / 3, 1 / 3, 1 / 3)]),
        (0.132394152788506, _orbit3(0.470142064105115)),
        (0.125939180544827, _orbit3(0.101286507323456)),
    ], 5),
    "dunavant12": _make([
        (0.116786275726379, _orbit3(0.249286745170910)),
        (0.050844906370207, _orbit3(0.063089014491502)),
        (0.082851075618374, _orbit6(0.053145049844817, 0.310352451033784)),
    ], 6),
}

DEFAULT_RULE = "midpoints"


class Quadrature:
    """A fixed quadrature rule on every triangle of a surface of fixed connectivity.

    faces : (m, 3) int64, the simulated surface's triangles (they never change; only
      the vertices move).
    rule : a name of :data:`RULES` (default "midpoints").
    subdivisions : k >= 1; each triangle is split into k^2 congruent sub-triangles
      and the rule applied on each (a dense reference: "dunavant6" with k = 10 is 600
      points per triangle).

    Points that coincide between triangles (edge and corner points of the rule, and
    of the sub-triangles) are merged into one sample whose weight collects every
    triangle's share, so each is queried once. Built once per connectivity:
    ``face`` (U,) and ``bary`` (U, 3) locate each sample in one of its triangles;
    ``share_start`` (U + 1,), ``share_face`` (K,), ``share_weight`` (K,) list, per
    sample, the triangles it belongs to and their rule weights. Per evaluation only
    the points ``bary . vertices[faces[face]]`` and the weights
    ``sum(area(share_face) * share_weight)`` of the current vertices are computed.
    """

    def __init__(self, faces, *, rule: str = DEFAULT_RULE, subdivisions: int = 1):
        if not isinstance(rule, str) or rule not in RULES:
            raise SettingsError(f"rule: got {rule!r}, expected one of {list(RULES)}")
        if not isinstance(subdivisions, (int, np.integer)) or isinstance(subdivisions, bool) or subdivisions < 1:
            raise SettingsError(f"subdivisions: got {subdivisions!r}, expected an integer >= 1")
        if isinstance(faces, Surface):
            raise InputError("faces: got a Surface; pass its faces (surface.faces), the connectivity that stays fixed")
        try:
            faces = np.ascontiguousarray(faces, dtype=np.int64)
        except (TypeError, ValueError):
            raise InputError(f"faces: expected an (m, 3) array of vertex indices, got {type(faces).__name__}") from None
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise InputError(f"faces: expected a non-empty (m, 3) index array, got shape {faces.shape}")
        if faces.min() < 0:
            raise InputError(f"faces: indices must be >= 0, got {faces.min()}")
        self.faces = faces
        self.used_vertices = np.unique(faces)  # (k,) the vertices on the surface
        self.rule = rule
        self.subdivisions = int(subdivisions)
        bary, w = _subdivided(RULES[rule], self.subdivisions)
        # merge points that coincide inside the reference triangle (sub-triangle edges)
        _, first, inv = np.unique(np.round(bary * 2.0**30).astype(np.int64), axis=0,
                                  return_index=True, return_inverse=True)
        inv = inv.ravel()
        bary = bary[np.sort(first)]
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first)] = np.arange(len(first))
        w = np.bincount(rank[inv], weights=w, minlength=len(first))
        self.points_per_triangle = len(bary)
        m = len(faces)
        interior = (bary > 0.0).all(axis=1)
        bi, bb = bary[interior], bary[~interior]
        wi, wb = w[interior], w[~interior]
        # interior points belong to one triangle: one sample each, triangle-major
        face_i = np.repeat(np.arange(m), len(bi))
        bary_i = np.tile(bi, (m, 1))
        weight_i = np.tile(wi, m)
        # edge and corner points are shared by every triangle holding them: key each
        # by its vertices and barycentrics sorted by vertex id, zeros dropped
        q = len(bb)
        if q:
            lam = np.broadcast_to(bb, (m, q, 3))
            vid = np.where(lam > 0.0, np.broadcast_to(faces[:, None, :], (m, q, 3)), -1)
            order = np.argsort(vid, axis=2, kind="stable")
            keys = np.concatenate([np.take_along_axis(vid, order, axis=2).reshape(-1, 3),
                                   np.round(np.take_along_axis(lam, order, axis=2).reshape(-1, 3) * 2.0**30)
                                   .astype(np.int64)], axis=1)
            _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
            inv = inv.ravel()
            rank = np.empty(len(first), np.int64)
            rank[np.argsort(first, kind="stable")] = np.arange(len(first))
            sample_b = rank[inv]  # (m * q,) shared-sample index of each (face, point)
            firsts = np.sort(first)
            face_b = firsts // q
            bary_b = bb[firsts % q]
            order = np.argsort(sample_b, kind="stable")
            share_face_b = order // q
            share_weight_b = np.tile(wb, m)[order]
            counts_b = np.bincount(sample_b, minlength=len(firsts))
        else:
            face_b = share_face_b = counts_b = np.zeros(0, np.int64)
            bary_b = np.zeros((0, 3))
            share_weight_b = np.zeros(0)
        self.face = np.ascontiguousarray(np.concatenate([face_i, face_b]), dtype=np.int64)
        self.bary = np.ascontiguousarray(np.concatenate([bary_i, bary_b]))
        self.share_face = np.ascontiguousarray(np.concatenate([face_i, share_face_b]), dtype=np.int64)
        self.share_weight = np.ascontiguousarray(np.concatenate([weight_i, share_weight_b]))
        counts = np.concatenate([np.ones(len(face_i), np.int64), counts_b])
        self.share_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    @property
    def n_samples(self) -> int:
        """Number of distinct sample points (queries per evaluation)."""
        return len(self.face)

    def sample(self, vertices) -> tuple[np.ndarray, np.ndarray]:
        """Sample points (U, 3) world mm and their weights (U,) mm^2 (summing to the
        surface area) for vertex positions (n, 3) world mm."""
        v = _check_vertices(vertices, self.faces)
        t = v[self.faces]  # (m, 3, 3)
        points = np.einsum("uj,ujd->ud", self.bary, t[self.face])
        areas = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        per_share = areas[self.share_face] * self.share_weight
        weights = np.add.reduceat(per_share, self.share_start[:-1])
        return points, weights


def _subdivided(rule: Rule, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The rule applied on the k^2 congruent sub-triangles: (k^2 q, 3), (k^2 q,)."""
    if k == 1:
        return rule.bary, rule.weights
    pts = []
    for i in range(k):
        for j in range(k - i):
            subs = [((i, j), (i + 1, j), (i, j + 1))]
            if i + j <= k - 2:
                subs.append(((i + 1, j), (i + 1, j + 1), (i, j + 1)))
            for tri in subs:
                corners = np.array([[k - u - v, u, v] for u, v in tri], dtype=np.float64) / k
                pts.append(rule.bary @ corners)
    n_sub = k * k
    return np.concatenate(pts), np.tile(rule.weights, n_sub) / n_sub


def _check_points(name: str, points) -> np.ndarray:
    if np.iscomplexobj(points):
        raise InputError(f"{name}: expected real coordinates (world mm), got complex values")
    try:
        p = np.ascontiguousarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected an (n, 3) array of world mm, got {type(points).__name__} ({exc})") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name}: expected an (n, 3) array of world mm, got shape {p.shape}")
    if not np.isfinite(p).all():
        bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
        raise InputError(f"{name}: {len(bad)} rows contain NaN or inf (first at row {bad[0]}); every point must be finite")
    return p


def _check_vertices(vertices, faces: np.ndarray) -> np.ndarray:
    v = _check_points("vertices", vertices)
    if faces.size and faces.max() >= len(v):
        raise InputError(
            f"vertices: got {len(v)} vertices, but the faces index vertex {faces.max()}; "
            "pass the vertices of the surface this metric was built for"
        )
    return v


def _positive(name: str, value, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool):
        raise SettingsError(f"{name}: got {value!r}, expected a number")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise SettingsError(f"{name}: got {value!r}, expected a number") from None
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise SettingsError(f"{name}: got {value!r}, expected a finite number {'>=' if allow_zero else '>'} 0")
    return x


# ---------------------------------------------------------------------------
# The accelerator


_TOP_CELL_MM = 32.0  # edge of the top cells is cell_size * 2^L >= this
_MAX_TOP_CELLS = 50_000_000  # a margin beyond this many top cells is a settings error
_ARRAY_NAMES = ("lo", "dims", "h", "node", "stream")
_FORMAT = 3


class SurfaceDistance:
    """Exact distances from points to one target surface, built once per target.

    target : the surface G_R ((n, 3) world mm vertices, (m, 3) faces).
    cell_size : edge of the finest cells, mm (default 1).
    margin : the grid covers the target's bounding box grown by this, mm (default 30;
      simulated surfaces stay near their target). Points outside it still get exact
      distances, by a slower scan of all triangles (bounding-box pruned).
    leaf_size : a cell is split (down to ``cell_size``) while it has more candidates
      than this (default 32: with the tangent-plane bound long lists are cheap, and a
      shallower tree is faster and smaller than with 8 or 64).
    far_field : beyond this distance from the target (mm, default 2), the finest cell
      allowed grows in proportion to the distance (cell_size * d / far_field), which
      bounds memory; far queries scan longer lists but stay exact.

    The structure (see :mod:`respfit._distance`) is a grid of top cells, each an
    octree whose leaves hold every triangle whose distance to the leaf's centre c is
    at most (distance of the nearest triangle to c) + 2 r, r the leaf's
    half-diagonal: a complete list of the triangles that can be nearest to any point
    of the leaf. Each query descends to its leaf and computes exact distances to the
    candidates, nearest-to-centre first, skipping those whose tangent-plane bound
    (the distance to a triangle is convex) exceeds the best so far and stopping once
    no remaining one can be nearer. Points outside the grid are scanned against every
    triangle (bounding-box pruned), so every answer is exact. A degenerate target
    triangle (sin of its smallest angle below 1e-7) counts as its three edges.

    Cost, measured by ``benchmarks/metric.py`` for a 3,996-triangle liver-sized
    target: about 0.3 to 0.5 s to build and 17 MB with the defaults; E_RMS of a
    2,000-vertex surface near the target (5,994 queries) about 0.7 to 1 ms on one
    core of the shared development machine, about 1.2 ms 10 mm away; inside a fit
    (the model's work between queries evicts the structure from the cache) about
    1 to 1.5 ms.
    ``build_seconds``, ``nbytes`` and ``stats`` report it per instance. Rebuilding per
    problem is cheap; :meth:`to_arrays` and :meth:`from_arrays` store and restore the
    structure if a cache is wanted.

    Instances are picklable (plain arrays), for process pools.
    """

    def __init__(self, target: Surface, *, cell_size: float = 1.0, margin: float = 30.0,
                 leaf_size: int = 32, far_field: float = 2.0, _arrays: dict | None = None):
        if not isinstance(target, Surface):
            raise InputError(f"target: expected a respfit.geometry.Surface, got {type(target).__name__}")
        if len(target.faces) == 0:
            raise InputError("target: the surface has no triangles")
        self.target = target
        self.cell_size = _positive("cell_size", cell_size)
        self.margin = _positive("margin", margin, allow_zero=True)
        if not isinstance(leaf_size, (int, np.integer)) or isinstance(leaf_size, bool) or leaf_size < 1:
            raise SettingsError(f"leaf_size: got {leaf_size!r}, expected an integer >= 1")
        self.leaf_size = int(leaf_size)
        self.far_field = _positive("far_field", far_field)
        v, f = target.vertices, target.faces
        self._tri = _k.triangle_table(v, f)
        t = v[f]
        self._tmin = np.ascontiguousarray(t.min(axis=1))
        self._tmax = np.ascontiguousarray(t.max(axis=1))
        t0 = time.perf_counter()
        if _arrays is None:
            arrays = self._build()
        else:
            arrays = _arrays
        self._lo = np.ascontiguousarray(arrays["lo"], dtype=np.float64)
        self._dims = np.ascontiguousarray(arrays["dims"], dtype=np.int64)
        self._h = float(arrays["h"])
        self._node = np.ascontiguousarray(arrays["node"], dtype=np.int32)
        self._stream = np.ascontiguousarray(arrays["stream"], dtype=np.int32)
        self._stream_f = self._stream.view(np.float32)
        self.build_seconds = time.perf_counter() - t0

    def __getstate__(self):
        state = dict(self.__dict__)
        del state["_stream_f"]  # a view of _stream: rebuilt on load, not copied
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._stream_f = self._stream.view(np.float32)

    # -- construction -------------------------------------------------------

    def _grid(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The top grid for the target and settings: origin lo (3,) mm, dims (3,), edge h mm."""
        v = self.target.vertices
        levels = max(0, math.ceil(math.log2(_TOP_CELL_MM / self.cell_size)))
        h = self.cell_size * 2.0**levels
        lo = v.min(axis=0) - self.margin
        hi = v.max(axis=0) + self.margin
        cells = np.maximum(1.0, np.ceil((hi - lo) / h))
        if float(np.prod(cells)) > _MAX_TOP_CELLS:
            raise SettingsError(f"margin: got {self.margin:g} mm, which makes a grid of {np.prod(cells):.3g} top "
                                f"cells around a {np.ptp(v, axis=0).max():.0f} mm target; use a margin of at most "
                                "a few hundred mm (points outside the grid still get exact distances)")
        dims = cells.astype(np.int64)
        lo = lo - 0.5 * (dims * h - (hi - lo))  # centre the padded grid on the box
        return lo, dims, h

    def _build(self) -> dict:
        v = self.target.vertices
        m = len(self.target.faces)
        lo, dims, h = self._grid()
        slack = 1e-9 * (1.0 + float(np.abs(v).max()))  # rounding in centres and distances

        idx = np.indices(dims).reshape(3, -1).T  # C order = (ix * ny + iy) * nz + iz
        origins = lo + idx * h
        parent = np.zeros(len(origins), np.int64)
        pstart = np.zeros(1, np.int64)
        pcount = np.full(1, m, np.int64)
        ptri = np.arange(m, dtype=np.int32)
        size = h
        offsets = np.array([[(b >> 0) & 1, (b >> 1) & 1, (b >> 2) & 1] for b in range(8)], dtype=np.float64)
        # per level: child pointer, leaf counts, and the leaves' lists only (interior
        # cells' lists are kept just long enough to seed their children)
        child, counts, tris, lbs, gs = [], [], [], [], []
        n_first = 0
        while True:
            r = size * math.sqrt(3.0) / 2.0
            start, count, dmin, ctri, clb, cg = self._cells(origins + 0.5 * size, r, parent,
                                                              pstart, pcount, ptri, slack)
            child_size = 0.5 * size
            refine = (
                (count > self.leaf_size)
                & (child_size >= self.cell_size * (1.0 - 1e-9))
                & (child_size >= self.cell_size * dmin / self.far_field)
            )
            n_first += len(count)
            ch = np.full(len(count), -1, np.int64)
            ch[refine] = n_first + 8 * np.arange(int(refine.sum()))
            child.append(ch)
            counts.append(np.where(refine, 0, count))
            leaf = ~refine
            keep = np.repeat(start[leaf], count[leaf]) + _ranges(count[leaf])
            tris.append(ctri[keep])
            lbs.append(clb[keep])
            gs.append(cg[keep])
            if not refine.any():
                break
            sel = np.flatnonzero(refine)
            keep = np.repeat(start[sel], count[sel]) + _ranges(count[sel])
            ptri = ctri[keep]
            pcount = count[sel]
            pstart = np.concatenate([[0], np.cumsum(pcount)[:-1]]).astype(np.int64)
            origins = (origins[sel][:, None, :] + offsets[None] * child_size).reshape(-1, 3)
            parent = np.repeat(np.arange(len(sel)), 8)
            size = child_size
            del start, count, dmin, ctri, clb, cg, keep

        counts = np.concatenate(counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        node, stream = _k.pack_tree(np.concatenate(child), int(np.prod(dims)), starts, counts,
                                    np.concatenate(tris), np.concatenate(lbs), np.ascontiguousarray(np.concatenate(gs)))
        return {"lo": lo, "dims": dims, "h": h, "node": node, "stream": stream}

    def _cells(self, centres, r, parent, pstart, pcount, ptri, slack, chunk_entries=1 << 21):
        """Candidate lists of cells, computed in chunks so that the scratch space
        (a parent's list per cell) stays bounded."""
        need = pcount[parent]
        bounds = [0]
        acc = 0
        for i, n in enumerate(need.tolist()):
            if acc and acc + n > chunk_entries:
                bounds.append(i)
                acc = 0
            acc += n
        bounds.append(len(need))
        parts = []
        offset = 0
        for a, b in zip(bounds[:-1], bounds[1:]):
            start, count, dmin, ctri, clb, cg = _k.cell_candidates(
                centres[a:b], r, parent[a:b], pstart, pcount, ptri, self._tri, slack, int(need[a:b].sum()))
            parts.append((start + offset, count, dmin, ctri.copy(), clb.copy(), cg.copy()))
            offset += len(ctri)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(6))

    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(self.target.vertices.tobytes())
        h.update(self.target.faces.tobytes())
        h.update(repr((_FORMAT, self.cell_size, self.margin, self.leaf_size, self.far_field)).encode())
        return h.hexdigest()

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The built structure as plain arrays (for ``numpy.savez``), with the
        settings and a fingerprint of the target so that :meth:`from_arrays` refuses a
        structure built for another surface."""
        return {
            "lo": self._lo, "dims": self._dims, "h": np.float64(self._h), "node": self._node, "stream": self._stream,
            "settings": np.array([self.cell_size, self.margin, self.leaf_size, self.far_field]),
            "fingerprint": np.array(self._fingerprint()),
        }

    @classmethod
    def from_arrays(cls, target: Surface, arrays) -> "SurfaceDistance":
        """Restore a structure saved with :meth:`to_arrays` for the same ``target``
        (an InputError if the arrays are incomplete or were built for another
        surface or other settings)."""
        missing = [k for k in (*_ARRAY_NAMES, "settings", "fingerprint") if k not in arrays]
        if missing:
            raise InputError(f"SurfaceDistance.from_arrays: missing arrays {missing}; save with to_arrays()")
        try:
            cs, mg, ls, ff = (float(x) for x in np.asarray(arrays["settings"]))
        except (TypeError, ValueError):
            raise InputError("SurfaceDistance.from_arrays: malformed 'settings' (expected 4 numbers); "
                             "rebuild with SurfaceDistance(target)") from None
        out = cls(target, cell_size=cs, margin=mg, leaf_size=int(ls), far_field=ff,
                  _arrays={k: arrays[k] for k in _ARRAY_NAMES})
        if str(np.asarray(arrays["fingerprint"])) != out._fingerprint():
            raise InputError(
                "SurfaceDistance.from_arrays: the arrays were built for another target surface "
                "(fingerprint mismatch); rebuild with SurfaceDistance(target)"
            )
        lo, dims, h = out._grid()
        if not (np.array_equal(out._lo, lo) and np.array_equal(out._dims, dims) and out._h == h):
            raise InputError("SurfaceDistance.from_arrays: the grid (lo, dims, h) is not the one these settings "
                             "give for this target; rebuild with SurfaceDistance(target)")
        if not _k.check_tree(out._node, int(np.prod(out._dims)), out._stream, len(target.faces)):
            raise InputError("SurfaceDistance.from_arrays: inconsistent arrays; rebuild with SurfaceDistance(target)")
        return out

    # -- queries ------------------------------------------------------------

    @property
    def nbytes(self) -> int:
        """Memory held by the structure (octree, candidate lists, triangle table), bytes."""
        return sum(a.nbytes for a in (self._node, self._stream, self._tri, self._tmin, self._tmax))

    @property
    def stats(self) -> dict:
        """Size of the structure: nodes, leaves, candidate entries, mean and max per
        leaf, top grid dimensions, bytes, build seconds."""
        leaves = self._node < 0
        c = self._stream[-self._node[leaves] - 1]
        return {"nodes": len(self._node), "leaves": int(leaves.sum()), "entries": int(c.sum()),
                "mean_per_leaf": float(c.mean()), "max_per_leaf": int(c.max()),
                "top_dims": tuple(int(x) for x in self._dims), "nbytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def _args(self):
        return (self._tri, self._tmin, self._tmax, self._lo, self._h, self._dims, self._node,
                self._stream, self._stream_f)

    def distance(self, points) -> np.ndarray:
        """Exact distance (n,) float64 mm from each point ((n, 3) world mm) to the target."""
        p = _check_points("points", points)
        d, _, _ = _k.query_points(p, *self._args(), False)
        return d

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distances (n,) mm, closest points on the target (n, 3) world mm and the
        index (n,) int64 of the target triangle holding each (the first found on ties)."""
        p = _check_points("points", points)
        d, t, q = _k.query_points(p, *self._args(), True)
        return d, q, t


def _ranges(counts: np.ndarray) -> np.ndarray:
    """concatenate(arange(c) for c in counts), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    ends = np.cumsum(counts)
    return np.arange(total) - np.repeat(ends - counts, counts)


# ---------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class SurfaceError:
    """One-sided errors of a surface against a target (METHOD.md section 4), mm.

    rms : E_RMS, the area-weighted root mean square distance.
    mean : the area-weighted mean distance.
    max : the Hausdorff (one-sided) distance, max over sample points and the vertices
      that faces use.
    area : area of the measured surface, mm^2; n_samples : quadrature points used.
    """

    rms: float
    mean: float
    max: float
    area: float
    n_samples: int


@dataclass(frozen=True)
class SymmetricError:
    """Errors both ways between surfaces a and b, mm.

    rms, mean, max : the larger of the two one-sided values (the convention of Metro
    and MESH for the symmetric Hausdorff distance, applied to all three).
    a_to_b, b_to_a : the one-sided :class:`SurfaceError` of each direction.
    """

    rms: float
    mean: float
    max: float
    a_to_b: SurfaceError
    b_to_a: SurfaceError


class SurfaceMetric:
    """Errors of a moving surface (fixed faces, moving vertices) against one target.

    E_RMS as METHOD.md section 4 defines it: one-sided (simulated G_S to real G_R),
    area-weighted over G_S by a quadrature rule on its triangles (not over vertices
    alone), every distance exact. Build one per (organ, target state) of a fitting
    problem; :meth:`rms` is the per-evaluation call.

    faces : (m, 3) int64 faces of the simulated surface G_S (they never change).
    target : the real surface G_R, or a :class:`SurfaceDistance` already built for it
      (share one between metrics of the same target).
    rule, subdivisions : the quadrature rule (:class:`Quadrature`).
    distance_options : settings of :class:`SurfaceDistance` when ``target`` is a Surface.

    Per evaluation only the sample points and triangle areas of the current vertices
    are computed, fused with the distance queries in one compiled pass.
    """

    def __init__(self, faces, target, *, rule: str = DEFAULT_RULE,
                 subdivisions: int = 1, distance_options: dict | None = None):
        self.quadrature = Quadrature(faces, rule=rule, subdivisions=subdivisions)
        self.distance = _as_distance(target, distance_options)

    def _moments(self, vertices, with_vertices: bool):
        q = self.quadrature
        v = _check_vertices(vertices, q.faces)
        area, s2, s1, dmax = _k.surface_moments(v, q.faces, q.face, q.bary, q.share_start, q.share_face,
                                                q.share_weight, with_vertices, q.used_vertices, *self.distance._args())
        if not area > 0.0:
            raise InputError("vertices: the surface has zero area; E_RMS is undefined")
        return area, s2, s1, dmax

    def rms(self, vertices) -> float:
        """E_RMS (mm) of the surface with these vertices ((n, 3) world mm): the fast path."""
        area, s2, _, _ = self._moments(vertices, False)
        return math.sqrt(max(s2, 0.0) / area)

    def error(self, vertices) -> SurfaceError:
        """E_RMS, mean and Hausdorff (max over sample points and the vertices faces use), mm."""
        area, s2, s1, dmax = self._moments(vertices, True)
        return SurfaceError(rms=math.sqrt(max(s2, 0.0) / area), mean=s1 / area, max=dmax,
                            area=area, n_samples=self.quadrature.n_samples)

    def vertex_distances(self, vertices) -> np.ndarray:
        """Distance (n,) mm of every vertex to the target (for error-map meshes)."""
        return self.distance.distance(_check_vertices(vertices, self.quadrature.faces))

    def sample_distances(self, vertices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample points (U, 3) world mm, their area weights (U,) mm^2 and their
        distances (U,) mm: the terms of the E_RMS sum, for inspection and checks."""
        points, weights = self.quadrature.sample(vertices)
        return points, weights, self.distance.distance(points)


_DISTANCE_OPTIONS = ("cell_size", "margin", "leaf_size", "far_field")


def _distance_options(options: dict | None) -> dict:
    if options is not None and not isinstance(options, dict):
        raise SettingsError(f"distance_options: expected a dict of SurfaceDistance settings, got {type(options).__name__}")
    options = dict(options or {})
    unknown = sorted(set(options) - set(_DISTANCE_OPTIONS))
    if unknown:
        raise SettingsError(f"distance_options: unknown setting(s) {unknown}; valid names are {list(_DISTANCE_OPTIONS)}")
    return options


def _as_distance(target, options) -> SurfaceDistance:
    if isinstance(target, SurfaceDistance):
        if options:
            raise SettingsError("distance_options: only used when target is a Surface, not a SurfaceDistance")
        return target
    if isinstance(target, Surface):
        return SurfaceDistance(target, **_distance_options(options))
    raise InputError(f"target: expected a Surface or a SurfaceDistance, got {type(target).__name__}")


def surface_error(simulated: Surface, target, *, rule: str = DEFAULT_RULE,
                  subdivisions: int = 1, distance_options: dict | None = None) -> SurfaceError:
    """One-sided errors of ``simulated`` against ``target`` (a Surface or a
    SurfaceDistance): E_RMS, mean, Hausdorff, mm. For repeated evaluations build a
    :class:`SurfaceMetric` once instead."""
    if not isinstance(simulated, Surface):
        raise InputError(f"simulated: expected a respfit.geometry.Surface, got {type(simulated).__name__}")
    metric = SurfaceMetric(simulated.faces, _as_distance(target, distance_options),
                           rule=rule, subdivisions=subdivisions)
    return metric.error(simulated.vertices)


def symmetric_error(a: Surface, b: Surface, *, rule: str = DEFAULT_RULE,
                    subdivisions: int = 1, distance_options: dict | None = None) -> SymmetricError:
    """Errors both ways between surfaces ``a`` and ``b`` (builds an accelerator for
    each: for reports, not for the fitting loop, which uses the one-sided E_RMS)."""
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, Surface):
            raise InputError(f"{name}: expected a respfit.geometry.Surface, got {type(s).__name__}")
    kw = dict(rule=rule, subdivisions=subdivisions, distance_options=distance_options)
    ab = surface_error(a, b, **kw)
    ba = surface_error(b, a, **kw)
    return SymmetricError(rms=max(ab.rms, ba.rms), mean=max(ab.mean, ba.mean), max=max(ab.max, ba.max),
                          a_to_b=ab, b_to_a=ba)


def vertex_distances(surface: Surface, target, *, distance_options: dict | None = None) -> np.ndarray:
    """Distance (n,) mm of every vertex of ``surface`` to ``target`` (a Surface or a
    SurfaceDistance): the scalar of an error-map mesh."""
    if not isinstance(surface, Surface):
        raise InputError(f"surface: expected a respfit.geometry.Surface, got {type(surface).__name__}")
    return _as_distance(target, distance_options).distance(surface.vertices)
