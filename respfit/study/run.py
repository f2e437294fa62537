"""A study on Dask: prepare each patient once, then one task per (patient, target
state, optimiser, seed), fairness runs after the reference run they pair with.

Without a scheduler address the study starts a :class:`distributed.LocalCluster` of
worker processes (one per usable core, one thread each) that listens on 127.0.0.1
only, dashboard included; with one (``tcp://host:8786``, ``tls://host:8786``) it uses
that cluster, with TLS through :class:`distributed.security.Security`.

Finished runs (a complete ``DIR/runs/<run_id>.json``) are never run again: a rerun,
with or without ``resume``, does only what is left. A worker that dies mid-run has its
task run again elsewhere (Dask reschedules it; exceptions are retried once), and the
retried fit resumes from its checkpoints, so no run is lost or duplicated and each
equals an undisturbed study's.
"""

from __future__ import annotations

import json
import logging
import os
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from .._io import atomic_write_json, check_output, check_writable
from .._version import __version__
from .._lock import lock_output
from ..errors import InputError, RespfitError
from .graph import RunTask, plan_runs
from .progress import StudyProgress
from .spec import StudySpec, load_study
from .table import write_runs_csv
from .tasks import (
    EndWithParent,
    bundle_dir,
    bundle_ready,
    finished_run,
    prepare_patient,
    run_fit,
    warm_kernels,
)

__all__ = ["STUDY_FILE", "StudyError", "StudyResult", "run_study", "security_from"]

log = logging.getLogger("respfit.study")

#: The study's own record in DIR: the study file's content, what decides its runs, the runs.
STUDY_FILE = "study.json"
STUDY_FORMAT = "respfit-study/1"
#: Retries of a task that raised (a worker that died is rescheduled by Dask regardless,
#: up to distributed.scheduler.allowed-failures times).
RETRIES = 1


class StudyError(RespfitError):
    """Runs of a study failed; the others are kept and a rerun does what is left."""


@dataclass
class StudyResult:
    """What :func:`run_study` did. tasks : every run, in table order; ran / skipped :
    runs done in this call / finished before; wall_time_s : this call's;
    workers : the cluster's worker threads (0 if no cluster was needed)."""

    directory: Path
    runs_csv: Path
    tasks: list[RunTask]
    ran: int
    skipped: int
    wall_time_s: float
    workers: int
    report: Path | None = None
    worker_peak_rss_mb: dict = field(default_factory=dict)
    #: run_id -> seconds its task computed on a worker (the whole fit call: set-up,
    #: the run, the result file), from Dask's task stream; runs done in this call only
    task_time_s: dict = field(default_factory=dict)


def security_from(*, ca_file=None, cert=None, key=None, spec: StudySpec | None = None):
    """A :class:`distributed.security.Security` from certificate files (options first,
    then the study file's [cluster] table), or None to use Dask's configuration
    (``DASK_DISTRIBUTED__COMM__TLS__...`` environment variables or dask's config files)."""
    c = spec.cluster if spec is not None else None
    ca_file = ca_file or (c.tls_ca_file if c else None)
    cert = cert or (c.tls_cert if c else None)
    key = key or (c.tls_key if c else None)
    if not (ca_file or cert or key):
        return None
    missing = [n for n, v in (("CA file", ca_file), ("certificate", cert)) if not v]
    if missing:
        raise InputError(f"TLS: the {' and '.join(missing)} not given; give --tls-ca-file, --tls-cert "
                         "(and --tls-key unless the certificate file holds the key)")
    for what, p in (("--tls-ca-file", ca_file), ("--tls-cert", cert), ("--tls-key", key)):
        if p is not None and not Path(p).is_file():
            raise InputError(f"{what} {p}: no such file")
    from distributed.security import Security

    return Security(tls_ca_file=str(ca_file), tls_client_cert=str(cert),
                    tls_client_key=None if key is None else str(key), require_encryption=True)


def _check_cluster(*, scheduler: str | None, workers: int | None, security):
    """The cluster options checked (before any file is written); the security settings
    to connect with (dask's own configuration when none were given)."""
    if scheduler is None:
        return security
    if workers is not None:
        raise InputError("--workers: only for the local cluster; an existing cluster (--scheduler) has its own workers")
    if not isinstance(scheduler, str) or "://" not in scheduler and not scheduler.endswith(".json"):
        raise InputError(f"--scheduler {scheduler!r}: expected an address such as tcp://host:8786 or "
                         "tls://host:8786, or a scheduler file (.json)")
    if security is None:
        from distributed.security import Security

        security = Security()  # dask's configuration: DASK_DISTRIBUTED__COMM__TLS__... or config files
    if scheduler.startswith("tls://") and not (security.tls_ca_file and security.tls_client_cert):
        raise InputError(f"--scheduler {scheduler}: a TLS address needs certificates; give --tls-ca-file, "
                         "--tls-cert and --tls-key (or [cluster] tls_ca_file, tls_cert, tls_key in the study "
                         "file, or dask's distributed.comm.tls settings)")
    return security


@contextmanager
def _client(*, scheduler: str | None, workers: int | None, security):
    from distributed import Client, LocalCluster

    if scheduler is None:
        from .._workers import usable_cores

        n = workers or usable_cores()
        import dask

        if logging.getLogger("respfit").getEffectiveLevel() > logging.DEBUG:
            # the worker processes take the scheduler's config: without this each logs its
            # start, connections and shutdown (a dozen lines per worker) over the progress
            dask.config.set({"logging.distributed": "warning"})
        try:
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", worker_dashboard_address=None,
                                   silence_logs=logging.CRITICAL)
        except RuntimeError as exc:  # "Nanny failed to start": a worker process died starting
            from ..errors import WorkerError

            raise WorkerError("the local Dask cluster's worker processes did not start; if you call run_study from "
                              "a script, put the call under 'if __name__ == \"__main__\":' (worker processes "
                              f"import the script again) ({exc})") from None
        client = Client(cluster)
        try:
            import bokeh  # noqa: F401
            where = client.dashboard_link
        except ImportError:
            where = f"{client.dashboard_link} (its pages need bokeh: pip install bokeh)"
        log.info("local Dask cluster: %d worker process(es) on 127.0.0.1; dashboard %s", n, where)
    else:
        cluster = None  # scheduler and security were checked by run_study, before any file was written
        try:
            if scheduler.endswith(".json"):
                client = Client(scheduler_file=scheduler, security=security, timeout="30s")
            else:
                client = Client(scheduler, security=security, timeout="30s")
        except (OSError, TimeoutError, TypeError, ValueError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc}); is the scheduler running "
                             "(dask scheduler), and are the TLS files right for a tls:// address?") from None
        n = sum(client.nthreads().values())
        log.info("Dask cluster %s: %d worker thread(s)%s", scheduler, n,
                 "" if n else "; none yet: the runs wait for workers to join")
    try:
        client.register_plugin(EndWithParent())
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _check_dir(spec: StudySpec, directory: Path, resume: bool) -> None:
    record = directory / STUDY_FILE
    if resume and not record.is_file():
        raise InputError(f"--resume: {directory} holds no study (no {STUDY_FILE}); start it without --resume")
    if directory.exists() and not directory.is_dir():
        raise InputError(f"-o {directory}: is a file; give a folder for the study")
    if record.is_file():
        try:
            old = json.loads(record.read_text(encoding="utf-8"))
        except ValueError:
            raise InputError(f"{record}: is not a study record; give another -o") from None
        before, now = old.get("spec", {}), spec.to_dict()
        diffs = [k for k in now if before.get(k) != now[k]]
        if diffs:
            k = diffs[0]
            raise InputError(f"{directory} holds a study made with another {k!r} ({before.get(k)!r} then, "
                             f"{now[k]!r} now); give another -o, or restore the study file")
    elif directory.is_dir() and any(directory.iterdir()):
        raise InputError(f"-o {directory}: exists and is not a study folder; give a new or empty folder")
    check_output(directory, what="-o")  # a folder it can write in, before any work
    if directory.is_dir():
        check_writable(directory, directory, what="-o")


def _record(spec: StudySpec, directory: Path, tasks, extra: dict) -> None:
    atomic_write_json(directory / STUDY_FILE, {
        "format": STUDY_FORMAT, "respfit_version": __version__, "study_file": str(spec.source),
        "study_file_text": spec.source.read_text(encoding="utf-8"), "spec": spec.to_dict(),
        "deterministic_optimizers": spec.deterministic_labels,
        "runs": [t.run_id for t in tasks], **extra})


def _report(directory: Path, *, unchanged: bool = False) -> Path | None:
    html = directory / "report.html"
    try:
        from respfit.report import write_study_report
        from respfit.report.study import REPORT_FILES
    except ImportError:
        log.info("report: skipped (this respfit has no respfit.report.write_study_report)")
        return None
    if unchanged and all((directory / name).is_file() for name in REPORT_FILES):
        log.info("report: %s is up to date", html)
        return html
    try:
        path = write_study_report(directory)
    except Exception as exc:  # noqa: BLE001 - the runs and the table are complete whatever the report does
        log.warning("report: not written (%s: %s); the runs and runs.csv are complete", type(exc).__name__, exc)
        return None
    log.info("report: %s", path)
    return path


def run_study(study: str | os.PathLike | StudySpec, output: str | os.PathLike | None = None, *,
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              security=None, progress_every_s: float = 5.0, report: bool = True) -> StudyResult:
    """Run a study file (or a loaded :class:`StudySpec`) into ``output`` (default
    ``./study-<file stem>``); return what was done.

    DIR gets: ``study.json`` (the study and its runs), ``patients/<name>/`` (phantoms
    and bundles made here), ``runs/<run_id>.json`` (one fit result per run, the format
    of ``respfit fit``), ``checkpoints/`` (runs under way), ``runs.csv`` (one row per
    run, when every run is finished), and the report if respfit.report is present.
    """
    spec = study if isinstance(study, StudySpec) else load_study(study)
    directory = Path(output) if output is not None else Path(f"study-{spec.source.stem}")
    if workers is not None:
        from .._validation import whole_number

        whole_number("--workers", workers)
    security = _check_cluster(scheduler=scheduler, workers=workers, security=security)  # before any file
    _check_dir(spec, directory, resume)
    directory = directory.resolve()
    with lock_output(directory, what="the study folder"):  # one study process per folder at a time
        return _run(spec, directory, scheduler=scheduler, workers=workers, security=security,
                    progress_every_s=progress_every_s, report=report)


def _run(spec: StudySpec, directory: Path, *, scheduler, workers, security, progress_every_s, report) -> StudyResult:
    """The body of :func:`run_study`, with the study folder locked."""
    (directory / "runs").mkdir(parents=True, exist_ok=True)
    if not (directory / STUDY_FILE).is_file():  # marks the folder as this study's from the start
        _record(spec, directory, [], {})
    t0 = time.perf_counter()

    tasks_by_patient: dict[str, list[RunTask]] = {}
    to_prepare = []
    for patient in spec.patients:
        path = bundle_dir(patient, directory)
        loaded = bundle_ready(path)
        if loaded is None:
            to_prepare.append(patient)
        else:
            tasks_by_patient[patient.name] = _plan(spec, patient, loaded, directory)
    finished: dict[str, dict] = {}
    read: dict[str, dict] = {}  # run_id -> its result file, read once
    for tasks in tasks_by_patient.values():
        for t in tasks:
            done = finished_run(t)
            if done is not None:
                read[t.run_id] = done
                finished[t.run_id] = done["runs"][0]
    planned = sum(len(v) for v in tasks_by_patient.values())
    if finished:
        log.info("%s: %d of %d planned runs finished before; kept", directory, len(finished), planned)
    for label in spec.deterministic_labels:
        log.info("%s is deterministic: one run per problem (seed %d), not one per seed", label, spec.seeds[0])
    n_workers = 0
    peak, task_time = {}, {}
    if to_prepare or len(finished) < planned:
        with _client(scheduler=scheduler, workers=workers, security=security) as client:
            from distributed import get_task_stream

            with get_task_stream(client=client) as stream:
                failures = _execute(client, spec, directory, tasks_by_patient, to_prepare, finished,
                                    progress_every_s)
            task_time = _compute_seconds(stream.data)
            n_workers = sum(client.nthreads().values())
            peak = _peak_rss(client)
        if failures:
            first_id, first_exc = failures[0]
            raise StudyError(f"{len(failures)} run(s) or preparation(s) of the study failed; the first, {first_id}: "
                             f"{type(first_exc).__name__}: {first_exc}. The finished runs are kept in "
                             f"{directory / 'runs'}; run the study again to do what is left")
    else:
        log.info("%s: every run is finished; nothing to do", directory)
    tasks = [t for p in spec.patients for t in tasks_by_patient[p.name]]
    results = [read[t.run_id] if t.run_id in read else finished_run(t) for t in tasks]  # new runs: read now
    missing = [t.run_id for t, r in zip(tasks, results) if r is None]
    if missing:  # pragma: no cover - every run finished or raised above
        raise StudyError(f"runs without a result file: {', '.join(missing[:5])}")
    ran = len(tasks) - len(finished)
    csv = directory / "runs.csv"
    before = csv.stat().st_mtime_ns if csv.is_file() else None
    write_runs_csv(csv, tasks, results)
    unchanged = before is not None and before == csv.stat().st_mtime_ns
    wall = time.perf_counter() - t0
    _record(spec, directory, tasks, {"last_call": {"wall_time_s": round(wall, 3), "ran": ran,
                                                   "workers": n_workers, "scheduler": scheduler or "local"}})
    log.info("study %s: %d runs (%d in this call) in %.1f s; table %s", spec.name, len(tasks), ran, wall, csv)
    rep = _report(directory, unchanged=unchanged and ran == 0) if report else None
    return StudyResult(directory=directory, runs_csv=csv, tasks=tasks, ran=ran, skipped=len(finished),
                       wall_time_s=wall, workers=n_workers, report=rep, worker_peak_rss_mb=peak,
                       task_time_s=task_time)


def _plan(spec, patient, loaded, directory) -> list[RunTask]:
    states = patient.states if patient.states is not None else loaded.target_states
    for s in states:
        loaded.check_target_state(s)
    return plan_runs(spec, patient, states, loaded.path.resolve(), directory)


def _execute(client, spec, directory, tasks_by_patient, to_prepare, finished, every_s):
    """Submit everything left, wait, and return the failures [(id, exception)]."""
    from distributed import as_completed

    tag = uuid.uuid4().hex[:8]  # keys unique to this call, on a cluster that may serve others
    futures: dict[str, object] = {}
    kind: dict = {}
    failures = []
    ours: set[str] = set()

    def running() -> int:  # a worker's processing list holds its queue too: at most nthreads run
        nthreads = client.nthreads()
        return sum(min(nthreads.get(w, 1), sum(1 for k in keys if str(k) in ours))
                   for w, keys in client.processing().items())

    progress = StudyProgress(0, running=running, every_s=every_s)
    progress.pending_patients = len(to_prepare)

    warm: list = []  # the one task compiling the kernels, which every run waits for

    def submit_runs(tasks):
        todo = [t for t in tasks if t.run_id not in finished]
        if todo and not warm:
            key = f"respfit-warm-up-{tag}"
            warm.append(client.submit(warm_kernels, todo[0].bundle, todo[0].state, todo[0].problem, key=key,
                                      retries=RETRIES, pure=False, priority=3))
        progress.add(len(tasks))
        progress.skipped += len(tasks) - len(todo)
        # reference runs first: their dependants wait for them
        for t in sorted(todo, key=lambda t: t.reference is not None):
            ref = None
            if t.reference is not None:
                ref = finished.get(t.reference) or futures[t.reference]
            key = f"respfit-run-{t.run_id}-{tag}"
            ours.add(key)
            fut = client.submit(run_fit, t, ref, warm[0], key=key, retries=RETRIES, pure=False,
                                priority=1 if t.reference is None else 0)
            futures[t.run_id] = fut
            kind[fut] = ("run", t.run_id, None)
            ac.add(fut)

    ac = as_completed()
    for patient in to_prepare:
        key = f"respfit-prepare-{patient.name}-{tag}"
        ours.add(key)
        fut = client.submit(prepare_patient, patient, directory, key=key, retries=RETRIES, pure=False, priority=2)
        kind[fut] = ("prepare", patient.name, patient)
        ac.add(fut)
        log.info("patient %s: preparing its bundle on the cluster", patient.name)
    with progress:
        for tasks in tasks_by_patient.values():
            submit_runs(tasks)
        for fut in ac:
            what, ident, patient = kind[fut]
            try:
                value = fut.result()
            except Exception as exc:  # noqa: BLE001 - reported together at the end
                failures.append((ident, exc))
                log.error("%s %s failed: %s: %s", what, ident, type(exc).__name__, exc)
                if what == "run":
                    progress.finished()
                else:
                    progress.pending_patients -= 1
                continue
            if what == "prepare":
                from ..patient import load_patient

                loaded = load_patient(value, verify_hashes=False)
                try:
                    tasks = _plan(spec, patient, loaded, directory)
                except RespfitError as exc:
                    failures.append((ident, exc))
                    progress.pending_patients -= 1
                    continue
                tasks_by_patient[patient.name] = tasks
                progress.pending_patients -= 1
                log.info("patient %s: bundle ready, %d run(s)", patient.name, len(tasks))
                for t in tasks:
                    done = finished_run(t)
                    if done is not None:
                        finished[t.run_id] = done["runs"][0]
                submit_runs(tasks)
            else:
                progress.finished()
        progress.report(progress.line())
    # keep the plan's order for the patients whose preparation failed out of the table
    for patient in spec.patients:
        tasks_by_patient.setdefault(patient.name, [])
    return failures


def _compute_seconds(records) -> dict:
    """run_id -> compute seconds of its (last) successful task, from task-stream records."""
    out = {}
    for r in records:
        key = str(r.get("key", ""))
        if not key.startswith("respfit-run-") or r.get("status") == "error":
            continue
        run = key[len("respfit-run-"):].rsplit("-", 1)[0]
        out[run] = sum(s["stop"] - s["start"] for s in r.get("startstops", ()) if s.get("action") == "compute")
    return out


def _peak_rss(client) -> dict:
    """Peak resident memory (MB) of each worker process so far."""
    def peak() -> float:
        import resource
        import sys

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return kb / 1024 / (1024 if sys.platform == "darwin" else 1)

    try:
        return {w: round(v, 1) for w, v in client.run(peak).items()}
    except Exception:  # noqa: BLE001 - a measurement only
        return {}
