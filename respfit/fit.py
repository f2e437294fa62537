"""Fitting a patient: one optimisation per (target state, run), resumable.

:func:`fit` joins a bundle (:mod:`respfit.patient`), the fitting problem
(:mod:`respfit.problem`: the respiration model and the metric), an evaluator
(:mod:`respfit.parallel`) and an optimiser found by name (:mod:`respfit.optimizers`).
Each run is seeded (run r of seed S uses seed S + r) and checkpointed after every
generation (at most every :data:`CHECKPOINT_INTERVAL_S` seconds) in the folder that
:mod:`respfit.checkpoints` keeps; ``resume=True`` skips the runs already finished and
continues an interrupted one from its last checkpoint, ending with exactly the result
an uninterrupted run gives. :func:`resume_fit` continues one from its checkpoints'
options alone.

The scalarisation is chosen by what the optimiser declares
(:func:`respfit.problem.scalarization_spec`); the comparison's fairness rules
(docs/method.md section 7) come from :mod:`respfit.fairness` through
``fair_reference`` (an adaptive optimiser's result file). The result format is
:mod:`respfit.results` (docs/result-format.md).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable, Sequence

from ._validation import whole_number
from ._io import atomic_write_json, check_output
from ._version import __version__
from .checkpoints import CheckpointStore, checkpoint_dir, read_header
from .errors import InputError
from .results import RESULT_FORMAT, progress_text, run_record, summary

log = logging.getLogger("respfit.fit")

__all__ = ["fit", "resume_fit", "DEFAULT_BUDGET", "CHECKPOINT_INTERVAL_S", "checkpoint_dir"]

#: Evaluations a run may use unless told otherwise (100 generations of 200).
DEFAULT_BUDGET = 20_000
#: Checkpoints are written after a generation at most this often (seconds): every
#: generation of a population optimiser (each takes longer), a few per second of the
#: one-evaluation steps of nelder-mead and powell.
CHECKPOINT_INTERVAL_S = 0.25
#: The options a fit's checkpoints record (and --resume alone takes back).
FIT_OPTIONS = ("optimizer", "states", "runs", "seed", "budget", "settings", "weights", "fair_reference",
               "alpha", "model_settings", "adaptive_rule", "field_of_view", "violation_penalty")


@dataclass(frozen=True)
class RunKey:
    state: str
    run: int
    seed: int

    @property
    def slug(self) -> str:
        return f"{self.state}-run{self.run:02d}"


class _Progress:
    """Per-generation progress line: state, run, generation, evaluations, best errors,
    the optimiser's statistics, elapsed and remaining time.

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
        remaining = None if done else self._remaining(now, record)
        left = "done" if done else ("estimating the time left" if remaining is None else f"at most ~{remaining:.0f} s left")
        self.report(f"{self.key.state} run {self.key.run + 1}/{self.runs_total} "
                    f"{progress_text(record, self.names, self.budget)}; {now - self.start:.0f} s elapsed, {left}")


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


def _check_request(bundle, output, *, runs, seed, budget, workers, alpha, progress, model_settings,
                   field_of_view, violation_penalty) -> Path:
    """Argument checks that need no bundle (before anything is read or written)."""
    output = check_output(output, protect=[bundle], what="-o")
    if output.suffix.lower() != ".json":
        raise InputError(f"-o {output}: the result file must end in .json")
    if output.is_dir():
        raise InputError(f"-o {output}: is a folder; give the name of a result file")
    for name, value in (("--runs", runs), ("--budget", budget)):
        whole_number(name, value)
    if workers is not None:
        whole_number("--workers", workers)
    whole_number("--seed", seed, low=0)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (math.isfinite(alpha) and 0 <= alpha <= 1):
        raise InputError(f"alpha: expected a number in [0, 1] (the diaphragm's weight, 0.33 in the source), got {alpha!r}")
    if progress is not None and not callable(progress):
        raise InputError(f"progress: expected a function taking one line of text, got {type(progress).__name__}")
    from .model.respiration import ModelSettings

    ModelSettings.from_mapping(model_settings)
    if not isinstance(field_of_view, bool):
        raise InputError(f"field_of_view: expected True or False, got {field_of_view!r}")
    from .problem import is_violation_penalty

    if not is_violation_penalty(violation_penalty):
        raise InputError(f"--violation-penalty: expected a number >= 0 (mm of objective per mm of link "
                         f"violation), got {violation_penalty!r}")
    return output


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


def fit(bundle: str | os.PathLike, *, optimizer: str = "adaptive-ea", states: Sequence[str] | str | None = None,
        runs: int = 1, seed: int = 0, budget: int = DEFAULT_BUDGET, workers: int | None = None, evaluator=None,
        settings: dict | None = None, weights=None, fair_reference: str | os.PathLike | None = None,
        alpha: float = 0.33, output: str | os.PathLike, resume: bool = False, force: bool = False,
        model_settings: dict | None = None, adaptive_rule: str = "inverse", field_of_view: bool = True,
        violation_penalty: float = 0.0,
        progress: Callable[[str], None] | None = None) -> dict:
    """Fit ``states`` (default every non-reference state) of a bundle; write and
    return the result (the dict written to ``output``, JSON, docs/result-format.md).

    optimizer, settings : a registered optimiser and its settings. runs, seed : run r
    uses seed ``seed + r``. budget : evaluations per run. workers : processes for the
    batch evaluation (default one per usable core); or ``evaluator``, any
    :mod:`respfit.parallel` evaluator (the caller closes it). weights : fixed weights
    by organ (or in objective order) for an optimiser without adaptive fitness.
    fair_reference : an adaptive optimiser's result file: the comparison's fairness
    rules (:func:`respfit.fairness.fair_terms`) give each state's weights and, for an
    optimiser that declares ``equal_evaluations``, its budget. alpha : the plain /
    initial weight of the diaphragm (0.33). adaptive_rule : the adaptive weighting,
    ``"inverse"`` (the source's) or ``"proportional"``. field_of_view : the
    field-of-view rule of the metric (docs/method.md section 4; False turns it off).
    violation_penalty : lambda >= 0 adds lambda times each organ's RMS link violation
    (mm) to its objective (:class:`respfit.problem.ProblemSpec`; 0, the default, is
    the source's E_RMS).
    resume : continue from the
    checkpoints next to ``output``; refused (listing what differs) if they were made
    with other options.
    """
    from .optimizers import get_optimizer, get_optimizer_class
    from .patient import load_patient

    output = _check_request(bundle, output, runs=runs, seed=seed, budget=budget, workers=workers, alpha=alpha,
                            progress=progress, model_settings=model_settings, field_of_view=field_of_view,
                            violation_penalty=violation_penalty)
    if weights is not None and fair_reference is not None:
        raise InputError("weights and fair_reference: give one (fair_reference takes the weights from a result)")
    opt_cls = get_optimizer_class(optimizer)
    full_settings = get_optimizer(optimizer, **dict(settings or {})).validated_settings()  # checked before any work
    patient = load_patient(bundle)
    states = _states(patient, states)
    problems = _problem_terms(opt_cls, patient, states, budget=budget, weights=weights, fair_reference=fair_reference,
                              alpha=alpha, adaptive_rule=adaptive_rule)
    header = {
        "bundle": str(patient.path.resolve()), "bundle_manifest_sha256": patient.manifest_sha256,
        "optimizer": optimizer, "settings": full_settings, "seed": int(seed), "budget": int(budget),
        "runs": int(runs), "states": list(states), "alpha": float(alpha),
        "weights": None if weights is None else (dict(weights) if isinstance(weights, dict) else [float(w) for w in weights]),
        "fair_reference": None if fair_reference is None else str(Path(fair_reference).resolve()),
        "model_settings": dict(model_settings or {}), "adaptive_rule": adaptive_rule,
        "field_of_view": bool(field_of_view), "violation_penalty": float(violation_penalty),
    }
    store = CheckpointStore(output)
    store.open(header, resume=resume, force=force)

    from .parallel import evaluator_for

    own_evaluator = evaluator is None
    evaluator = evaluator_for(workers) if own_evaluator else evaluator
    n_workers = getattr(evaluator, "workers", None)
    log.info("fitting with %s, budget %d evaluations per run, %s worker(s); result -> %s",
             optimizer, budget, n_workers, output)
    result = {
        "format": RESULT_FORMAT, "respfit_version": __version__,
        "bundle": str(patient.path.resolve()), "bundle_manifest_sha256": patient.manifest_sha256,
        "objectives": None,
        "optimizer": {"name": optimizer, "package_version": _package_version(opt_cls), "settings": full_settings,
                      "capabilities": _capabilities(opt_cls)},
        "budget": int(budget), "seed": int(seed), "runs_per_state": int(runs), "workers": n_workers, "runs": [],
    }
    from .warmup import warm_up

    warm_up(patient.path, states[0], model_settings=model_settings,
            problem_options={"field_of_view": field_of_view, "violation_penalty": violation_penalty},
            workers=n_workers, report=progress)
    try:
        for state in states:
            terms = problems[state]
            from .problem import RespirationProblem

            problem = RespirationProblem(patient, state, scalarization=terms["scalarization"], evaluator=evaluator,
                                         model_settings=model_settings, field_of_view=field_of_view,
                                         violation_penalty=violation_penalty)
            result["objectives"] = list(problem.objective_names)
            identity = problem.identity_report()
            for r in range(runs):
                key = RunKey(state, r, int(seed) + r)
                record = store.finished(key.slug) if resume else None
                if record is not None:
                    log.info("%s: finished before, kept", key.slug)
                else:
                    record = _run_one(key, problem, identity, store, optimizer=optimizer, settings=settings,
                                      budget=terms["budget"], runs_total=runs, resume=resume, progress=progress)
                    store.save_finished(key.slug, record)
                result["runs"].append(record)
    finally:
        if own_evaluator:
            evaluator.close()
    result["summary"] = summary(result["runs"], result["objectives"])
    atomic_write_json(output, result)
    store.clear()
    return result


def _problem_terms(opt_cls, patient, states, *, budget, weights, fair_reference, alpha, adaptive_rule) -> dict:
    """Per state: the scalarisation spec and the budget (fairness rules applied)."""
    from .fairness import fair_terms, reference_runs
    from .model import respiration
    from .problem import scalarization_spec

    out = {}
    for state in states:
        w, b = weights, budget
        if fair_reference is not None:
            terms = fair_terms(opt_cls, reference_runs(fair_reference, state))
            log.info("%s: %s (from %s)", state, terms.reason, fair_reference)
            w = terms.weights
            b = terms.budget if terms.budget is not None else budget
        out[state] = {"scalarization": scalarization_spec(opt_cls, respiration.RespirationModel.organs, alpha=alpha, weights=w,
                                                          adaptive_rule=adaptive_rule), "budget": int(b)}
    return out


def _run_one(key: RunKey, problem, identity: dict, store: CheckpointStore, *, optimizer, settings, budget,
             runs_total, resume, progress) -> dict:
    """One seeded run, from its checkpoint when resuming; its result record."""
    from .optimizers import Checkpoint, get_optimizer, load_checkpoint
    from .optimizers import resume as resume_run
    from .optimizers import run as run_opt

    ckpt_file = store.state_file(key.slug)
    callbacks = [_Progress(key, runs_total, budget, problem.objective_names, report=progress),
                 Checkpoint(ckpt_file, min_interval_s=CHECKPOINT_INTERVAL_S)]
    t0 = time.perf_counter()
    if resume and ckpt_file.is_file():
        log.info("%s: resuming from %s", key.slug, ckpt_file)
        res = resume_run(load_checkpoint(ckpt_file), problem, callbacks=callbacks)
    else:
        res = run_opt(get_optimizer(optimizer, **dict(settings or {})), problem, budget=budget, seed=key.seed,
                      callbacks=callbacks)
    return run_record(state=key.state, run=key.run, seed=key.seed, res=res, problem=problem, identity=identity,
                      wall=time.perf_counter() - t0)


def resume_fit(output: str | os.PathLike, *, workers: int | None = None, evaluator=None,
               progress: Callable[[str], None] | None = None, **given) -> dict:
    """Continue the interrupted fit of ``output`` with the options its checkpoints
    recorded. Options in ``given`` (any of :data:`FIT_OPTIONS`) must agree with them;
    the checkpoint store's refusal lists every one that differs."""
    header = read_header(output)
    unknown = sorted(set(given) - set(FIT_OPTIONS) - {"bundle"})
    if unknown:
        raise InputError(f"resume_fit: unknown option(s) {', '.join(unknown)}; valid: {', '.join(FIT_OPTIONS)}")
    options = {k: header[k] for k in FIT_OPTIONS if k in header}
    bundle = given.pop("bundle", None) or header["bundle"]
    return fit(bundle, output=output, resume=True, workers=workers, evaluator=evaluator, progress=progress,
               **{**options, **given})
