"""Reading segmented label volumes with SimpleITK.

Inputs are what SimpleITK reads: NIfTI (.nii, .nii.gz), NRRD, MHA/MHD, or a folder
holding one DICOM series; one file per breathing state, or one 4D NIfTI whose 4th
axis is the phase. :func:`scan_inputs` reads only headers and checks everything that
can be checked without the voxels (readable, 3D or 4D, integer pixels, identical
grids); :func:`read_labels` reads one state's voxels and checks they look like a
label volume, not an intensity image.

Arrays are in SimpleITK/numpy order ``(z, y, x)``; geometry is given in ITK order
``(x, y, z)``. World coordinates are LPS millimetres with the direction matrix
applied: ``world = origin + direction @ (spacing * index_xyz)``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import SimpleITK as sitk

from .errors import InputError

#: More distinct values than this and a volume is taken for an intensity image.
MAX_DISTINCT_LABELS = 512

_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".dcm")
_INTEGER_PIXELS = {
    sitk.sitkUInt8, sitk.sitkInt8, sitk.sitkUInt16, sitk.sitkInt16,
    sitk.sitkUInt32, sitk.sitkInt32, sitk.sitkUInt64, sitk.sitkInt64,
}


@dataclass(frozen=True)
class ImageGeometry:
    """The grid of a 3D image, in ITK order.

    size : voxels along (x, y, z). spacing : mm along (x, y, z). origin : world mm of
    voxel (0, 0, 0)'s centre. direction : 3x3 direction cosines, row-major (columns
    are the world directions of the index axes).
    """

    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    direction: tuple[float, ...]

    @classmethod
    def of(cls, image_or_reader) -> "ImageGeometry":
        """Geometry of a 3D ``sitk.Image`` (or the first three axes of a reader's)."""
        dim = image_or_reader.GetDimension()
        size = tuple(int(v) for v in image_or_reader.GetSize()[:3])
        spacing = tuple(float(v) for v in image_or_reader.GetSpacing()[:3])
        origin = tuple(float(v) for v in image_or_reader.GetOrigin()[:3])
        d = np.asarray(image_or_reader.GetDirection(), dtype=float).reshape(dim, dim)[:3, :3]
        return cls(size, spacing, origin, tuple(float(v) for v in d.ravel()))

    @property
    def direction_matrix(self) -> np.ndarray:
        """(3, 3) float64 direction cosines."""
        return np.asarray(self.direction, dtype=float).reshape(3, 3)

    @property
    def index_to_world(self) -> np.ndarray:
        """(3, 3) float64 matrix M with ``world = origin + M @ index_xyz``."""
        return self.direction_matrix * np.asarray(self.spacing)[None, :]

    def world_from_index(self, index_xyz: np.ndarray) -> np.ndarray:
        """(n, 3) continuous indices in (x, y, z) order -> (n, 3) world mm."""
        return np.asarray(index_xyz, dtype=float) @ self.index_to_world.T + np.asarray(self.origin)

    @property
    def voxel_volume(self) -> float:
        """mm^3."""
        return float(np.prod(self.spacing))

    def difference(self, other: "ImageGeometry", *, tol: float = 1e-4) -> str | None:
        """How ``other`` differs (size, spacing, origin or direction): "its NAME is
        (other's), not (this one's)", or None."""
        if self.size != other.size:
            return f"its size is {tuple(other.size)}, not {tuple(self.size)}"
        for name in ("spacing", "origin", "direction"):
            a, b = np.asarray(getattr(self, name)), np.asarray(getattr(other, name))
            if not np.allclose(a, b, rtol=0, atol=tol * max(1.0, float(np.abs(a).max()))):
                def show(x):
                    return "(" + ", ".join(f"{float(v):g}" for v in np.round(x, 6)) + ")"
                return f"its {name} is {show(b)}, not {show(a)}"
        return None

    def index_from_world(self, world: np.ndarray) -> np.ndarray:
        """(n, 3) world mm -> (n, 3) continuous indices in (x, y, z) order."""
        return np.linalg.solve(self.index_to_world, (np.asarray(world, dtype=float) - np.asarray(self.origin)).T).T

    def voxel_centre_corners(self) -> np.ndarray:
        """(8, 3) world mm of the corners of the box of voxel centres (index 0 and
        n - 1 on each axis), ordered like the bits (x, y, z) of 0..7."""
        n = np.asarray(self.size, dtype=float) - 1.0
        bits = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], dtype=float)
        return self.world_from_index(bits * n)

    def extent_json(self) -> dict:
        """The image's field of view as recorded in a bundle: ``voxel_centres_box_mm``
        (the world-axis-aligned box ``min``/``max`` of the voxel centres), the 8
        ``corners_mm`` of the (possibly oblique) box of voxel centres, and the grid
        (size, spacing, origin, direction) that defines it exactly."""
        corners = self.voxel_centre_corners()
        return {"voxel_centres_box_mm": {"min": corners.min(axis=0).tolist(), "max": corners.max(axis=0).tolist()},
                "corners_mm": corners.tolist(), **self.to_json()}

    def to_json(self) -> dict:
        return {"size": list(self.size), "spacing": list(self.spacing),
                "origin": list(self.origin), "direction": list(self.direction)}

    @classmethod
    def from_json(cls, data) -> "ImageGeometry":
        return cls(tuple(int(v) for v in data["size"]), tuple(float(v) for v in data["spacing"]),
                   tuple(float(v) for v in data["origin"]), tuple(float(v) for v in data["direction"]))


@dataclass(frozen=True)
class StateSource:
    """One breathing state's label volume: where it is and what its header says.

    ``phase`` is the index on the 4th axis of a 4D file, else None. ``sha256`` is the
    hash of the input file (of the sorted series files for a DICOM folder). ``staged``:
    a private 3D copy of the phase to read instead (``prepare`` writes one per phase of
    a 4D file); messages still name ``path`` and ``phase`` (:attr:`where`).
    """

    name: str
    path: Path
    phase: int | None
    sha256: str
    geometry: ImageGeometry
    pixel_type: str
    staged: Path | None = None

    @property
    def where(self) -> str:
        """The user's file as given, with the phase of a 4D file: ``ct4d.nii.gz phase 3``."""
        return str(self.path) if self.phase is None else f"{self.path} phase {self.phase}"

    def to_json(self) -> dict:
        return {"state": self.name, "path": str(self.path), "phase": self.phase,
                "sha256": self.sha256, "pixel_type": self.pixel_type}


def _sha256(paths: Sequence[Path]) -> str:
    digest = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def state_name_of(path: Path) -> str:
    """State name from a file name: ``inhale.nii.gz`` -> ``inhale``."""
    name = path.name
    for suffix in _SUFFIXES:
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "state"
    return name


def _dicom_files(folder: Path) -> list[str]:
    ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder))
    if not ids:
        raise InputError(
            f"{folder}: is a folder but holds no DICOM series; give a label volume file "
            f"({', '.join(_SUFFIXES[:-1])}) or a folder with one DICOM series"
        )
    if len(ids) > 1:
        raise InputError(f"{folder}: holds {len(ids)} DICOM series ({', '.join(ids)}); put one series per folder")
    return list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), ids[0]))


@contextlib.contextmanager
def _unambiguous(path: Path) -> Iterator[str]:
    """A path SimpleITK cannot confuse with a sibling (``x.nii`` beside ``x.nii.gz``).

    Some ITK versions open ``x.nii`` when asked for ``x.nii.gz`` if both exist; when a
    sibling is present the file is read through a private symbolic link.
    """
    name = path.name.lower()
    sibling = None
    if name.endswith(".nii.gz"):
        sibling = path.with_name(path.name[:-3])
    elif name.endswith(".nii"):
        sibling = path.with_name(path.name + ".gz")
    if sibling is None or not sibling.exists():
        yield str(path)
        return
    with tempfile.TemporaryDirectory(prefix="respfit-read-") as tmp:
        link = Path(tmp) / ("input" + (".nii.gz" if name.endswith(".gz") else ".nii"))
        link.symlink_to(path.resolve())
        yield str(link)


def _reader_info(path: Path) -> sitk.ImageFileReader:
    if path.is_file() and path.stat().st_size == 0:
        raise InputError(f"{path}: is empty (0 bytes); give a label volume (NIfTI, NRRD, MHA/MHD or a DICOM series "
                         "folder), or write this one again")
    reader = sitk.ImageFileReader()
    with _unambiguous(path) as p:
        reader.SetFileName(p)
        try:
            reader.ReadImageInformation()
        except RuntimeError as exc:
            text = str(exc)
            detail = ("no image reader recognises its format" if "ImageIO" in text or "Could not create IO" in text
                      else "the file is damaged or cut short")
            raise InputError(
                f"{path}: cannot be read as an image ({detail}); give a label volume that SimpleITK reads "
                "(NIfTI, NRRD, MHA/MHD or a DICOM series folder)"
            ) from None
    return reader


def _check_pixel_type(path: Path, pixel_id: int, components: int) -> str:
    type_name = sitk.GetPixelIDValueAsString(pixel_id)
    if components != 1:
        raise InputError(f"{path}: has {components} components per voxel; a label volume has one integer label per voxel")
    if pixel_id not in _INTEGER_PIXELS:
        raise InputError(
            f"{path}: holds {type_name} voxels, which looks like an intensity image (a CT?), not labels; "
            "give the segmentation's label volume (integer labels, e.g. uint8)"
        )
    return type_name


def _nifti_data_end(header: bytes) -> int | None:
    """Byte length a NIfTI-1 or -2 file needs (vox_offset + the voxel data), from its
    first 540 bytes; None if they are not a NIfTI header."""
    import struct

    for order in "<>":
        size = struct.unpack(order + "i", header[:4])[0]
        if size == 348 and len(header) >= 348:
            dims = struct.unpack(order + "8h", header[40:56])
            bitpix = struct.unpack(order + "h", header[72:74])[0]
            offset = int(struct.unpack(order + "f", header[108:112])[0])
        elif size == 540 and len(header) >= 540:
            bitpix = struct.unpack(order + "h", header[14:16])[0]
            dims = struct.unpack(order + "8q", header[16:80])
            offset = struct.unpack(order + "q", header[168:176])[0]
        else:
            continue
        n = dims[0]
        if not 1 <= n <= 7 or bitpix <= 0 or any(d < 1 for d in dims[1:n + 1]):
            return None
        voxels = 1
        for d in dims[1:n + 1]:
            voxels *= d
        return max(offset, size) + voxels * bitpix // 8
    return None


def _check_nifti_complete(path: Path) -> None:
    """A truncated NIfTI is an error: SimpleITK reads the missing voxels as zeros.

    A .nii.gz file records its uncompressed length (mod 2^32) in its last four bytes;
    only when that disagrees with the header is the whole stream decompressed to decide
    (a file of several gzip members records the last one's length only)."""
    import gzip
    import zlib

    name = path.name.lower()
    if name.endswith(".nii"):
        with open(path, "rb") as f:
            need = _nifti_data_end(f.read(540))
        if need is not None and path.stat().st_size < need:
            raise InputError(f"{path}: is truncated ({path.stat().st_size} bytes of the {need} its header needs); "
                             "copy or export the file again")
        return
    if not name.endswith(".nii.gz"):
        return
    try:
        with gzip.open(path, "rb") as f:
            need = _nifti_data_end(f.read(540))
        if need is None:
            return
        with open(path, "rb") as f:
            f.seek(-4, os.SEEK_END)
            recorded = int.from_bytes(f.read(4), "little")
        if recorded == need % 2**32:
            return
        total = 0
        with gzip.open(path, "rb") as f:
            while chunk := f.read(1 << 22):
                total += len(chunk)
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: is truncated or corrupt ({exc}); copy or export the file again") from None
    if total < need:
        raise InputError(f"{path}: is truncated ({total} bytes of voxel data and header, of the {need} its header "
                         "needs); copy or export the file again")


def scan_inputs(paths: Sequence[str | os.PathLike]) -> list[StateSource]:
    """Read the headers of the inputs; return one :class:`StateSource` per state.

    A 4D file gives states ``phase00``..``phaseNN``. Raises :class:`InputError` for a
    missing or unreadable input, a non-integer or multi-component image, duplicate
    state names, or states whose grids differ.
    """
    if not paths:
        raise InputError("no label volume given; pass one file per breathing state, or one 4D file")
    sources: list[StateSource] = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise InputError(f"{path}: no such file or folder")
        if path.is_dir():
            files = _dicom_files(path)
            reader = _reader_info(Path(files[0]))
            series = sitk.ImageSeriesReader()
            series.SetFileNames(files)
            try:
                image = series.Execute()
            except RuntimeError:
                raise InputError(f"{path}: the DICOM series cannot be read; check that the files are complete") from None
            type_name = _check_pixel_type(path, image.GetPixelID(), image.GetNumberOfComponentsPerPixel())
            sources.append(StateSource(state_name_of(path), path, None, _sha256([Path(f) for f in files]),
                                       ImageGeometry.of(image), type_name))
            continue
        if not os.access(path, os.R_OK):
            raise InputError(f"{path}: is not readable (permission denied)")
        reader = _reader_info(path)
        _check_nifti_complete(path)
        type_name = _check_pixel_type(path, reader.GetPixelID(), reader.GetNumberOfComponents())
        dim = reader.GetDimension()
        digest = _sha256([path])
        geometry = ImageGeometry.of(reader)
        if dim == 3:
            sources.append(StateSource(state_name_of(path), path, None, digest, geometry, type_name))
        elif dim == 4:
            phases = reader.GetSize()[3]
            if phases < 2:
                raise InputError(f"{path}: is 4D with {phases} phase; a 4D input needs at least two phases")
            width = max(2, len(str(phases - 1)))
            for k in range(phases):
                sources.append(StateSource(f"phase{k:0{width}d}", path, k, digest, geometry, type_name))
        else:
            raise InputError(f"{path}: is a {dim}D image; give 3D label volumes (one per state) or one 4D file")
    names = [s.name for s in sources]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(
            f"two inputs give the same state name {duplicates[0]!r} (state names come from the file names); "
            "rename the files so each state has its own name"
        )
    first = sources[0]
    for other in sources[1:]:
        diff = first.geometry.difference(other.geometry)
        if diff:
            raise InputError(
                f"{other.path} (state {other.name!r}) is on a different grid from {first.path} "
                f"(state {first.name!r}): {diff}; every state must share one image grid (resample them first)"
            )
    return sources


def read_file(path: Path) -> sitk.Image:
    """The whole image at ``path`` (a file, 3D or 4D, or a DICOM series folder)."""
    try:
        if path.is_dir():
            series = sitk.ImageSeriesReader()
            series.SetFileNames(_dicom_files(path))
            return series.Execute()
        with _unambiguous(path) as p:
            return sitk.ReadImage(p)
    except RuntimeError:
        raise InputError(f"{path}: the voxel data cannot be read (truncated or corrupt file?)") from None


def extract_phase(image: sitk.Image, phase: int) -> sitk.Image:
    """The 3D volume of ``phase`` (an index on the 4th axis) of a 4D image."""
    size = list(image.GetSize())
    size[3] = 0
    return sitk.Extract(image, size, [0, 0, 0, phase])


def read_image(source: StateSource) -> sitk.Image:
    """One state's 3D image (its phase extracted from a 4D file, or its staged copy)."""
    if source.staged is not None:
        try:
            return sitk.ReadImage(str(source.staged))
        except RuntimeError:
            raise InputError(f"{source.where}: the voxel data cannot be read back from the staging copy") from None
    image = read_file(source.path)
    return image if source.phase is None else extract_phase(image, source.phase)


def read_labels(source: StateSource) -> np.ndarray:
    """The label voxels of one state: ``(z, y, x)`` integer array.

    Raises :class:`InputError` if the voxels look like an intensity image (negative
    values, or more than :data:`MAX_DISTINCT_LABELS` distinct values).
    """
    array = sitk.GetArrayFromImage(read_image(source))
    lo, hi = int(array.min()), int(array.max())
    if lo < 0:
        raise InputError(
            f"{source.where}: has negative voxel values (minimum {lo}), which looks like an intensity image "
            "(a CT in Hounsfield units?), not labels; give the segmentation's label volume"
        )
    distinct = np.unique(array) if hi >= 65536 else np.flatnonzero(np.bincount(array.ravel()))
    if len(distinct) > MAX_DISTINCT_LABELS:
        raise InputError(
            f"{source.where}: has {len(distinct)} distinct values, far more than a segmentation's labels "
            f"(at most {MAX_DISTINCT_LABELS}); this looks like an intensity image, not labels"
        )
    if array.dtype.itemsize > 2 and hi < 65536:
        array = array.astype(np.uint16 if hi >= 256 else np.uint8)
    return array


def labels_present(array: np.ndarray) -> list[int]:
    """Sorted label values present in ``array`` (0, the background, excluded)."""
    counts = np.bincount(array.ravel()) if array.dtype.kind in "ui" and array.max() < 65536 else None
    values = np.flatnonzero(counts) if counts is not None else np.unique(array)
    return [int(v) for v in values if v != 0]
