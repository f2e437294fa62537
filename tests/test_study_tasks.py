"""respfit.study.tasks: what a study's worker does for one run, in this process (the
Dask cluster around it is tested in test_study.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from respfit.errors import InputError
from respfit.problem import ProblemOptions
from respfit.study.graph import RunTask, run_id
from respfit.study.spec import MethodSpec, PatientSpec
from respfit.study.tasks import bundle_dir, bundle_ready, finished_run, run_fit

EA = MethodSpec(name="adaptive-ea", settings={"population_size": 8}, budget=24, fair_fitness="own",
                equal_evaluations=False, deterministic=False, adaptive_fitness=True)


def _task(toy_bundle, study_dir: Path, *, seed=0, optimizer=EA, problem=None) -> RunTask:
    return RunTask(run_id=run_id("toy", "exhale", optimizer.label, seed), patient="toy", state="exhale",
                   optimizer=optimizer, seed=seed, bundle=Path(toy_bundle.path), study_dir=study_dir,
                   problem=problem or ProblemOptions())


def test_a_patients_bundle_lives_under_the_study_unless_it_is_given(tmp_path, toy_bundle):
    phantom = PatientSpec(name="A", phantom={"case": "A"})
    assert bundle_dir(phantom, tmp_path) == tmp_path / "patients" / "A" / "bundle"
    given = PatientSpec(name="B", bundle=Path(toy_bundle.path))
    assert bundle_dir(given, tmp_path) == Path(toy_bundle.path)
    assert bundle_ready(tmp_path / "nowhere") is None
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "patient.json").write_text("{")  # an interrupted copy, not a bundle
    assert bundle_ready(tmp_path / "half") is None
    assert bundle_ready(toy_bundle.path).path == toy_bundle.path


def test_one_run_writes_its_file_once_and_leaves_no_checkpoints(toy_bundle, tmp_path):
    task = _task(toy_bundle, tmp_path, problem=ProblemOptions(model_settings={"membership": "smooth"}))
    assert finished_run(task) is None
    record = run_fit(task, None)
    assert task.output.is_file() and not task.checkpoints.exists()
    result = json.loads(task.output.read_text(encoding="utf-8"))
    assert result["runs"][0] == record and record["seed"] == 0 and record["evaluations"] <= 24
    assert record["problem"]["model_settings"] == {"membership": "smooth"}  # the study's problem options
    mtime = task.output.stat().st_mtime_ns
    assert run_fit(task, None) == record and task.output.stat().st_mtime_ns == mtime  # done: not run again


def test_a_run_file_of_another_study_is_refused_and_a_broken_one_is_redone(toy_bundle, tmp_path):
    task = _task(toy_bundle, tmp_path, seed=1)
    run_fit(task, None)
    other = _task(toy_bundle, tmp_path, seed=1, optimizer=MethodSpec(**{**EA.__dict__, "budget": 48}))
    with pytest.raises(InputError, match="is a run of another study \\(budget 24, not 48\\)"):
        finished_run(other)
    task.output.write_text("{ half written")
    assert finished_run(task) is None  # unreadable: the run is done again
