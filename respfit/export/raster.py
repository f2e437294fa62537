"""Tetrahedra onto a voxel grid: the model's piecewise-linear motion at voxel centres.

:func:`rasterise` visits every tetrahedron once, and in the box of voxels around it
computes each voxel centre's barycentric coordinates ``lambda`` (4,) with respect to
the tetrahedron's corners. A voxel centre inside (every ``lambda_k >= -1e-9``) takes
the value ``sum_k lambda_k * value_k`` of the corners' values: for node displacements,
the model's own motion, exactly as it moves the surface vertices embedded in that
tetrahedron. Within ``band_mm`` outside the tetrahedra a voxel takes the value of its
nearest tetrahedron extended linearly (the same ``lambda``, some of them negative):
the rule the model applies to the prepared-surface vertices just outside their
tetrahedra. "Nearest" is measured from the voxel centre to the point of the
tetrahedron with the negative coordinates clipped to zero (and renormalised), the
distance :func:`respfit.meshing.tetra.embed` reports.

Precedence, fixed and deterministic: a voxel inside several tetrahedra (a shared
face, two organs touching) keeps the first one visited (meshes in the order given,
tetrahedra in index order); inside beats band (every mesh's inside is rasterised
before any band); in the band the nearest of the tetrahedra with a node on the mesh's
boundary wins, ties to the first. Inverted tetrahedra (negative volume) are rasterised alike (the
barycentric test does not depend on orientation); degenerate ones (volume under
1e-12 mm^3) are skipped.

Grids are in ITK order: ``world = origin + M @ (i, j, k)`` with ``M = direction *
spacing`` (world LPS mm); arrays are ``(k, j, i)`` (numpy/SimpleITK order), restricted
to a box ``lo <= (i, j, k) < hi`` of the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._jit import kernel

#: Mask codes in the ``code`` array: 0 outside the model, the mesh's code inside its
#: tetrahedra, :data:`BAND` in the band around them.
BAND = 255
_INSIDE_EPS = 1e-9


@kernel(nogil=True)
def _rasterise_mesh(points, tets, values, code_value, origin, m, m_inv, lo, hi, band_index, band_mm,
                    out_values, out_dist, out_code):
    """Rasterise one mesh into the box arrays (in place): the voxels inside its
    tetrahedra when ``band_mm`` is 0, else only the band (voxels inside some
    tetrahedron already are skipped at once). points (N, 3) world mm; tets
    (T, 4); values (N, C); lo, hi (3,) int64 box (i, j, k); band_index (3,) the band in
    voxels per index axis; out_values (nk, nj, ni, C) float32; out_dist (nk, nj, ni)
    float32 (inf where nothing yet, 0 inside); out_code (nk, nj, ni) uint8."""
    n_comp = values.shape[1]
    for t in range(tets.shape[0]):
        a, b, c, d = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
        e = np.empty((3, 3))
        for r in range(3):
            e[r, 0] = points[b, r] - points[a, r]
            e[r, 1] = points[c, r] - points[a, r]
            e[r, 2] = points[d, r] - points[a, r]
        det = (e[0, 0] * (e[1, 1] * e[2, 2] - e[1, 2] * e[2, 1])
               - e[0, 1] * (e[1, 0] * e[2, 2] - e[1, 2] * e[2, 0])
               + e[0, 2] * (e[1, 0] * e[2, 1] - e[1, 1] * e[2, 0]))
        if abs(det) < 6e-12:
            continue
        inv = np.empty((3, 3))
        inv[0, 0] = (e[1, 1] * e[2, 2] - e[1, 2] * e[2, 1]) / det
        inv[0, 1] = (e[0, 2] * e[2, 1] - e[0, 1] * e[2, 2]) / det
        inv[0, 2] = (e[0, 1] * e[1, 2] - e[0, 2] * e[1, 1]) / det
        inv[1, 0] = (e[1, 2] * e[2, 0] - e[1, 0] * e[2, 2]) / det
        inv[1, 1] = (e[0, 0] * e[2, 2] - e[0, 2] * e[2, 0]) / det
        inv[1, 2] = (e[0, 2] * e[1, 0] - e[0, 0] * e[1, 2]) / det
        inv[2, 0] = (e[1, 0] * e[2, 1] - e[1, 1] * e[2, 0]) / det
        inv[2, 1] = (e[0, 1] * e[2, 0] - e[0, 0] * e[2, 1]) / det
        inv[2, 2] = (e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]) / det
        # the tetrahedron's box in continuous index coordinates, grown by the band
        imin = np.full(3, np.inf)
        imax = np.full(3, -np.inf)
        for q in (a, b, c, d):
            for r in range(3):
                s = 0.0
                for col in range(3):
                    s += m_inv[r, col] * (points[q, col] - origin[col])
                imin[r] = min(imin[r], s)
                imax[r] = max(imax[r], s)
        box_lo = np.empty(3, np.int64)
        box_hi = np.empty(3, np.int64)
        empty = False
        for r in range(3):
            box_lo[r] = max(lo[r], int(np.ceil(imin[r] - band_index[r] - 1e-9)))
            box_hi[r] = min(hi[r], int(np.floor(imax[r] + band_index[r] + 1e-9)) + 1)
            if box_hi[r] <= box_lo[r]:
                empty = True
        if empty:
            continue
        lam = np.empty(4)
        for kk in range(box_lo[2], box_hi[2]):
            for jj in range(box_lo[1], box_hi[1]):
                for ii in range(box_lo[0], box_hi[0]):
                    zk, zj, zi = kk - lo[2], jj - lo[1], ii - lo[0]
                    if out_dist[zk, zj, zi] == 0.0:
                        continue  # inside a tetrahedron visited before: the first one wins
                    x0 = origin[0] + m[0, 0] * ii + m[0, 1] * jj + m[0, 2] * kk
                    x1 = origin[1] + m[1, 0] * ii + m[1, 1] * jj + m[1, 2] * kk
                    x2 = origin[2] + m[2, 0] * ii + m[2, 1] * jj + m[2, 2] * kk
                    r0 = x0 - points[a, 0]
                    r1 = x1 - points[a, 1]
                    r2 = x2 - points[a, 2]
                    lam[1] = inv[0, 0] * r0 + inv[0, 1] * r1 + inv[0, 2] * r2
                    lam[2] = inv[1, 0] * r0 + inv[1, 1] * r1 + inv[1, 2] * r2
                    lam[3] = inv[2, 0] * r0 + inv[2, 1] * r1 + inv[2, 2] * r2
                    lam[0] = 1.0 - lam[1] - lam[2] - lam[3]
                    low = min(min(lam[0], lam[1]), min(lam[2], lam[3]))
                    if low >= -_INSIDE_EPS:
                        if band_mm > 0.0:
                            continue  # the band pass: inside voxels were done by the inside pass
                        dist = 0.0
                        code = code_value
                    else:
                        if band_mm <= 0.0:
                            continue
                        # distance to the clipped-coordinate point of the tetrahedron
                        total = 0.0
                        for q in range(4):
                            total += max(lam[q], 0.0)
                        p0 = 0.0
                        p1 = 0.0
                        p2 = 0.0
                        for q, node in enumerate((a, b, c, d)):
                            w = max(lam[q], 0.0) / total
                            p0 += w * points[node, 0]
                            p1 += w * points[node, 1]
                            p2 += w * points[node, 2]
                        dist = np.sqrt((x0 - p0) ** 2 + (x1 - p1) ** 2 + (x2 - p2) ** 2)
                        if dist > band_mm or not dist < out_dist[zk, zj, zi]:
                            continue
                        code = np.uint8(255)
                    out_dist[zk, zj, zi] = dist
                    out_code[zk, zj, zi] = code
                    for comp in range(n_comp):
                        out_values[comp, zk, zj, zi] = (lam[0] * values[a, comp] + lam[1] * values[b, comp]
                                                        + lam[2] * values[c, comp] + lam[3] * values[d, comp])


def boundary_tetrahedra(tets: np.ndarray) -> np.ndarray:
    """(T,) bool: the tetrahedra with a node on the mesh's boundary (a face that only
    one tetrahedron has); the band's nearest tetrahedron is always one of them."""
    faces = np.sort(tets[:, [1, 2, 3, 0, 3, 2, 0, 1, 3, 0, 2, 1]].reshape(-1, 4, 3), axis=2).reshape(-1, 3)
    _, inverse, counts = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    on_boundary = np.zeros(int(tets.max(initial=-1)) + 1, dtype=bool)
    on_boundary[faces[counts[inverse.ravel()] == 1].ravel()] = True
    return on_boundary[tets].any(axis=1)


@dataclass(frozen=True)
class Raster:
    """What :func:`rasterise` returns, on the box ``lo <= (i, j, k) < hi`` of its grid:
    ``values`` (C, nk, nj, ni) float32, components first (0 where no tetrahedron
    reaches), ``code`` (nk, nj, ni) uint8 (0 outside, the mesh's code inside,
    :data:`BAND`)."""

    lo: tuple[int, int, int]
    hi: tuple[int, int, int]
    values: np.ndarray
    code: np.ndarray


def rasterise(grid, meshes, *, lo, hi, band_mm: float = 0.0, codes=None) -> Raster:
    """Rasterise ``meshes`` (a sequence of ``(points (N, 3) world mm, tets (T, 4),
    values (N, C))``) on the box ``[lo, hi)`` (index (i, j, k)) of ``grid``
    (:class:`respfit.imaging.ImageGeometry`); see the module docstring. ``codes``: the
    mask code of each mesh (1 to 254; default 1, 2, ...)."""
    codes = list(range(1, len(meshes) + 1)) if codes is None else [int(c) for c in codes]
    if len(codes) != len(meshes) or not all(0 < c < BAND for c in codes):
        raise ValueError(f"rasterise: expected one code in 1..{BAND - 1} per mesh, got {codes}")
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    shape = tuple(int(v) for v in (hi - lo)[::-1])
    n_comp = int(np.shape(meshes[0][2])[1]) if meshes else 3
    values = np.zeros((n_comp,) + shape, dtype=np.float32)
    dist = np.full(shape, np.inf, dtype=np.float32)
    code = np.zeros(shape, dtype=np.uint8)
    m = np.ascontiguousarray(grid.index_to_world, dtype=np.float64)
    m_inv = np.ascontiguousarray(np.linalg.inv(m))
    origin = np.asarray(grid.origin, dtype=np.float64)
    band_index = np.full(3, float(band_mm)) / np.asarray(grid.spacing, dtype=np.float64)
    meshes = [(np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(t, dtype=np.int64),
               np.ascontiguousarray(v, dtype=np.float64)) for p, t, v in meshes]
    for number, (points, tets, vals) in enumerate(meshes):  # inside every mesh first
        _rasterise_mesh(points, tets, vals, np.uint8(codes[number]), origin, m, m_inv, lo, hi, np.zeros(3), 0.0,
                        values, dist, code)
    if band_mm > 0:
        for number, (points, tets, vals) in enumerate(meshes):  # then the band, from the boundary's tetrahedra
            outer = boundary_tetrahedra(tets)
            _rasterise_mesh(points, tets[outer], vals, np.uint8(codes[number]), origin, m, m_inv, lo, hi,
                            band_index, float(band_mm), values, dist, code)
    del dist
    return Raster(tuple(int(v) for v in lo), tuple(int(v) for v in hi), values, code)
