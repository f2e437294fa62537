"""respfit.parallel: every evaluator gives the serial evaluator's results, bit for bit."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing

import numpy as np
import pytest

from respfit._workers import usable_cores
from respfit.errors import InputError
from respfit.model.parameters import DEFAULT_SPACE
from respfit.parallel import (ExecutorEvaluator, ProcessPoolEvaluator, SerialEvaluator, default_workers,
                              evaluator_for)
from respfit.problem import RespirationProblem


@pytest.fixture(scope="module")
def batch():
    return DEFAULT_SPACE.from_unit(np.random.default_rng(1).random((20, 15)))


@pytest.fixture(scope="module")
def serial_errors(toy_bundle, batch):
    return RespirationProblem(toy_bundle, "exhale").evaluate(batch)


def test_a_process_pool_gives_the_serial_results(toy_bundle, batch, serial_errors):
    with ProcessPoolEvaluator(2) as pool:
        problem = RespirationProblem(toy_bundle, "exhale", evaluator=pool)
        np.testing.assert_array_equal(problem.evaluate(batch), serial_errors)
        np.testing.assert_array_equal(problem.evaluate(batch[:3]), serial_errors[:3])  # small batch: in-process
        assert problem.evaluations == 23


def test_any_executor_gives_the_serial_results(toy_bundle, batch, serial_errors):
    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as ex:
        problem = RespirationProblem(toy_bundle, "exhale", evaluator=ExecutorEvaluator(ex, workers=2))
        np.testing.assert_array_equal(problem.evaluate(batch), serial_errors)


@pytest.mark.slow
def test_a_dask_client_gives_the_serial_results(toy_bundle, batch, serial_errors):
    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        problem = RespirationProblem(toy_bundle, "exhale", evaluator=ExecutorEvaluator(client, workers=2))
        np.testing.assert_array_equal(problem.evaluate(batch), serial_errors)


def test_worker_counts_default_to_the_usable_cores():
    assert default_workers() == usable_cores() >= 1
    assert isinstance(evaluator_for(1), SerialEvaluator)
    pool = evaluator_for(None)
    assert pool.workers == usable_cores()
    pool.close()
    with pytest.raises(InputError, match="workers: expected a whole number >= 1, got 0"):
        evaluator_for(0)


def test_usable_cores_follows_the_cpu_affinity():
    import subprocess
    import sys

    out = subprocess.run(["taskset", "-c", "0", sys.executable, "-c",
                          "from respfit.parallel import default_workers; print(default_workers())"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
