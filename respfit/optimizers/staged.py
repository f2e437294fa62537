"""The staged fit: CMA-ES through a continuation from smooth to hard membership.

The hard tendon, rib and attachment sets make the respiration model's fitness
piecewise constant in six of its parameters (docs/method.md section 3, "Where the
fitness is piecewise"); the smooth membership setting ramps each set in over
``ramp_mm``. A staged fit searches the smooth landscapes first, with ramps that narrow
as the search closes in, and ends on the problem's own model:

1. one *smooth* stage per ramp of ``ramps`` (mm, widest first): the model's
   membership is ``smooth`` with that ramp;
2. the *own* stage: the problem's own model settings (the hard sets by default);
3. optionally a *polish*: a new CMA-ES of step ``polish_sigma`` from the best point,
   on the problem's own model;
4. then, while budget remains and ``restarts`` allow, the whole plan again from a new
   random point with the population multiplied by ``incpopsize`` (IPOP).

Every stage is pycma's CMA-ES (:class:`respfit.optimizers.cmaes.CMARun`). A stage
ends when pycma's own termination criteria fire, when its best fitness has improved
by less than ``stall_tol`` in ``stall_generations`` generations, or (smooth stages)
when it has used ``stage_budget`` of the run's budget. The next stage goes on with
the same distribution (``carry="state"``: mean, step size and covariance) or starts a
new one from the best point with step ``carry_sigma`` (``carry="restart"``). The
previous stage's best point is evaluated again in the first batch of each stage (one
extra row), so the own stage starts no worse than the smooth optimum scored on the
problem's own model.

The model settings of each batch reach the objective through
:meth:`~respfit.optimizers.base.Optimizer.model_overrides`: the driver evaluates the
batch on ``objective.with_model_settings(overrides)``. The best candidate the run
reports is the best evaluated on the problem's own model (before any such
evaluation, the current smooth stage's best). Each generation's ``info`` records its
stage (index, kind, ramp, restart, and why a stage ended), so a result says what ran,
stage by stage (:func:`stage_summary`).

``parametrization="normal-angles"`` searches the tendon plane's normal as two angles
instead of its three components (whose common scale does not change the model):
``n = (cos theta, sin theta cos phi, sin theta sin phi)``, theta in [0, pi] from the
x axis, phi in [-pi, pi], so the near-vertical normals of a diaphragm's dome lie far
from the chart's poles. It needs the 15 respiration parameters.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import SettingsError
from .base import Optimizer, Setting
from .cmaes import CMARun, default_population

__all__ = ["StagedCMA", "parse_ramps", "stage_summary", "NormalAngles"]

KINDS = ("smooth", "own", "polish")


def parse_ramps(text: str) -> tuple[float, ...]:
    """``"8,2"`` -> ``(8.0, 2.0)``: the smooth stages' ramps in mm, in order; ``""`` or
    ``"none"``: no smooth stage. SettingsError for anything but positive numbers."""
    text = str(text).strip()
    if text in ("", "none"):
        return ()
    out = []
    for part in text.split(","):
        try:
            v = float(part)
        except ValueError:
            raise SettingsError(f"ramps: {part.strip()!r} in {text!r} is not a number; give ramp widths in mm, "
                                "widest first, e.g. \"8,2\", or \"none\"") from None
        if not (math.isfinite(v) and v > 0):
            raise SettingsError(f"ramps: {v!r} in {text!r}: a ramp width must be a number > 0 (mm)")
        out.append(v)
    return tuple(out)


class NormalAngles:
    """The unit cube of 15 parameters with the plane normal's three components
    (``plane_a``, ``plane_b``, ``plane_c``) replaced by two angles: a 14-dimensional
    cube ``z`` and its maps to and from the 15-dimensional ``u``.

    bounds : ``(15, 2)`` the problem's bounds (the normal's unit vector is mapped
    through them and clipped to them)."""

    def __init__(self, bounds: np.ndarray):
        from ..model.parameters import INDEX, N_PARAMETERS

        if bounds.shape[0] != N_PARAMETERS:
            raise SettingsError(f"parametrization 'normal-angles' is for the {N_PARAMETERS} respiration parameters; "
                                f"this objective has {bounds.shape[0]} dimensions")
        self.abc = np.array([INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]])
        self.rest = np.array([i for i in range(N_PARAMETERS) if i not in set(self.abc.tolist())])
        self.lower = bounds[self.abc, 0]
        self.span = bounds[self.abc, 1] - bounds[self.abc, 0]
        self.dim = N_PARAMETERS - 1

    def to_u(self, Z: np.ndarray) -> np.ndarray:
        """``(m, 14)`` -> ``(m, 15)``: the angles (first two columns of ``z``) become a
        unit normal, mapped to the cube; the other 12 pass through."""
        Z = np.atleast_2d(Z)
        theta, phi = math.pi * Z[:, 0], math.pi * (2.0 * Z[:, 1] - 1.0)
        n = np.stack([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)
        U = np.empty((Z.shape[0], self.dim + 1))
        U[:, self.abc] = np.clip((n - self.lower) / self.span, 0.0, 1.0)
        U[:, self.rest] = Z[:, 2:]
        return U

    def to_z(self, U: np.ndarray) -> np.ndarray:
        """``(m, 15)`` -> ``(m, 14)``; a zero normal maps to +z."""
        U = np.atleast_2d(U)
        n = self.lower + U[:, self.abc] * self.span
        norm = np.linalg.norm(n, axis=1)
        n = np.where(norm[:, None] > 1e-12, n / np.where(norm > 1e-12, norm, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
        theta = np.arccos(np.clip(n[:, 0], -1.0, 1.0))
        phi = np.arctan2(n[:, 2], n[:, 1])
        Z = np.empty((U.shape[0], self.dim))
        Z[:, 0] = theta / math.pi
        Z[:, 1] = (phi / math.pi + 1.0) / 2.0
        Z[:, 2:] = U[:, self.rest]
        return np.clip(Z, 0.0, 1.0)


class _Cube:
    """The identity parametrization."""

    def __init__(self, dim: int):
        self.dim = dim

    def to_u(self, Z):
        return np.atleast_2d(Z)

    def to_z(self, U):
        return np.atleast_2d(U)


class StagedCMA(Optimizer):
    """CMA-ES in stages: smooth membership with narrowing ramps, then the problem's
    own model, optionally a polish, with IPOP restarts of the whole plan (module
    docstring)."""

    name = "staged-cma"
    summary = ("CMA-ES (pycma) through a continuation from smooth to the problem's own membership, "
               "with an optional polish and IPOP restarts, on fixed weights")
    batch = True
    deterministic = False
    multi_objective = False
    adaptive_fitness = False
    fair_fitness = "evolved"
    equal_evaluations = False
    settings_table = (
        Setting("population_size", int, None,
                "lambda of the first plan; none: pycma's 4 + 3 ln(d) (12 for 15 dimensions)", low=2, optional=True),
        Setting("sigma0", float, 0.25, "initial step size of each plan, as a fraction of each parameter's range",
                low=0.0, high=1.0, low_open=True),
        Setting("ramps", str, "8,2",
                "smooth stages' ramp widths (mm), widest first, before the problem's own model; none: no smooth stage"),
        Setting("stage_budget", float, 0.25,
                "at most this share of the run's budget per smooth stage", low=0.0, high=1.0, low_open=True),
        Setting("stall_generations", int, 20,
                "a stage ends when its best fitness improved by less than stall_tol in this many generations",
                low=1),
        Setting("stall_tol", float, 0.005, "improvement that counts against stalling (fitness units: mm of E_RMS)",
                low=0.0),
        Setting("carry", str, "state",
                "what the next stage keeps: state = pycma's distribution (mean, step, covariance); restart = a "
                "new distribution at the best point with step carry_sigma",
                choices=("state", "restart")),
        Setting("carry_sigma", float, 0.05, "carry=restart: the new stage's step size (fraction of the ranges)",
                low=0.0, high=1.0, low_open=True),
        Setting("polish_sigma", float, None,
                "after the own stage, a CMA-ES of this step from the best point on the own model; none: no polish",
                low=0.0, high=1.0, low_open=True, optional=True),
        Setting("restarts", int, 9, "restarts of the whole plan (IPOP) once it has ended; 0: stop then", low=0),
        Setting("incpopsize", float, 2.0, "factor on the population per restart", low=1.0),
        Setting("parametrization", str, "cube",
                "cube = the 15 parameters' unit cube; normal-angles = the plane normal as two angles (14 dimensions)",
                choices=("cube", "normal-angles")),
    )

    # -- life cycle -------------------------------------------------------------

    def _setup(self) -> None:
        s = self.settings
        self._ramps = parse_ramps(s["ramps"])
        self._chart = NormalAngles(self.bounds) if s["parametrization"] == "normal-angles" else _Cube(self.dim)
        self._popsize0 = s["population_size"] or default_population(self._chart.dim)
        self._restart = 0
        self._stage_count = 0          # stages begun, over all plans
        self._own = None               # (u, F, fitness) of the best on the own model
        self._carry_z = None           # best point of the last stage (z), evaluated again next stage
        self._last_end = None          # why the previous stage ended (recorded once)
        self._begin_plan()

    def _check_settings(self, values: dict) -> None:
        parse_ramps(values["ramps"])

    def _begin_plan(self) -> None:
        popsize = int(round(self._popsize0 * self.settings["incpopsize"] ** self._restart))
        mean = self.rng.random(self._chart.dim)
        self._plan = [("smooth", r) for r in self._ramps] + [("own", None)]
        if self.settings["polish_sigma"] is not None:
            self._plan.append(("polish", None))
        self._index = 0
        self._cma = CMARun(mean, self.settings["sigma0"], popsize=popsize, rng=self.rng)
        self._begin_stage(carry=None)

    def _begin_stage(self, carry) -> None:
        self._stage_count += 1
        self._stage_evals = 0
        self._stage_best = math.inf
        self._stage_best_z = None
        self._stall_ref = math.inf
        self._stall_count = 0
        self._carry_z = carry
        self._fresh = True  # the best tracker is reset at this stage's first ask

    @property
    def _kind(self) -> str:
        return self._plan[self._index][0]

    def model_overrides(self) -> dict | None:
        """The model settings of the current stage: smooth membership with the stage's
        ramp, or None (the problem's own) for the own stage and the polish."""
        kind, ramp = self._plan[self._index]
        return {"membership": "smooth", "ramp_mm": ramp} if kind == "smooth" else None

    # -- ask / tell -------------------------------------------------------------

    def _ask(self, max_n):
        if self._fresh:
            self._fresh = False
            if self._own is None:  # scores of another model are not comparable: start the tracker afresh
                self._best_u, self._best_F, self._best_fit = None, None, math.inf
        Z = self._cma.ask()
        self._extra = 0
        if self._carry_z is not None:
            Z = np.vstack([self._carry_z[None, :], Z])
            self._extra = 1
        U = self._chart.to_u(Z)
        self._asked_z = Z
        return U if max_n is None else U[:max_n]

    def _tell(self, U, F, fitness):
        kind, ramp = self._plan[self._index]
        self._told_stage = {"stage": int(self._stage_count), "stage_kind": kind, "ramp_mm": ramp,
                            "restart": int(self._restart)}
        n = U.shape[0]
        Z = self._asked_z[:n]
        self._stage_evals += n
        i = int(np.argmin(fitness))
        if fitness[i] < self._stage_best:
            self._stage_best, self._stage_best_z = float(fitness[i]), Z[i].copy()
        if self._kind != "smooth" and (self._own is None or fitness[i] < self._own[2]):
            self._own = (U[i].copy(), F[i].copy(), float(fitness[i]))
        self._last_end = None
        if n == self._extra + self._cma.popsize:  # a generation cut short by the budget is not told: the run ends
            self._cma.tell(fitness[self._extra:])
            self._told_stage.update(sigma=self._cma.sigma, popsize=int(self._cma.popsize),
                                    axis_ratio=self._cma.axis_ratio)
            self._carry_z = None
            why = self._stage_end()
            if why is not None:
                self._next_stage(why)
        if self._own is not None:  # the reported best is the best on the problem's own model
            self._best_u, self._best_F, self._best_fit = self._own[0].copy(), self._own[1].copy(), self._own[2]

    def _stage_end(self) -> str | None:
        s = self.settings
        if self._stage_best < self._stall_ref - s["stall_tol"]:
            self._stall_ref, self._stall_count = self._stage_best, 0
        else:
            self._stall_count += 1
        stop = self._cma.stop()
        if stop:
            return "pycma: " + ", ".join(f"{k}={v}" for k, v in stop.items())
        if self._stall_count >= s["stall_generations"]:
            return f"stalled: best improved by less than {s['stall_tol']:g} in {s['stall_generations']} generations"
        if self._kind == "smooth" and self.budget is not None and self._stage_evals >= s["stage_budget"] * self.budget:
            return f"stage budget: {self._stage_evals} evaluations"
        return None

    def _next_stage(self, why: str) -> None:
        s = self.settings
        self._last_end = why
        best_z = self._stage_best_z
        self._index += 1
        if self._index >= len(self._plan):
            if self._restart >= s["restarts"]:
                self._index -= 1
                self._stop_reason = f"converged: the plan ended ({why}) after {self._restart} restart(s)"
                return
            self._restart += 1
            self._begin_plan()
            return
        if self._kind == "polish":
            own_z = self._chart.to_z(self._own[0][None, :])[0]
            self._cma = CMARun(own_z, s["polish_sigma"], popsize=self._cma.popsize, rng=self.rng)
            self._begin_stage(carry=own_z)
            return
        if s["carry"] == "restart":
            self._cma = CMARun(best_z, s["carry_sigma"], popsize=self._cma.popsize, rng=self.rng)
        self._begin_stage(carry=best_z)

    # -- statistics -------------------------------------------------------------

    def info(self) -> dict:
        """The stage the last batch ran in (index over all plans, kind, ramp, restart),
        why that stage ended with this batch (None: it goes on), and its CMA-ES's step
        size, population and axis ratio."""
        told = getattr(self, "_told_stage", None) or {}
        return {"stage": None, "stage_kind": None, "ramp_mm": None, "restart": None, "sigma": None, "popsize": None,
                "axis_ratio": None, **told, "stage_end": self._last_end}


def stage_summary(history) -> list[dict]:
    """The stages of a staged run from its history entries (``info`` with ``stage``):
    per stage its index, kind, ramp (mm), restart, the evaluations at its end, the
    best errors then (``best_rms_mm``) and why it ended (None: the run ended in it).
    An empty list for a history without stages."""
    out: list[dict] = []
    for entry in history:
        info = entry.get("info") or {}
        if "stage" not in info:
            return []
        if not out or out[-1]["stage"] != info["stage"]:
            out.append({"stage": info["stage"], "kind": info.get("stage_kind"), "ramp_mm": info.get("ramp_mm"),
                        "restart": info.get("restart"), "start_evaluations": None, "ended": None})
        out[-1]["end_evaluations"] = entry.get("evaluations")
        out[-1]["best_rms_mm"] = entry.get("best_rms_mm")
        if info.get("stage_end"):
            out[-1]["ended"] = info["stage_end"]
    for prev, cur in zip([None] + out[:-1], out):
        cur["start_evaluations"] = 0 if prev is None else prev["end_evaluations"]
    return out
