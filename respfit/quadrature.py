"""Quadrature rules over triangles: where the E_RMS integral of docs/method.md
section 4 is sampled.

The integral over the simulated surface G_S is a fixed quadrature rule on every
triangle (docs/method.md section 4: "sample points spread over G_S's triangles with
area weights, not vertices alone"). :data:`RULES` is the one table of rules (add a
rule there); :class:`Quadrature` builds, once per connectivity (the model moves
vertices, never faces), the barycentric sample points and the weights of a rule,
merging the points that neighbouring triangles share.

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

Frames and units: points (n, 3) float64, world mm (LPS); weights mm^2.
"""

from __future__ import annotations

from ._validation import choice, whole_number
from dataclasses import dataclass

import numpy as np

from .errors import InputError, SettingsError
from .geometry import Surface, check_vertices

__all__ = ["RULES", "DEFAULT_RULE", "Rule", "Quadrature"]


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
        choice("rule", rule, tuple(RULES), error=SettingsError)
        subdivisions = whole_number("subdivisions", subdivisions, error=SettingsError)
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
        v = check_vertices(vertices, self.faces)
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
