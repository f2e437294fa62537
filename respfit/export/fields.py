"""Displacement fields of the fitted motion on a voxel grid, and their inverse.

For one breathing state, with reference node positions ``X`` and the model's
positions ``x`` in the state (world LPS mm):

- the **forward** field ``u`` lives on the reference grid: a reference point ``p``
  moves to ``p + u(p)``. Inside the tetrahedra ``u`` is the model's own motion,
  ``x - X`` interpolated barycentrically in the tetrahedron holding ``p``
  (:mod:`respfit.export.raster`).
- the **backward** field ``v`` lives on the same grid seen as the state's: the state
  point ``q`` came from ``q + v(q)``, so that SimpleITK's ``DisplacementFieldTransform``
  with ``v`` and ``Resample`` warp a reference image (or labels) into the state as
  they are. ``v`` is the exact inverse of the model's piecewise-linear map: the
  deformed tetrahedra are rasterised with the values ``X - x`` (a state point inside
  a deformed tetrahedron has the same barycentric coordinates as its reference point).
  Where deformed tetrahedra overlap (the model folded) the first one visited wins;
  :func:`inversion_error` measures what is left: ``|v(q) + u(q + v(q))|`` with ``u``
  interpolated trilinearly, as SimpleITK would.

Both are 0 outside the model's domain: its tetrahedra and a band of ``band_mm``
around them where the nearest tetrahedron's motion is extended linearly (the rule the
model applies to surface vertices just outside their tetrahedra; the band lets a
trilinear interpolation at the organ's surface use the model's motion on every
side). :func:`smooth_extension` optionally fills the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..imaging import ImageGeometry
from .raster import BAND, Raster, rasterise


def output_grid(reference: ImageGeometry, spacing=None) -> ImageGeometry:
    """The grid fields are written on: ``reference`` itself, or with ``spacing`` (mm,
    a number or three along x, y, z) the same origin and direction, voxel centres
    spanning the reference's box of voxel centres at the new spacing."""
    if spacing is None:
        return reference
    s = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,))
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise InputError(f"--spacing: expected spacings > 0 mm, got {spacing!r}")
    extent = (np.asarray(reference.size) - 1) * np.asarray(reference.spacing)
    size = tuple(int(math.floor(e / v + 1e-6)) + 1 for e, v in zip(extent, s))
    return ImageGeometry(size, tuple(float(v) for v in s), reference.origin, reference.direction)


def box_of(grid: ImageGeometry, points: np.ndarray, margin_mm: float) -> tuple[tuple, tuple]:
    """``(lo, hi)``: the box of voxel indices (i, j, k), ``lo <= index < hi``, holding
    every voxel centre within ``margin_mm`` of the points' bounding box (in index
    space), clipped to the grid. An empty box has ``hi == lo`` on some axis."""
    idx = grid.index_from_world(np.asarray(points, dtype=np.float64))
    pad = float(margin_mm) / np.asarray(grid.spacing) + 1.0
    size = np.asarray(grid.size)
    lo = np.clip(np.floor(idx.min(axis=0) - pad), 0, size).astype(int)
    hi = np.clip(np.ceil(idx.max(axis=0) + pad) + 1, 0, size).astype(int)
    hi = np.maximum(hi, lo)
    return tuple(int(v) for v in lo), tuple(int(v) for v in hi)


def default_band_mm(grid: ImageGeometry, outside_mm: float) -> float:
    """The band's default width: how far the prepared surfaces lie outside their
    tetrahedra (``outside_mm``), plus one voxel diagonal of ``grid``, so that every
    voxel a trilinear interpolation at a surface vertex reads is in the band."""
    return float(outside_mm) + float(np.linalg.norm(grid.spacing))


@dataclass(frozen=True)
class StateFields:
    """The fields of one state on ``grid``: ``forward`` and ``backward`` rasters
    (:class:`respfit.export.raster.Raster`, values (3, nk, nj, ni) float32 mm); the
    forward raster's ``code`` is the model mask in the reference frame, the
    backward's in the state's."""

    grid: ImageGeometry
    forward: Raster
    backward: Raster
    band_mm: float


def state_fields(grid: ImageGeometry, organs, rest: dict, moved: dict, tets: dict, *, band_mm: float,
                 margin_mm: float = 0.0, codes=None) -> StateFields:
    """Forward and backward fields of one state. ``organs``: the order of precedence;
    ``codes``: their mask codes (default 1, 2, ...); ``rest``, ``moved``: organ -> (N, 3) node positions (world
    mm) in the reference and the state; ``tets``: organ -> (T, 4). ``margin_mm``: room
    beyond the band in the rasters' boxes (for :func:`smooth_extension`)."""
    disp = {o: np.asarray(moved[o], dtype=np.float64) - np.asarray(rest[o], dtype=np.float64) for o in organs}
    lo_f, hi_f = box_of(grid, np.concatenate([rest[o] for o in organs]), band_mm + margin_mm)
    lo_b, hi_b = box_of(grid, np.concatenate([moved[o] for o in organs]), band_mm + margin_mm)
    forward = rasterise(grid, [(rest[o], tets[o], disp[o]) for o in organs], lo=lo_f, hi=hi_f, band_mm=band_mm,
                        codes=codes)
    backward = rasterise(grid, [(moved[o], tets[o], -disp[o]) for o in organs], lo=lo_b, hi=hi_b, band_mm=band_mm,
                         codes=codes)
    return StateFields(grid, forward, backward, float(band_mm))


def sample(grid: ImageGeometry, raster: Raster, points: np.ndarray, *, chunk: int = 1 << 20) -> np.ndarray:
    """(n, C) values of ``raster`` at world points (n, 3) mm, interpolated trilinearly
    between voxel centres (0 beyond the box, as the field is 0 outside it)."""
    from scipy.ndimage import map_coordinates

    points = np.asarray(points, dtype=np.float64)
    out = np.empty((len(points), raster.values.shape[0]), dtype=np.float64)
    lo = np.asarray(raster.lo, dtype=np.float64)
    for s in range(0, len(points), chunk):
        idx = grid.index_from_world(points[s:s + chunk]) - lo  # (m, 3) in (i, j, k)
        coords = idx[:, ::-1].T  # (3, m) in (k, j, i)
        for c in range(out.shape[1]):
            out[s:s + chunk, c] = map_coordinates(raster.values[c], coords, order=1, mode="constant", cval=0.0)
    return out


def inversion_error(fields: StateFields, *, chunk: int = 1 << 20) -> dict:
    """How far ``v`` is from the inverse of ``u``, over the voxel centres ``q`` inside
    the deformed tetrahedra: ``|v(q) + u(q + v(q))|`` mm (``u`` interpolated
    trilinearly); ``mean_mm``, ``p95_mm``, ``max_mm``, ``voxels``. Chunks of ``chunk``
    voxels at a time."""
    b = fields.backward
    flat = np.flatnonzero(((b.code > 0) & (b.code != BAND)).ravel())
    if not len(flat):
        return {"voxels": 0, "mean_mm": None, "p95_mm": None, "max_mm": None}
    errors = np.empty(len(flat), dtype=np.float32)
    for s in range(0, len(flat), chunk):
        idx = flat[s:s + chunk]
        kji = np.stack(np.unravel_index(idx, b.code.shape), axis=1)
        q = fields.grid.world_from_index(kji[:, ::-1] + np.asarray(b.lo))
        v = np.stack([b.values[c].ravel()[idx] for c in range(3)], axis=1).astype(np.float64)
        u = sample(fields.grid, fields.forward, q + v)
        errors[s:s + chunk] = np.linalg.norm(v + u, axis=1)
    return {"voxels": int(len(errors)), "mean_mm": float(errors.mean(dtype=np.float64)),
            "p95_mm": float(np.percentile(errors, 95)), "max_mm": float(errors.max())}


def folded_fraction(tets: dict, moved: dict) -> dict:
    """Per organ, the share of tetrahedra the motion turns inside out (signed volume
    <= 0 in the state): where the backward field cannot be the inverse."""
    out = {}
    for organ, t in tets.items():
        p = np.asarray(moved[organ])[t]
        vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
        out[organ] = float(np.mean(vol <= 0)) if len(vol) else 0.0
    return out


#: Box room a smooth extension of width sigma needs, in sigmas.
EXTENSION_REACH = 3.0


def smooth_extension(grid: ImageGeometry, raster: Raster, sigma_mm: float) -> None:
    """Fill ``raster``'s values outside the model's domain (code 0) in place with
    ``G * (m u) / max(G * m, 1/2)``: ``G`` a Gaussian of ``sigma_mm``, ``m`` the domain's
    indicator, ``u`` the field. Near the domain this is the Gaussian-weighted mean of
    the model's motion nearby; it fades to 0 as the Gaussian's mass on the domain falls
    below one half (about ``3 sigma_mm`` out). Inside the domain the field is unchanged.
    The raster's box should reach :data:`EXTENSION_REACH` sigmas beyond the band."""
    from scipy.ndimage import gaussian_filter

    if sigma_mm <= 0 or not np.isfinite(sigma_mm):
        raise InputError(f"--extend-sigma-mm: expected a width > 0 mm, got {sigma_mm!r}")
    m = (raster.code > 0).astype(np.float32)
    outside = raster.code == 0
    sigma = float(sigma_mm) / np.asarray(grid.spacing, dtype=np.float64)[::-1]
    denominator = np.maximum(gaussian_filter(m, sigma, mode="constant"), 0.5)
    for c in range(raster.values.shape[0]):
        smoothed = gaussian_filter(raster.values[c] * m, sigma, mode="constant") / denominator
        raster.values[c][outside] = smoothed[outside]
