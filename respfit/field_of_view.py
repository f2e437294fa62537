"""The field of view of a target image: which part of a simulated surface can be compared.

A segmented organ that touches the border of its image is cut by the field of view:
``prepare`` closes its surface along the border (a flat cap the organ does not
have), and whatever lies beyond the border was never imaged. Comparing a simulated
surface there against the target would measure the cap, not the anatomy: an error
band at the cut. The rule (docs/method.md section 4): where the target state's organ
touches a face of its image, the part of the simulated surface beyond that face,
moved inward by :data:`MARGIN_VOXELS` voxels, is left out of the metric; the faces
the organ does not touch do not clip. With no border contact nothing is left out.

Faces are those of the image's index axes (``x_min`` ... ``z_max``:
:data:`respfit.meshing.surface.FACES`), so an oblique image clips along its own
planes; the test is done on continuous voxel indices (world LPS mm mapped through
the inverse of the image's index-to-world matrix).

The scanned region may be smaller than the image grid: many scans pad the grid with
slabs of one constant value above and below (or beside) the range the scanner
covered. A :class:`ScannedBox` is that region, in voxel indices: found from the CT
image itself (:func:`scanned_box_of_ct`: the slices that are not constant), or given
by the user as a box in world mm (:func:`scanned_box_of_world`). An organ cut by a
face of the box that lies inside the image is treated as an organ cut by the image's
border: the faces of the box it reaches clip, at the box, not at the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .imaging import ImageGeometry

#: How far inside a touched face the kept part ends, in voxels of that axis: the
#: closing cap lies within about one voxel of the last voxel centre (the mask is
#: anti-aliased with a Gaussian of 0.8 voxel and contoured at 0.5), so two voxels
#: keep the cap and its rounded rim out of the comparison.
MARGIN_VOXELS = 2.0

_FACE_AXES = {"x_min": (0, False), "x_max": (0, True), "y_min": (1, False), "y_max": (1, True),
              "z_min": (2, False), "z_max": (2, True)}

#: A surface reaches a face of the scanned box when it comes within this many voxels
#: of the box's last scanned voxel centre (a surface cut there ends about half a voxel
#: beyond it).
TOUCH_VOXELS = 1.0


@dataclass(frozen=True)
class ScannedBox:
    """The scanned region of one state's image: inclusive voxel index bounds
    ``index_min``, ``index_max`` (x, y, z), and where they come from (``source``: "the
    whole image", "CT <file>: constant slabs ...", "a given box")."""

    index_min: tuple[int, int, int]
    index_max: tuple[int, int, int]
    source: str = "the whole image"

    @classmethod
    def whole(cls, geometry: ImageGeometry) -> "ScannedBox":
        return cls((0, 0, 0), tuple(int(n) - 1 for n in geometry.size))

    def is_whole(self, geometry: ImageGeometry) -> bool:
        """Whether the box is the image grid itself (nothing to add to its border)."""
        return self.index_min == (0, 0, 0) and self.index_max == tuple(int(n) - 1 for n in geometry.size)

    def inner_faces(self, geometry: ImageGeometry) -> list[str]:
        """The faces of the box that lie inside the image (the grid's border is
        already a face of its own)."""
        out = []
        for name, (axis, upper) in _FACE_AXES.items():
            if (self.index_max[axis] < geometry.size[axis] - 1) if upper else (self.index_min[axis] > 0):
                out.append(name)
        return out

    def touched_faces(self, vertices, geometry: ImageGeometry) -> list[str]:
        """The inner faces of the box (:meth:`inner_faces`) that a surface reaches:
        ``vertices`` (n, 3) world mm within :data:`TOUCH_VOXELS` of the face."""
        if len(vertices) == 0:
            return []
        index = geometry.index_from_world(np.asarray(vertices, dtype=np.float64).reshape(-1, 3))
        out = []
        for name in self.inner_faces(geometry):
            axis, upper = _FACE_AXES[name]
            if upper and index[:, axis].max() >= self.index_max[axis] - TOUCH_VOXELS:
                out.append(name)
            elif not upper and index[:, axis].min() <= self.index_min[axis] + TOUCH_VOXELS:
                out.append(name)
        return out

    def to_json(self) -> dict:
        return {"index_min": list(self.index_min), "index_max": list(self.index_max), "source": self.source}

    @classmethod
    def from_json(cls, data: dict) -> "ScannedBox":
        return cls(tuple(int(v) for v in data["index_min"]), tuple(int(v) for v in data["index_max"]),
                   str(data.get("source", "")))


def scanned_box_of_ct(array_zyx: np.ndarray, *, source: str = "CT") -> ScannedBox:
    """The scanned region of a CT image given as its (z, y, x) voxel array: along each
    index axis, from the first to the last slice that is not constant (padding slabs
    hold one value throughout). A constant slice between scanned ones is kept."""
    index_min, index_max, slabs = [], [], []
    for axis_xyz in range(3):
        axis = 2 - axis_xyz  # the array's axis of index axis x, y, z
        other = tuple(a for a in range(3) if a != axis)
        varies = np.flatnonzero(array_zyx.max(axis=other) != array_zyx.min(axis=other))
        n = array_zyx.shape[axis]
        lo, hi = (int(varies[0]), int(varies[-1])) if len(varies) else (0, n - 1)
        index_min.append(lo)
        index_max.append(hi)
        if lo > 0 or hi < n - 1:
            slabs.append(f"{'xyz'[axis_xyz]} {lo}-{hi} of 0-{n - 1}")
    what = f"{source}: scanned " + ", ".join(slabs) if slabs else f"{source}: no constant slabs"
    return ScannedBox(tuple(index_min), tuple(index_max), what)


def scanned_box_of_world(box_mm, geometry: ImageGeometry) -> ScannedBox:
    """The scanned region given as a world-mm box ``(x0, y0, z0, x1, y1, z1)`` (LPS):
    the voxels of the image whose centres lie inside it. An InputError when the box
    holds no voxel of the image."""
    values = [float(v) for v in box_mm]
    if len(values) != 6 or not all(np.isfinite(values)):
        raise InputError(f"--scanned-box: expected six numbers x0 y0 z0 x1 y1 z1 (world mm, LPS), got {box_mm!r}")
    lo, hi = np.minimum(values[:3], values[3:]), np.maximum(values[:3], values[3:])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    index = geometry.index_from_world(corners)
    size = np.asarray(geometry.size)
    imin = np.clip(np.ceil(index.min(axis=0) - 1e-6), 0, size - 1).astype(int)
    imax = np.clip(np.floor(index.max(axis=0) + 1e-6), 0, size - 1).astype(int)
    if np.any(index.max(axis=0) < 0) or np.any(index.min(axis=0) > size - 1) or np.any(imin > imax):
        raise InputError(f"--scanned-box {values}: holds no voxel of the image (its extent is "
                         f"{geometry.extent_json()}); give the box in world mm, LPS")
    return ScannedBox(tuple(int(v) for v in imin), tuple(int(v) for v in imax),
                      f"the given box {[round(v, 1) for v in values]} mm")


@dataclass(frozen=True)
class FieldOfView:
    """The kept region of a target image for one organ.

    geometry : the target state's image grid. faces : the faces its organ touches
    (a subset of ``x_min`` ... ``z_max``), the only ones that clip. margin_voxels :
    how far inside each touched face's voxel centres the kept region ends. box : the
    scanned region (:class:`ScannedBox`; None: the whole grid), whose faces the
    clipping planes are.
    """

    geometry: ImageGeometry
    faces: tuple[str, ...]
    margin_voxels: float = MARGIN_VOXELS
    box: ScannedBox | None = None

    def __post_init__(self):
        unknown = [f for f in self.faces if f not in _FACE_AXES]
        if unknown:
            raise InputError(f"field of view: unknown image face(s) {unknown}; expected {', '.join(_FACE_AXES)}")
        if not (isinstance(self.margin_voxels, (int, float)) and 0.0 <= float(self.margin_voxels) < 1e6):
            raise InputError(f"field of view: margin_voxels must be a number >= 0, got {self.margin_voxels!r}")

    @classmethod
    def of_target(cls, patient, state: str, organ: str, *, margin_voxels: float = MARGIN_VOXELS) -> "FieldOfView | None":
        """The field of view of ``organ`` in ``state`` of a bundle, or None when the
        organ touches no face of its image there (nothing to leave out)."""
        faces = tuple(patient.border_faces(state, organ))
        if not faces:
            return None
        return cls(patient.image_geometry(state), faces, margin_voxels, patient.scanned_box(state))

    def inside(self, points) -> np.ndarray:
        """(n,) bool: which of the (n, 3) world-mm points lie in the kept region."""
        index = self.geometry.index_from_world(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        keep = np.ones(len(index), dtype=bool)
        box = self.box or ScannedBox.whole(self.geometry)
        for face in self.faces:
            axis, upper = _FACE_AXES[face]
            if upper:
                keep &= index[:, axis] <= box.index_max[axis] - self.margin_voxels
            else:
                keep &= index[:, axis] >= box.index_min[axis] + self.margin_voxels
        return keep

    def to_json(self) -> dict:
        return {"faces": list(self.faces), "margin_voxels": float(self.margin_voxels),
                **({"scanned_box": self.box.to_json()} if self.box is not None else {})}
