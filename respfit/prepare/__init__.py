"""``prepare``: segmented label volumes -> a patient bundle.

Per state and organ (docs/method.md section 2): binary mask from the label map ->
connected components -> anti-aliased marching cubes in world mm -> decimation to
about ``target_vertices`` -> Taubin smoothing -> repair to a closed, manifold,
outward surface (:mod:`respfit.meshing.surface`). A diaphragm that is not labelled
is derived from the lung bases and the abdominal organs
(:mod:`respfit.meshing.diaphragm`). Then, for the reference state, liver and
diaphragm are tetrahedralised and the surfaces embedded in their tetrahedra
(:mod:`respfit.meshing.tetra`).

The label map is checked against the label values present before anything is
meshed: ``auto`` (the default) picks the preset they fit, a preset they do not fit
is refused (:mod:`respfit.labelmaps`). Only the reference state's ribs are required
(the model's fixed boundary): rib pieces under the noise volume are dropped and
recorded unless they lie near the diaphragm (the rib attachment), and another state's
ribs that cannot be meshed are recorded as absent with a warning. The reference
organs' tetrahedra are checked against targets (how far the surface lies outside them,
the smallest dihedral angle) and made again where they miss them. Each state's image extent and, per organ, the image faces its
mask touches are recorded for the field-of-view rule of the metric
(:mod:`respfit.field_of_view`).

States are processed in parallel worker processes (one state per worker; by default
as many as the usable cores and a memory estimate allow, :func:`prepare_workers`),
and the tetrahedra of the two organs in parallel, as soon as the reference surfaces
exist. Everything is written into a staging folder renamed into place at the end, so
an interrupted or failed prepare leaves no bundle behind; a prepare killed outright
(SIGKILL) leaves its staging folder, with a record of its pid and start time, which
the next prepare of the same output removes once that process no longer runs
(:func:`remove_stale_staging`).

The package: :mod:`~respfit.prepare.settings` (what can be set),
:mod:`~respfit.prepare.pipeline` (the steps), :mod:`~respfit.prepare.jobs` (the
workers' jobs and how many workers fit in memory), :mod:`~respfit.prepare.staging`
(the staging folder and its owner), :mod:`~respfit.prepare.manifest` (``patient.json``).
"""

from __future__ import annotations

from .jobs import JOB_BYTES_PER_VOXEL, MEMORY_BUDGET_BYTES, WORKER_BASE_BYTES, job_memory_bytes, prepare_workers
from .pipeline import prepare
from .settings import REFERENCE_ONLY_ORGANS, TET_MESHERS, TETRAHEDRA_PRESETS, TETRAHEDRAL_ORGANS, PrepareSettings
from .staging import OWNER_FILE, remove_stale_staging

__all__ = ["prepare", "PrepareSettings", "TETRAHEDRA_PRESETS", "TET_MESHERS", "TETRAHEDRAL_ORGANS",
           "REFERENCE_ONLY_ORGANS", "remove_stale_staging", "OWNER_FILE", "prepare_workers", "job_memory_bytes",
           "MEMORY_BUDGET_BYTES", "WORKER_BASE_BYTES", "JOB_BYTES_PER_VOXEL"]
