"""Deriving a diaphragm mask where the segmentation has none.

Most segmentations (TotalSegmentator among them) label the lung bases and the
abdominal organs under them, but not the diaphragm between. This module places a
sheet of a given thickness (default 5 mm) along their interface.

Method (docs/method.md section 2). Let L be the lung bases (lower lobes) and A the
abdominal organs under the diaphragm (liver, plus spleen, stomach... as the label
map's ``abdomen``), and s_L, s_A their signed Euclidean distance maps in mm (negative
inside). Across the interface, moving a distance delta from L toward A raises s_L and
lowers s_A by delta, so

* the mid-surface between the two is ``s_L = s_A``;
* a sheet of thickness t centred on it is ``|s_L - s_A| <= t`` (the *band*);
* the two organs face each other across a gap of ``s_L + s_A``, so the sheet is kept
  only where ``s_L + s_A <= max_gap_mm`` (default 15 mm): under the lung bases where
  an abdominal organ lies close beneath, not around the whole lung.

Where the organs touch (no gap), the sheet takes t/2 from each side. Where they part
by more than ``max_gap_mm`` inside the sheet (a hole enclosed by it), the band fills
the hole: the diaphragm is one sheet. The largest connected piece is kept.

The grid. A 5 mm sheet is 2.5 voxels of a 2 mm grid: contoured there it comes out
perforated and a millimetre thin in places. So the sheet is derived on a grid of its
own, with at least ``voxels_across`` voxels across its thickness (isotropic, the label
grid's directions), covering only the box where the sheet can lie plus the reach of
the distances; there the two masks are the label masks anti-aliased as their surfaces
are (a Gaussian of ``sigma_voxels``, level 0.5) and resampled (trilinear). Distances
come from Euclidean distance transforms of those masks, half a voxel taken off (the
boundary lies between voxel centres). The grid's voxel count is capped
(``max_voxels``; its spacing grows instead), which bounds the memory
(:func:`derivation_memory_bytes`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi

from ..errors import InputError
from ..imaging import ImageGeometry
from .surface import bounding_box, border_faces

_FACE_CONNECTIVITY = ndi.generate_binary_structure(3, 1)
#: The derivation grid's voxel cap (:func:`derive_diaphragm`).
MAX_VOXELS = 8_000_000
#: Peak bytes of a derivation per voxel of its grid (the masks, the distance transforms
#: and the band's pieces), measured about 66 to 76 on real 2 mm CT.
BYTES_PER_VOXEL = 80


def derivation_memory_bytes(max_voxels: int = MAX_VOXELS) -> int:
    """A bound on the extra memory (bytes) of deriving a sheet on a grid of at most
    ``max_voxels``."""
    return BYTES_PER_VOXEL * int(max_voxels)


@dataclass(frozen=True)
class DerivedSheet:
    """A derived diaphragm.

    mask : (z, y, x) bool on ``geometry``, the derivation grid (a box of the label
      grid's space at ``spacing_mm``, isotropic, the label grid's directions).
    label_mask : (z, y, x) bool on the label grid: the sheet sampled at its voxel centres.
    border_faces : the label image's faces (:data:`respfit.meshing.surface.FACES`) the
      sheet touches.
    holes_filled, holes_filled_mm3 : holes of the sheet (where the organs part by more
      than the gap) that the band filled, and their volume.
    closest_gap_mm : the organs' closest approach (smallest ``s_L + s_A``).
    """

    mask: np.ndarray
    geometry: ImageGeometry
    label_mask: np.ndarray
    border_faces: list
    spacing_mm: float
    holes_filled: int
    holes_filled_mm3: float
    closest_gap_mm: float

    def to_json(self) -> dict:
        return {"grid_spacing_mm": round(self.spacing_mm, 4), "grid_size": list(self.geometry.size),
                "holes_filled": self.holes_filled, "holes_filled_mm3": round(self.holes_filled_mm3, 1),
                "closest_gap_mm": round(self.closest_gap_mm, 2)}


def _signed_distance(mask: np.ndarray, sampling) -> np.ndarray:
    """(z, y, x) float32 signed distance in mm to the boundary of ``mask`` (negative
    inside), the boundary taken half a voxel from the voxel centres on either side."""
    half = 0.5 * float(min(np.atleast_1d(sampling)))
    out = ndi.distance_transform_edt(~mask, sampling=sampling)
    out -= half
    inside = ndi.distance_transform_edt(mask, sampling=sampling)
    out[mask] = half - inside[mask]
    del inside
    return out.astype(np.float32)


def _grow(box, pad_vox, shape):
    return tuple(slice(max(b.start - p, 0), min(b.stop + p, n)) for b, p, n in zip(box, pad_vox, shape))


def _no_sheet(max_gap_mm: float, closest_mm: float | None) -> InputError:
    known = closest_mm is not None and np.isfinite(closest_mm)
    closest = f" (they come no closer than {closest_mm:.0f} mm)" if known else ""
    wider = f"--diaphragm-max-gap {int(np.ceil(closest_mm)) + 5} bridges that, " if known else ""
    return InputError(
        f"cannot derive a diaphragm: the lung bases and the abdominal organs never come within "
        f"{max_gap_mm:g} mm of each other{closest}; {wider}or check the lung and liver/abdomen labels (--labels), "
        "or label the diaphragm"
    )


def _resample(mask: np.ndarray, box, sigma_voxels: float, scale_zyx, start_zyx, shape) -> np.ndarray:
    """``mask`` (label grid) anti-aliased (Gaussian ``sigma_voxels``) in ``box`` and
    sampled trilinearly at the derivation grid's voxel centres (label index
    ``start + scale * fine index``), thresholded at 0.5."""
    field_ = ndi.gaussian_filter(mask[box].astype(np.float32), sigma=sigma_voxels, mode="constant", truncate=3.0) \
        if sigma_voxels > 0 else mask[box].astype(np.float32)
    offset = [s - b.start for s, b in zip(start_zyx, box)]
    fine = ndi.affine_transform(field_, np.asarray(scale_zyx, dtype=float), offset=offset, output_shape=tuple(shape),
                                order=1, mode="constant", cval=0.0)
    return fine > 0.5


def derive_diaphragm(lung_bases: np.ndarray, abdomen: np.ndarray, geometry: ImageGeometry, *,
                     thickness_mm: float = 5.0, max_gap_mm: float = 15.0, voxels_across: int = 4,
                     sigma_voxels: float = 0.8, max_voxels: int = MAX_VOXELS) -> DerivedSheet:
    """The diaphragm between ``lung_bases`` and ``abdomen``, (z, y, x) bool masks on the
    label grid ``geometry``, on a derivation grid fine enough for ``thickness_mm``.

    Raises :class:`InputError` when the two masks never come within ``max_gap_mm`` of
    each other (the message gives their closest approach).
    """
    if not thickness_mm > 0:
        raise InputError(f"diaphragm thickness must be positive, got {thickness_mm} mm")
    shape = lung_bases.shape
    spacing_zyx = np.asarray(tuple(reversed(geometry.spacing)), dtype=float)
    lung_box, abd_box = bounding_box(lung_bases), bounding_box(abdomen)
    if lung_box is None or abd_box is None:
        raise InputError("cannot derive a diaphragm: the lung bases or the abdominal organs are empty")
    reach = max_gap_mm + thickness_mm
    pad = [int(np.ceil(reach / s)) + 2 for s in spacing_zyx]
    # Where the two expanded boxes overlap: the only place the sheet can be.
    grown = _grow(lung_box, pad, shape), _grow(abd_box, pad, shape)
    lo = [max(a.start, b.start) for a, b in zip(*grown)]
    hi = [min(a.stop, b.stop) for a, b in zip(*grown)]
    if any(h <= low for low, h in zip(lo, hi)):
        raise _no_sheet(max_gap_mm, None)
    crop = tuple(slice(low, h) for low, h in zip(lo, hi))
    # A first look on the label grid: where the sheet can lie (with a voxel's slack).
    s_l = _signed_distance(lung_bases[crop], spacing_zyx)
    s_a = _signed_distance(abdomen[crop], spacing_zyx)
    gap = s_l + s_a
    closest = float(gap.min())
    slack = 2.0 * float(spacing_zyx.max())
    candidate = (np.abs(s_l - s_a) <= thickness_mm + slack) & (gap <= max_gap_mm + slack)
    del s_l, s_a, gap
    where = bounding_box(candidate)
    if where is None:
        raise _no_sheet(max_gap_mm, closest)
    del candidate
    # The derivation grid: the candidate box grown by the distances' reach, in the
    # label grid's (z, y, x) index space.
    region = _grow(tuple(slice(c.start + w.start, c.start + w.stop) for c, w in zip(crop, where)), pad, shape)
    extent = np.array([(r.stop - 1 - r.start) * s for r, s in zip(region, spacing_zyx)])
    h = min(float(spacing_zyx.min()), thickness_mm / max(int(voxels_across), 1))
    n = np.floor(extent / h).astype(int) + 1
    if int(np.prod(n)) > max_voxels:
        h *= (float(np.prod(n)) / max_voxels) ** (1.0 / 3.0)
        n = np.floor(extent / h).astype(int) + 1
    scale = h / spacing_zyx  # label index per fine index
    start = np.array([r.start for r in region], dtype=float)
    margin = [int(np.ceil(3 * sigma_voxels)) + 2] * 3
    src = _grow(region, margin, shape)
    fine_l = _resample(lung_bases, src, sigma_voxels, scale, start, n)
    fine_a = _resample(abdomen, src, sigma_voxels, scale, start, n)
    s_l = _signed_distance(fine_l, h)
    s_a = _signed_distance(fine_a, h)
    del fine_l, fine_a
    band = np.abs(s_l - s_a) <= thickness_mm
    sheet = band & (s_l + s_a <= max_gap_mm)
    del s_l, s_a
    if not sheet.any():
        raise _no_sheet(max_gap_mm, closest)
    # Holes: pieces of the band outside the sheet that do not reach the grid's border
    # (where the organs part for good) lie inside the sheet: filled.
    labels, count = ndi.label(band & ~sheet, structure=_FACE_CONNECTIVITY)
    del band
    holes = 0
    if count:
        edge = np.zeros(count + 1, dtype=bool)
        for axis in range(3):
            for index in (0, -1):
                edge[np.unique(np.take(labels, index, axis=axis))] = True
        inner = ~edge
        inner[0] = False
        holes = int(inner.sum())
        if holes:
            hole = inner[labels]
            filled_mm3 = float(np.count_nonzero(hole)) * h ** 3
            sheet |= hole
            del hole
        else:
            filled_mm3 = 0.0
    else:
        filled_mm3 = 0.0
    del labels
    labels, count = ndi.label(sheet, structure=_FACE_CONNECTIVITY)
    if count > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        sheet = labels == int(np.argmax(sizes))
    del labels
    origin = geometry.world_from_index(start[::-1][None, :])[0]
    fine_geometry = ImageGeometry(tuple(int(v) for v in n[::-1]), (h, h, h), tuple(float(v) for v in origin),
                                  geometry.direction)
    # The sheet on the label grid: nearest fine voxel of each label voxel centre in the region.
    region_shape = [r.stop - r.start for r in region]
    on_labels = ndi.affine_transform(sheet.astype(np.uint8), 1.0 / scale, offset=np.zeros(3),
                                     output_shape=tuple(region_shape), order=0, mode="constant", cval=0) > 0
    label_mask = np.zeros(shape, dtype=bool)
    label_mask[region] = on_labels
    return DerivedSheet(sheet, fine_geometry, label_mask, border_faces(label_mask), h, holes, filled_mm3, closest)
