"""Streaming NIfTI-1 writing of a large image that is zero outside a box.

A displacement field on a CT grid of 512 x 512 x 287 voxels is 900 MB as 3-vector
float32; SimpleITK would hold it whole, twice (ITK's NIfTI writer reorders vector
pixels into a second buffer). :func:`write_boxed` writes the same file slice by slice
instead: the header is nibabel's (:class:`nibabel.Nifti1Header`, the affine and the
vector intent exactly as ITK writes them), then the voxels, zeros outside the box,
through one gzip stream. Memory: one slice at a time besides the box itself.

What ITK (and so SimpleITK, 3D Slicer, elastix, plastimatch) reads back: the grid's
size, spacing, origin and direction (the header's affine is the RAS form of the LPS
geometry, as ITK writes it), and for a vector image (intent ``vector``, dim 5 = the
components) the components as stored, in ITK's LPS world frame: ITK writes and reads
vector components unchanged, and so does this writer. The gzip header carries no
time or name, so the same field gives the same bytes.
"""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np

#: zlib level of the written .nii.gz: 1, the fastest (on a 512 x 512 x 287 field 16 s
#: instead of 27 s at the default 6, for a file 6% larger).
COMPRESS_LEVEL = 1
#: Slices written per call of the gzip stream.
_SLICES = 8


def nifti_affine(grid) -> np.ndarray:
    """(4, 4) RAS affine of an :class:`respfit.imaging.ImageGeometry` (LPS), as ITK
    writes it into a NIfTI header's qform and sform."""
    a = np.eye(4)
    a[:3, :3] = grid.index_to_world
    a[:3, 3] = grid.origin
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ a


def nifti_header(grid, dtype, components: int = 1):
    """nibabel header of an image on ``grid`` with ``components`` per voxel (1: a
    scalar image, 3: a vector image, intent ``vector`` as ITK writes it)."""
    import nibabel as nib

    header = nib.Nifti1Header()
    size = tuple(int(v) for v in grid.size)
    header.set_data_shape(size if components == 1 else size + (1, components))
    header.set_data_dtype(np.dtype(dtype))
    affine = nifti_affine(grid)
    header.set_qform(affine, code=1)
    header.set_sform(affine, code=1)
    header.set_xyzt_units("mm", "sec")
    if components > 1:
        header.set_intent("vector")
    return header


def write_boxed(path: str | os.PathLike, grid, box_lo, box: np.ndarray, *, compresslevel: int = COMPRESS_LEVEL) -> Path:
    """Write a ``.nii.gz`` image on ``grid`` that holds ``box`` ((nk, nj, ni) for a
    scalar image, (C, nk, nj, ni), components first, for a vector image; numpy order)
    with its first voxel at index ``box_lo`` (i, j, k), and zeros everywhere else. The file is written under a temporary name beside ``path``
    and renamed when complete. Returns ``path``."""
    path = Path(path)
    box = np.asarray(box)
    components = 1 if box.ndim == 3 else int(box.shape[0])
    dtype = box.dtype.newbyteorder("<") if box.dtype.byteorder == ">" else box.dtype
    header = nifti_header(grid, dtype, components)
    ni, nj, nk = (int(v) for v in grid.size)
    i0, j0, k0 = (int(v) for v in box_lo)
    bk, bj, bi = box.shape[-3:]
    if min(i0, j0, k0) < 0 or i0 + bi > ni or j0 + bj > nj or k0 + bk > nk:
        raise ValueError(f"box at {box_lo} of shape {box.shape[-3:]} does not fit the grid {grid.size}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, compresslevel=compresslevel,
                                                   mtime=0) as out:
            header.write_to(out)
            for c in range(components):
                for k in range(0, nk, _SLICES):
                    ks = min(_SLICES, nk - k)
                    slab = np.zeros((ks, nj, ni), dtype=dtype)
                    lo, hi = max(k, k0), min(k + ks, k0 + bk)
                    if lo < hi:
                        part = box[lo - k0:hi - k0] if components == 1 else box[c, lo - k0:hi - k0]
                        slab[lo - k:hi - k, j0:j0 + bj, i0:i0 + bi] = part
                    out.write(slab.tobytes())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
