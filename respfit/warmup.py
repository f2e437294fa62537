"""Compiling every kernel a fit uses up front, so that no generation pays for it.

:func:`warm_up` compiles (or loads from the cache of :mod:`respfit._jit`) every
kernel a fit of one problem uses, before its first generation, in parallel processes,
and says so when it has to compile. It sits above the fitting problem (it builds one
to exercise the kernels with the argument types a fit passes).
"""

from __future__ import annotations

import logging
import time
from typing import Callable

from ._jit import KERNELS, cache_dir

log = logging.getLogger("respfit.numba")

#: Rough wall time of compiling every kernel of a fit, seconds, measured with two
#: processes on two cores (benchmarks/demo.py prints it); said before compiling.
COMPILE_SECONDS = 25

#: The modules that declare kernels (imported so that :data:`respfit._jit.KERNELS` is complete).
KERNEL_MODULES = ("respfit._distance", "respfit.model.chainmail", "respfit.model.respiration")


def _load_kernel_modules() -> None:
    import importlib

    for name in KERNEL_MODULES:
        importlib.import_module(name)


def _has_valid_cache(dispatcher) -> bool | None:
    """Whether numba's cache holds code of this source for ``dispatcher`` (None:
    unknown, e.g. not cached at all)."""
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except AttributeError:  # NullCache (no cache) or a numba without these internals
        return None
    except Exception:  # noqa: BLE001 - a corrupt index: numba recompiles, so do we
        return False


def kernels_cached() -> bool:
    """True when each kernel module has compiled code for its current source in the
    cache (so a fit loads instead of compiling). A module's kernels share one source
    file, so one valid entry means the module was compiled by this version; kernels
    a fit does not use may stay uncompiled."""
    _load_kernel_modules()
    by_module: dict[str, list] = {}
    for d in KERNELS:
        by_module.setdefault(d.py_func.__module__, []).append(_has_valid_cache(d))
    if any(v is None for states in by_module.values() for v in states):
        return False  # no cache: every process compiles
    return all(any(states) for states in by_module.values())


def _compile_problem(bundle: str, state: str, options) -> float:
    """Build the fitting problem (model sets, distance accelerators), measure the
    errors of the reference surfaces as given (read-only arrays: the no-motion errors)
    and as a simulation returns them (writable: a second signature of each kernel),
    then evaluate the centre of the parameter ranges: compiles every kernel but
    ChainMail's solver, which :func:`_compile_chainmail` has usually cached meanwhile.
    Returns seconds."""
    import numpy as np

    from .patient import load_patient
    from .problem import RespirationProblem

    t0 = time.perf_counter()
    problem = RespirationProblem(load_patient(bundle, verify_hashes=False), state, options=options)
    problem.identity_report()
    for organ in problem.objective_names:
        vertices = problem.model.surfaces[organ].vertices.copy()
        problem.metrics[organ].rms(vertices)
        problem.metrics[organ].error(vertices)
    centre = np.asarray(problem.bounds, dtype=np.float64).mean(axis=1)
    problem.errors(centre)
    problem.report(centre)
    return time.perf_counter() - t0


def _compile_chainmail(bundle: str, model_settings: dict) -> float:
    """One ChainMail solve on each organ's link graph, with the argument types the
    respiration model passes: compiles the solver's kernels. Returns seconds."""
    import numpy as np

    from .model import chainmail as cm
    from .model.respiration import ORGANS, ModelSettings
    from .patient import load_patient

    t0 = time.perf_counter()
    patient = load_patient(bundle, verify_hashes=False)
    opts = ModelSettings.from_options(**model_settings).solver
    for organ in ORGANS:
        graph = cm.LinkGraph.from_tetmesh(patient.tetmesh(organ))
        weight = np.zeros(len(graph.rest))
        weight[0] = 1.0
        L = graph.lengths
        cm.solve_unchecked(graph, weight, graph.rest.copy(), 0.8 * L, 1.2 * L, 0.1 * L, opts)
    return time.perf_counter() - t0


def warm_up(bundle, state: str, *, options=None, workers: int | None = 1,
            report: Callable[[str], None] | None = None) -> float:
    """Make sure every kernel a fit of ``state`` of ``bundle`` uses is compiled and
    cached, before the fit's first generation (so that no generation pays for
    compiling and the worker processes load instead of each compiling the same).

    When the cache already holds them this only checks (milliseconds) and says
    nothing. Otherwise it says ``compiling the model's kernels (first run only, about
    N s)`` through ``report`` (default: the log) and compiles, in two processes at once
    when ``workers >= 2`` (the ChainMail solver in one, everything else in the other),
    else in this process. ``options``: the fit's
    :class:`respfit.problem.ProblemOptions` (None: the defaults). Returns the seconds spent."""
    report = report or log.info
    t0 = time.perf_counter()
    if kernels_cached():
        return time.perf_counter() - t0
    if options is None:
        from .problem import ProblemOptions

        options = ProblemOptions()
    if all(_has_valid_cache(d) is None for d in KERNELS):
        report("compiling the model's kernels (no writable cache folder, so every run compiles: "
               "set NUMBA_CACHE_DIR to a writable folder)")
        return time.perf_counter() - t0  # compiling in other processes would be lost
    report(f"compiling the model's kernels (first run only, about {COMPILE_SECONDS} s)")
    if (workers or 1) >= 2:
        import concurrent.futures as cf
        import multiprocessing
        from concurrent.futures.process import BrokenProcessPool

        from ._workers import init_worker, stop_workers, submit_quietly, worker_died

        pool = cf.ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=init_worker)
        try:
            futures = [submit_quietly(pool, _compile_chainmail, str(bundle), options.model_settings),
                       submit_quietly(pool, _compile_problem, str(bundle), state, options)]
            for f in futures:
                f.result()
        except BrokenProcessPool:
            raise worker_died("compiling the kernels") from None
        except BaseException:
            stop_workers(pool)
            raise
        pool.shutdown(wait=True)
    else:
        _compile_problem(str(bundle), state, options)
    seconds = time.perf_counter() - t0
    log.info("kernels compiled and cached in %.0f s%s", seconds,
             f" ({cache_dir()})" if cache_dir() is not None else "")
    return seconds


__all__ = ["warm_up", "kernels_cached", "COMPILE_SECONDS", "KERNEL_MODULES"]
