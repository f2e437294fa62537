"""Fitting a patient: one optimisation per (target state, run), resumable.

:func:`fit` joins a bundle (:mod:`respfit.patient`), the fitting problem
(:mod:`respfit.problem`: the respiration model and the metric), an evaluator
(:mod:`respfit.parallel`) and an optimiser found by name (:mod:`respfit.optimizers`).
It takes three values: the problem's options (:class:`respfit.problem.ProblemOptions`),
the optimiser (a name or an instance with its settings) and the plan of runs
(:class:`FitPlan`: states, runs, seed, budget, fairness reference). Each run is
seeded (run r of seed S uses seed S + r) and checkpointed after every generation (at
most every :data:`CHECKPOINT_INTERVAL_S` seconds) in the folder that
:mod:`respfit.checkpoints` keeps; ``if_exists="resume"`` skips the runs already
finished and continues an interrupted one from its last checkpoint, ending with
exactly the result an uninterrupted run gives. :func:`resume_fit` continues one from
its checkpoints' options alone.

The scalarisation is chosen by what the optimiser declares
(:meth:`respfit.problem.ProblemOptions.scalarization`); the comparison's fairness
rules (docs/method.md section 7) come from :mod:`respfit.fairness` through the plan's
``fair_reference`` (an adaptive optimiser's result file). The result format is
:mod:`respfit.results` (docs/result-format.md).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from dataclasses import dataclass, fields
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from ._io import atomic_write_json, check_output
from ._validation import choice, known_keys, whole_number
from ._version import __version__
from ._lock import OutputLock
from .checkpoints import CheckpointStore, checkpoint_dir, read_header
from .errors import InputError
from .optimizers.registry import DEFAULT_OPTIMIZER
from .results import RESULT_FORMAT, progress_details, progress_text, run_record, summary

if TYPE_CHECKING:
    from .problem import ProblemOptions

log = logging.getLogger("respfit.fit")

__all__ = ["fit", "resume_fit", "FitPlan", "IF_EXISTS", "DEFAULT_BUDGET", "CHECKPOINT_INTERVAL_S", "checkpoint_dir"]

#: Evaluations a run may use unless told otherwise (100 generations of 200).
DEFAULT_BUDGET = 20_000
#: Checkpoints are written after a generation at most this often (seconds): every
#: generation of a population optimiser (each takes longer), a few per second of the
#: one-evaluation steps of nelder-mead and powell.
CHECKPOINT_INTERVAL_S = 0.25


@dataclass(frozen=True)
class RunKey:
    state: str
    run: int
    seed: int

    @property
    def slug(self) -> str:
        return f"{self.state}-run{self.run:02d}"


class _Progress:
    """Per-generation progress line, within 80 columns: state (and run of several),
    evaluations of the budget, each organ's best E_RMS, and the time left or spent;
    the generation and the optimiser's statistics go to the debug log (``respfit -v``).

    The remaining time is the budget's at the rate measured after the first
    generation (which pays the one-off start: worker processes, compiled kernels), and
    is not printed before it means something: three generations and 5% of the budget
    after the first. A run that stops on stagnation ends sooner, so it is "at most"."""

    MIN_GENERATIONS = 3
    MIN_FRACTION = 0.05

    def __init__(self, key: RunKey, runs_total: int, budget: int, objective_names, every_seconds: float = 2.0,
                 report: Callable[[str], None] | None = None):
        self.key, self.runs_total, self.budget = key, runs_total, budget
        self.names = tuple(objective_names)
        self.start = time.perf_counter()
        self.every = every_seconds
        self.last = -1e9
        self.first: tuple[float, int, int] | None = None  # (time, evaluations, generation) after the first line
        self.report = report or log.info

    def _remaining(self, now: float, record) -> float | None:
        t0, e0, g0 = self.first
        done = record.evaluations - e0
        if record.generation - g0 < self.MIN_GENERATIONS or done < self.MIN_FRACTION * self.budget or now <= t0:
            return None
        return max(self.budget - record.evaluations, 0) * (now - t0) / done

    def __call__(self, state, record) -> None:
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, record.evaluations, record.generation)
        done = record.evaluations >= self.budget or state.stop_reason is not None
        if now - self.last < self.every and not done:
            return
        self.last = now
        elapsed = now - self.start
        remaining = None if done else self._remaining(now, record)
        when = (f"done in {elapsed:.0f} s" if done else f"{elapsed:.0f} s so far" if remaining is None
                else f"at most ~{remaining:.0f} s left")
        run = f" run {self.key.run + 1}/{self.runs_total}" if self.runs_total > 1 else ""
        self.report(f"{self.key.state}{run}: {progress_text(record, self.names, self.budget)}, {when}")
        log.debug("%s%s %s", self.key.state, run, progress_details(record))


@functools.lru_cache(maxsize=None)
def _distributions() -> dict:
    """Installed distributions by top-level module (scanning them takes about a second:
    once per process)."""
    return metadata.packages_distributions()


def _package_version(optimizer_cls) -> str | None:
    module = optimizer_cls.__module__.split(".")[0]
    for dist, mods in _distributions().items():
        if module in mods or dist == module:
            try:
                return metadata.version(dist)
            except metadata.PackageNotFoundError:
                return None
    return None


def _capabilities(cls) -> dict:
    from .optimizers.registry import CAPABILITY_FLAGS

    return {k: getattr(cls, k) for k in (*CAPABILITY_FLAGS, "fair_fitness", "equal_evaluations")}


@dataclass(frozen=True)
class FitPlan:
    """Which runs a fit makes: ``states`` (None: every non-reference state), ``runs``
    per state (run r uses seed ``seed + r``), ``budget`` evaluations per run (None: the
    optimiser's ``default_budget``, else :data:`DEFAULT_BUDGET`), and
    ``fair_reference``: an adaptive optimiser's result file, whose runs give each state
    the comparison's weights and, for an optimiser that declares
    ``equal_evaluations``, its budget (:func:`respfit.fairness.fair_terms`)."""

    states: tuple[str, ...] | None = None
    runs: int = 1
    seed: int = 0
    budget: int | None = None
    fair_reference: str | None = None

    def __post_init__(self):
        states = self.states
        if isinstance(states, str):
            states = None if states == "all" else (states,)
        elif states is not None:
            states = tuple(states)
            if not states:
                raise InputError("states: none given; give one or more state names, or None for every target state")
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "runs", whole_number("--runs", self.runs))
        object.__setattr__(self, "seed", whole_number("--seed", self.seed, low=0))
        if self.budget is not None:
            object.__setattr__(self, "budget", whole_number("--budget", self.budget, meaning="evaluations per run"))
        if self.fair_reference is not None:
            object.__setattr__(self, "fair_reference", str(Path(self.fair_reference).resolve()))

    def to_dict(self) -> dict:
        return {"states": None if self.states is None else list(self.states), "runs": self.runs, "seed": self.seed,
                "budget": self.budget, "fair_reference": self.fair_reference}

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


#: What to do when the result (or an interrupted fit's checkpoints) already exists.
IF_EXISTS = ("fail", "resume", "replace")


def _check_output(bundle, output) -> Path:
    """The result file's path, checked before anything is read or written."""
    output = check_output(output, protect=[bundle], what="-o")
    if output.suffix.lower() != ".json":
        raise InputError(f"-o {output}: the result file must end in .json")
    if output.is_dir():
        raise InputError(f"-o {output}: is a folder; give the name of a result file")
    return output


def _optimizer_choice(optimizer):
    """``(name, class, settings given)`` of a registered name or an optimiser instance
    (settings given to its constructor, not set up)."""
    from .optimizers import Optimizer, get_optimizer_class

    if isinstance(optimizer, Optimizer):
        return optimizer.label(), type(optimizer), optimizer.get_settings()
    if not isinstance(optimizer, str):
        raise InputError(f"optimizer: expected a registered name (respfit optimizers lists them) or an optimiser "
                         f"instance (respfit.optimizers.get_optimizer(name, **settings)), got {type(optimizer).__name__}")
    return optimizer, get_optimizer_class(optimizer), {}


def _states(patient, states) -> list[str]:
    from .model.respiration import RespirationModel

    if states in (None, "all"):
        states = list(patient.target_states)
        if not states:
            raise InputError(f"bundle {patient.path} has only the reference state {patient.reference!r}: nothing to fit")
    elif isinstance(states, str):
        states = [states]
    states = list(states)
    if not states:
        raise InputError(f"states: none given; give one or more of {', '.join(patient.target_states)}, or None for all")
    RespirationModel.check_patient(patient)
    for i, s in enumerate(states):
        patient.check_target_state(s)
        if s in states[:i]:
            raise InputError(f"states: {s!r} is given twice; use runs= to fit a state more than once")
    return states


def fit(bundle: str | os.PathLike, *, output: str | os.PathLike, problem: ProblemOptions | None = None,
        optimizer=DEFAULT_OPTIMIZER, plan: FitPlan | None = None, if_exists: str = "fail", workers=None,
        progress: Callable[[str], None] | None = None) -> dict:
    """Fit the target states of a bundle; write and return the result (the dict
    written to ``output``, JSON, docs/result-format.md).

    problem : the :class:`respfit.problem.ProblemOptions` (default: the source's problem).
    optimizer : a registered name (default :data:`respfit.optimizers.DEFAULT_OPTIMIZER`,
      the staged CMA-ES fit), or an optimiser instance carrying its settings
      (``respfit.optimizers.get_optimizer("adaptive-ea", population_size=100)``).
    plan : the :class:`FitPlan` (states, runs, seed, budget, fairness reference).
    if_exists : ``"fail"`` (default) refuses an existing result or an interrupted fit's
      checkpoints; ``"resume"`` continues from the checkpoints next to ``output``
      (refused, listing what differs, if they were made with other options);
      ``"replace"`` starts afresh.
    workers : processes for the batch evaluation (default one per usable core), or any
      :mod:`respfit.parallel` evaluator (the caller closes it).
    progress : a function taking one line of text per progress report (default: the log).
    """
    from .optimizers import get_optimizer
    from .patient import load_patient
    from .problem import ProblemOptions

    output = _check_output(bundle, output)
    problem = ProblemOptions() if problem is None else problem
    plan = FitPlan() if plan is None else plan
    if not isinstance(problem, ProblemOptions):
        raise InputError(f"problem: expected a respfit.problem.ProblemOptions, got {type(problem).__name__}")
    if not isinstance(plan, FitPlan):
        raise InputError(f"plan: expected a respfit.fit.FitPlan, got {type(plan).__name__}")
    choice("if_exists", if_exists, IF_EXISTS)
    if progress is not None and not callable(progress):
        raise InputError(f"progress: expected a function taking one line of text, got {type(progress).__name__}")
    evaluator = workers if callable(workers) else None
    if evaluator is None and workers is not None:
        whole_number("--workers", workers)
    if problem.weights is not None and plan.fair_reference is not None:
        raise InputError("weights and fair_reference: give one (fair_reference takes the weights from a result)")
    name, opt_cls, settings = _optimizer_choice(optimizer)
    if plan.budget is None:  # the optimiser's own default, else the source's
        plan = dataclasses.replace(plan, budget=opt_cls.default_budget or DEFAULT_BUDGET)
    full_settings = get_optimizer(name, **settings).validated_settings()  # checked before any work
    patient = load_patient(bundle)
    states = _states(patient, plan.states)
    terms = _problem_terms(opt_cls, problem, states, plan)
    _check_setup(name, settings, problem, terms)  # settings that need the problem's shape, before anything is written
    header = {  # the bundle as given (so a resumed fit records the same problem) and where it is
        "bundle": str(patient.path), "bundle_path": str(patient.path.resolve()),
        "bundle_manifest_sha256": patient.manifest_sha256,
        "optimizer": name, "settings": full_settings, "problem": problem.to_dict(),
        "plan": {**plan.to_dict(), "states": list(states)},
    }
    lock = OutputLock(output, what="the fit result and its checkpoints").acquire()  # one writer at a time
    try:
        return _fit_states(patient, states, terms, header, output=output, problem=problem, name=name,
                           settings=settings, full_settings=full_settings, opt_cls=opt_cls, plan=plan,
                           if_exists=if_exists, workers=workers, evaluator=evaluator, progress=progress)
    finally:
        lock.release()


def _check_setup(name: str, settings: dict, problem, terms: dict) -> None:
    """Set the optimiser up once on each state's problem shape (parameter bounds, the
    organs' objectives, the state's scalarisation) without evaluating anything, so that
    settings valid only for some shapes (a staged fit's blocks) are refused before a
    result or checkpoint is written."""
    import numpy as np

    from .model import respiration
    from .model.parameters import DEFAULT_SPACE, ParameterSpace
    from .optimizers import get_optimizer
    from .optimizers.scalarization import make_scalarization

    space = ParameterSpace(problem.ranges) if problem.ranges else DEFAULT_SPACE
    organs = respiration.RespirationModel.organs  # the objective columns, as _problem_terms reads them
    for term in terms.values():
        get_optimizer(name, **settings).setup(np.asarray(space.bounds, dtype=np.float64), rng=np.random.default_rng(0),
                                              n_objectives=len(organs),
                                              scalarization=make_scalarization(term["scalarization"], organs),
                                              budget=term["budget"])


def _fit_states(patient, states, terms, header, *, output, problem, name, settings, full_settings, opt_cls, plan,
                if_exists, workers, evaluator, progress) -> dict:
    """The runs of :func:`fit` once its output is locked: checkpoints, the runs, the result."""
    from .problem import RespirationProblem

    store = CheckpointStore(output)
    store.open(header, resume=if_exists == "resume", force=if_exists == "replace")

    from .parallel import evaluator_for

    own_evaluator = evaluator is None
    evaluator = evaluator_for(workers) if own_evaluator else evaluator
    n_workers = getattr(evaluator, "workers", None)
    log.info("fitting with %s, budget %d evaluations per run, %s worker(s); result -> %s",
             name, plan.budget, n_workers, output)
    result = {
        "format": RESULT_FORMAT, "respfit_version": __version__,
        "bundle": str(patient.path.resolve()), "bundle_manifest_sha256": patient.manifest_sha256,
        "objectives": None,
        "optimizer": {"name": name, "package_version": _package_version(opt_cls), "settings": full_settings,
                      "capabilities": _capabilities(opt_cls)},
        "budget": plan.budget, "seed": plan.seed, "runs_per_state": plan.runs, "workers": n_workers, "runs": [],
    }
    from .warmup import warm_up

    warm_up(patient.path, states[0], options=problem, workers=n_workers, report=progress)
    try:
        for state in states:
            rp = RespirationProblem(patient, state, options=problem, scalarization=terms[state]["scalarization"],
                                    evaluator=evaluator)
            result["objectives"] = list(rp.objective_names)
            identity = rp.identity_report()
            rigid = rp.rigid_translation()  # the baseline beside no motion
            for r in range(plan.runs):
                key = RunKey(state, r, plan.seed + r)
                record = store.finished(key.slug) if if_exists == "resume" else None
                if record is not None:
                    log.info("%s: finished before, kept", key.slug)
                else:
                    record = _run_one(key, rp, identity, rigid, store, optimizer=name, settings=settings,
                                      budget=terms[state]["budget"], runs_total=plan.runs,
                                      resume=if_exists == "resume", progress=progress)
                    store.save_finished(key.slug, record)
                result["runs"].append(record)
    finally:
        if own_evaluator:
            evaluator.close()
    result["summary"] = summary(result["runs"], result["objectives"])
    for state, entry in result["summary"].items():
        if entry["worse_than_no_motion"]:
            log.warning("warning: %s: the fit is worse than no motion for %s (%.0f evaluations); fit again with a "
                        "larger budget", state, ", ".join(entry["worse_than_no_motion"]), entry["mean_evaluations"])
    atomic_write_json(output, result)
    store.clear()
    return result


def _problem_terms(opt_cls, problem, states, plan: FitPlan) -> dict:
    """Per state: the scalarisation spec and the budget (fairness rules applied)."""
    from .fairness import fair_terms, reference_runs
    from .model import respiration

    out = {}
    for state in states:
        weights, budget = None, plan.budget
        if plan.fair_reference is not None:
            terms = fair_terms(opt_cls, reference_runs(plan.fair_reference, state))
            log.info("%s: %s (from %s)", state, terms.reason, plan.fair_reference)
            weights = terms.weights
            budget = terms.budget if terms.budget is not None else plan.budget
        organs = respiration.RespirationModel.organs  # the objective columns the model declares
        out[state] = {"scalarization": problem.scalarization(opt_cls, organs, weights=weights), "budget": int(budget)}
    return out


def _run_one(key: RunKey, problem, identity: dict, rigid: dict, store: CheckpointStore, *, optimizer, settings, budget,
             runs_total, resume, progress) -> dict:
    """One seeded run, from its checkpoint when resuming; its result record."""
    from .optimizers import Checkpoint, get_optimizer, load_checkpoint
    from .optimizers import resume as resume_run
    from .optimizers import run as run_opt

    ckpt_file = store.state_file(key.slug)
    callbacks = [_Progress(key, runs_total, budget, problem.objective_names, report=progress),
                 Checkpoint(ckpt_file, min_interval_s=CHECKPOINT_INTERVAL_S)]
    if resume and ckpt_file.is_file():
        log.info("%s: resuming from %s", key.slug, ckpt_file)
        res = resume_run(load_checkpoint(ckpt_file), problem, callbacks=callbacks)
    else:
        res = run_opt(get_optimizer(optimizer, **dict(settings or {})), problem, budget=budget, seed=key.seed,
                      callbacks=callbacks)
    return run_record(state=key.state, run=key.run, seed=key.seed, res=res, problem=problem, identity=identity,
                      rigid=rigid,
                      wall=res.timing["total"])  # every session of a resumed run


def resume_fit(output: str | os.PathLike, *, workers=None, progress: Callable[[str], None] | None = None,
               **given) -> dict:
    """Continue the interrupted fit of ``output`` with the options its checkpoints
    recorded. ``given`` options (``bundle``, ``optimizer``, any field of
    :class:`respfit.problem.ProblemOptions` or :class:`FitPlan`) must agree with them;
    the checkpoint store's refusal lists every one that differs."""
    from .problem import ProblemOptions

    header = read_header(output)
    valid = ("bundle", "optimizer") + ProblemOptions.names() + FitPlan.names()
    known_keys("resume_fit", given, valid, what="option")
    problem = {**header["problem"], **{k: v for k, v in given.items() if k in ProblemOptions.names()}}
    plan = {**header["plan"], **{k: v for k, v in given.items() if k in FitPlan.names()}}
    optimizer = given.get("optimizer", header["optimizer"])
    if optimizer == header["optimizer"]:
        from .optimizers import get_optimizer

        optimizer = get_optimizer(optimizer, **header["settings"])
    bundle = given.get("bundle") or (header["bundle"] if Path(header["bundle"]).is_dir()
                                     else header.get("bundle_path", header["bundle"]))  # resumed from elsewhere
    return fit(bundle, output=output, if_exists="resume", workers=workers,
               progress=progress, problem=ProblemOptions.from_mapping(problem, source=f"{output} checkpoints"),
               optimizer=optimizer, plan=FitPlan(**plan))
