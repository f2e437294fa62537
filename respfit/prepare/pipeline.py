"""``prepare``: label volumes -> a patient bundle (the steps of :mod:`respfit.prepare`)."""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import organs as organ_table
from .. import patient as bundle
from .._validation import whole_number
from .._io import atomic_directory, atomic_write_json, check_new_output
from .._lock import lock_output
from .._workers import init_worker, stop_workers, worker_died
from ..errors import InputError
from ..imaging import labels_present, read_labels, scan_inputs
from ..labelmaps import AUTO, MESHED_ORGANS, LabelMap, check_fits, choose_label_map, load_label_map
from .jobs import InlineExecutor, prepare_workers, run_jobs
from .manifest import build_manifest
from .settings import TETRAHEDRAL_ORGANS, PrepareSettings
from .staging import OWNER_FILE, owner_record, remove_stale_staging, split_4d

log = logging.getLogger("respfit.prepare")

def _resolve_organs(organs: Sequence[str], label_map: LabelMap) -> tuple[str, ...]:
    organs = tuple(dict.fromkeys(o.strip() for o in organs if o.strip()))
    unknown = [o for o in organs if o not in MESHED_ORGANS]
    if unknown:
        raise InputError(f"--organs: unknown organ {unknown[0]!r}; choose from {', '.join(MESHED_ORGANS)}")
    if not organs:
        raise InputError(f"--organs: no organ given; choose from {', '.join(MESHED_ORGANS)}")
    for organ in organs:
        between = organ_table.organ(organ).derived_between
        if between is not None and not label_map.values(organ):
            above, below = between
            if not any(label_map.values(o) for o in above) or not any(label_map.values(o) for o in below):
                raise InputError(
                    f"label map {label_map.name!r} has no {organ}, and no {organ_table.in_words(above)} and "
                    f"{organ_table.in_words(below)} to derive one from; give a label map with '{organ}', or with "
                    f"{' or '.join(repr(o) for o in above)} and {' or '.join(repr(o) for o in below)}"
                )
        elif between is None and not label_map.values(organ):
            raise InputError(f"label map {label_map.name!r} has no label values for {organ!r}; add them to the map (--labels)")
    return tuple(o for o in MESHED_ORGANS if o in organs)  # the table's order, whatever order they were given in


def scanned_boxes(inputs, sources, *, ct=None, box_mm=None) -> dict:
    """``{state: ScannedBox}`` from the CT images (one per input, in the inputs' order)
    or one world-mm box; empty when neither is given. Every CT must be on its labels'
    grid."""
    from ..field_of_view import scanned_box_of_ct, scanned_box_of_world
    from ..imaging import extract_phase, read_file

    if ct is not None and box_mm is not None:
        raise InputError("--ct and --scanned-box: give one (the CT finds the scanned region, or the box says it)")
    if box_mm is not None:
        return {s.name: scanned_box_of_world(box_mm, s.geometry) for s in sources}
    if ct is None:
        return {}
    ct = [Path(c) for c in ([ct] if isinstance(ct, (str, os.PathLike)) else ct)]
    if len(ct) != len(inputs):
        raise InputError(f"--ct: {len(ct)} CT image(s) for {len(inputs)} label input(s); give one CT per label "
                         "volume, in the same order (a 4D CT for a 4D label file)")
    by_input = {Path(i).resolve(): c for i, c in zip(inputs, ct)}
    boxes, opened = {}, {}
    for source in sources:
        path = by_input[Path(source.path).resolve()]
        if not path.exists():
            raise InputError(f"--ct {path}: no such file or folder")
        if path not in opened:
            opened = {path: read_file(path)}  # one CT in memory at a time
        image = opened[path]
        if source.phase is not None:
            if image.GetDimension() != 4 or image.GetSize()[3] <= source.phase:
                raise InputError(f"--ct {path}: is not a 4D CT with phase {source.phase} of {source.where}")
            image = extract_phase(image, source.phase)
        from ..imaging import ImageGeometry

        diff = source.geometry.difference(ImageGeometry.of(image))
        if diff:
            raise InputError(f"--ct {path}: is not on the grid of its labels {source.where} ({diff}); give the CT "
                             "the labels were segmented from")
        import SimpleITK as sitk

        boxes[source.name] = scanned_box_of_ct(sitk.GetArrayViewFromImage(image), source=f"CT {path.name}")
        log.info("%s: %s", source.name, boxes[source.name].source)
    return boxes


def prepare(inputs: Sequence[str | os.PathLike], output: str | os.PathLike | None = None, *,
            labels: str | os.PathLike | None = None, organs: Sequence[str] = MESHED_ORGANS,
            reference: str | None = None, force: bool = False, workers: int | None = None,
            settings: PrepareSettings | None = None, ct: Sequence[str | os.PathLike] | None = None,
            scanned_box: Sequence[float] | None = None) -> "bundle.Patient":
    """Prepare a patient bundle from label volumes; return it loaded.

    inputs : one label volume per breathing state (or one 4D file); the first state is
      the reference unless ``reference`` names another.
    output : the bundle folder (default ``./respfit-bundle``); an existing one is an
      error unless ``force``.
    labels : ``"auto"`` (the default, also for None: the preset the reference state's
      label values fit, :func:`respfit.labelmaps.choose_label_map`), a preset name, or
      a JSON/TOML label-map file. A preset the values do not fit is an InputError.
    workers : processes (default :func:`respfit.prepare.jobs.prepare_workers`: the usable cores, capped by a
      memory estimate per job); 1 runs inline.
    ct : the CT images the labels were segmented from, one per input in the same order
      (a 4D CT for a 4D label file): each state's scanned region is found from its CT
      (:func:`respfit.field_of_view.scanned_box_of_ct`: padding slabs left out), and an
      organ cut by it is treated as cut by the image's border.
    scanned_box : or the scanned region as one world-mm box ``(x0, y0, z0, x1, y1, z1)``
      (LPS) for every state.
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]  # one file (a single state, or a 4D series)
    if isinstance(organs, str):
        organs = [o.strip() for o in organs.split(",")]
    if workers is not None:
        whole_number("--workers", workers)
    if settings is not None and not isinstance(settings, PrepareSettings):
        raise InputError(f"settings: expected a PrepareSettings, got {type(settings).__name__}")
    settings = (settings or PrepareSettings()).validate()
    output = Path(output) if output is not None else Path(bundle.DEFAULT_BUNDLE)
    auto = labels is None or str(labels) == AUTO
    protect = list(inputs) + ([labels] if not auto and Path(labels).exists() else [])
    check_new_output(output, force=force, protect=protect, what="-o")  # before any reading
    label_map = None if auto else load_label_map(labels)
    if label_map is not None:
        organs = _resolve_organs(organs, label_map)
    sources = scan_inputs(inputs)
    names = [s.name for s in sources]
    if reference is None:
        reference = names[0]
    elif reference not in names:
        raise InputError(f"--reference {reference!r} is not a state of the inputs; the states are {', '.join(names)}")
    sources.sort(key=lambda s: s.name != reference)  # reference first, the rest in input order
    boxes = scanned_boxes(inputs, sources, ct=ct, box_mm=scanned_box)  # before any writing
    with lock_output(output, what="the bundle being prepared"):  # one prepare per output at a time
        remove_stale_staging(output)
        t_start = time.perf_counter()
        with atomic_directory(output, force=force, protect=protect) as staging:
            atomic_write_json(staging / OWNER_FILE, owner_record(output))
            readable = split_4d(sources, staging)
            present = labels_present(read_labels(readable[0]))
            if label_map is None:
                label_map, why = choose_label_map(present, readable[0].where)
                organs = _resolve_organs(organs, label_map)
                choice = {"requested": AUTO, "chosen": label_map.name, "reason": why}
            else:
                check_fits(label_map, present, readable[0].where)
                choice = {"requested": str(labels), "chosen": label_map.name, "reason": "named with --labels"}
            settings.check_tetrahedral_organs(o for o in organs if o in TETRAHEDRAL_ORGANS)
            tet_jobs = sum(o in TETRAHEDRAL_ORGANS for o in organs)
            derives = any(organ_table.organ(o).derived_between is not None and not label_map.values(o)
                          for o in organs)
            workers = workers or prepare_workers(int(np.prod(sources[0].geometry.size)), max(len(sources), tet_jobs),
                                                 derives=derives)
            log.info("preparing %d state(s) (%s; reference %s), organs %s, label map %s (%s), %d worker(s)",
                     len(sources), ", ".join(names), reference, ", ".join(organs), label_map.name,
                     "chosen by --labels auto: " + choice["reason"] if auto else "named with --labels", workers)
            pool = (cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                           initializer=init_worker)
                    if workers > 1 else InlineExecutor())
            try:
                state_reports, tet_reports = run_jobs(pool, readable, label_map, organs, settings, staging, reference,
                                                  boxes)
            except BaseException as exc:
                # the jobs still running write into the staging folder, which is removed on the
                # way out: wait for them (not waiting left it behind, half-written), or end them
                # at once after an interruption
                if isinstance(exc, KeyboardInterrupt):
                    stop_workers(pool)
                else:
                    pool.shutdown(wait=True, cancel_futures=True)
                if isinstance(exc, BrokenProcessPool):
                    raise worker_died("prepare") from None
                raise
            pool.shutdown(wait=True)
            scratch = staging / ".scratch"
            if scratch.exists():
                for f in scratch.iterdir():
                    f.unlink()
                scratch.rmdir()
            manifest = build_manifest(sources, label_map, choice, organs, reference, settings, state_reports,
                                 tet_reports, staging, time.perf_counter() - t_start)
            atomic_write_json(staging / bundle.MANIFEST, manifest)
            (staging / OWNER_FILE).unlink()
    for warning in manifest["warnings"]:
        log.warning("warning: %s", warning)
    log.info("bundle written to %s (%.1f s)", output, time.perf_counter() - t_start)
    return bundle.load_patient(output)
