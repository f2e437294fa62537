"""``respfit export``: a fit's motion as displacement fields, glTF, ParaView, and its
accuracy as Dice and HD95 (the files are described in docs/export.md)."""

from __future__ import annotations

import json
import logging
import os
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger("respfit.export")

FORMAT = "respfit-export/1"
SUMMARY = "export.json"
#: Where tetrahedra of several organs hold a voxel, the first of these wins.
PRECEDENCE = ("liver", "diaphragm")


def mask_code(organ: str) -> int:
    """The code of ``organ`` in model_mask.nii.gz / state_mask.nii.gz: its respfit
    label value (the band is 255)."""
    from ..organs import organ as row

    return int(row(organ).respfit_labels[0])
EXTENSIONS = ("none", "smooth")


@dataclass(frozen=True)
class ExportOptions:
    """What :func:`export` writes. ``states``: names (None: every fitted state).
    ``spacing``: output voxel size, mm (a number or (x, y, z); None: the reference
    grid). ``band_mm``: width of the band around the tetrahedra where the nearest
    one's motion is extended (None: how far the surfaces lie outside the tetrahedra
    plus a voxel diagonal). ``extend``: "none" (0 outside the model) or "smooth"
    (:func:`respfit.export.fields.smooth_extension` of ``extend_sigma_mm``).
    ``frames``: frames over the cycle for playback and fields per frame (None: the
    states only). ``fields``: write the NIfTI fields. ``overlap``: Dice and HD95."""

    states: tuple | None = None
    spacing: object = None
    band_mm: float | None = None
    extend: str = "none"
    extend_sigma_mm: float = 10.0
    frames: int | None = None
    fields: bool = True
    overlap: bool = True

    def __post_init__(self):
        if self.extend not in EXTENSIONS:
            raise InputError(f"--extend: {self.extend!r} is not one of {', '.join(EXTENSIONS)}")
        if self.band_mm is not None and not (np.isfinite(self.band_mm) and self.band_mm >= 0):
            raise InputError(f"--band-mm: expected a width >= 0 mm, got {self.band_mm!r}")
        if self.frames is not None and (isinstance(self.frames, bool) or int(self.frames) < 2):
            raise InputError(f"--frames: expected at least 2 frames over the cycle, got {self.frames!r}")
        if not (np.isfinite(self.extend_sigma_mm) and self.extend_sigma_mm > 0):
            raise InputError(f"--extend-sigma-mm: expected a width > 0 mm, got {self.extend_sigma_mm!r}")


def _peak_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _stats(e: np.ndarray) -> dict:
    e = e[np.isfinite(e)]
    if not len(e):
        return {"rms_mm": None, "p95_mm": None, "max_mm": None}
    return {"rms_mm": float(np.sqrt(np.mean(e * e))), "p95_mm": float(np.percentile(e, 95)), "max_mm": float(e.max())}


def _write_fields(folder: Path, grid, fields, written: dict) -> None:
    from .nifti import write_boxed

    f, b = fields.forward, fields.backward
    for name, lo, box in (("displacement_forward", f.lo, f.values), ("displacement_backward", b.lo, b.values),
                          ("model_mask", f.lo, f.code), ("state_mask", b.lo, b.code)):
        path = write_boxed(folder / f"{name}.nii.gz", grid, lo, box)
        written[name] = path


def _compute_fields(motion, grid, organs, nodes, band, options):
    from .fields import EXTENSION_REACH, smooth_extension, state_fields

    margin = EXTENSION_REACH * options.extend_sigma_mm if options.extend == "smooth" else 0.0
    fields = state_fields(grid, organs, motion.rest_nodes, nodes, motion.tets, band_mm=band, margin_mm=margin,
                          codes=[mask_code(o) for o in organs])
    if options.extend == "smooth":
        smooth_extension(grid, fields.forward, options.extend_sigma_mm)
        smooth_extension(grid, fields.backward, options.extend_sigma_mm)
    return fields


def _domain_on_labels(patient, grid, fields, motion, organs, nodes, band) -> np.ndarray:
    """(z, y, x) bool on the labels' grid: inside the deformed tetrahedra or their band."""
    from .raster import rasterise
    from .fields import box_of

    shape = tuple(reversed(patient.geometry.size))
    out = np.zeros(shape, dtype=bool)
    if grid == patient.geometry:
        b = fields.backward
        out[b.lo[2]:b.hi[2], b.lo[1]:b.hi[1], b.lo[0]:b.hi[0]] = b.code > 0
        return out
    lo, hi = box_of(patient.geometry, np.concatenate([nodes[o] for o in organs]), band)
    r = rasterise(patient.geometry, [(nodes[o], motion.tets[o], np.zeros((len(nodes[o]), 1))) for o in organs],
                  lo=lo, hi=hi, band_mm=band)
    out[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] = r.code > 0
    return out


def _overlap(motion, state, grid, fields, organs, band, reference_masks, checked) -> dict:
    from .overlap import LabelsUnavailable, overlap_entry, state_masks, warp_mask

    patient = motion.patient
    try:
        target = state_masks(patient, state.state, organs, checked=checked)
    except LabelsUnavailable as exc:
        return {"skipped": str(exc)}
    spacing_zyx = tuple(reversed(patient.geometry.spacing))
    domain = _domain_on_labels(patient, grid, fields, motion, organs, state.nodes, band)
    out = {}
    for organ in organs:
        warped = warp_mask(reference_masks[organ], patient.geometry, grid, fields.backward.lo, fields.backward.values)
        out[organ] = {"no_motion": overlap_entry(reference_masks[organ], target[organ], spacing_zyx),
                      "warped": overlap_entry(warped, target[organ], spacing_zyx),
                      "warped_in_model": overlap_entry(warped & domain, target[organ], spacing_zyx)}
    return out


def _error_colours(motion, vmax):
    from ..report.errormaps import error_colours

    out = {o: [error_colours(s.error_mm[o], vmax) for s in motion.states] for o in motion.organs}
    out["reference"] = {o: error_colours(np.zeros(len(motion.surfaces[o].vertices)), vmax) for o in motion.organs}
    return out


def export(result_path: str | os.PathLike, out_dir: str | os.PathLike, *, options: ExportOptions | None = None,
           bundle: str | os.PathLike | None = None, force: bool = False) -> dict:
    """Export the fit ``result_path`` into ``out_dir`` (built under a temporary name,
    renamed when complete; an existing folder is replaced only with ``force``).
    Returns the summary written as ``out_dir/export.json``."""
    from .._io import atomic_directory, atomic_write_json, check_new_output
    from ..patient import file_sha256
    from .fields import default_band_mm, folded_fraction, inversion_error, output_grid, sample
    from .gltf import write_glb
    from .motion import fitted_motion, frame_weights
    from .overlap import LabelsUnavailable, state_masks
    from .paraview import write_pvd

    options = options or ExportOptions()
    t_start = time.perf_counter()
    result_path = Path(result_path)
    out_dir = Path(out_dir)
    check_new_output(out_dir, force=force, protect=[result_path] + ([bundle] if bundle else []))
    motion = fitted_motion(result_path, states=options.states, bundle=bundle)
    patient = motion.patient
    check_new_output(out_dir, force=force, protect=[result_path, patient.path])
    organs = tuple(o for o in PRECEDENCE if o in motion.organs) + tuple(o for o in motion.organs if o not in PRECEDENCE)
    grid = output_grid(patient.geometry, options.spacing)
    outside = motion.outside_mm()
    band = default_band_mm(grid, outside) if options.band_mm is None else float(options.band_mm)
    log.info("export of %s: states %s; grid %s voxels at %s mm; band %.2f mm", result_path,
             ", ".join(motion.state_names), "x".join(map(str, grid.size)),
             "x".join(f"{s:g}" for s in grid.spacing), band)
    summary = {
        "format": FORMAT, "result": str(result_path), "result_sha256": file_sha256(result_path),
        "bundle": str(patient.path), "bundle_manifest_sha256": patient.manifest_sha256,
        "reference": patient.reference, "organs": list(organs),
        "grid": grid.to_json(), "reference_grid": patient.geometry.to_json(),
        "frame": "world LPS mm, as SimpleITK reports the reference image",
        "band_mm": band, "surfaces_outside_tetrahedra_mm": outside,
        "mask_codes": {**{o: mask_code(o) for o in organs}, "band": 255}, "extension": options.extend,
        "extension_sigma_mm": options.extend_sigma_mm if options.extend == "smooth" else None,
        "cycle": [{"state": patient.reference, "t": 0.0}] + [{"state": s.state, "t": s.time} for s in motion.states],
        "states": {},
    }
    with atomic_directory(out_dir, force=force, protect=[result_path, patient.path]) as tmp:
        reference_masks, checked, labels_note = None, {}, None
        if options.overlap:
            try:
                reference_masks = state_masks(patient, patient.reference, organs, checked=checked)
            except LabelsUnavailable as exc:
                labels_note = str(exc)
                log.warning("Dice and HD95 are skipped: %s", exc)
        for s in motion.states:
            t0 = time.perf_counter()
            entry: dict = {"t": s.time, "run": s.record["run"], "seed": s.record["seed"],
                           "folded_tetrahedra": folded_fraction(motion.tets, s.nodes)}
            fields = _compute_fields(motion, grid, organs, s.nodes, band, options)
            entry["inversion_error"] = inversion_error(fields)
            entry["surface_check"] = {}
            for o in organs:
                rest = motion.surfaces[o].vertices
                moved = rest + sample(grid, fields.forward, rest)
                entry["surface_check"][o] = _stats(np.linalg.norm(moved - s.vertices[o], axis=1))
            if options.fields:
                files: dict = {}
                _write_fields(tmp / s.state, grid, fields, files)
                entry["files"] = {k: {"path": f"{s.state}/{p.name}", "bytes": p.stat().st_size} for k, p in files.items()}
            if options.overlap:
                entry["overlap"] = ({"skipped": labels_note} if reference_masks is None else
                                    _overlap(motion, s, grid, fields, organs, band, reference_masks, checked))
            del fields
            entry["time_s"] = round(time.perf_counter() - t0, 2)
            summary["states"][s.state] = entry
            log.info("%s: fields in %.1f s; inversion error mean %.3f mm, 95%% %.3f mm; peak memory %.2f GiB",
                     s.state, entry["time_s"], entry["inversion_error"]["mean_mm"] or 0.0,
                     entry["inversion_error"]["p95_mm"] or 0.0, _peak_gib())
        # frames over the cycle
        times = [s.time for s in motion.states]
        if options.frames:
            frame_t, weights = frame_weights(times, int(options.frames))
            keyframes, key_weights = np.append(frame_t, 1.0), np.vstack([weights, weights[:1]])
        else:
            n = len(motion.states)
            keyframes = np.array([0.0, *times, 1.0])
            key_weights = np.vstack([np.zeros(n), np.eye(n), np.zeros(n)])
        summary["frames"] = None
        if options.frames:
            frame_entries = []
            for f, (t, w) in enumerate(zip(frame_t, weights)):
                entry = {"frame": f, "t": float(t), "weights": dict(zip(motion.state_names, map(float, w)))}
                if options.fields:
                    fields = _compute_fields(motion, grid, organs, motion.nodes_at(w), band, options)
                    files = {}
                    _write_fields(tmp / "frames" / f"frame_{f:03d}", grid, fields, files)
                    entry["files"] = {k: {"path": f"frames/frame_{f:03d}/{p.name}", "bytes": p.stat().st_size}
                                      for k, p in files.items()}
                    entry["inversion_error"] = inversion_error(fields)
                    del fields
                frame_entries.append(entry)
                log.info("frame %d/%d (t = %.3f) written", f + 1, len(frame_t), t)
            summary["frames"] = frame_entries
        vmax = max((float(np.nanmax(s.error_mm[o], initial=0.0)) for s in motion.states for o in organs), default=0.0)
        write_glb(tmp / "breathing.glb", motion, keyframes, key_weights, error_colours=_error_colours(motion, vmax),
                  vmax=vmax)
        steps = [(patient.reference, 0.0, np.zeros(len(motion.states)),
                  {o: np.zeros(len(motion.surfaces[o].vertices)) for o in organs})]
        steps += [(s.state, s.time, np.eye(len(motion.states))[k], s.error_mm) for k, s in enumerate(motion.states)]
        pvd = write_pvd(tmp, motion, steps, name="breathing")
        if options.frames:
            pvd += write_pvd(tmp, motion, [(f"frame_{f:03d}", float(t), w, None)
                                           for f, (t, w) in enumerate(zip(frame_t, weights))], name="breathing_frames")
        summary["glb"] = {"path": "breathing.glb", "bytes": (tmp / "breathing.glb").stat().st_size,
                          "error_vmax_mm": vmax, "keyframes": len(keyframes)}
        summary["pvd"] = {"path": "breathing.pvd", "bytes": sum(p.stat().st_size for p in pvd)}
        summary["time_s"] = round(time.perf_counter() - t_start, 2)
        summary["peak_memory_gib"] = round(_peak_gib(), 3)
        summary["total_bytes"] = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
        atomic_write_json(tmp / SUMMARY, summary)
    return summary


def load_summary(path: str | os.PathLike) -> dict:
    """An export summary (``export.json``), or InputError."""
    from .._io import read_user_text

    text = read_user_text(path, what="export summary", hint="give the export.json of 'respfit export'")
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise InputError(f"{path}: is not JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{path}: is not a respfit export summary (format {data.get('format') if isinstance(data, dict) else None!r})")
    return data
