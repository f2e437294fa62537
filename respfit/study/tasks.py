"""What a Dask worker does for a study: prepare a patient, run one seeded fit.

Both are plain functions of picklable arguments and write only under the study
folder, atomically, so a task killed with its worker and retried elsewhere leaves no
half-written file and gives the same result: a fit resumes from its checkpoints in
``DIR/checkpoints/<run_id>/`` (or restarts if they do not match), and writes
``DIR/runs/<run_id>.json`` by renaming. The study folder must be on a filesystem
every worker sees at the same path.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

from ..errors import InputError, RespfitError

__all__ = ["EndWithParent", "bundle_dir", "bundle_ready", "finished_run", "prepare_patient", "run_fit",
           "warm_kernels"]

log = logging.getLogger("respfit.study")


def bundle_dir(patient, study_dir: Path) -> Path:
    """A patient's bundle: its own for ``bundle = ...``, else ``DIR/patients/<name>/bundle``."""
    if patient.bundle is not None:
        return Path(patient.bundle)
    return Path(study_dir) / "patients" / patient.name / "bundle"


def bundle_ready(path: Path):
    """The loaded bundle at ``path`` if it is complete, else None."""
    from ..patient import MANIFEST, load_patient

    if not (Path(path) / MANIFEST).is_file():
        return None
    try:
        return load_patient(path, verify_hashes=False)
    except RespfitError:
        return None


def prepare_patient(patient, study_dir: Path) -> str:
    """Make (phantom) and prepare a patient's bundle, once; return its path.

    Phantoms go to ``DIR/patients/<name>/phantom``, bundles to ``.../bundle``; both are
    written under a temporary name and renamed, so a killed task leaves nothing that
    looks finished. The work runs in a child process of its own: a Dask task runs in a
    worker thread, and the tetrahedral mesher (gmsh) corrupts the heap when used from
    any thread but a process's main thread."""
    import pickle
    import subprocess
    import sys

    out = bundle_dir(patient, study_dir)
    if bundle_ready(out) is not None:
        return str(out)
    if patient.bundle is not None:  # checked when the study file was read
        raise InputError(f"patient {patient.name}: {out} is not a complete bundle")
    code = ("import pickle, sys\nfrom respfit.errors import RespfitError\n"
            "from respfit.study.tasks import _prepare_here\n"
            "try:\n    _prepare_here(*pickle.loads(sys.stdin.buffer.read()))\n"
            "except RespfitError as exc:\n    print(exc, file=sys.stderr)\n    sys.exit(2)\n")
    proc = subprocess.run([sys.executable, "-c", code], input=pickle.dumps((patient, Path(study_dir))),
                          capture_output=True, check=False)
    if proc.returncode != 0:
        lines = proc.stderr.decode(errors="replace").strip().splitlines()
        raise InputError(f"patient {patient.name}: preparing its bundle failed: "
                         + (lines[-1] if lines else f"exit code {proc.returncode}"))
    return str(out)


def _prepare_here(patient, study_dir: Path) -> None:
    """The child process of :func:`prepare_patient` (it ends with its parent)."""
    from .._workers import die_with_parent
    from ..phantom import make_phantom
    from ..prepare import PrepareSettings, prepare

    die_with_parent()
    out = bundle_dir(patient, study_dir)
    settings = PrepareSettings(**patient.prepare) if patient.prepare else None
    if patient.phantom is not None:
        folder = Path(study_dir) / "patients" / patient.name / "phantom"
        truth = folder / "truth.json"
        if not truth.is_file():
            make_phantom(folder, force=True, **patient.phantom)
        data = json.loads(truth.read_text(encoding="utf-8"))  # states in order, reference first
        files = list(dict.fromkeys(folder / data["files"][s] for s in data["states"]))
        inputs, label_map, reference = files, None, None
    else:
        inputs, label_map, reference = list(patient.labels), patient.label_map, patient.reference
    prepare(inputs, out, labels=label_map, reference=reference, force=True, workers=1, settings=settings)


def _matches(task, result: dict) -> str | None:
    """What differs between a run file and the task (None: it is the task's run)."""
    run = result["runs"][0]
    opt = result.get("optimizer", {})
    if run.get("state") != task.state:
        return f"state {run.get('state')!r}, not {task.state!r}"
    if run.get("seed") != task.seed:
        return f"seed {run.get('seed')!r}, not {task.seed}"
    if opt.get("name") != task.optimizer.name:
        return f"optimizer {opt.get('name')!r}, not {task.optimizer.name!r}"
    for k, v in task.optimizer.settings.items():
        if (opt.get("settings") or {}).get(k) != v:
            return f"setting {k}={(opt.get('settings') or {}).get(k)!r}, not {v!r}"
    if not task.optimizer.equal_evaluations and result.get("budget") != task.optimizer.budget:
        return f"budget {result.get('budget')!r}, not {task.optimizer.budget}"
    return None


def finished_run(task) -> dict | None:
    """The run file of ``task`` if it exists and is complete (else None); an
    :class:`InputError` if it is another run's (made with other settings)."""
    from ..results import load_result

    path = task.output
    if not path.is_file():
        return None
    try:
        result = load_result(path)
    except InputError:  # unreadable or incomplete: the run is done again
        return None
    if len(result["runs"]) != 1:
        return None
    why = _matches(task, result)
    if why is not None:
        raise InputError(f"{path}: is a run of another study ({why}); remove it, or give the study another -o")
    return result


def _quiet(line: str) -> None:
    log.debug(line)


def warm_kernels(bundle, state: str, options) -> float:
    """Compile (or load from the cache) every kernel a fit of this problem uses, in
    this worker (:func:`respfit.warmup.warm_up`): the study's first task, which every
    run waits for, so that one worker compiles into the kernel cache and the others
    load from it instead of each compiling the same. Returns seconds."""
    from ..warmup import warm_up

    return warm_up(bundle, state, options=options, workers=1, report=log.info)


def run_fit(task, reference_run: dict | None, kernels_ready=None) -> dict:
    """Run one seeded fit in this worker (one process: ``workers=1``) and write its
    result file; return its RUN record (what a dependent fairness run reads).

    ``reference_run``: the RUN record of the reference run, for fairness runs.
    ``kernels_ready``: the result of :func:`warm_kernels` (a dependency, unused)."""
    from dataclasses import replace

    from ..fit import FitPlan, checkpoint_dir, fit
    from .graph import run_terms

    done = finished_run(task)
    if done is not None:
        return done["runs"][0]
    weights, budget = run_terms(task.optimizer, reference_run)
    task.checkpoints.mkdir(parents=True, exist_ok=True)
    scratch = task.checkpoints / "fit.json"
    if not scratch.is_file():
        from ..optimizers import get_optimizer

        problem = task.problem if weights is None else replace(task.problem, weights=weights)
        kwargs = {"output": scratch, "problem": problem,
                  "optimizer": get_optimizer(task.optimizer.name, **task.optimizer.settings),
                  "plan": FitPlan(states=(task.state,), runs=1, seed=task.seed, budget=budget),
                  "workers": 1, "progress": _quiet}
        resume = (checkpoint_dir(scratch) / "header.json").is_file()
        try:
            fit(task.bundle, if_exists="resume" if resume else "replace", **kwargs)
        except InputError:
            if not resume:
                raise
            log.warning("%s: its checkpoints do not match; starting it afresh", task.run_id)
            fit(task.bundle, if_exists="replace", **kwargs)
    task.output.parent.mkdir(parents=True, exist_ok=True)
    os.replace(scratch, task.output)  # same filesystem: atomic
    shutil.rmtree(task.checkpoints, ignore_errors=True)
    from ..results import load_result

    return load_result(task.output)["runs"][0]


try:
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError:  # pragma: no cover - distributed is a core dependency
    WorkerPlugin = object


class EndWithParent(WorkerPlugin):
    """Worker plugin: the worker process ends when its parent (the nanny: the
    ``respfit study`` process for a local cluster) ends, however it ends."""

    name = "respfit-end-with-parent"

    def setup(self, worker) -> None:
        from .._workers import die_with_parent

        die_with_parent()
