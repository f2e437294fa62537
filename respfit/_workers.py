"""Process-pool helpers shared by prepare and the fitting problem: what a dead worker
means, and how workers and their parent handle Ctrl-C."""

from __future__ import annotations

from .errors import WorkerError


def worker_died(task: str) -> WorkerError:
    """The error raised when a pool of ``task`` (e.g. "prepare") loses a worker."""
    return WorkerError(
        f"a worker process of {task} died; if you call respfit from a script with workers > 1, "
        "put the calls under 'if __name__ == \"__main__\":' (worker processes import the script "
        "again); otherwise it was killed or ran out of memory: retry with workers=1"
    )


def ignore_interrupts() -> None:
    """Initializer of worker processes: Ctrl-C reaches the whole process group, and the
    parent, not each worker, stops the work (workers printed a traceback each)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def stop_workers(pool) -> None:
    """After an interruption: end ``pool``'s worker processes now (they ignore SIGINT,
    and waiting for their running jobs could take long or, with the main thread
    interrupted inside the pool, forever), then shut the pool down. Only the pool's
    own processes are ended, never other children of the caller."""
    terminate = getattr(pool, "terminate_workers", None)  # Python 3.14+
    if terminate is not None:
        terminate()
    else:
        processes = list((getattr(pool, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(timeout=30)
    pool.shutdown(wait=True, cancel_futures=True)
