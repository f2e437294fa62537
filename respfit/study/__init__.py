"""Studies: a study file (TOML) -> a Dask graph of seeded fits -> ``DIR/runs/`` and
``DIR/runs.csv`` (and the report, when :mod:`respfit.report` is present).

    from respfit.study import load_study, run_study
    result = run_study("pipelines/quick.toml", "study-quick")

See docs/study.md for the study file, local and remote clusters, SLURM and TLS.
"""

from __future__ import annotations

from .graph import RunTask, paired_seed, run_terms, plan_runs, run_id
from .run import STUDY_FILE, StudyError, StudyResult, run_study, security_from
from .spec import ClusterSpec, MethodSpec, PatientSpec, StudySpec, load_study
from .table import write_runs_csv

__all__ = [
           "STUDY_FILE",
           "ClusterSpec",
           "MethodSpec",
           "PatientSpec",
           "RunTask",
           "StudyError",
           "StudyResult",
           "StudySpec",
           "run_terms",
           "load_study",
           "paired_seed",
           "plan_runs",
           "run_id",
           "run_study",
           "security_from",
           "write_runs_csv",
]
