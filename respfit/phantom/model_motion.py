"""Phantom states moved by respfit's own respiration model, from known parameters.

``motion="model"`` (docs/method.md section 3): the reference (inhale) state is the
analytic phantom's, as for ``motion="analytic"``. It is prepared into a temporary
bundle (:func:`respfit.prepare.prepare` with default settings, one worker), the
respiration model of that bundle simulates the liver and diaphragm surfaces at the
true parameters, and the simulated closed surfaces are voxelised on the same grid
(:func:`surface_mask`: a voxel belongs to an organ when its centre is inside the
surface). The ribs, and every other label, are those of the reference; the moved
liver and diaphragm are painted over them (liver, then diaphragm), never over a rib.

This is deliberately an inverse crime: fitting such a phantom with the default
preparation uses the same reference meshes and the same model, so what remains is
what the voxelisation and the re-segmentation of the target states lose, and what the
parameters leave unidentified. It measures whether a fit recovers a known motion; the
analytic motion (:mod:`respfit.phantom.motion`) measures how well the model describes a
motion it did not make.

4D phases: phase amplitude ``a`` (Lujan's profile, :func:`motion.cycle_amplitudes`)
scales the tendon displacement ``F``; the other 12 parameters are those of the truth.
"""

from __future__ import annotations

import logging

import math
import tempfile
from pathlib import Path

import numpy as np

from .. import organs

from ..errors import InputError
from .voxelise import Grid, _keep_largest

#: The deformed organs in the order their simulated surfaces are painted into the
#: labels: where the two overlap (a voxel centre inside both), the diaphragm wins.
PAINT_ORDER = ("liver", "diaphragm")
if set(PAINT_ORDER) != set(organs.DEFORMED):
    raise RuntimeError(f"model-motion phantom: PAINT_ORDER {PAINT_ORDER} must hold the deformed organs {organs.DEFORMED}")

#: The tendon displacement is taken from the case's analytic motion amplitudes
#: (lr, ap, si); the other parameters are these (inside the default ranges, away from
#: their bounds; d with normal +z puts the tendon in the dome's upper part).
_TRUE_BASE = {
    "liver_compression": 0.20, "liver_stretch": 0.10, "liver_shear": 0.15,
    "diaphragm_compression": 0.25, "diaphragm_stretch": 0.15, "diaphragm_shear": 0.20,
    "plane_a": 0.0, "plane_b": 0.0, "plane_c": 0.8, "plane_d": -5.0,
    "d_ribs": 10.0, "d_diaph": 15.0,
}


def default_true_parameters(motion) -> dict[str, float]:
    """The 15 true parameters (name -> value) of a case with analytic ``motion``
    (:class:`respfit.phantom.motion.Motion`): F = (lr, ap, si) mm, the rest fixed."""
    out = dict(_TRUE_BASE)
    out.update(force_x=float(motion.lr), force_y=float(motion.ap), force_z=float(motion.si))
    from ..model.parameters import NAMES

    return {n: float(out[n]) for n in NAMES}


def check_true_parameters(values) -> np.ndarray:
    """(15,) vector of ``values`` ({name: value}, all 15); InputError naming what is wrong
    (unknown or missing names, non-numbers, values outside the default ranges)."""
    from ..model.parameters import DEFAULT_SPACE

    if not isinstance(values, dict):
        raise InputError(f"phantom model parameters: expected a mapping of the 15 parameter names to values, "
                         f"got {type(values).__name__}")
    p = DEFAULT_SPACE.from_dict(values)
    try:
        return DEFAULT_SPACE.validate(p, within_ranges=True)
    except InputError as exc:
        raise InputError(f"phantom model parameters: {exc}") from None


def surface_mask(vertices: np.ndarray, faces: np.ndarray, grid: Grid) -> np.ndarray:
    """(nz, ny, nx) bool: voxels of ``grid`` whose centre lies inside the closed surface.

    vertices : (n, 3) world mm; faces : (m, 3) vertex indices of a closed surface.
    Even-odd rule along +x rays through the voxel centres of every (j, k) row: each
    triangle crossed by a ray toggles the parity of the voxels beyond the crossing.
    Rays are shifted by 1e-7 voxel in y and z so that none runs exactly through an
    edge or a vertex (each crossing is counted once). Identity direction cosines.
    """
    if np.reshape(grid.direction, (3, 3)).tolist() != np.eye(3).tolist():
        raise InputError("surface_mask: only grids with identity direction cosines are supported")
    nx, ny, nz = grid.size
    p = (np.asarray(vertices, dtype=np.float64) - np.asarray(grid.origin)) / np.asarray(grid.spacing)
    tri = p[np.asarray(faces, dtype=np.int64)]  # (m, 3 corners, 3 axes), index units
    eps = 1e-7
    y_lo = np.ceil(tri[:, :, 1].min(axis=1) - eps).astype(np.int64)
    y_hi = np.floor(tri[:, :, 1].max(axis=1) - eps).astype(np.int64)
    z_lo = np.ceil(tri[:, :, 2].min(axis=1) - eps).astype(np.int64)
    z_hi = np.floor(tri[:, :, 2].max(axis=1) - eps).astype(np.int64)
    y_lo, z_lo = np.maximum(y_lo, 0), np.maximum(z_lo, 0)
    y_hi, z_hi = np.minimum(y_hi, ny - 1), np.minimum(z_hi, nz - 1)
    ny_t = np.maximum(y_hi - y_lo + 1, 0)
    nz_t = np.maximum(z_hi - z_lo + 1, 0)
    count = ny_t * nz_t
    toggles = np.zeros((nz, ny, nx + 1), dtype=np.int32)
    if count.sum() == 0:
        return np.zeros((nz, ny, nx), dtype=bool)
    t = np.repeat(np.arange(len(tri)), count)
    start = np.repeat(np.cumsum(count) - count, count)
    local = np.arange(t.size) - start
    j = y_lo[t] + local % ny_t[t]
    k = z_lo[t] + local // ny_t[t]
    yr, zr = j + eps, k + eps
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    # 2-D barycentric coordinates of the ray (yr, zr) in the triangle's (y, z) projection
    det = (b[:, 1] - a[:, 1]) * (c[:, 2] - a[:, 2]) - (c[:, 1] - a[:, 1]) * (b[:, 2] - a[:, 2])
    ok = np.abs(det) > 1e-14
    det = np.where(ok, det, 1.0)
    u = ((yr - a[:, 1]) * (c[:, 2] - a[:, 2]) - (c[:, 1] - a[:, 1]) * (zr - a[:, 2])) / det
    v = ((b[:, 1] - a[:, 1]) * (zr - a[:, 2]) - (yr - a[:, 1]) * (b[:, 2] - a[:, 2])) / det
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    x = a[hit, 0] + u[hit] * (b[hit, 0] - a[hit, 0]) + v[hit] * (c[hit, 0] - a[hit, 0])
    i0 = np.clip(np.ceil(x), 0, nx).astype(np.int64)  # first voxel centre beyond the crossing
    np.add.at(toggles, (k[hit], j[hit], i0), 1)
    parity = np.cumsum(toggles, axis=2, dtype=np.int32)[:, :, :nx] & 1
    return parity.astype(bool)


class _DropSingleStateWarning(logging.Filter):
    """Drops prepare's "one breathing state only" warning: the model's reference bundle
    holds the reference state alone on purpose."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "one breathing state only" not in record.getMessage()


class ModelMotion:
    """The respiration model of a phantom's reference state, and its voxelised states.

    reference_labels : (nz, ny, nx) uint8 reference volume in the ``respfit`` label
    map (liver 1, diaphragm 2, ribs 3); grid : its geometry; params : (15,) true
    parameters. The reference is prepared once, in a temporary folder removed before
    the constructor returns.
    """

    def __init__(self, reference_labels: np.ndarray, grid: Grid, params: np.ndarray):
        import SimpleITK as sitk

        from ..model.respiration import RespirationModel
        from ..prepare import prepare
        from . import to_sitk

        self.grid = grid
        self.params = np.asarray(params, dtype=np.float64)
        with tempfile.TemporaryDirectory(prefix="respfit-phantom-model-") as tmp:
            tmp = Path(tmp)
            sitk.WriteImage(to_sitk(reference_labels, grid), str(tmp / "inhale.nii.gz"), True)
            single_state = _DropSingleStateWarning()  # one state is what this bundle is for
            logging.getLogger("respfit.prepare").addFilter(single_state)
            try:
                patient = prepare([tmp / "inhale.nii.gz"], tmp / "bundle", workers=1)
            except InputError as exc:
                raise InputError(f"phantom motion 'model': the reference state could not be prepared for the "
                                 f"model ({exc}); use a larger --scale") from None
            finally:
                logging.getLogger("respfit.prepare").removeFilter(single_state)
            self.model = RespirationModel.from_patient(patient)
        self._cache: dict[float, object] = {}

    def parameters_at(self, amplitude: float) -> np.ndarray:
        """(15,) parameters of the state at ``amplitude``: F scaled by it, the rest as the truth."""
        from ..model.parameters import INDEX

        p = self.params.copy()
        for n in ("force_x", "force_y", "force_z"):
            p[INDEX[n]] *= amplitude
        return p

    def simulation(self, amplitude: float):
        """The model's :class:`~respfit.model.respiration.Simulation` at ``amplitude``."""
        key = float(amplitude)
        if key not in self._cache:
            self._cache[key] = self.model.run(self.parameters_at(key))
        return self._cache[key]

    def state_codes(self, reference_codes: np.ndarray, amplitude: float, codes: dict[str, int],
                    rib_codes: np.ndarray) -> np.ndarray:
        """(nz, ny, nx) uint8 internal codes of the state at ``amplitude``: the reference's
        codes with liver and diaphragm replaced by the voxelised simulated surfaces.

        codes : organ -> internal code of liver and diaphragm; rib_codes : the codes
        never painted over.
        """
        out = reference_codes.copy()
        if amplitude == 0.0:
            return out
        sim = self.simulation(amplitude)
        for organ in PAINT_ORDER:
            out[out == codes[organ]] = 0
        protected = np.isin(out, rib_codes)
        for organ in PAINT_ORDER:
            mask = surface_mask(sim.surfaces[organ], self.model.surfaces[organ].faces, self.grid)
            out[mask & ~protected] = codes[organ]
        for organ in PAINT_ORDER:
            _keep_largest(out, codes[organ])
        return out

    def centroid_shift(self, amplitude: float, organ: str) -> np.ndarray:
        """(3,) mm: volume centroid of the simulated closed surface minus the reference's."""
        faces = self.model.surfaces[organ].faces
        rest = self.model.surfaces[organ].vertices
        moved = rest if amplitude == 0.0 else self.simulation(amplitude).surfaces[organ]
        return _volume_centroid(moved, faces) - _volume_centroid(rest, faces)

    def landmark_displacements(self, amplitude: float, points: np.ndarray, organs: list[str]) -> np.ndarray:
        """(n, 3) mm: displacement at ``amplitude`` of the surface vertex nearest to each
        reference point (``points`` (n, 3) world mm, ``organs`` the organ of each)."""
        sim = self.simulation(amplitude) if amplitude != 0.0 else None
        out = np.zeros((len(points), 3))
        for i, (pt, organ) in enumerate(zip(points, organs)):
            rest = self.model.surfaces[organ].vertices
            v = int(np.argmin(((rest - pt) ** 2).sum(axis=1)))
            if sim is not None:
                out[i] = sim.surfaces[organ][v] - rest[v]
        return out


def unit_cube(params: np.ndarray) -> list[float]:
    """The position of ``params`` in the default ranges' unit cube (15 values in [0, 1])."""
    from ..model.parameters import DEFAULT_SPACE

    return [float(v) for v in DEFAULT_SPACE.to_unit(params)]


def describe_parameters(params: np.ndarray) -> dict:
    """truth.json's record of the true parameters: name -> value, unit, symbol, unit-cube position."""
    from ..model.parameters import NAMES, PARAMETERS

    u = unit_cube(params)
    return {n: {"value": round(float(v), 6), "unit": q.unit, "symbol": q.symbol, "unit_cube": round(ui, 6)}
            for n, v, q, ui in zip(NAMES, params, PARAMETERS, u) if math.isfinite(v)}


def _volume_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) volume centroid of a closed surface (signed tetrahedra from the origin)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return ((a + b + c) / 4.0 * vol[:, None]).sum(axis=0) / vol.sum()
