"""The accuracy imaging users know: reference labels warped into each state, against
that state's labels: Dice and the 95th-percentile Hausdorff distance, per organ.

The labels are the bundle's inputs (``patient.json`` records each state's file, its 4D
phase and its sha256): each organ's mask is the union of its label values in the
bundle's label map; a diaphragm the labels do not hold is derived from the lung bases
and the organs under them exactly as ``respfit prepare`` derived it
(:func:`respfit.meshing.diaphragm.derive_diaphragm`, with the bundle's settings).

**Warping** (:func:`warp_mask`): SimpleITK's ``Resample`` of the reference mask
(nearest neighbour) through a ``DisplacementFieldTransform`` of the backward field as
written, onto the labels' grid: the very call a user makes with the exported file.
It is done slab by slab over the box where the field is not zero (outside it the
warped mask is the reference mask), so memory stays at one slab's field.

Two warped numbers are reported. ``warped``: the mask as that call gives it. Where
the field is zero (outside the model's domain) nothing moves, so the part of an organ
the motion vacated stays labelled; ``warped_in_model`` keeps the warped organ only
inside the deformed tetrahedra and their band, where the backward field is the
model's: the model's own accuracy.

**Dice** ``2 |A & B| / (|A| + |B|)``. **HD95**: the larger of the two directed 95th
percentiles of the distances (mm, the voxel spacing applied) from one mask's surface
voxels (voxels with a 6-neighbour outside) to the other's.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..imaging import ImageGeometry


class LabelsUnavailable(Exception):
    """A state's labels cannot be read as recorded (moved, changed, another grid): the
    overlap is skipped, with this message as the reason."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _input_record(manifest: dict, state: str) -> tuple[Path, int | None, str | None]:
    source = (manifest.get("state_sources") or {}).get(state)
    if not source:
        raise LabelsUnavailable(f"the bundle records no input file for state {state!r}")
    path = Path(source["input"])
    sha = next((i.get("sha256") for i in manifest.get("inputs", []) if i.get("path") == source["input"]), None)
    return path, source.get("phase"), sha


def state_masks(patient, state: str, organs, *, checked: dict | None = None) -> dict:
    """organ -> (z, y, x) bool mask of ``state`` from the bundle's recorded labels.
    Raises :class:`LabelsUnavailable` when the file is gone, changed (sha256) or on
    another grid than the bundle's. ``checked``: a cache of verified files."""
    from ..imaging import extract_phase, read_file
    from ..labelmaps import LabelMap
    from ..meshing.diaphragm import derive_diaphragm
    from ..organs import organ as row

    import SimpleITK as sitk

    manifest = patient.manifest
    path, phase, sha = _input_record(manifest, state)
    if not path.exists():
        raise LabelsUnavailable(f"{path} (the labels of state {state!r}, as the bundle records them) is not there")
    key = str(path)
    if checked is None or key not in checked:
        if sha is not None and _sha256(path) != sha:
            raise LabelsUnavailable(f"{path} has changed since the bundle was prepared (its sha256 differs)")
        if checked is not None:
            checked[key] = True
    try:
        image = read_file(path)
    except InputError as exc:
        raise LabelsUnavailable(str(exc)) from None
    if phase is not None:
        image = extract_phase(image, int(phase))
    diff = patient.geometry.difference(ImageGeometry.of(image))
    if diff:
        raise LabelsUnavailable(f"{path}: is not on the bundle's image grid ({diff})")
    labels = sitk.GetArrayViewFromImage(image)
    label_map = LabelMap.from_json(manifest["label_map"])
    settings = manifest.get("settings", {})
    out = {}
    for organ in organs:
        values = label_map.values(organ)
        mask = np.isin(labels, values) if values else np.zeros(labels.shape, dtype=bool)
        derived = row(organ).derived_between
        if derived and not mask.any():  # not labelled: derived as prepare derives it
            above = np.isin(labels, [v for o in derived[0] for v in label_map.values(o)])
            below = np.isin(labels, [v for o in derived[1] for v in label_map.values(o)])
            try:
                mask = derive_diaphragm(above, below, patient.geometry,
                                        thickness_mm=float(settings.get("diaphragm_thickness_mm", 5.0)),
                                        max_gap_mm=float(settings.get("diaphragm_max_gap_mm", 15.0)),
                                        voxels_across=int(settings.get("diaphragm_voxels_across", 4)),
                                        sigma_voxels=float(settings.get("sigma_voxels", 0.8))).label_mask
            except InputError as exc:
                raise LabelsUnavailable(f"{path}: {exc}") from None
        out[organ] = mask
    return out


def _image(array: np.ndarray, grid: ImageGeometry, lo=(0, 0, 0)):
    """SimpleITK image of a (k, j, i[, C]) array placed at index ``lo`` of ``grid``."""
    import SimpleITK as sitk

    vector = array.ndim == 4
    image = sitk.GetImageFromArray(array, isVector=vector)
    image.SetSpacing(grid.spacing)
    image.SetDirection(grid.direction)
    image.SetOrigin(tuple(float(v) for v in grid.world_from_index(np.asarray([lo], dtype=float))[0]))
    return image


def warp_mask(mask: np.ndarray, label_grid: ImageGeometry, field_grid: ImageGeometry, field_lo, field: np.ndarray,
              *, slab: int = 32) -> np.ndarray:
    """The (z, y, x) bool ``mask`` on ``label_grid`` warped through the displacement
    field ``field`` ((3, nk, nj, ni) mm, at index ``field_lo`` of ``field_grid``, 0
    elsewhere) with SimpleITK's Resample (nearest neighbour) and
    DisplacementFieldTransform, as a user would warp it; slab by slab."""
    import SimpleITK as sitk

    out = mask.copy()
    if field.size == 0:
        return out
    moving = _image(mask.astype(np.uint8), label_grid)
    # the field's box in the labels' index space
    f_lo = np.asarray(field_lo, dtype=float)
    shape_ijk = np.asarray(field.shape[1:][::-1])
    f_hi = f_lo + shape_ijk - 1
    corners = np.array([[a, b, c] for a in (f_lo[0], f_hi[0]) for b in (f_lo[1], f_hi[1]) for c in (f_lo[2], f_hi[2])])
    idx = label_grid.index_from_world(field_grid.world_from_index(corners))
    size = np.asarray(label_grid.size)
    lo = np.clip(np.floor(idx.min(axis=0)), 0, size).astype(int)
    hi = np.clip(np.ceil(idx.max(axis=0)) + 1, 0, size).astype(int)
    if np.any(hi <= lo):
        return out
    to_field = np.linalg.inv(field_grid.index_to_world)
    for k in range(lo[2], hi[2], slab):
        k1 = min(k + slab, hi[2])
        region_lo = np.array([lo[0], lo[1], k])
        region_size = np.array([hi[0] - lo[0], hi[1] - lo[1], k1 - k])
        # the field's voxels that reach this slab (one voxel more on each side)
        c = label_grid.world_from_index(np.array([region_lo, region_lo + region_size - 1], dtype=float))
        fi = (c - np.asarray(field_grid.origin)) @ to_field.T - f_lo
        flo = np.clip(np.floor(fi.min(axis=0)) - 1, 0, shape_ijk).astype(int)
        fhi = np.clip(np.ceil(fi.max(axis=0)) + 2, 0, shape_ijk).astype(int)
        if np.any(fhi <= flo):
            continue
        part = np.stack([field[c, flo[2]:fhi[2], flo[1]:fhi[1], flo[0]:fhi[0]] for c in range(3)],
                        axis=-1).astype(np.float64)
        transform = sitk.DisplacementFieldTransform(_image(part, field_grid, np.asarray(field_lo) + flo))
        ref = sitk.Image([int(v) for v in region_size], sitk.sitkUInt8)
        ref.SetSpacing(label_grid.spacing)
        ref.SetDirection(label_grid.direction)
        ref.SetOrigin(tuple(float(v) for v in c[0]))
        warped = sitk.Resample(moving, ref, transform, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
        out[k:k1, lo[1]:hi[1], lo[0]:hi[0]] = sitk.GetArrayViewFromImage(warped) > 0
    return out


def dice(a: np.ndarray, b: np.ndarray) -> float | None:
    """Dice coefficient of two bool masks (None when both are empty)."""
    total = int(np.count_nonzero(a)) + int(np.count_nonzero(b))
    return None if total == 0 else 2.0 * int(np.count_nonzero(a & b)) / total


def _distance_to(mask: np.ndarray, spacing_zyx) -> np.ndarray:
    """(z, y, x) float32: each voxel's distance (mm) to the nearest voxel of ``mask``
    (0 on it): SimpleITK's Maurer distance map (exact, Euclidean, multi-threaded)."""
    import SimpleITK as sitk

    image = sitk.GetImageFromArray(mask.astype(np.uint8))
    image.SetSpacing(tuple(float(v) for v in reversed(spacing_zyx)))
    d = sitk.SignedMaurerDistanceMap(image, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    return np.maximum(sitk.GetArrayViewFromImage(d), 0.0)


def hd95(a: np.ndarray, b: np.ndarray, spacing_zyx) -> float | None:
    """95th-percentile Hausdorff distance (mm) of two bool (z, y, x) masks, the larger
    of the two directed 95th percentiles between their surface voxels (None if either
    is empty); computed in the box of both masks."""
    from scipy import ndimage as ndi

    if not a.any() or not b.any():
        return None
    both = ndi.find_objects((a | b).astype(np.uint8))[0]
    box = tuple(slice(max(s.start - 2, 0), s.stop + 2) for s in both)
    a, b = a[box], b[box]
    cross = ndi.generate_binary_structure(3, 1)
    surf_a = a & ~ndi.binary_erosion(a, cross, border_value=0)
    surf_b = b & ~ndi.binary_erosion(b, cross, border_value=0)
    d_ab = _distance_to(surf_b, spacing_zyx)[surf_a]
    d_ba = _distance_to(surf_a, spacing_zyx)[surf_b]
    return float(max(np.percentile(d_ab, 95), np.percentile(d_ba, 95)))


def overlap_entry(warped: np.ndarray, target: np.ndarray, spacing_zyx) -> dict:
    return {"dice": dice(warped, target), "hd95_mm": hd95(warped, target, spacing_zyx)}
