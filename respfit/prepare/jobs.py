"""The jobs of ``prepare`` and the workers that run them.

One job per state (:func:`state_surfaces`: every organ's surface of that state) and
one per tetrahedral organ of the reference state (:func:`organ_tetrahedra`), started
as soon as the reference surfaces exist (:func:`run_jobs`). The worker count is capped
by a memory estimate per job (:func:`prepare_workers`).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import time
from pathlib import Path

import numpy as np

from .. import organs
from .. import patient as bundle
from .._workers import submit_quietly, usable_cores
from ..errors import InputError
from ..imaging import StateSource, labels_present, read_labels
from ..labelmaps import LabelMap, check_fits
from .settings import REFERENCE_ONLY_ORGANS, TETRAHEDRAL_ORGANS, PrepareSettings

log = logging.getLogger("respfit.prepare")

#: Memory budget of a whole prepare (the parent and its workers), bytes: the default
#: worker count is capped so that the jobs running at once fit in it.
MEMORY_BUDGET_BYTES = 4 * 2**30
#: Resident memory of a worker before its job (Python, numpy, SimpleITK, pymeshlab,
#: gmsh loaded), and of the parent, bytes; measured about 0.25 GiB each.
WORKER_BASE_BYTES = 300 * 2**20
#: Peak bytes of one state's job per voxel of its grid, beyond the base (the labels,
#: the organ index, masks, connected-component labels and the anti-aliased field of
#: an organ's box). Measured on phantom case E at full size (ten 512 x 512 x 287
#: states): 0.91 GB for one state in one process; the whole prepare with 3 workers
#: peaks at 3.44 GiB (benchmarks/prepare.py), which 11 bytes per voxel estimates.
JOB_BYTES_PER_VOXEL = 11


def job_memory_bytes(voxels: int, *, derives: bool = False) -> int:
    """Estimated peak resident memory (bytes) of one worker meshing a state of ``voxels``;
    ``derives``: with a derived diaphragm, whose own grid adds up to
    :func:`respfit.meshing.diaphragm.derivation_memory_bytes`."""
    from ..meshing.diaphragm import derivation_memory_bytes

    return WORKER_BASE_BYTES + JOB_BYTES_PER_VOXEL * int(voxels) + (derivation_memory_bytes() if derives else 0)


def prepare_workers(voxels: int, jobs: int, *, cores: int | None = None,
                    budget_bytes: int = MEMORY_BUDGET_BYTES, derives: bool = False) -> int:
    """The worker count ``prepare`` uses when none is given: the usable cores, no more
    than there are jobs, and no more than fit in ``budget_bytes`` at
    :func:`job_memory_bytes` each (after the parent's own base), at least 1."""
    cores = usable_cores() if cores is None else cores
    fit = (budget_bytes - WORKER_BASE_BYTES) // job_memory_bytes(voxels, derives=derives)
    return max(1, min(cores, jobs, int(fit)))


class OrganMasks:
    """Masks of the label map's organs in one state, from one pass over the voxels.

    Every organ's labels are mapped to a small organ index (one table lookup per
    voxel), whose bounding boxes ``scipy.ndimage.find_objects`` finds in one more
    pass; each mask is then built inside its organ's box only.
    """

    def __init__(self, labels: np.ndarray, label_map: LabelMap):
        import scipy.ndimage as ndi

        self.names = [o for o in label_map.organs if label_map.values(o)]
        self.shape = labels.shape
        top = int(labels.max(initial=0))
        lut = np.zeros(max(top, max((v for o in self.names for v in label_map.values(o)), default=0)) + 1,
                       dtype=np.uint8)
        for k, organ in enumerate(self.names, start=1):
            lut[list(label_map.values(organ))] = k
        self.index = lut[labels]
        self.boxes = ndi.find_objects(self.index, max_label=len(self.names))

    def mask(self, *organs: str) -> np.ndarray:
        """(z, y, x) bool mask of the union of ``organs`` (all False if none is present)."""
        out = np.zeros(self.shape, dtype=bool)
        for organ in organs:
            if organ not in self.names:
                continue
            k = self.names.index(organ) + 1
            box = self.boxes[k - 1]
            if box is not None:
                out[box] |= self.index[box] == k
        return out


def _who(source: StateSource) -> str:
    """The user's file (and phase) in messages: ``ct4d.nii.gz phase 3``, or
    ``inhale.nii.gz (state 'inhale')``; never a staging path."""
    return source.where if source.phase is not None else f"{source.path} (state {source.name!r})"


def _absent(source: StateSource, organ: str, values, present: list[int], label_map: LabelMap) -> InputError:
    shown = ", ".join(map(str, present[:40])) + (" ..." if len(present) > 40 else "")
    return InputError(
        f"{_who(source)}: no voxel carries the {organ} labels {list(values)} of label map "
        f"{label_map.name!r}; labels present: {shown or 'none'}; choose the right map with --labels"
    )


def _organ_mask(organ, source, masks, present, label_map, settings):
    """(mask, geometry, faces, derived): the organ's (z, y, x) mask in one state on the
    grid ``geometry`` (the label grid, or a derived organ's own finer grid), the image
    faces it touches (None: from the mask after its components are chosen), and how a
    derived organ (the diaphragm) was made (None when labelled). InputError when it is
    absent."""
    from ..meshing.diaphragm import derive_diaphragm

    values = label_map.values(organ)
    mask = masks.mask(organ) if values else None
    between = organs.organ(organ).derived_between
    if between is not None and (mask is None or not mask.any()):
        # Not labelled: derive it as the sheet between the organs above and below it.
        above, below = between
        upper = masks.mask(*above)
        if not upper.any():
            shown = ", ".join(map(str, present[:40])) or "none"
            kept = ",".join(o for o in organs.MESHED if o != organ)
            raise InputError(
                f"{_who(source)}: no {organ} (labels {list(values)}) and no {organs.in_words(above)} "
                f"(labels {[v for o in above for v in label_map.values(o)]}) to derive one from, in label map "
                f"{label_map.name!r}; labels present: {shown}; choose the right map with --labels, "
                f"or leave the {organ} out with --organs {kept}"
            )
        lower = masks.mask(*below)
        try:
            sheet = derive_diaphragm(upper, lower, source.geometry, thickness_mm=settings.diaphragm_thickness_mm,
                                     max_gap_mm=settings.diaphragm_max_gap_mm,
                                     voxels_across=settings.diaphragm_voxels_across,
                                     sigma_voxels=settings.sigma_voxels)
        except InputError as exc:
            raise InputError(f"{_who(source)}: {exc}") from None
        del upper, lower
        return sheet.mask, sheet.geometry, sheet.border_faces, {
            "method": f"sheet between {organs.in_words(above)} and {organs.in_words(below)} (respfit.meshing.diaphragm)",
            "thickness_mm": settings.diaphragm_thickness_mm, "max_gap_mm": settings.diaphragm_max_gap_mm,
            **sheet.to_json()}
    if mask is None or not mask.any():
        raise _absent(source, organ, values, present, label_map)
    return mask, source.geometry, None, None


def _organ_surface(organ, source, mask, geometry, settings, out_dir, derived, faces=None, near_points=None,
                   box=None) -> dict:
    """Mesh one organ's mask (on the grid ``geometry``) into ``out_dir``; return its
    manifest record. Rib pieces under ``min_rib_volume_mm3`` are dropped and recorded,
    unless they lie within ``rib_keep_near_mm`` of ``near_points`` (the diaphragm's
    surface vertices); InputError when nothing usable is left."""
    from ..meshing import surface as surf

    t0 = time.perf_counter()
    keep = organs.organ(organ).keep_pieces
    mask, components = surf.select_components(mask, geometry.voxel_volume, keep=keep,
                                              min_volume_mm3=settings.min_rib_volume_mm3, geometry=geometry,
                                              near_points=near_points, near_mm=settings.rib_keep_near_mm)
    if keep == "largest" and components.kept_volume_mm3 < settings.min_organ_volume_mm3:
        raise InputError(
            f"{_who(source)}: the {organ} mask is tiny "
            f"({components.kept_volume_mm3:.0f} mm^3 in its largest piece, under {settings.min_organ_volume_mm3:.0f}); "
            "check the label values (--labels) or the segmentation"
        )
    if components.kept == 0:
        raise InputError(f"{_who(source)}: every {organ} piece is under "
                         f"{settings.min_rib_volume_mm3} mm^3; check the segmentation")
    if faces is None:
        faces = surf.border_faces(mask)
    target = settings.rib_target_vertices if keep == "all" else settings.target_vertices
    try:
        made = surf.mesh_mask(mask, geometry, target_vertices=target, sigma_voxels=settings.sigma_voxels,
                              taubin_steps=settings.taubin_steps, pieces=keep == "all")
    except surf.MeshingError as exc:
        raise InputError(f"{_who(source)}, {organ}: {exc}; check the segmentation and its label values (--labels)") \
            from None
    del mask
    final, raw = made.surface, made.raw
    if box is not None and not box.is_whole(source.geometry):  # cut by the scanned region inside the image
        cut = set(faces) | set(box.touched_faces(final.vertices, source.geometry))
        faces = [f for f in surf.FACES if f in cut]
    quality = surf.mesh_quality(final)
    distance = surf.distance_to_raw(final, raw)
    rel = bundle.surface_path(source.name, organ)
    bundle.write_surface(Path(out_dir) / rel, final)
    warnings = []
    if faces:
        warnings.append(f"{organ} touches the border of the {'scanned region' if box is not None else 'image'} in "
                        f"state {source.name!r} ({', '.join(faces)}): its surface is closed along the border, the "
                        "organ may be cut off")
    return {
        "file": rel, **quality, "raw_vertices": int(len(raw.vertices)), "raw_faces": int(len(raw.faces)),
        "components": components.to_json(), "raw_distance": distance, "touches_border": bool(faces),
        "border_faces": faces, "derived": derived, "warnings": warnings,
        "sigma_voxels": made.sigma_voxels, "decimation": made.decimation,
        "contour_dropped_mm3": round(made.contour_dropped_mm3, 1),
        **({"pieces_by_sigma_voxels": made.pieces_by_sigma_voxels} if made.pieces_by_sigma_voxels is not None else {}),
        "time_s": round(time.perf_counter() - t0, 3),
    }


def state_surfaces(source: StateSource, label_map: LabelMap, names: tuple[str, ...],
                   settings: PrepareSettings, out_dir: str, reference: bool = True, box=None) -> dict:
    """Worker: all surfaces of one state, written into ``out_dir``; returns the reports.

    The label values present are checked against ``label_map`` first
    (:func:`respfit.labelmaps.check_fits`). Only the reference state's ribs are used
    (the fixed boundary of the model), so in other states (``reference`` false) the
    ribs are meshed when they can be, and otherwise recorded as absent with a warning
    (``file`` None), never an error. Organs are meshed in the table's order, so the
    diaphragm's surface exists when the ribs it is anchored to are chosen. ``box``: the
    state's scanned region (:class:`respfit.field_of_view.ScannedBox`; None: the grid),
    whose faces inside the image an organ may be cut by too."""
    start = time.perf_counter()
    labels = read_labels(source)
    masks = OrganMasks(labels, label_map)
    present = labels_present(labels)
    del labels
    check_fits(label_map, present, source.where)
    reports: dict = {}
    for organ in names:
        t0 = time.perf_counter()
        anchored = [o for o in names if organs.organ(o).anchor == organ and reports.get(o, {}).get("file")]
        near = (np.vstack([bundle.read_surface(Path(out_dir) / reports[o]["file"]).vertices for o in anchored])
                if anchored else None)
        try:
            mask, geometry, faces, derived = _organ_mask(organ, source, masks, present, label_map, settings)
            reports[organ] = _organ_surface(organ, source, mask, geometry, settings, out_dir, derived, faces, near,
                                            box)
        except InputError as exc:
            if reference or organ not in REFERENCE_ONLY_ORGANS:
                raise
            reports[organ] = {
                "file": None, "vertices": 0, "absent": str(exc), "border_faces": [], "touches_border": False,
                "warnings": [f"{organ} in state {source.name!r} left out (only the reference state's {organ} are "
                             f"used): {exc}"],
                "time_s": round(time.perf_counter() - t0, 3),
            }
    return {"state": source.name, "organs": reports, "present_labels": present,
            "scanned_box": None if box is None else box.to_json(), "time_s": round(time.perf_counter() - start, 3)}


def organ_tetrahedra(organ: str, out_dir: str, surface_rel: str, settings: PrepareSettings) -> dict:
    """Worker: tetrahedra of one reference organ and the surface's embedding. With the
    gmsh mesher, the tetrahedra are checked against the targets of ``settings``
    (:func:`respfit.meshing.tetra.tetrahedralize_checked`: more boundary vertices until
    they are met); fTetWild is the fallback when gmsh cannot mesh the surface at all.
    The report says which ran, each attempt, and whether the targets are met."""
    from ..meshing import tetra
    from ..meshing.surface import MeshingError

    t0 = time.perf_counter()
    surface = bundle.read_surface(Path(out_dir) / surface_rel)
    edge_mm = float(settings.tet_edge_mm[organ])
    used, note = settings.tet_mesher, None
    mesh, quality, attempts = None, None, []
    if used == "gmsh":
        boundary_vertices = int(settings.tet_boundary_vertices[organ])
        try:
            mesh, quality, attempts = tetra.tetrahedralize_checked(
                surface, edge_length_mm=edge_mm, boundary_vertices=boundary_vertices,
                p99_outside_mm=settings.tet_p99_outside_mm, max_outside_mm=settings.tet_max_outside_mm,
                min_dihedral_deg=settings.tet_min_dihedral_deg)
        except MeshingError as exc:
            used, note = "ftetwild", f"gmsh failed ({exc}); fTetWild used instead, which is not deterministic"
            log.warning("%s: %s", organ, note)
    if mesh is None:
        epsilon, coarsen = settings.epsilon_for(organ), bool(settings.tet_coarsen.get(organ, False))
        mesh = tetra.tetrahedralize(surface, edge_length_mm=edge_mm, epsilon=epsilon,
                                    stop_energy=settings.tet_stop_energy, coarsen=coarsen)
        quality = tetra.tetrahedra_quality(mesh, surface)
    t_tet = time.perf_counter() - t0
    outside = quality["outside"]
    bundle.write_tetmesh(Path(out_dir) / bundle.tetmesh_path(organ), mesh)
    bundle.write_embedding(Path(out_dir) / bundle.embedding_path(organ), quality["embedding"])
    meets = (quality["p99_outside_mm"] <= settings.tet_p99_outside_mm
             and quality["max_outside_mm"] <= settings.tet_max_outside_mm
             and quality["min_dihedral_deg"] >= settings.tet_min_dihedral_deg)
    report = {
        "file": bundle.tetmesh_path(organ), "embedding": bundle.embedding_path(organ),
        "nodes": int(len(mesh.nodes)), "tets": int(len(mesh.tets)), "links": int(len(mesh.edges)),
        "volume_mm3": float(mesh.signed_volumes.sum()), "surface_volume_mm3": surface.volume,
        "min_dihedral_deg": quality["min_dihedral_deg"], "p1_dihedral_deg": quality["p1_dihedral_deg"],
        "mesher": used, "mesher_note": note, "edge_length_mm": edge_mm,
        **({"boundary_vertices": quality["boundary_vertices"], "algorithm": quality["algorithm"],
            "attempts": attempts} if used == "gmsh" else {"epsilon": epsilon, "coarsen": coarsen}),
        "surface_vertices_outside": int((outside > 0).sum()),
        "surface_max_outside_mm": quality["max_outside_mm"],
        "surface_p99_outside_mm": quality["p99_outside_mm"],
        "meets_targets": bool(meets),
        "time_s": round(time.perf_counter() - t0, 3), "mesher_time_s": round(t_tet, 3),
    }
    if not meets:
        report["warning"] = (f"{organ} tetrahedra miss the targets (99% of the surface within "
                             f"{settings.tet_p99_outside_mm:g} mm: {quality['p99_outside_mm']:.2f}; none beyond "
                             f"{settings.tet_max_outside_mm:g} mm: {quality['max_outside_mm']:.2f}; smallest dihedral "
                             f"{settings.tet_min_dihedral_deg:g} deg: {quality['min_dihedral_deg']:.2f}); the best of "
                             f"{len(attempts) or 1} tried is used")
    return report


class InlineExecutor:
    """An executor that runs each job at once in this process (``workers=1``)."""

    def submit(self, fn, *args):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller via the future
            future.set_exception(exc)
        return future

    def shutdown(self, **_):
        pass


def run_jobs(pool, sources, label_map, organs, settings, staging, reference, boxes=None):
    tet_organs = [o for o in organs if o in TETRAHEDRAL_ORGANS]
    boxes = boxes or {}
    state_futures = {submit_quietly(pool, state_surfaces, s, label_map, organs, settings, str(staging),
                                    s.name == reference, boxes.get(s.name)): s for s in sources}
    state_reports: dict = {}
    tet_futures: dict = {}
    pending = set(state_futures)
    while pending:
        done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
        for future in done:
            result = future.result()
            state_reports[result["state"]] = result
            summary = ", ".join(f"{o} {r['vertices']} vertices" if r["file"] else f"{o} left out"
                                for o, r in result["organs"].items())
            log.info("[%d/%d] %s: %s (%.1f s)", len(state_reports), len(sources), result["state"], summary, result["time_s"])
            if result["state"] == reference:
                for organ in tet_organs:
                    rel = result["organs"][organ]["file"]
                    log.info("tetrahedralising %s (%s, edge %.1f mm)...", organ, settings.tet_mesher,
                             settings.tet_edge_mm[organ])
                    tet_futures[submit_quietly(pool, organ_tetrahedra, organ, str(staging), rel, settings)] = organ
    tet_reports: dict = {}
    for future in cf.as_completed(tet_futures):
        organ = tet_futures[future]
        report = future.result()
        tet_reports[organ] = report
        log.info("tetrahedra %s: %d nodes, %d tetrahedra, min dihedral %.1f deg (%.1f s)", organ,
                 report["nodes"], report["tets"], report["min_dihedral_deg"], report["time_s"])
    return state_reports, {o: tet_reports[o] for o in tet_organs}
