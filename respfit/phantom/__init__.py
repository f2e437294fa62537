"""Synthetic patients with known breathing motion: respfit's built-in default data.

A phantom is five patients after the source study (docs/method.md section 1): cases A, B,
C are breath-hold pairs (states ``inhale``, ``exhale``), D and E are 4D CT with ten
phases ``phase00``..``phase09`` (``phase00`` = inhale, the reference). Each state is
one label volume on the case's grid (world LPS mm, identity direction), written as
``<state>.nii.gz`` (uint8) with the ``respfit`` label values (liver 1, diaphragm 2,
ribs 3, lung bases 4) or, with ``label_map="totalsegmentator"``, the TotalSegmentator
values (liver 5, ribs 92-115 one label per rib, lower lobes 11 and 14, spleen 1,
stomach 6, and no diaphragm: TotalSegmentator has none). ``truth.json`` records the
grid, the anatomy and motion parameters actually used, per state the true
displacement of landmarks (liver dome top, liver centroid, diaphragm dome apex, in
world mm) and the organ volumes in mL.

Public API:

- :func:`make_phantom` writes a phantom folder and returns a :class:`PhantomResult`.
- :func:`phantom_volumes` returns every state's label volume in memory
  (:class:`PhantomVolumes`), for tests and for generating data without files.
- :class:`Phantom` is the validated generator both use: one state at a time.

Anatomy: :mod:`respfit.phantom.anatomy`; motion (analytic, not ChainMail, so fitting
a phantom is not an inverse crime): :mod:`respfit.phantom.motion`; or, with
``motion="model"``, respfit's own respiration model at known parameters (recorded in
truth.json; an inverse crime on purpose, to measure what a fit recovers):
:mod:`respfit.phantom.model_motion`; voxelisation and
label noise: :mod:`respfit.phantom.voxelise`; the five patients:
:mod:`respfit.phantom.cases`. One seed gives byte-identical files.

Choices made here: ``scale`` keeps the field of view (larger voxels, same anatomy);
the diaphragm is voxelised at least two voxels thick along its normal, so coarse grids
(case B's 5 mm slices, scaled-down tests) keep it one connected, meshable piece; the
liver and the diaphragm are each one 6-connected component in every state (stray rim
voxels are cleared); the ribs are static (the motion vanishes outside the rib cage).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import organs
from .._validation import choice, number, whole_number
from .._version import __version__
from ..errors import InputError
from ..labelmaps import RESPFIT_LABELS, TOTALSEGMENTATOR_LABELS
from . import anatomy as _anat
from .cases import CASES, Case, jittered
from .motion import cycle_amplitudes, displacement, grad_weight
from .voxelise import Grid, add_label_noise, state_codes

__all__ = ["CASES", "Grid", "Phantom", "PhantomResult", "PhantomVolumes", "make_phantom", "phantom_volumes",
           "to_sitk", "case_grid", "MOTIONS", "LABEL_MAPS", "FOUR_D_FILE"]

log = logging.getLogger(__name__)

MOTIONS = ("analytic", "model")
LABEL_MAPS = ("respfit", "totalsegmentator")
#: File name of a 4D series written as one 4D NIfTI (phases on the 4th axis).
FOUR_D_FILE = "phases.nii.gz"
#: Time between 4D phases written in the 4D file's 4th spacing (a 4 s cycle), s.
PHASE_INTERVAL_S = 0.4
TRUTH_FORMAT = "respfit-phantom-truth/1"
_MAX_PHASES = 100


def _lut(label_map: str) -> np.ndarray:
    """(256,) uint8: internal part code -> label value of ``label_map``."""
    lut = np.zeros(256, dtype=np.uint8)
    ribs = _anat.rib_table(CASES["A"].anatomy)  # rib order is the same for every case
    if label_map == "respfit":
        lut[_anat.CODE_LIVER] = RESPFIT_LABELS["liver"][0]
        lut[_anat.CODE_DIAPHRAGM] = RESPFIT_LABELS["diaphragm"][0]
        lut[_anat.CODE_LUNG_RIGHT] = lut[_anat.CODE_LUNG_LEFT] = RESPFIT_LABELS["lung_bases"][0]
        for i in range(len(ribs)):
            lut[_anat.CODE_RIB0 + i] = RESPFIT_LABELS["ribs"][0]
    else:
        ts = TOTALSEGMENTATOR_LABELS
        lut[_anat.CODE_LIVER] = ts["liver"][0]
        lut[_anat.CODE_LUNG_LEFT], lut[_anat.CODE_LUNG_RIGHT] = ts["lung_bases"]   # 11 left, 14 right lower lobe
        lut[_anat.CODE_SPLEEN], lut[_anat.CODE_STOMACH] = ts["abdomen"]            # 1 spleen, 6 stomach
        for i, rib in enumerate(ribs):
            lut[_anat.CODE_RIB0 + i] = (92 if rib["side"] == "left" else 104) + rib["number"] - 1
    return lut


def _label_values(label_map: str) -> dict[str, list[int]]:
    lut = _lut(label_map)
    groups = {
        "liver": [_anat.CODE_LIVER],
        "diaphragm": [_anat.CODE_DIAPHRAGM],
        "ribs": [_anat.CODE_RIB0 + i for i in range(2 * len(_anat.RIB_NUMBERS))],
        "lung_bases": [_anat.CODE_LUNG_LEFT, _anat.CODE_LUNG_RIGHT],
        "abdomen": [_anat.CODE_SPLEEN, _anat.CODE_STOMACH],
    }
    out = {}
    for organ, codes in groups.items():
        values = sorted({int(lut[c]) for c in codes} - {0})
        if values:
            out[organ] = values
    return out


#: Organ name -> internal codes, for volumes.
_ORGAN_CODES = {
    "liver": (_anat.CODE_LIVER,),
    "diaphragm": (_anat.CODE_DIAPHRAGM,),
    "ribs": tuple(_anat.CODE_RIB0 + i for i in range(2 * len(_anat.RIB_NUMBERS))),
    "lung_bases": (_anat.CODE_LUNG_LEFT, _anat.CODE_LUNG_RIGHT),
    "spleen": (_anat.CODE_SPLEEN,),
    "stomach": (_anat.CODE_STOMACH,),
}


def case_grid(case: Case, scale: float) -> Grid:
    """The case's grid at ``scale``: sizes ``max(4, round(n * scale))``, spacing enlarged so
    the field of view (size x spacing) is unchanged, centred on the anatomy."""
    size = tuple(max(4, int(round(n * scale))) for n in case.size)
    spacing = tuple(float(s * n / m) for s, n, m in zip(case.spacing, case.size, size))
    boxes = _anat.organ_boxes(case.anatomy)
    z_lo = min(b[2][0] for b in boxes.values())
    z_hi = max(b[2][1] for b in boxes.values())
    centre = np.array(case.table, dtype=np.float64) + [0.0, 0.0, 0.5 * (z_lo + z_hi)]
    origin = centre - 0.5 * (np.array(size) - 1) * np.array(spacing)
    # Round to 1 um so that text and binary headers agree exactly.
    return Grid(size=size, spacing=spacing, origin=tuple(float(round(v, 3)) for v in origin))


def _validate(case, scale, motion, seed, label_noise, label_map, phases, four_d, model_params=None) -> tuple:
    case = choice("phantom case", case.upper() if isinstance(case, str) else case, tuple(CASES))
    scale = number("phantom scale", scale, low=0.0, high=1.0, low_open=True,
                   meaning="1 = the case's full grid, 0.25 = a quarter of its voxels along each axis")
    choice("phantom motion", motion, MOTIONS)
    if model_params is not None and motion != "model":
        raise InputError(f"phantom model parameters were given with motion {motion!r}; they are the true "
                         "parameters of motion 'model' (--motion model)")
    seed = whole_number("phantom seed", seed, low=0)
    label_noise = number("phantom label noise", label_noise, low=0.0, high=1.0, high_open=True,
                         meaning="the chance that a boundary voxel is flipped")
    choice("phantom label map", label_map, LABEL_MAPS)
    if phases is not None:
        phases = whole_number("phantom phases", phases, low=2, high=_MAX_PHASES,
                              meaning="the number of 4D phases over one breathing cycle")
    if CASES[case].kind == "4d" and phases is None:
        phases = 10
    if four_d and phases is None:
        raise InputError(f"a 4D file was asked for, but case {case} is a breath-hold pair (inhale, exhale); "
                         "use a 4D case (D, E) or give a number of phases")
    return case, float(scale), motion, int(seed), float(label_noise), label_map, phases, bool(four_d)


@dataclass(frozen=True)
class PhantomVolumes:
    """Every state of a phantom in memory.

    states : state names in order (the first is the reference, inhale).
    volumes : state -> (nz, ny, nx) uint8 label volume (label values of the label map),
        indexed [k, j, i] as SimpleITK's GetArrayFromImage returns it.
    grid : the geometry of every volume (world LPS mm).
    truth : the content of ``truth.json``. Landmarks: ``liver_dome_top`` (the liver's
        highest point at inhale), ``diaphragm_dome_apex`` and ``..._left`` (highest points
        of the sheet's mid-surface over each side) are material points carried by the
        motion; ``liver_centroid`` is the centroid of the liver in each state (what a
        mask's centroid measures, not a material point).
    """

    states: tuple[str, ...]
    volumes: dict[str, np.ndarray]
    grid: Grid
    truth: dict

    def image(self, state: str):
        """The state's volume as a ``SimpleITK.Image`` with the grid's geometry."""
        return to_sitk(self.volumes[state], self.grid)


@dataclass(frozen=True)
class PhantomResult:
    """What :func:`make_phantom` wrote.

    out_dir : the phantom folder. paths : state -> label file (for a 4D file every state
    maps to the one file), plus ``"truth"`` -> truth.json. truth : truth.json's content.
    timings : seconds per stage (``setup``: validation and landmarks; ``voxelise``:
    warping, evaluation and label noise; ``write``: SimpleITK), not part of truth.json.
    """

    out_dir: Path
    paths: dict[str, Path]
    truth: dict
    timings: dict[str, float] = field(default_factory=dict)


def to_sitk(volume: np.ndarray, grid: Grid):
    """A 3-D (nz, ny, nx) or 4-D (nt, nz, ny, nx) uint8 array as a SimpleITK image on ``grid``."""
    import SimpleITK as sitk

    image = sitk.GetImageFromArray(np.ascontiguousarray(volume), isVector=False)
    if volume.ndim == 4:
        image.SetSpacing(tuple(grid.spacing) + (PHASE_INTERVAL_S,))
        image.SetOrigin(tuple(grid.origin) + (0.0,))
        d = np.eye(4)
        d[:3, :3] = np.reshape(grid.direction, (3, 3))
        image.SetDirection(tuple(d.ravel()))
    else:
        image.SetSpacing(grid.spacing)
        image.SetOrigin(grid.origin)
        image.SetDirection(grid.direction)
    return image


class Phantom:
    """A validated phantom generator: one case, seed and set of options.

    Parameters (keyword-only): ``case`` "A".."E"; ``scale`` in (0, 1] shrinks the grid
    (larger spacing, same field of view and anatomy); ``motion`` "analytic" or "model"
    (the respiration model at ``model_params``, {name: value} of all 15 parameters,
    default :func:`~respfit.phantom.model_motion.default_true_parameters`; the reference
    is prepared with respfit's default preparation on construction, a few seconds);
    ``seed`` a non-negative int (jitters the anatomy and motion by
    a few per cent and draws the label noise); ``label_noise`` in [0, 1), the chance
    that a boundary voxel is flipped; ``label_map`` "respfit" or "totalsegmentator";
    ``phases`` the number of 4D phases (default 10 for D, E; giving it for A-C makes a
    4D series of that patient); ``four_d`` asks :func:`make_phantom` for one 4D file.
    Every bad option is an :class:`InputError` naming the valid values.
    """

    def __init__(self, *, case: str = "A", scale: float = 1.0, motion: str = "analytic", seed: int = 0,
                 label_noise: float = 0.0, label_map: str = "respfit", phases: int | None = None,
                 four_d: bool = False, model_params: dict | None = None):
        (self.case_name, self.scale, self.motion_name, self.seed, self.label_noise, self.label_map,
         self.phases, self.four_d) = _validate(case, scale, motion, seed, label_noise, label_map, phases, four_d,
                                               model_params)
        t0 = time.perf_counter()
        nominal = CASES[self.case_name]
        seq = np.random.SeedSequence(self.seed, spawn_key=(ord(self.case_name),))
        anat_seq, self._noise_seq = seq.spawn(2)
        self.case = jittered(nominal, np.random.default_rng(anat_seq))
        self.grid = case_grid(nominal, self.scale)
        if self.phases is None:
            self.states = ("inhale", "exhale")
            self.amplitudes = (0.0, 1.0)
        else:
            self.states = tuple(f"phase{k:02d}" for k in range(self.phases))
            self.amplitudes = tuple(float(a) for a in cycle_amplitudes(self.phases, self.case.motion.cycle_n))
        self._lut = _lut(self.label_map)
        self._noise_seqs = self._noise_seq.spawn(len(self.states))
        self._landmarks_local, self._reference = self._landmarks()
        self._counts: dict[str, np.ndarray] = {}
        self._model = None
        if self.motion_name == "model":
            self._setup_model(model_params)
        self.setup_seconds = time.perf_counter() - t0

    def _setup_model(self, model_params) -> None:
        """Prepare the reference for the respiration model and keep its clean codes."""
        from .model_motion import ModelMotion, check_true_parameters, default_true_parameters

        values = default_true_parameters(self.case.motion) if model_params is None else model_params
        params = check_true_parameters(values)
        c = self.case
        self._clean_reference = state_codes(c.anatomy, c.motion, 0.0, self.grid, c.table)
        ref = self._clean_reference
        if self.label_noise > 0.0:
            ref = add_label_noise(ref, self.label_noise, np.random.default_rng(self._noise_seqs[0]))
        self._model = ModelMotion(_lut("respfit")[ref], self.grid, params)

    @property
    def reference(self) -> str:
        return self.states[0]

    # ---- landmarks (inhale, continuous) ------------------------------------------------
    def _landmarks(self):
        """Liver dome top, liver centroid, dome apexes (local mm, float64), and the
        liver's volume measured on a 1.5 mm sampling (mL)."""
        anat = self.case.anatomy
        (x0, x1), (y0, y1), (z0, z1) = _anat.organ_boxes(anat)["liver"]
        step = 1.5
        xs = np.arange(x0, x1, step, dtype=np.float32)
        ys = np.arange(y0, y1, step, dtype=np.float32)
        zs = np.arange(z0, z1, step, dtype=np.float32)
        gx, gy, gz = (g.ravel() for g in np.meshgrid(xs, ys, zs, indexing="ij"))
        inside = _anat.liver_inside(anat, gx, gy, gz)
        pts = np.stack([gx[inside], gy[inside], gz[inside]], axis=1).astype(np.float64)
        centroid = pts.mean(axis=0)
        volume = inside.sum() * step**3 / 1000.0
        top = pts[np.argmax(pts[:, 2])]
        fine = np.arange(-3.0, 3.0001, 0.2)
        fx, fy, fz = (g.ravel().astype(np.float32) for g in np.meshgrid(top[0] + fine, top[1] + fine,
                                                                         top[2] - 2.0 + np.arange(0.0, 4.0001, 0.1),
                                                                         indexing="ij"))
        fin = _anat.liver_inside(anat, fx, fy, fz)
        j = np.argmax(np.where(fin, fz, -np.inf))
        dome_top = np.array([fx[j], fy[j], fz[j]], dtype=np.float64)
        marks = {
            "liver_dome_top": dome_top,
            "liver_centroid": centroid,
            "diaphragm_dome_apex": _anat.dome_apex(anat, "right"),
            "diaphragm_dome_apex_left": _anat.dome_apex(anat, "left"),
        }
        self._liver_samples = pts
        return marks, {"liver_volume_ml": float(volume)}

    def _liver_centroid_shift(self, amplitude: float) -> np.ndarray:
        """(3,) mm: centroid of the warped liver minus the inhale centroid.

        The warped liver's centroid is ``sum phi(X) det J(X) / sum det J(X)`` over the
        inhale liver's 1.5 mm samples X, with the exact Jacobian determinant
        ``det J = 1 + a v . grad w`` of the rank-one motion (matrix determinant lemma).
        """
        c = self.case
        pts = self._liver_samples
        v = np.array([c.motion.lr, c.motion.ap, c.motion.si])
        p32 = pts.T.astype(np.float32)
        grad = np.stack(grad_weight(c.anatomy, c.motion, *p32), axis=1).astype(np.float64)
        det = 1.0 + amplitude * grad @ v
        moved = pts + displacement(c.anatomy, c.motion, amplitude, pts)
        centroid = (moved * det[:, None]).sum(axis=0) / det.sum()
        return centroid - pts.mean(axis=0)

    # ---- states -----------------------------------------------------------------------
    def state_codes(self, state: str) -> np.ndarray:
        """(nz, ny, nx) uint8 internal part codes of ``state`` (label noise applied)."""
        i = self._index(state)
        c = self.case
        if self._model is not None:
            codes = self._model.state_codes(
                self._clean_reference, self.amplitudes[i],
                {"liver": _anat.CODE_LIVER, "diaphragm": _anat.CODE_DIAPHRAGM},
                np.array(_ORGAN_CODES["ribs"], dtype=np.uint8))
        else:
            codes = state_codes(c.anatomy, c.motion, self.amplitudes[i], self.grid, c.table)
        if self.label_noise > 0.0:
            codes = add_label_noise(codes, self.label_noise, np.random.default_rng(self._noise_seqs[i]))
        box = _nonzero_box(codes)
        counts = np.zeros(256, dtype=np.int64)
        if box is not None:
            counts += np.bincount(codes[box].ravel(), minlength=256)
        self._counts[state] = counts
        return codes

    def label_volume(self, state: str) -> np.ndarray:
        """(nz, ny, nx) uint8 label volume of ``state`` in the phantom's label map."""
        codes = self.state_codes(state)
        box = _nonzero_box(codes)
        out = np.zeros_like(codes)
        if box is not None:
            out[box] = self._lut[codes[box]]   # index arrays are intp: only the anatomy's box
        return out

    def _index(self, state: str) -> int:
        try:
            return self.states.index(state)
        except ValueError:
            raise InputError(f"phantom state {state!r} is unknown; states are {', '.join(self.states)}") from None

    # ---- truth ------------------------------------------------------------------------
    def _motion_truth(self) -> dict:
        c = self.case
        profile = ("breath-hold: inhale a = 0, exhale a = 1" if self.phases is None else
                   f"a_k = 1 - cos^(2n)(pi k / N), n = {c.motion.cycle_n}, N = {self.phases} (Lujan)")
        amplitudes = {s: _r(a) for s, a in zip(self.states, self.amplitudes)}
        if self._model is None:
            return {
                "model": self.motion_name,
                "description": "phi_a(X) = X + a w(X) v, w = w_rho(rho) w_z(z); see respfit.phantom.motion",
                "parameters": {k: _r(v) if isinstance(v, float) else v for k, v in c.motion.to_json().items()},
                "profile": profile,
                "amplitudes": amplitudes,
            }
        from .model_motion import describe_parameters

        m = self._model
        return {
            "model": "model",
            "description": ("respfit's respiration model (default preparation of the reference state, default "
                            "model settings) at the true parameters; liver and diaphragm voxelised from the "
                            "simulated surfaces (voxel centres inside), the other labels those of the reference; "
                            "state at amplitude a: the tendon displacement F scaled by a; see "
                            "respfit.phantom.model_motion"),
            "parameters": describe_parameters(m.params),
            "state_parameters": {s: {n: _r(v) for n, v in zip(_param_names(), m.parameters_at(a))}
                                 for s, a in zip(self.states, self.amplitudes)},
            "profile": profile,
            "amplitudes": amplitudes,
            "reference_mesh": {o: {"vertices": int(len(m.model.surfaces[o].vertices)),
                                   "nodes": int(m.model.graphs[o].n_nodes)} for o in organs.DEFORMED},
            "analytic_motion_unused": {k: _r(v) if isinstance(v, float) else v for k, v in c.motion.to_json().items()},
        }

    def truth(self, files: dict[str, str] | None = None) -> dict:
        """The truth record (JSON-ready dict); volumes for the states generated so far."""
        c = self.case
        table = np.array(c.table, dtype=np.float64)
        names = list(self._landmarks_local)
        local = np.stack([self._landmarks_local[n] for n in names])
        per_state = {}
        for state, a in zip(self.states, self.amplitudes):
            if self._model is not None:
                disp = self._model.landmark_displacements(
                    a, local + table, ["diaphragm" if n.startswith("diaphragm") else "liver" for n in names])
                disp[names.index("liver_centroid")] = self._model.centroid_shift(a, "liver")
            else:
                disp = displacement(c.anatomy, c.motion, a, local)
                disp[names.index("liver_centroid")] = self._liver_centroid_shift(a)
            entry = {
                "amplitude": _r(a),
                "landmarks": {n: {"position_mm": _r(local[i] + table + disp[i]), "displacement_mm": _r(disp[i])}
                              for i, n in enumerate(names)},
            }
            if state in self._counts:
                counts = self._counts[state]
                entry["volumes_ml"] = {organ: _r(float(counts[list(codes)].sum()) * self.grid.voxel_volume_ml)
                                       for organ, codes in _ORGAN_CODES.items()}
            per_state[state] = entry
        ribs = [{"side": r["side"], "number": r["number"],
                 "label": int(self._lut[_anat.CODE_RIB0 + i])} for i, r in enumerate(_anat.rib_table(c.anatomy))]
        return {
            "format": TRUTH_FORMAT,
            "generator": f"respfit {__version__} respfit.phantom",
            "case": self.case_name,
            "kind": c.kind,
            "seed": self.seed,
            "scale": self.scale,
            "grid": self.grid.to_json(),
            "frame": "world LPS mm (+x left, +y posterior, +z superior), as SimpleITK reports it",
            "table_mm": _r(table),
            "label_map": {"name": self.label_map, "organs": _label_values(self.label_map)},
            "ribs": ribs,
            "label_noise": self.label_noise,
            "states": list(self.states),
            "reference": self.reference,
            "files": dict(files or {}),
            "motion": self._motion_truth(),
            "anatomy": _r(c.anatomy.to_json()),
            "reference_volumes_ml": {"liver": _r(self._reference["liver_volume_ml"])},
            "per_state": per_state,
        }


def _param_names():
    from ..model.parameters import NAMES

    return NAMES


def _nonzero_box(volume: np.ndarray):
    """Slices of the bounding box of the non-zero voxels, or None if there are none."""
    ranges = [np.flatnonzero(volume.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    if ranges[0].size == 0:
        return None
    return tuple(slice(int(r[0]), int(r[-1]) + 1) for r in ranges)


def _r(value):
    """Round floats (and nested lists/dicts of them) to 1e-6 for a stable, readable JSON."""
    if isinstance(value, dict):
        return {k: _r(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_r(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return round(float(value), 6)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def phantom_volumes(*, case: str = "A", scale: float = 1.0, motion: str = "analytic", seed: int = 0,
                    label_noise: float = 0.0, label_map: str = "respfit",
                    phases: int | None = None, model_params: dict | None = None) -> PhantomVolumes:
    """Every state's label volume in memory (see :class:`Phantom` for the options).

    Memory: one uint8 volume per state (ten 75 MB volumes for a full-size case E).
    """
    ph = Phantom(case=case, scale=scale, motion=motion, seed=seed, label_noise=label_noise,
                 label_map=label_map, phases=phases, model_params=model_params)
    volumes = {s: ph.label_volume(s) for s in ph.states}
    return PhantomVolumes(states=ph.states, volumes=volumes, grid=ph.grid, truth=ph.truth())


def make_phantom(out_dir: str | os.PathLike, *, case: str = "A", scale: float = 1.0, motion: str = "analytic",
                 seed: int = 0, label_noise: float = 0.0, label_map: str = "respfit", phases: int | None = None,
                 four_d: bool = False, force: bool = False, model_params: dict | None = None) -> PhantomResult:
    """Write a phantom folder: one ``<state>.nii.gz`` per state (or one 4D
    ``phases.nii.gz`` with ``four_d``) and ``truth.json``.

    The folder is built under a temporary name and renamed when complete; an existing
    ``out_dir`` is an :class:`OutputExistsError` unless ``force``. States are generated
    and written one at a time (peak memory about one volume plus the chunk temporaries),
    except with ``four_d``, which holds every phase (and SimpleITK's copy) at once.
    """
    import SimpleITK as sitk

    from .._io import atomic_directory, atomic_write_json

    ph = Phantom(case=case, scale=scale, motion=motion, seed=seed, label_noise=label_noise,
                 label_map=label_map, phases=phases, four_d=four_d, model_params=model_params)
    timings = {"setup": ph.setup_seconds, "voxelise": 0.0, "write": 0.0}
    out_dir = Path(out_dir)
    files: dict[str, str] = {}
    with atomic_directory(out_dir, force=force) as tmp:
        stack = np.zeros((len(ph.states),) + ph.grid.shape_zyx, dtype=np.uint8) if ph.four_d else None
        for i, state in enumerate(ph.states):
            t0 = time.perf_counter()
            volume = ph.label_volume(state)
            t1 = time.perf_counter()
            timings["voxelise"] += t1 - t0
            if stack is not None:
                stack[i] = volume
                files[state] = FOUR_D_FILE
            else:
                sitk.WriteImage(to_sitk(volume, ph.grid), str(tmp / f"{state}.nii.gz"), True)
                files[state] = f"{state}.nii.gz"
                timings["write"] += time.perf_counter() - t1
            log.info("phantom %s: %s (a = %.3f) voxelised in %.2f s", ph.case_name, state, ph.amplitudes[i], t1 - t0)
            del volume
        if stack is not None:
            t1 = time.perf_counter()
            image = to_sitk(stack, ph.grid)
            del stack
            sitk.WriteImage(image, str(tmp / FOUR_D_FILE), True)
            del image
            timings["write"] += time.perf_counter() - t1
        truth = ph.truth(files)
        atomic_write_json(tmp / "truth.json", truth)
    paths = {s: out_dir / f for s, f in files.items()}
    paths["truth"] = out_dir / "truth.json"
    return PhantomResult(out_dir=out_dir, paths=paths, truth=truth, timings=timings)
