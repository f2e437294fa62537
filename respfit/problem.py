"""The fitting problem: one patient bundle, one target breathing state.

:class:`ProblemOptions` holds everything a user chooses about a problem besides the
bundle and the state (the weighting, the model's settings, the parameter ranges, the
metric's quadrature rule, the field-of-view rule, the violation penalty): one frozen
value that ``fit``, the command line and study files build the same way. A
:class:`ProblemSpec` is what defines a problem: the bundle (path and the sha256 of its
manifest), the target state, the options and the scalarisation it is run with (how
the per-organ errors become one fitness, docs/method.md section 5). It is a plain,
JSON-serialisable value: every fit result records it whole (``spec.to_dict()``), and
``show``, ``evaluate`` and the study's workers rebuild the identical problem from it
(:func:`build_problem`).

A :class:`RespirationProblem` is the objective every optimiser sees (the protocol of
:mod:`respfit.optimizers.driver`): ``bounds`` ``(15, 2)`` (the model's parameter
ranges, in their units), ``evaluate(X)`` ``(n, 15) -> (n, k)`` per-organ E_RMS (mm),
one column per name of ``objective_names`` (the organs the model declares, in its
order: :data:`respfit.model.respiration.ORGANS`), ``n_objectives = k``,
``scalarization`` and ``name``.

Everything that depends only on the patient and the target is built once: the
respiration model (:class:`respfit.model.RespirationModel`) and, per organ, the
metric of the simulated surface against the target surface
(:class:`respfit.metrics.SurfaceMetric`). How a batch is spread over processes is
not the problem's business: ``evaluate`` hands it to the ``evaluator`` it was given
(:mod:`respfit.parallel`: a process pool or any executor; without one, in this
process); every candidate is computed independently, so the result is
bit-identical whichever evaluator runs it.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import json
import threading
from dataclasses import dataclass, field, fields

import numpy as np

from ._validation import boolean, choice, known_keys, number
from .errors import BundleError, InputError, SettingsError
from .field_of_view import FieldOfView
from .metrics import SurfaceMetric
from .model.violations import link_residuals, link_violations, rms_mm
from .optimizers.fitness import DEFAULT_ALPHA, AdaptiveWeightedSum
from .optimizers.scalarization import (alpha_weights, make_scalarization, scalarization_record, scalarization_spec,
                                       weights_by_name)
from .organs import ALPHA_ORGAN, DEFORMED
from .patient import Patient

SPEC_FORMAT = "respfit-problem/1"


@dataclass(frozen=True)
class ProblemOptions:
    """Everything that defines a fitting problem besides the bundle and the target
    state: one frozen, checked, serialisable value, the same for ``fit``, the command
    line (one flag per field), a study file's ``[problem]`` table and every record.

    alpha : the plain (and, for an adaptive optimiser, the initial) weight of the
      diaphragm's E_RMS; the liver's is ``1 - alpha`` (docs/method.md section 5; 0.33).
    adaptive_rule : the adaptive weighting, ``"inverse"`` (the source's w = alpha / E*)
      or ``"proportional"`` (w = alpha E*).
    weights : fixed weights by organ (or in objective order) for an optimiser without
      adaptive fitness (None: the plain weights of ``alpha``).
    model_settings : settings of the respiration model
      (:class:`respfit.model.respiration.ModelSettings`: membership, ramp_mm, the solver's).
    ranges : parameter range overrides ``{name: (low, high)}`` (None: the defaults).
    metric_rule : the quadrature rule of E_RMS (None: the metric's default).
    field_of_view : apply the field-of-view rule (docs/method.md section 4): where the
      target organ touches its image's border, the part of the simulated surface beyond
      it is left out of E_RMS (:mod:`respfit.field_of_view`).
    violation_penalty : lambda >= 0; each organ's objective becomes E_RMS + lambda * (the
      RMS, mm, of that organ's link violations: :mod:`respfit.model.violations`), so a
      fit prefers shapes the model's own material limits allow (0: the source's E_RMS).
    """

    alpha: float = DEFAULT_ALPHA
    adaptive_rule: str = "inverse"
    weights: dict | None = None
    model_settings: dict = field(default_factory=dict)
    ranges: dict | None = None
    metric_rule: str | None = None
    field_of_view: bool = True
    violation_penalty: float = 0.0

    def __post_init__(self):
        from .model.parameters import ParameterSpace
        from .model.respiration import ModelSettings
        from .quadrature import RULES

        set_ = functools.partial(object.__setattr__, self)
        set_("alpha", number("alpha", self.alpha, low=0.0, high=1.0, meaning=f"the {ALPHA_ORGAN}'s weight",
                             error=SettingsError))
        choice("adaptive weighting rule", self.adaptive_rule, AdaptiveWeightedSum.RULES, error=SettingsError)
        if self.weights is not None:
            set_("weights", weights_by_name(self.weights, DEFORMED))
        ModelSettings.from_mapping(self.model_settings)
        set_("model_settings", dict(self.model_settings or {}))
        if self.ranges is not None:
            if not isinstance(self.ranges, dict):
                raise SettingsError(f"ranges: expected a mapping of parameter name -> (low, high), got {self.ranges!r}")
            ranges = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in self.ranges.items()}
            ParameterSpace(ranges)
            set_("ranges", ranges)
        if self.metric_rule is not None:
            choice("metric rule", self.metric_rule, tuple(RULES), error=SettingsError)
        boolean("field_of_view", self.field_of_view, error=SettingsError)
        set_("violation_penalty", number("violation_penalty", self.violation_penalty, low=0.0,
                                         meaning="mm of objective per mm of link violation", error=SettingsError))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The field names: the keys of :meth:`to_dict` and of a study file's ``[problem]`` table."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict:
        """The JSON form (ranges as [low, high] lists)."""
        out = {f: getattr(self, f) for f in self.names()}
        out["model_settings"] = dict(self.model_settings)
        out["weights"] = None if self.weights is None else dict(self.weights)
        if self.ranges is not None:
            out["ranges"] = {k: [float(x) for x in v] for k, v in self.ranges.items()}
        return out

    @classmethod
    def from_mapping(cls, data, *, source: str = "problem options") -> "ProblemOptions":
        """From a mapping of field names (a study file's ``[problem]`` table, a checkpoint
        header, a spec): an unknown key names the closest valid one; a bad value names
        ``source`` and the key."""
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a table of problem options, got {type(data).__name__}")
        known_keys(source, data, cls.names(), what="option")
        try:
            return cls(**data)
        except (SettingsError, InputError) as exc:
            raise InputError(f"{source}: {exc}") from None

    def scalarization(self, optimizer_cls, objective_names=DEFORMED, *, weights=None) -> dict:
        """The scalarisation spec an optimiser class is run with on these options
        (:func:`respfit.optimizers.scalarization.scalarization_spec`); ``weights``
        (the comparison's fairness rule) replace :attr:`weights` when given."""
        return scalarization_spec(optimizer_cls, objective_names, alpha_name=ALPHA_ORGAN, alpha=self.alpha,
                                  weights=self.weights if weights is None else weights,
                                  adaptive_rule=self.adaptive_rule)

    def plain_scalarization(self, objective_names=DEFORMED) -> dict:
        """The plain fitness ``alpha E_d + (1 - alpha) E_l`` as a scalarisation spec."""
        return {"kind": "weighted-sum", "weights": alpha_weights(self.alpha, objective_names, ALPHA_ORGAN)}


@dataclass(frozen=True)
class ProblemSpec:
    """What defines a fitting problem: a plain, serialisable value.

    bundle : path of the patient bundle. state : the target state. options : the
    :class:`ProblemOptions`. scalarization : the weighting it is run with,
    ``{"kind": "weighted-sum", "weights": {organ: w}}`` or ``{"kind": "adaptive",
    "base_weights": {organ: w}, "rule": "inverse" | "proportional"}`` (docs/method.md
    section 5; None: the plain weights of ``options.alpha``).
    bundle_manifest_sha256 : the sha256 of the bundle's manifest when the spec was made
    ("" before a bundle was read); a rebuild refuses a bundle whose manifest changed.
    objectives : the organs whose E_RMS are the objective columns, in order (the
    model's declaration; empty: the model's).

    Its JSON form (:meth:`to_dict`, recorded whole in every fit result) is flat: the
    options' fields beside bundle, state, scalarization, manifest and objectives.
    """

    bundle: str
    state: str
    options: ProblemOptions = field(default_factory=ProblemOptions)
    scalarization: dict | None = None
    bundle_manifest_sha256: str = ""
    objectives: tuple = ()

    def to_dict(self) -> dict:
        """The JSON form recorded in results."""
        return {"format": SPEC_FORMAT, "bundle": self.bundle, "state": self.state,
                "bundle_manifest_sha256": self.bundle_manifest_sha256, "objectives": list(self.objectives),
                **self.options.to_dict(), "scalarization": self.scalarization}

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "problem") -> "ProblemSpec":
        """The spec a result recorded (``to_dict()``); an error names ``source`` and the key."""
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a problem spec (a JSON object), got {type(data).__name__}")
        data = dict(data)
        fmt = data.pop("format", SPEC_FORMAT)
        if fmt != SPEC_FORMAT:
            raise InputError(f"{source}: problem spec format {fmt!r}; this respfit reads {SPEC_FORMAT!r}")
        own = ("bundle", "state", "scalarization", "bundle_manifest_sha256", "objectives")
        known_keys(source, data, own + ProblemOptions.names(), what="problem spec key")
        for key in ("bundle", "state"):
            if not isinstance(data.get(key), str):
                raise InputError(f"{source}: {key}: expected a string, got {data.get(key)!r}")
        options = ProblemOptions.from_mapping({k: data[k] for k in ProblemOptions.names() if k in data}, source=source)
        return cls(bundle=data["bundle"], state=data["state"], options=options,
                   scalarization=data.get("scalarization"),
                   bundle_manifest_sha256=str(data.get("bundle_manifest_sha256") or ""),
                   objectives=tuple(data.get("objectives") or ()))

    @functools.cached_property
    def key(self) -> str:
        """A short hash of the spec: equal specs give the same problem (worker caches).
        Computed once and pickled with the spec, not per worker task."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:20]


class RespirationProblem:
    """Per-organ errors of the respiration model against one target state.

    patient : a loaded bundle (:func:`respfit.load_patient`). state : a non-reference
    state of it. options : :class:`ProblemOptions` (default: the source's problem).
    scalarization : a scalarisation spec (see :class:`ProblemSpec`; default the plain
    fitness of ``options.alpha``). evaluator : how :meth:`evaluate` runs a batch
    (:mod:`respfit.parallel`; default in this process).
    """

    def __init__(self, patient, state: str, *, options: ProblemOptions | None = None,
                 scalarization: dict | None = None, evaluator=None):
        if not isinstance(patient, Patient):
            raise InputError(f"patient: expected a loaded bundle (respfit.load_patient(path)), got {type(patient).__name__}")
        options = ProblemOptions() if options is None else options
        if not isinstance(options, ProblemOptions):
            raise InputError(f"options: expected a respfit.problem.ProblemOptions, got {type(options).__name__}")
        patient.check_target_state(state)
        if evaluator is not None and not callable(evaluator):
            raise InputError(f"evaluator: expected a respfit.parallel evaluator, got {type(evaluator).__name__}")
        self.patient = patient
        self.state = state
        self.options = options
        core = _core(patient, state, options)  # built once per process for the same problem
        self.space, self.model, self.targets = core.space, core.model, core.targets
        #: per organ, the target's field of view (None: the organ touches no image border,
        #: or the rule is off)
        self.fields_of_view, self.metrics = core.fields_of_view, core.metrics
        self._core = core
        #: the organs whose E_RMS are the objective columns, in the model's order
        self.objective_names = tuple(self.model.organs)
        self.n_objectives = len(self.objective_names)
        given = scalarization if scalarization is not None else options.plain_scalarization(self.objective_names)
        self.scalarization = make_scalarization(given, self.objective_names)
        self.spec = ProblemSpec(
            bundle=str(patient.path), state=state, options=options,
            scalarization=scalarization_record(given, self.scalarization, self.objective_names),
            bundle_manifest_sha256=patient.manifest_sha256, objectives=self.objective_names)
        self.violation_penalty = options.violation_penalty
        self.bounds = np.asarray(self.space.bounds, dtype=np.float64)
        self.name = f"{patient.path.name}/{state}"
        #: how :meth:`evaluate` runs a batch: None, this process (:meth:`errors_of_rows`)
        self.evaluator = evaluator
        self.evaluations = 0

    # -- one candidate -------------------------------------------------------------

    def errors(self, params) -> np.ndarray:
        """E_RMS (mm) per objective organ, ``(k,)``, for one ``(15,)`` parameter vector
        (plus the violation penalty when the spec sets one)."""
        if self.violation_penalty == 0.0:
            surfaces = self.model.simulate(params)
            return np.array([self.metrics[o].rms(surfaces[o]) for o in self.objective_names])
        sim = self.model.run(np.asarray(params, dtype=np.float64))
        residuals = link_residuals(self.model, params, sim)
        return np.array([self.metrics[o].rms(sim.surfaces[o]) + self.violation_penalty * rms_mm(residuals.get(o))
                         for o in self.objective_names])

    def errors_of_rows(self, X: np.ndarray) -> np.ndarray:
        """``(n, 15)`` checked parameter vectors -> ``(n, k)`` E_RMS (mm), in this process."""
        F = np.empty((len(X), self.n_objectives))
        for i, x in enumerate(X):
            F[i] = self.errors(x)
        return F

    def report(self, params) -> dict:
        """Per organ: E_RMS, mean and Hausdorff (mm) of the simulation, the fraction of
        its surface area the field-of-view rule left out (``fov_excluded_fraction``, 0
        when the target touches no image border), and the simulation's diagnostics
        (counts of fixed, tendon, attached and moved nodes, residual link violation)."""
        params = np.asarray(params, dtype=np.float64)
        sim = self.model.run(params)
        violations = link_violations(self.model, params, sim)
        out = {}
        for organ in self.objective_names:
            e = self.metrics[organ].error(sim.surfaces[organ])
            diagnostics = dict(sim.diagnostics[organ])
            if organ in violations:  # the share of links outside their limits, and by how much
                v = violations[organ]
                diagnostics.update(links=v["links"], violated_fraction=v["violated_fraction"],
                                   max_violation_mm=v["max_mm"], rms_violation_mm=v["rms_mm"])
            out[organ] = {"rms_mm": e.rms, "mean_mm": e.mean, "hausdorff_mm": e.max,
                          "fov_excluded_fraction": e.excluded_fraction, "diagnostics": diagnostics}
        return out

    def identity_report(self) -> dict:
        """The same errors for no motion at all (the reference surfaces against the
        target): the baseline a fit must beat."""
        out = {}
        for organ in self.objective_names:
            e = self.metrics[organ].error(self.model.surfaces[organ].vertices)
            out[organ] = {"rms_mm": e.rms, "mean_mm": e.mean, "hausdorff_mm": e.max,
                          "fov_excluded_fraction": e.excluded_fraction}
        return out

    def error_surfaces(self, params=None) -> dict:
        """Per organ: the simulated surface (:class:`respfit.geometry.Surface`, world mm)
        and each vertex's distance to the target, ``(n,)`` mm (NaN where the
        field-of-view rule leaves the surface out): what an error map shows. ``params=None``: the reference surfaces, no motion (the "before" map)."""
        if params is None:
            vertices = {o: self.model.surfaces[o].vertices for o in self.objective_names}
        else:
            vertices = self.model.simulate(np.asarray(params, dtype=np.float64))
        return {o: (self.model.surfaces[o].with_vertices(vertices[o]), self.metrics[o].vertex_distances(vertices[o]))
                for o in self.objective_names}

    def rigid_translation(self) -> dict:
        """The best rigid translation of each organ (:func:`respfit.baseline.rigid_translation`),
        computed once per problem and kept with it."""
        if self._core.rigid is None:
            from .baseline import rigid_translation

            self._core.rigid = rigid_translation(self)
        return self._core.rigid

    def identity_errors(self) -> np.ndarray:
        """``(k,)`` identity E_RMS (mm), one per objective organ."""
        rep = self.identity_report()
        return np.array([rep[o]["rms_mm"] for o in self.objective_names])

    def with_model_settings(self, overrides: dict) -> "RespirationProblem":
        """This problem with the model's settings ``overrides`` (e.g. ``{"membership":
        "smooth", "ramp_mm": 4.0}``) merged over its own: the same patient, targets,
        metrics, scalarisation and evaluator, the model's patient-only geometry shared
        (a staged fit's stages, :mod:`respfit.optimizers.staged`)."""
        import dataclasses

        from .model.respiration import ModelSettings

        options = dataclasses.replace(self.options, model_settings={**self.options.model_settings, **dict(overrides)})
        variant = object.__new__(type(self))  # not copy.copy: a problem refuses to pickle
        variant.__dict__.update(self.__dict__)
        variant.options = options
        variant.model = self.model.with_settings(ModelSettings.from_mapping(options.model_settings))
        variant.spec = dataclasses.replace(self.spec, options=options)
        variant.evaluations = 0
        return variant

    # -- batches -------------------------------------------------------------------

    def evaluate(self, X) -> np.ndarray:
        """``(n, 15)`` parameter vectors -> ``(n, k)`` E_RMS (mm), one column per organ.

        Every row must be finite and physically valid (an error names the row); values
        outside the search ranges are accepted (the optimisers keep to them). The
        batch is run by :attr:`evaluator` (None: in this process). Counts evaluations
        in :attr:`evaluations`.
        """
        if np.ndim(X) != 2 or np.shape(X)[1] != len(self.bounds):
            raise InputError(f"evaluate: expected an (n, {len(self.bounds)}) array of parameter vectors, "
                             f"got shape {np.shape(X)}")
        X = self.space.validate(X, within_ranges=False)  # every row, before any work
        F = self.errors_of_rows(X) if self.evaluator is None else self.evaluator(self, X)
        self.evaluations += len(X)
        return F

    def __getstate__(self):
        raise TypeError("RespirationProblem is not picklable; rebuild it from its ProblemSpec (problem.spec)")

    def __repr__(self) -> str:
        return f"RespirationProblem({self.name!r}, objectives={list(self.objective_names)})"


@dataclass
class _Core:
    """What a problem builds from the patient, the state and the options alone: the
    parameter space, the respiration model, the targets, their fields of view and
    metrics (read-only once built), and the rigid baseline once computed."""

    space: object
    model: object
    targets: dict
    fields_of_view: dict
    metrics: dict
    rigid: dict | None = None
    #: the key of everything but the model's settings: cores that share it share all
    #: but the model's settings (a staged fit's stages)
    geometry_key: str = ""


#: Problems' cores built in this process, newest last: a study's worker runs many fits
#: of one problem, and a fit's problem is otherwise rebuilt (a second or two) each time.
_CORES: "collections.OrderedDict[str, _Core]" = collections.OrderedDict()
_CORES_LOCK = threading.Lock()
KEEP_CORES = 4


def _core(patient, state: str, options: ProblemOptions) -> _Core:
    """The core of (patient, state, options), built once per process and kept (the
    :data:`KEEP_CORES` newest); the weighting options do not change it."""
    from .model.parameters import DEFAULT_SPACE, ParameterSpace
    from .model.respiration import ModelSettings, RespirationModel

    shaping = {k: v for k, v in options.to_dict().items() if k not in ("alpha", "adaptive_rule", "weights")}
    where = [str(patient.path.resolve()), patient.manifest_sha256, state,
             f"{RespirationModel.__module__}.{RespirationModel.__qualname__}:{id(RespirationModel)}"]
    key = json.dumps(where + [shaping], sort_keys=True)
    geometry_key = json.dumps(where + [{k: v for k, v in shaping.items() if k != "model_settings"}], sort_keys=True)
    with _CORES_LOCK:
        core = _CORES.get(key)
        if core is not None:
            _CORES.move_to_end(key)
            return core
        sibling = next((c for c in reversed(_CORES.values()) if c.geometry_key == geometry_key), None)
        if sibling is not None:  # only the model's settings differ: share the rest
            model = sibling.model.with_settings(ModelSettings.from_mapping(options.model_settings))
            return _keep(key, _Core(sibling.space, model, sibling.targets, sibling.fields_of_view,
                                    sibling.metrics, sibling.rigid, geometry_key))
        space = ParameterSpace(options.ranges) if options.ranges else DEFAULT_SPACE
        model = RespirationModel.from_patient(patient, space=space, **options.model_settings)
        targets = {o: patient.surface(state, o) for o in model.organs}
        fields = {o: FieldOfView.of_target(patient, state, o) if options.field_of_view else None for o in model.organs}
        kw = {} if options.metric_rule is None else {"rule": options.metric_rule}
        metrics = {o: SurfaceMetric(model.surfaces[o].faces, targets[o], field_of_view=fields[o], **kw)
                   for o in model.organs}
        return _keep(key, _Core(space, model, targets, fields, metrics, geometry_key=geometry_key))


def _keep(key: str, core: _Core) -> _Core:
    """Cache ``core`` under ``key`` (the caller holds the lock), the oldest dropped."""
    _CORES[key] = core
    while len(_CORES) > KEEP_CORES:
        _CORES.popitem(last=False)
    return core


def build_problem(spec: ProblemSpec | dict, *, evaluator=None, verify_hashes: bool = False,
                  check_manifest: bool = True) -> RespirationProblem:
    """The problem a :class:`ProblemSpec` (or its ``to_dict()`` form) defines: how
    worker processes, ``show``, ``evaluate`` and studies rebuild it. With
    ``check_manifest`` a bundle whose manifest differs from the recorded one is
    refused (its surfaces are not the ones the spec was fitted on)."""
    from .patient import load_patient

    if isinstance(spec, dict):
        spec = ProblemSpec.from_dict(spec)
    patient = load_patient(spec.bundle, verify_hashes=verify_hashes)
    if check_manifest and spec.bundle_manifest_sha256 and patient.manifest_sha256 != spec.bundle_manifest_sha256:
        raise BundleError(f"bundle {spec.bundle}: its manifest changed since this problem was defined "
                          f"(sha256 {patient.manifest_sha256[:12]}..., recorded {spec.bundle_manifest_sha256[:12]}...); "
                          "the surfaces are not the ones that were fitted")
    problem = RespirationProblem(patient, spec.state, options=spec.options, scalarization=spec.scalarization,
                                 evaluator=evaluator)
    if spec.objectives and tuple(spec.objectives) != problem.objective_names:
        raise InputError(f"problem spec: objectives {list(spec.objectives)}; this respfit's model gives "
                         f"{list(problem.objective_names)}")
    return problem
