"""The runs of a study, planned: one :class:`RunTask` per (patient, target state,
optimiser, seed), each fairness run tied to the reference run it takes its terms
from. Pure planning (no Dask, no files written); :mod:`respfit.study.run` turns the
plan into Dask futures and :mod:`respfit.study.table` into runs.csv.

Order (the rows of runs.csv): patients, states, optimisers and seeds as declared.
A deterministic optimiser (its class's ``deterministic`` flag with the given
settings) runs once per problem, with the first declared seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..problem import ProblemOptions
from .spec import MethodSpec, PatientSpec, StudySpec

__all__ = ["RunTask", "run_terms", "paired_seed", "plan_runs", "run_id"]


def run_id(patient: str, state: str, optimizer: str, seed: int) -> str:
    """``<patient>__<state>__<optimizer>__s<seed>``: the run's file name in DIR/runs/
    (``optimizer``: the method's label)."""
    return f"{patient}__{state}__{optimizer}__s{seed}"


@dataclass(frozen=True)
class RunTask:
    """One seeded fit of one target state (everything a worker needs; picklable).

    bundle : the patient bundle folder (absolute). problem : the study's
    :class:`respfit.problem.ProblemOptions`. reference : the run_id whose record gives
    this run's evolved weights / evaluation count, or None.
    """

    run_id: str
    patient: str
    state: str
    optimizer: MethodSpec
    seed: int
    bundle: Path
    study_dir: Path
    problem: ProblemOptions
    reference: str | None = None

    @property
    def output(self) -> Path:
        return self.study_dir / "runs" / f"{self.run_id}.json"

    @property
    def checkpoints(self) -> Path:
        return self.study_dir / "checkpoints" / self.run_id


def paired_seed(spec: StudySpec, optimizer: MethodSpec, seed: int) -> int:
    """The seed of the reference run a fairness run pairs with (the rule in
    :mod:`respfit.study.spec`): the same seed, or the first declared seed for
    ``pairing = "first-seed"`` and for deterministic optimisers (run once)."""
    reference = spec.optimizer(spec.reference)
    if reference.deterministic or optimizer.deterministic or spec.pairing == "first-seed":
        return spec.seeds[0]
    return seed


def plan_runs(spec: StudySpec, patient: PatientSpec, states, bundle: Path, study_dir: Path) -> list[RunTask]:
    """The runs of one prepared patient, in table order; ``states``: its target states."""
    tasks = []
    for state in states:
        for opt in spec.optimizers:
            for seed in (spec.seeds[:1] if opt.deterministic else spec.seeds):
                ref = None
                if opt.needs_reference:
                    ref_opt = spec.optimizer(spec.reference)
                    ref = run_id(patient.name, state, ref_opt.label, paired_seed(spec, opt, seed))
                tasks.append(RunTask(run_id=run_id(patient.name, state, opt.label, seed), patient=patient.name,
                                     state=state, optimizer=opt, seed=seed, bundle=Path(bundle),
                                     study_dir=Path(study_dir), problem=spec.problem, reference=ref))
    return tasks


def run_terms(optimizer: MethodSpec, reference_run: dict | None) -> tuple[dict | None, int]:
    """(weights, budget) of a run under the fairness rules (docs/method.md section 7,
    :func:`respfit.fairness.fair_terms`): the reference run's final weights by organ
    for an optimiser whose class declares ``fair_fitness = "evolved"`` (else None: its
    own or the plain fitness), and its evaluation count for one that declares
    ``equal_evaluations`` (else the optimiser's budget). ``reference_run``: a RUN
    record of the adaptive result it pairs with."""
    if not optimizer.needs_reference:
        return None, optimizer.budget
    if reference_run is None:
        raise ValueError(f"{optimizer.label}: a fairness run needs its reference run's record")
    from ..fairness import fair_terms as terms_of
    from ..optimizers import get_optimizer_class

    terms = terms_of(get_optimizer_class(optimizer.name), [reference_run])
    return terms.weights, optimizer.budget if terms.budget is None else int(terms.budget)
