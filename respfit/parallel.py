"""Evaluators: how a fitting problem's batch of candidates is computed.

Parallelism is passed in, not owned by the problem: a
:class:`respfit.problem.RespirationProblem` hands each checked ``(n, 15)`` batch to
its evaluator, ``evaluator(problem, X) -> (n, k)``. Every candidate is computed
independently by the same code, so every evaluator gives bit-identical results:

- :class:`SerialEvaluator`: in this process (the default).
- :class:`ProcessPoolEvaluator`: a local pool of worker processes (``workers``, by
  default one per core this process may use), each holding its own copy of the
  problem, rebuilt from the problem's :class:`respfit.problem.ProblemSpec`.
- :class:`ExecutorEvaluator`: any executor whose ``submit(fn, *args)`` returns a
  future with ``result()``: a ``concurrent.futures`` executor, or a
  ``distributed.Client`` (the bundle must then be readable by the cluster's workers).

Worker processes are started fresh ("spawn") and import the calling script again: a
script that uses a process pool needs the usual ``if __name__ == "__main__":`` guard.
They ignore Ctrl-C (the parent stops them) and end with their parent, however it
ends.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from ._validation import whole_number
from ._workers import init_worker, stop_workers, submit_quietly, usable_cores, worker_died

__all__ = ["SerialEvaluator", "ProcessPoolEvaluator", "ExecutorEvaluator", "default_workers", "evaluator_for"]

#: Rows per task sent to a worker: measured, 8 rows per chunk is 10% faster than 8
#: chunks of 25 on a 200-candidate generation (the workers stay busy to the end).
ROWS_PER_CHUNK = 8


def default_workers() -> int:
    """One worker per core this process may use (its CPU affinity: ``taskset``,
    cpusets and batch schedulers are respected)."""
    return usable_cores()


class _Evaluator:
    """What every evaluator has: ``evaluator(problem, X) -> F`` and a context manager
    whose exit calls :meth:`close` (nothing to release unless it owns processes)."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class SerialEvaluator(_Evaluator):
    """Evaluate every candidate in this process, in order."""

    workers = 1

    def __call__(self, problem, X: np.ndarray) -> np.ndarray:
        return problem.errors_of_rows(X)

    def __repr__(self) -> str:
        return "SerialEvaluator()"


def _chunks(n: int, workers: int) -> list[np.ndarray]:
    return np.array_split(np.arange(n), max(2 * workers, n // ROWS_PER_CHUNK))


class ExecutorEvaluator(_Evaluator):
    """Spread each batch over an executor's workers in chunks of about
    :data:`ROWS_PER_CHUNK` rows; each worker rebuilds the problem once from its spec
    and keeps it. ``executor.submit(fn, *args)`` must return futures with ``result()``
    (``concurrent.futures`` executors, ``distributed.Client``). ``workers`` is the
    executor's number of workers (how finely a batch is split). Batches smaller than
    two rows per worker are evaluated in this process."""

    def __init__(self, executor, *, workers: int):
        whole_number("workers", workers)
        self.executor = executor
        self.workers = int(workers)

    def _submit(self, spec, rows):
        return self.executor.submit(evaluate_rows, spec, rows)

    def __call__(self, problem, X: np.ndarray) -> np.ndarray:
        if self.workers == 1 or len(X) < 2 * self.workers:
            return problem.errors_of_rows(X)
        futures = [self._submit(problem.spec, X[idx]) for idx in _chunks(len(X), self.workers)]
        return np.concatenate([f.result() for f in futures], axis=0)

    def __repr__(self) -> str:
        return f"ExecutorEvaluator({self.executor!r}, workers={self.workers})"


class ProcessPoolEvaluator(ExecutorEvaluator):
    """A local pool of ``workers`` processes (default :func:`default_workers`), started
    at the first batch that needs it and stopped by :meth:`close` (use it as a context
    manager). A worker that dies is a :class:`respfit.errors.WorkerError`; Ctrl-C ends
    the workers at once."""

    def __init__(self, workers: int | None = None):
        super().__init__(None, workers=default_workers() if workers is None else workers)

    def _pool(self) -> cf.ProcessPoolExecutor:
        if self.executor is None:
            self.executor = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                   initializer=_pool_worker_init)
        return self.executor

    def _submit(self, spec, rows):
        return submit_quietly(self._pool(), evaluate_rows, spec, rows)

    def __call__(self, problem, X: np.ndarray) -> np.ndarray:
        try:
            return super().__call__(problem, X)
        except BrokenProcessPool:
            self.executor = None
            raise worker_died("the fitting problem") from None
        except KeyboardInterrupt:
            pool, self.executor = self.executor, None
            if pool is not None:
                stop_workers(pool)
            raise

    def close(self) -> None:
        """Stop the worker processes (also done when the evaluator is garbage-collected)."""
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __getstate__(self):
        raise TypeError("ProcessPoolEvaluator is not picklable; make one per process")

    def __repr__(self) -> str:
        return f"ProcessPoolEvaluator(workers={self.workers})"


def evaluator_for(workers: int | None):
    """The evaluator for a worker count: serial for 1, a process pool otherwise
    (None: one worker per usable core)."""
    workers = default_workers() if workers is None else workers
    whole_number("workers", workers)
    return SerialEvaluator() if workers == 1 else ProcessPoolEvaluator(workers)


# -- the worker side ----------------------------------------------------------------

#: Problems built in this process, by spec key (a worker serves one problem at a time;
#: four are kept so that a staged fit's stages, each the problem with other model
#: settings, and alternating problems do not rebuild each time).
_PROBLEMS: dict = {}
_KEEP = 4


def _pool_worker_init() -> None:
    init_worker()
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def evaluate_rows(spec, X: np.ndarray) -> np.ndarray:
    """Worker task: the ``(n, k)`` errors of checked rows ``X`` of the problem ``spec``
    defines (built once per process and kept)."""
    key = spec.key
    problem = _PROBLEMS.get(key)
    if problem is None:
        from .problem import build_problem

        problem = build_problem(spec, check_manifest=False)
        while len(_PROBLEMS) >= _KEEP:
            _PROBLEMS.pop(next(iter(_PROBLEMS)))
        _PROBLEMS[key] = problem
    return problem.errors_of_rows(np.asarray(X, dtype=np.float64))
