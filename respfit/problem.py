"""The fitting problem: one patient bundle, one target breathing state.

A :class:`ProblemSpec` is what defines a problem: the bundle (path and the sha256 of
its manifest), the target state, the model's settings, the parameter ranges, the
metric's quadrature rule and the scalarisation (how the per-organ errors become one
fitness, docs/method.md section 5). It is a plain, JSON-serialisable value: every
fit result records it whole (``spec.to_dict()``), and ``show``, ``evaluate`` and
the study's workers rebuild the identical problem from it (:func:`build_problem`).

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

import functools
import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .errors import BundleError, InputError, SettingsError
from .field_of_view import FieldOfView
from .metrics import SurfaceMetric
from .organs import ALPHA_ORGAN
from .model.violations import link_residuals, link_violations, rms_mm
from .optimizers.fitness import DEFAULT_ALPHA, AdaptiveWeightedSum, WeightedSum
from .patient import Patient

SPEC_FORMAT = "respfit-problem/1"
SCALARIZATION_KINDS = ("weighted-sum", "adaptive")


def alpha_weights(alpha: float, objective_names) -> dict[str, float]:
    """The source's plain weights by organ: ``alpha`` for the diaphragm, ``1 - alpha``
    shared equally by the other organs (for liver and diaphragm: alpha E_d + (1 -
    alpha) E_l, docs/method.md section 5)."""
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.floating)) or not 0.0 <= float(alpha) <= 1.0:
        raise SettingsError(f"alpha: expected a number in [0, 1] (the diaphragm's weight), got {alpha!r}")
    names = list(objective_names)
    if ALPHA_ORGAN not in names:
        raise SettingsError(f"alpha weighs the {ALPHA_ORGAN}'s error, which is not an objective here "
                            f"({', '.join(names)}); give the weights by organ instead")
    rest = (1.0 - float(alpha)) / (len(names) - 1) if len(names) > 1 else 0.0
    return {o: (float(alpha) if o == ALPHA_ORGAN else rest) for o in names}


def weights_by_organ(weights, objective_names, *, what: str = "weights") -> dict[str, float]:
    """``weights`` given as a mapping organ -> weight, or as a sequence in the order of
    ``objective_names``, as a dict in that order (every organ exactly once)."""
    names = list(objective_names)
    if isinstance(weights, dict):
        unknown = sorted(set(weights) - set(names))
        missing = [o for o in names if o not in weights]
        if unknown or missing:
            raise SettingsError(f"{what}: expected one weight per organ ({', '.join(names)}); "
                                + (f"unknown {', '.join(map(str, unknown))}" if unknown else f"missing {', '.join(missing)}"))
        values = [weights[o] for o in names]
    else:
        try:
            values = list(weights)
        except TypeError:
            raise SettingsError(f"{what}: expected a mapping organ -> weight or one number per organ "
                                f"({', '.join(names)}), got {weights!r}") from None
        if len(values) != len(names):
            raise SettingsError(f"{what}: got {len(values)} values; expected {len(names)}, one per organ ({', '.join(names)})")
    out = {}
    for o, v in zip(names, values):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v < 0:
            raise SettingsError(f"{what}: {o}: expected a finite weight >= 0, got {v!r}")
        out[o] = float(v)
    if sum(out.values()) <= 0:
        raise SettingsError(f"{what}: the weights are all zero; at least one organ must count")
    return out


@dataclass(frozen=True)
class ProblemSpec:
    """What defines a fitting problem: a plain, serialisable value.

    bundle : path of the patient bundle. bundle_manifest_sha256 : the sha256 of its
    manifest when the spec was made ("" before a bundle was read); a rebuild refuses a
    bundle whose manifest changed. state : the target state.
    objectives : the organs whose E_RMS are the objective columns, in order (the model's
    declaration; empty: the model's). model_settings : keyword settings of the
    respiration model (:class:`respfit.model.respiration.ModelSettings`).
    ranges : parameter range overrides {name: (low, high)} (None: the defaults).
    metric_rule : the quadrature rule of E_RMS (None: the metric's default).
    field_of_view : apply the field-of-view rule (docs/method.md section 4): where the
    target organ touches its image's border, the part of the simulated surface beyond
    it is left out of E_RMS (:mod:`respfit.field_of_view`). No effect without border
    contact.
    violation_penalty : lambda >= 0; each organ's objective becomes E_RMS + lambda * (the
    RMS, mm, of that organ's link violations: :mod:`respfit.model.violations`), so a fit
    prefers shapes the model's own material limits allow (0: the source's plain E_RMS).
    scalarization : ``{"kind": "weighted-sum", "weights": {organ: w}}`` or ``{"kind":
    "adaptive", "base_weights": {organ: w}, "rule": "inverse" | "proportional"}``
    (docs/method.md section 5); None: the plain weighted sum with alpha 0.33.
    """

    bundle: str
    state: str
    bundle_manifest_sha256: str = ""
    objectives: tuple = ()
    model_settings: dict = field(default_factory=dict)
    ranges: dict | None = None
    metric_rule: str | None = None
    scalarization: dict | None = None
    field_of_view: bool = True
    violation_penalty: float = 0.0

    def to_dict(self) -> dict:
        """The JSON form recorded in results (ranges as [low, high] lists)."""
        d = asdict(self)
        d["objectives"] = list(self.objectives)
        if self.ranges is not None:
            d["ranges"] = {k: [float(v) for v in r] for k, r in self.ranges.items()}
        return {"format": SPEC_FORMAT, **d}

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "problem") -> "ProblemSpec":
        """The spec a result recorded (``to_dict()``); an error names ``source`` and the key."""
        if not isinstance(data, dict):
            raise InputError(f"{source}: expected a problem spec (a JSON object), got {type(data).__name__}")
        data = dict(data)
        fmt = data.pop("format", SPEC_FORMAT)
        if fmt != SPEC_FORMAT:
            raise InputError(f"{source}: problem spec format {fmt!r}; this respfit reads {SPEC_FORMAT!r}")
        names = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(f"{source}: unknown problem spec key(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
        for key in ("bundle", "state"):
            if not isinstance(data.get(key), str):
                raise InputError(f"{source}: {key}: expected a string, got {data.get(key)!r}")
        if data.get("ranges") is not None:
            data["ranges"] = {k: tuple(v) for k, v in data["ranges"].items()}
        penalty = data.get("violation_penalty", 0.0)
        if not is_violation_penalty(penalty):
            raise InputError(f"{source}: violation_penalty: expected a number >= 0, got {penalty!r}")
        if not isinstance(data.get("field_of_view", True), bool):
            raise InputError(f"{source}: field_of_view: expected true or false, got {data['field_of_view']!r}")
        data["objectives"] = tuple(data.get("objectives") or ())
        data["model_settings"] = dict(data.get("model_settings") or {})
        return cls(**data)

    @functools.cached_property
    def key(self) -> str:
        """A short hash of the spec: equal specs give the same problem (worker caches).
        Computed once and pickled with the spec, not per worker task."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:20]


def make_scalarization(spec: dict | None, objective_names):
    """The scalarisation object of a spec's ``scalarization`` entry (see
    :class:`ProblemSpec`), its weights in the order of ``objective_names``."""
    names = list(objective_names)
    if spec is None:
        return WeightedSum(list(alpha_weights(DEFAULT_ALPHA, names).values()))
    if not isinstance(spec, dict) or spec.get("kind") not in SCALARIZATION_KINDS:
        raise SettingsError(f"scalarization: expected {{'kind': one of {', '.join(SCALARIZATION_KINDS)}, ...}}, got {spec!r}")
    if spec["kind"] == "weighted-sum":
        w = weights_by_organ(spec.get("weights"), names, what="scalarization weights")
        return WeightedSum(list(w.values()))
    base = weights_by_organ(spec.get("base_weights"), names, what="scalarization base_weights")
    return AdaptiveWeightedSum(list(base.values()), rule=spec.get("rule", "inverse"))


def scalarization_spec(optimizer_cls, objective_names, *, alpha: float = DEFAULT_ALPHA, weights=None,
                       adaptive_rule: str = "inverse") -> dict:
    """The scalarisation an optimiser is run with, chosen by what it declares.

    An optimiser that declares ``adaptive_fitness`` evolves its weights: the adaptive
    weighting of docs/method.md section 5, from the plain weights of ``alpha``, with
    the source's ``"inverse"`` rule or the ``"proportional"`` setting. Any other
    optimiser gets fixed weights: ``weights`` when given (the evolved weights of an
    adaptive result, the comparison's fairness rule, docs/method.md section 7), else
    the plain fitness ``alpha E_d + (1 - alpha) E_l``. A multi-objective optimiser
    searches the raw errors; the plain fitness only picks its reported compromise.
    """
    names = list(objective_names)
    if getattr(optimizer_cls, "adaptive_fitness", False):
        if weights is not None:
            raise SettingsError(f"weights: {optimizer_cls.name or optimizer_cls.__name__} evolves its own weights "
                                "(it declares adaptive_fitness); fixed weights are for the other optimisers")
        if adaptive_rule not in AdaptiveWeightedSum.RULES:
            raise SettingsError(f"adaptive weighting rule: got {adaptive_rule!r}; expected one of "
                                f"{', '.join(AdaptiveWeightedSum.RULES)}")
        return {"kind": "adaptive", "base_weights": alpha_weights(alpha, names), "rule": adaptive_rule}
    if weights is not None:
        return {"kind": "weighted-sum", "weights": weights_by_organ(weights, names)}
    return {"kind": "weighted-sum", "weights": alpha_weights(alpha, names)}


class RespirationProblem:
    """Per-organ errors of the respiration model against one target state.

    patient : a loaded bundle (:func:`respfit.load_patient`). state : a non-reference
    state of it. scalarization : a scalarisation spec (see :class:`ProblemSpec`;
    default the plain fitness). evaluator : how :meth:`evaluate` runs a batch
    (:mod:`respfit.parallel`; default in this process). model_settings, ranges,
    metric_rule, field_of_view : see :class:`ProblemSpec`.
    """

    def __init__(self, patient, state: str, *, scalarization: dict | None = None, evaluator=None,
                 model_settings: dict | None = None, ranges: dict | None = None, metric_rule: str | None = None,
                 field_of_view: bool = True, violation_penalty: float = 0.0):
        from .model.parameters import DEFAULT_SPACE, ParameterSpace
        from .model.respiration import ModelSettings, RespirationModel

        if not isinstance(patient, Patient):
            raise InputError(f"patient: expected a loaded bundle (respfit.load_patient(path)), got {type(patient).__name__}")
        ModelSettings.from_mapping(model_settings)
        patient.check_target_state(state)
        if not is_violation_penalty(violation_penalty):
            raise SettingsError(f"violation_penalty: expected a number >= 0 (mm of objective per mm of link "
                                f"violation), got {violation_penalty!r}")
        if not isinstance(field_of_view, bool):
            raise InputError(f"field_of_view: expected True or False, got {field_of_view!r}")
        if evaluator is not None and not callable(evaluator):
            raise InputError(f"evaluator: expected a respfit.parallel evaluator, got {type(evaluator).__name__}")
        self.patient = patient
        self.state = state
        self.space = ParameterSpace(ranges) if ranges else DEFAULT_SPACE
        self.model = RespirationModel.from_patient(patient, space=self.space, **dict(model_settings or {}))
        #: the organs whose E_RMS are the objective columns, in the model's order
        self.objective_names = tuple(self.model.organs)
        self.n_objectives = len(self.objective_names)
        self.scalarization = make_scalarization(scalarization, self.objective_names)
        self.spec = ProblemSpec(
            bundle=str(patient.path), state=state, bundle_manifest_sha256=patient.manifest_sha256,
            objectives=self.objective_names, model_settings=dict(model_settings or {}),
            ranges=None if ranges is None else {k: tuple(v) for k, v in dict(ranges).items()},
            metric_rule=metric_rule, scalarization=_scalarization_record(scalarization, self.scalarization,
                                                                         self.objective_names),
            field_of_view=field_of_view, violation_penalty=float(violation_penalty))
        self.violation_penalty = float(violation_penalty)
        kw = {} if metric_rule is None else {"rule": metric_rule}
        self.targets = {o: patient.surface(state, o) for o in self.objective_names}
        #: per organ, the target's field of view (None: the organ touches no image border,
        #: or the rule is off)
        self.fields_of_view = {o: FieldOfView.of_target(patient, state, o) if field_of_view else None
                               for o in self.objective_names}
        self.metrics = {o: SurfaceMetric(self.model.surfaces[o].faces, self.targets[o],
                                         field_of_view=self.fields_of_view[o], **kw)
                        for o in self.objective_names}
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

    def identity_errors(self) -> np.ndarray:
        """``(k,)`` identity E_RMS (mm), one per objective organ."""
        rep = self.identity_report()
        return np.array([rep[o]["rms_mm"] for o in self.objective_names])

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


def is_violation_penalty(value) -> bool:
    """Whether ``value`` is a valid violation penalty lambda: a finite number >= 0."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value) and value >= 0


def _scalarization_record(given: dict | None, scal, names) -> dict:
    """The scalarisation entry a spec records: what was given, or the default made explicit."""
    if given is not None and given.get("kind") == "adaptive":
        return {"kind": "adaptive", "base_weights": dict(zip(names, map(float, scal.base_weights))), "rule": scal.rule}
    return {"kind": "weighted-sum", "weights": dict(zip(names, map(float, scal.weights)))}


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
    problem = RespirationProblem(patient, spec.state, scalarization=spec.scalarization, evaluator=evaluator,
                                 model_settings=spec.model_settings, ranges=spec.ranges, metric_rule=spec.metric_rule,
                                 field_of_view=spec.field_of_view, violation_penalty=spec.violation_penalty)
    if spec.objectives and tuple(spec.objectives) != problem.objective_names:
        raise InputError(f"problem spec: objectives {list(spec.objectives)}; this respfit's model gives "
                         f"{list(problem.objective_names)}")
    return problem
