"""The study file (TOML): patients, target states, optimisers and their settings,
seeds, budget and stopping, fairness rules; read and checked before any work.

A study file, with every key (see docs/study.md)::

    name = "quick"                 # optional; default: the file's stem
    states = "all"                 # or ["exhale"]: the target states of every patient
    seeds = 3                      # a count (0, 1, 2) or a list [0, 5, 9]
    budget = 2000                  # evaluations per run, an upper bound

    [stopping]                     # optional: settings given to every optimiser whose
    stagnation_generations = 20    # settings table has them (unless its own table sets them)

    [fairness]                     # optional (docs/method.md section 7)
    reference = "adaptive-ea"      # default: the first optimiser with adaptive fitness
    pairing = "same-seed"          # or "first-seed"
    enabled = true                 # false: every optimiser its own fitness and budget

    [problem]                      # optional: respfit.problem.ProblemOptions, e.g.
    alpha = 0.33                   # the diaphragm's weight
    field_of_view = true
    violation_penalty = 0.0
    model_settings = { membership = "hard" }

    [[patients]]
    name = "A"                     # optional; default: case / folder name
    phantom = { case = "A", scale = 0.35, seed = 0 }   # or bundle = "DIR", or labels = [...]
    states = "all"                 # optional: this patient's own target states
    prepare = { target_vertices = 2000 }               # optional: respfit.prepare.PrepareSettings

    [[optimizers]]
    name = "adaptive-ea"
    label = "adaptive-ea-rank"     # optional; default: the name. Names the method in runs,
                                   # tables and figures, so one optimiser can be declared
                                   # several times with different settings
    settings = { population_size = 40, stress_reference = "rank" }
    budget = 2000                  # optional: this optimiser's own budget

    [cluster]                      # optional: an existing Dask cluster, TLS files
    scheduler = "tls://host:8786"
    tls_ca_file = "ca.pem"
    tls_cert = "client.pem"
    tls_key = "client-key.pem"

Paths are relative to the study file's folder. A bad file is one
:class:`~respfit.errors.InputError` naming the file and the key, e.g.
``quick.toml: optimizers[1].settings.population_size: ...`` (list indices from 0);
unknown keys are errors that list the valid ones.

Fairness terms come from each optimiser's class (:mod:`respfit.fairness`): one
declaring ``fair_fitness = "evolved"`` (and neither adaptive nor multi-objective) runs
with the final weights of a reference run, one declaring ``equal_evaluations`` with its
evaluation count as budget.

Pairing rule (fairness): a stochastic optimiser's run with seed s takes its evolved
weights and evaluation count from the reference optimiser's run of the same problem
and seed s ("same-seed"), or from that of the first declared seed ("first-seed"); a
deterministic optimiser runs once per problem (with the first declared seed) and
pairs with the reference run of the first declared seed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._io import read_user_text
from .._validation import boolean, did_you_mean, is_whole_number, whole_number
from ..errors import InputError, RespfitError
from ..problem import ProblemOptions

__all__ = ["PAIRINGS", "ClusterSpec", "MethodSpec", "PatientSpec", "StudySpec", "load_study"]

PAIRINGS = ("same-seed", "first-seed")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

_TOP = ("name", "description", "states", "seeds", "budget", "stopping", "fairness", "problem", "patients",
        "optimizers", "cluster")
_PATIENT = ("name", "phantom", "bundle", "labels", "label_map", "reference", "states", "prepare")
_PHANTOM = ("case", "scale", "seed", "label_noise", "phases")
_OPTIMIZER = ("name", "label", "settings", "budget")
_FAIRNESS = ("reference", "pairing", "enabled")
_CLUSTER = ("scheduler", "tls_ca_file", "tls_cert", "tls_key")


@dataclass(frozen=True)
class PatientSpec:
    """One patient: exactly one of ``phantom`` (make_phantom options), ``bundle`` (a
    prepared bundle folder) or ``labels`` (label files to prepare)."""

    name: str
    phantom: dict | None = None
    bundle: Path | None = None
    labels: tuple[Path, ...] | None = None
    label_map: str | None = None
    reference: str | None = None
    states: tuple[str, ...] | None = None  # None: every target state
    prepare: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"name": self.name, "phantom": self.phantom, "bundle": None if self.bundle is None else str(self.bundle),
                "labels": None if self.labels is None else [str(p) for p in self.labels],
                "label_map": self.label_map, "reference": self.reference,
                "states": None if self.states is None else list(self.states), "prepare": self.prepare}


@dataclass(frozen=True)
class MethodSpec:
    """One method of the study: a registered optimiser (``name``) with the settings
    given (stopping settings merged in), its budget and its fairness terms. ``label``
    names the method in run ids, runs.csv and the report (the name unless the study
    file gives one)."""

    name: str
    settings: dict
    budget: int
    fair_fitness: str          # "evolved": runs with the reference run's final weights (respfit.fairness.FITNESS_TERMS)
    equal_evaluations: bool    # runs with the reference run's evaluation count as budget
    deterministic: bool        # runs once per problem, not once per seed
    adaptive_fitness: bool
    label: str = ""

    def __post_init__(self):
        if not self.label:
            object.__setattr__(self, "label", self.name)

    @property
    def needs_reference(self) -> bool:
        return self.fair_fitness == "evolved" or self.equal_evaluations

    def to_dict(self) -> dict:
        out = {"name": self.name, "settings": self.settings, "budget": self.budget,
               "fair_fitness": self.fair_fitness, "equal_evaluations": self.equal_evaluations,
               "deterministic": self.deterministic}
        if self.label != self.name:  # recorded only when given: a study without labels keeps its digest
            out["label"] = self.label
        return out


@dataclass(frozen=True)
class ClusterSpec:
    scheduler: str | None = None
    tls_ca_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None


@dataclass(frozen=True)
class StudySpec:
    """A checked study file. ``source``: the file it came from."""

    name: str
    source: Path
    description: str
    seeds: tuple[int, ...]
    budget: int
    patients: tuple[PatientSpec, ...]
    optimizers: tuple[MethodSpec, ...]
    reference: str | None      # the label of the method whose runs give the fairness terms
    pairing: str
    problem: ProblemOptions
    cluster: ClusterSpec

    @property
    def deterministic_labels(self) -> list[str]:
        """The methods that run once per problem (their optimiser is deterministic)."""
        return [o.label for o in self.optimizers if o.deterministic]

    def optimizer(self, label: str) -> MethodSpec:
        """The declared method with this label."""
        return next(o for o in self.optimizers if o.label == label)

    def to_dict(self) -> dict:
        """Everything that decides the runs (not the cluster): recorded in study.json.
        The problem options are recorded as ``model`` (its model settings) plus
        ``problem`` (the other options that differ from their defaults), so a study
        with default options keeps its digest."""
        problem = self.problem.to_dict()
        model = problem.pop("model_settings")
        defaults = ProblemOptions().to_dict()
        changed = {k: v for k, v in problem.items() if v != defaults[k]}
        return {"name": self.name, "seeds": list(self.seeds), "budget": self.budget,
                "patients": [p.to_dict() for p in self.patients],
                "optimizers": [o.to_dict() for o in self.optimizers],
                "reference": self.reference, "pairing": self.pairing, "model": model,
                **({"problem": changed} if changed else {})}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


class _StudyFile:
    """A study file's errors: ``file: key.path: message``."""

    def __init__(self, path: Path):
        self.file = path.name

    def name(self, key: str) -> str:
        """``file: key`` (the name a check of :mod:`respfit._validation` reports)."""
        return f"{self.file}: {key}" if key else self.file

    def error(self, key: str, message: str) -> InputError:
        return InputError(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")

    def unknown(self, key: str, table: dict, valid: tuple[str, ...]) -> None:
        """An error at the first key of ``table`` (at ``key``) that is not in ``valid``."""
        for k in table:
            if k not in valid:
                where = f"{key}.{k}" if key else k
                raise self.error(where, f"unknown key{did_you_mean(k, valid)}; valid keys are: {', '.join(valid)}")


def _table(w: _StudyFile, key: str, value, *, optional: bool = True) -> dict:
    if value is None and optional:
        return {}
    if not isinstance(value, dict):
        raise w.error(key, f"expected a table, got {_kind(value)} {value!r}")
    return value


def _kind(value) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(value), type(value).__name__)


def _whole(w: _StudyFile, key: str, value, *, low: int) -> int:
    return whole_number(w.name(key), value, low=low)


def _string(w: _StudyFile, key: str, value, choices=None) -> str:
    if not isinstance(value, str) or not value.strip():
        raise w.error(key, f"expected a non-empty string, got {_kind(value)} {value!r}")
    if choices is not None and value not in choices:
        raise w.error(key, f"got {value!r}; expected one of {', '.join(choices)}")
    return value


def _states(w: _StudyFile, key: str, value) -> tuple[str, ...] | None:
    if value == "all":
        return None
    if isinstance(value, list) and value and all(isinstance(s, str) and s for s in value):
        if len(set(value)) != len(value):
            raise w.error(key, f"a state is given twice: {value}")
        return tuple(value)
    raise w.error(key, f'expected "all" or a non-empty list of state names, got {value!r}')


def _path(w: _StudyFile, key: str, value, base: Path) -> Path:
    text = _string(w, key, value)
    p = Path(os.path.expanduser(text))
    p = p if p.is_absolute() else base / p
    if not p.exists():
        raise w.error(key, f"{p} does not exist")
    return p.resolve()


def _seeds(w: _StudyFile, value) -> tuple[int, ...]:
    if isinstance(value, list):
        if not value:
            raise w.error("seeds", "the list is empty; give seeds as a count (e.g. 15) or a list of seeds")
        out = tuple(_whole(w, f"seeds[{i}]", s, low=0) for i, s in enumerate(value))
        if len(set(out)) != len(out):
            raise w.error("seeds", f"a seed is given twice: {list(out)}")
        return out
    if not is_whole_number(value) or value < 1:
        raise w.error("seeds", f"expected a count >= 1 (seeds 0..count-1) or a list of seeds, got {value!r}")
    return tuple(range(int(value)))


def _patient(w: _StudyFile, i: int, raw, base: Path, states_default) -> PatientSpec:
    key = f"patients[{i}]"
    raw = _table(w, key, raw, optional=False)
    w.unknown(key, raw, _PATIENT)
    sources = [k for k in ("phantom", "bundle", "labels") if k in raw]
    if len(sources) != 1:
        raise w.error(key, "give exactly one of phantom = {case, scale, seed}, bundle = \"DIR\" or "
                           f"labels = [\"state1.nii.gz\", ...]; got {', '.join(sources) or 'none'}")
    phantom = bundle = labels = None
    default_name = None
    if "phantom" in raw:
        from ..phantom import Phantom

        ph = _table(w, f"{key}.phantom", raw["phantom"], optional=False)
        w.unknown(f"{key}.phantom", ph, _PHANTOM)
        phantom = {"case": "A", "scale": 1.0, "seed": 0, **ph}
        try:
            made = Phantom(**phantom)  # validates case, scale, seed, ... (cheap: no voxels)
        except RespfitError as exc:
            raise w.error(f"{key}.phantom", str(exc)) from None
        phantom_states = made.states
        default_name = f"{made.case_name}"
    elif "bundle" in raw:
        bundle = _path(w, f"{key}.bundle", raw["bundle"], base)
        default_name = bundle.name
    else:
        files = raw["labels"]
        if isinstance(files, str):
            files = [files]
        if not isinstance(files, list) or not files:
            raise w.error(f"{key}.labels", f"expected a list of label files (one per state, or one 4D file), got {files!r}")
        labels = tuple(_path(w, f"{key}.labels[{j}]", f, base) for j, f in enumerate(files))
        default_name = labels[0].parent.name
    name = _string(w, f"{key}.name", raw.get("name", default_name))
    if not _NAME.match(name) or "__" in name:
        raise w.error(f"{key}.name", f"{name!r}: use letters, digits, '.', '-' and '_' (not '__'): it names files")
    label_map = raw.get("label_map")
    if label_map is not None:
        if labels is None:
            raise w.error(f"{key}.label_map", "only for labels = [...] (phantoms and bundles know their label map)")
        label_map = _string(w, f"{key}.label_map", label_map)
        if not label_map.isidentifier():  # a file, relative to the study file
            label_map = str(_path(w, f"{key}.label_map", label_map, base))
    reference = raw.get("reference")
    if reference is not None:
        if labels is None:
            raise w.error(f"{key}.reference", "only for labels = [...] (a phantom's or bundle's reference is fixed)")
        reference = _string(w, f"{key}.reference", reference)
    states = _states(w, f"{key}.states", raw["states"]) if "states" in raw else states_default
    prep = _table(w, f"{key}.prepare", raw.get("prepare"))
    if prep:
        if bundle is not None:
            raise w.error(f"{key}.prepare", "a bundle is prepared already; prepare settings are for phantom or labels")
        from dataclasses import fields

        from ..prepare import PrepareSettings

        w.unknown(f"{key}.prepare", prep, tuple(f.name for f in fields(PrepareSettings)))
        try:
            PrepareSettings(**prep).validate()
        except (RespfitError, TypeError, ValueError) as exc:
            raise w.error(f"{key}.prepare", str(exc)) from None
    if states is not None:
        if phantom is not None:
            known, ref = phantom_states, phantom_states[0]
        elif bundle is not None:
            from ..patient import load_patient

            try:
                p = load_patient(bundle, verify_hashes=False)
            except RespfitError as exc:
                raise w.error(f"{key}.bundle", str(exc)) from None
            known, ref = p.states, p.reference
        else:
            known, ref = None, None  # label files: checked when prepared
        for s in states if known is not None else ():
            where = f"{key}.states" if "states" in raw else "states"
            if s not in known:
                raise w.error(where, f"patient {name} has no state {s!r}; its states are {', '.join(known)}")
            if s == ref:
                raise w.error(where, f"{s!r} is patient {name}'s reference state; the targets are the others")
    elif bundle is not None:
        from ..patient import load_patient

        try:
            load_patient(bundle, verify_hashes=False)
        except RespfitError as exc:
            raise w.error(f"{key}.bundle", str(exc)) from None
    return PatientSpec(name=name, phantom=phantom, bundle=bundle, labels=labels, label_map=label_map,
                       reference=reference, states=states, prepare=dict(prep))


def _problem(w: _StudyFile, table: dict) -> ProblemOptions:
    """The ``[problem]`` table: :class:`respfit.problem.ProblemOptions`, field by field."""
    w.unknown("problem", table, ProblemOptions.names())
    for key, value in table.items():  # name the key whose value is refused
        try:
            ProblemOptions(**{key: value})
        except RespfitError as exc:
            raise w.error(f"problem.{key}", str(exc)) from None
    return ProblemOptions(**table)


def _optimizer(w: _StudyFile, i: int, raw, budget: int, stopping: dict, fairness: bool) -> tuple[MethodSpec, set]:
    from ..optimizers import get_optimizer_class
    from ..optimizers.base import Setting

    key = f"optimizers[{i}]"
    raw = _table(w, key, raw, optional=False)
    w.unknown(key, raw, _OPTIMIZER)
    if "name" not in raw:
        raise w.error(f"{key}.name", "missing: give the registered optimiser's name (see `respfit optimizers`)")
    name = _string(w, f"{key}.name", raw["name"])
    try:
        cls = get_optimizer_class(name)
    except RespfitError as exc:
        raise w.error(f"{key}.name", str(exc)) from None
    table: dict[str, Setting] = {s.name: s for s in cls.settings_table}
    valid = ", ".join(table) or "(none)"
    given = _table(w, f"{key}.settings", raw.get("settings"))
    settings: dict[str, Any] = {}
    for k, v in given.items():
        if k not in table:
            raise w.error(f"{key}.settings.{k}", f"{name} has no setting {k!r}{did_you_mean(k, table)}; "
                                                 f"its settings are: {valid}")
        try:
            settings[k] = table[k].check(v, owner=name)
        except RespfitError as exc:
            raise w.error(f"{key}.settings.{k}", str(exc)) from None
    used = set()
    for k, v in stopping.items():
        if k in table:
            used.add(k)
            if k not in settings:
                try:
                    settings[k] = table[k].check(v, owner=name)
                except RespfitError as exc:
                    raise w.error(f"stopping.{k}", f"for {name}: {exc}") from None
    try:
        instance = cls(**settings)
        instance.validated_settings()  # relations between settings
    except RespfitError as exc:
        raise w.error(f"{key}.settings", str(exc)) from None
    label = _string(w, f"{key}.label", raw.get("label", name))
    if not _NAME.match(label) or "__" in label:
        raise w.error(f"{key}.label", f"{label!r}: use letters, digits, '.', '-' and '_' (not '__'): it names files")
    own_budget = _whole(w, f"{key}.budget", raw["budget"], low=1) if "budget" in raw else budget
    from ..fairness import declared_terms

    fair, equal = declared_terms(cls)  # the class's declarations, as respfit.fairness.fair_terms reads them
    if not fairness and fair != "own":
        fair, equal = "plain", False
    spec = MethodSpec(name=name, label=label, settings=settings, budget=own_budget, fair_fitness=fair,
                         equal_evaluations=equal, deterministic=bool(instance.is_deterministic()),
                         adaptive_fitness=bool(cls.adaptive_fitness))
    return spec, used


def load_study(path: str | os.PathLike) -> StudySpec:
    """Read and check a study file; :class:`InputError` naming the file and key."""
    path = Path(path)
    w = _StudyFile(path)
    text = read_user_text(path, what="study file", hint="give a study file (TOML), e.g. pipelines/quick.toml")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path.name}: is not valid TOML ({exc})") from None
    base = path.resolve().parent
    w.unknown("", raw, _TOP)
    for key in ("patients", "optimizers"):
        if key not in raw:
            raise w.error(key, f"missing: declare at least one [[{key}]] table")
        if not isinstance(raw[key], list) or not raw[key]:
            raise w.error(key, f"expected one or more [[{key}]] tables, got {raw[key]!r}")
    name = _string(w, "name", raw.get("name", path.stem))
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise w.error("description", f"expected a string, got {description!r}")
    seeds = _seeds(w, raw.get("seeds", 1))
    if "budget" not in raw:
        raise w.error("budget", "missing: give the evaluations each run may use, e.g. budget = 20000")
    budget = _whole(w, "budget", raw["budget"], low=1)
    states = _states(w, "states", raw.get("states", "all"))
    stopping = _table(w, "stopping", raw.get("stopping"))
    problem = _problem(w, _table(w, "problem", raw.get("problem")))
    patients = tuple(_patient(w, i, p, base, states) for i, p in enumerate(raw["patients"]))
    names = [p.name for p in patients]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise w.error(f"patients[{i}].name", f"{n!r} is used by patients[{names.index(n)}] too; give each patient its own name")
    fairness = _table(w, "fairness", raw.get("fairness"))
    w.unknown("fairness", fairness, _FAIRNESS)
    enabled = boolean(w.name("fairness.enabled"), fairness.get("enabled", True))
    optimizers, used = [], set()
    for i, o in enumerate(raw["optimizers"]):
        spec, u = _optimizer(w, i, o, budget, stopping, enabled)
        labels = [x.label for x in optimizers]
        if spec.label in labels:
            where = f"optimizers[{i}].label" if isinstance(o, dict) and "label" in o else f"optimizers[{i}].name"
            raise w.error(where, f"{spec.label!r} is declared twice (optimizers[{labels.index(spec.label)}] too); "
                                 "give each declaration of one optimiser its own label = \"...\"")
        optimizers.append(spec)
        used |= u
    for k in stopping:
        if k not in used:
            raise w.error(f"stopping.{k}", f"no declared optimiser has a setting {k!r}; the stopping settings "
                                           "are given to every optimiser whose settings table has them")
    pairing = _string(w, "fairness.pairing", fairness.get("pairing", "same-seed"), PAIRINGS)
    reference = fairness.get("reference")
    if reference is not None:
        reference = _string(w, "fairness.reference", reference)
        if reference not in [o.label for o in optimizers]:
            raise w.error("fairness.reference", f"{reference!r} is not a declared method; declared: "
                                                f"{', '.join(o.label for o in optimizers)}")
        if not next(o for o in optimizers if o.label == reference).adaptive_fitness:
            raise w.error("fairness.reference", f"{reference} has no adaptive fitness; the evolved weights come "
                                                "from an optimiser whose class declares adaptive_fitness")
    else:
        reference = next((o.label for o in optimizers if o.adaptive_fitness), None)
    for i, o in enumerate(optimizers):
        if o.needs_reference and reference is None:
            raise w.error(f"optimizers[{i}]", f"{o.label} takes its weights or budget from an adaptive run "
                                              "(docs/method.md section 7), but no declared optimiser has adaptive "
                                              "fitness; declare one (e.g. adaptive-ea), or set [fairness] "
                                              "enabled = false")
    cluster = _table(w, "cluster", raw.get("cluster"))
    w.unknown("cluster", cluster, _CLUSTER)
    cspec = ClusterSpec(
        scheduler=_string(w, "cluster.scheduler", cluster["scheduler"]) if "scheduler" in cluster else None,
        **{k: _path(w, f"cluster.{k}", cluster[k], base) for k in _CLUSTER[1:] if k in cluster})
    return StudySpec(name=name, source=path.resolve(), description=description, seeds=seeds, budget=budget,
                     patients=patients, optimizers=tuple(optimizers), reference=reference, pairing=pairing,
                     problem=problem, cluster=cspec)

