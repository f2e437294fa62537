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

A plan's first stage may run ``starts`` independent searches from random points, side
by side in each batch; when all have ended, the one with the best fitness goes on
(the others are dropped).

Every stage is pycma's CMA-ES (:class:`respfit.optimizers.cmaes.CMARun`). A stage
ends when pycma's own termination criteria fire, or when for ``stall_generations``
generations neither its best fitness nor the median fitness of its generations has
improved by more than ``stall_tol`` (the median keeps a search whose distribution is
still moving from counting as stalled on the plateaus of the hard sets); a smooth
stage also ends once its step size has shrunk by ``stage_shrink`` since it began
(the ramp narrows as the search closes in: with ``sigma0 = 0.25`` and a shrink of 4,
the stages of ramps 8 and 2 mm end at steps of about 7.5 and 1.9 mm of the plane
offset's 120 mm range) or has used ``stage_budget`` of the run's budget. The next stage goes on with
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

``blocks`` fits the parameters block by block (a block coordinate descent): each block
of coordinates is searched on its own, the others held at the best point so far, and
on one objective column (or the fitness). ``blocks = "respiration"`` is the split of
the respiration model: the diaphragm's E_RMS depends only on its own 11 parameters
(its material limits, the tendon plane, ``d_ribs`` and the force), not on the liver's
limits or ``d_diaph``; so the diaphragm block searches those 11 on the diaphragm's
E_RMS alone, then the liver block the other 4 on the liver's E_RMS with the diaphragm
fixed. Each block runs the stages above (smooth ramps, then the own model) on its
coordinates (``ramps`` may give each block its own: ``"8,2;none"``, smooth stages for
the diaphragm only); a plan is the blocks in order, then the optional polish on all
coordinates and the fitness. A restart (IPOP) begins the plan again from a new random
point in the first block (the other blocks' coordinates kept from the best point so
far); when its first block ends no better (by ``stall_tol``) than an earlier plan's,
the later blocks are skipped and the next restart begins. An explicit split is
``"0-2,14:1;3-13:0"``: blocks separated by ``;``, each a list of 0-based coordinates and
ranges, ``:k`` the objective column it is searched on (no ``:k``: the fitness); the
blocks run in the order given; a later block may search a coordinate again (``"6-13:0;
3-13:0;0-2,14:1"``: the diaphragm's plane, ribs and force, then its 11 together, then the
liver's 4); the coordinates no block names form a last block, ``"rest"``, searched on
the fitness. A block starts from the best point so far with step ``sigma0``, or with its
entry of ``block_sigma`` (``"none;0.08;none"``: the second block refines with 0.08).

The material limits (both organs' compression, stretch and shear; 15 respiration
parameters only) have two settings of their own. ``limits_scale`` is the scale they are
searched on (:class:`LimitsScale`: ``linear``, ``sqrt`` or ``log``, which give the
near-rigid limits more of the search's cube); the problem is still asked for its own
parameters. ``limits_start`` (block fits) sets the limits of every plan's start to one
unit-cube coordinate instead of a random one; a block that does not search them holds
them there, so ``blocks = "6-13:0;3-13:0;0-2,14:1", limits_start = 0.5`` fits the
diaphragm's plane, ribs and force with its limits at a quarter of rest length before it
searches the limits: a random start of the limits near rigid leads a joint search into a
near-rigid minimum where the rib set and a tilted plane stand in for the shear.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import SettingsError
from .base import Optimizer, Setting
from .cmaes import CMARun, default_population

__all__ = ["StagedCMA", "parse_ramps", "parse_blocks", "stage_summary", "NormalAngles", "Block", "LimitsScale"]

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


def _step(part: str, text: str) -> float:
    """One entry of ``block_sigma``: a number in (0, 1]; SettingsError otherwise."""
    try:
        v = float(part)
    except ValueError:
        v = math.nan
    if not (0.0 < v <= 1.0):
        raise SettingsError(f"block_sigma: {part!r} in {text!r} is not a step in (0, 1] (a fraction of the ranges) "
                            "or none")
    return v


class Block:
    """One block of a block fit: its ``name``, its coordinates ``index`` ``(b,)`` (0-based,
    ascending) and the objective column it is searched on (None: the fitness)."""

    def __init__(self, name: str, index, column: int | None):
        self.name, self.index, self.column = name, np.asarray(index, dtype=np.intp), column

    def __repr__(self) -> str:
        return f"Block({self.name!r}, {self.index.tolist()}, column={self.column})"


def respiration_blocks() -> list[Block]:
    """The respiration model's split: the diaphragm's 11 parameters on its E_RMS
    (column 0), then the liver's limits and ``d_diaph`` on the liver's (column 1)."""
    from ..model.parameters import INDEX, NAMES, limit_names
    from ..organs import DEFORMED

    if tuple(DEFORMED) != ("diaphragm", "liver"):  # pragma: no cover - organ table error
        raise SettingsError(f"blocks 'respiration' expects the objectives (diaphragm, liver); got {DEFORMED}")
    liver = sorted([INDEX[n] for n in limit_names("liver")] + [INDEX["d_diaph"]])
    diaphragm = [i for i in range(len(NAMES)) if i not in liver]
    return [Block("diaphragm", diaphragm, 0), Block("liver", liver, 1)]


def _block_parts(text: str) -> list[tuple[str, list[int], int | None]]:
    """``"0-2,14:1;3"`` -> ``[("0-2,14:1", [0, 1, 2, 14], 1), ("3", [3], None)]``;
    SettingsError for text that is not coordinates and ranges with an optional column."""
    out = []
    for part in text.split(";"):
        coords, _, column = part.partition(":")
        index = []
        try:
            for item in coords.split(","):
                lo, dash, hi = item.strip().partition("-")
                index.extend(range(int(lo), int(hi) + 1) if dash else [int(lo)])
            col = int(column) if column.strip() else None
        except ValueError:
            raise SettingsError(f"blocks: {part.strip()!r} in {text!r} is not a list of coordinates with an optional "
                                "\":column\"; e.g. \"0-2,14:1;3-13:0\", \"auto\", \"respiration\" or \"none\"") from None
        out.append((part, index, col))
    return out


def parse_blocks(text: str, dim: int, n_objectives: int) -> list[Block]:
    """The blocks of the setting ``blocks`` for ``dim`` coordinates and ``n_objectives``
    columns: ``"none"`` -> ``[]`` (no blocks: every stage searches all coordinates);
    ``"auto"``: ``"respiration"`` for 15 coordinates and 2 columns, else ``"none"``;
    ``"respiration"`` -> :func:`respiration_blocks` (15 coordinates, 2 columns);
    ``"0-2,14:1;3-13:0"`` -> blocks in that order, then a block ``"rest"`` of the
    coordinates none names (module docstring); a coordinate may be in several blocks.
    SettingsError for a coordinate out of range, a column out of range, or a block of
    fewer than 2 coordinates."""
    from ..model.parameters import N_PARAMETERS

    text = str(text).strip()
    if text == "auto":  # the respiration split where the objective is the respiration problem
        text = "respiration" if (dim, n_objectives) == (N_PARAMETERS, 2) else "none"
    if text in ("", "none"):
        return []
    if text == "respiration":
        if dim != N_PARAMETERS or n_objectives != 2:
            raise SettingsError(f"blocks 'respiration' is for the {N_PARAMETERS} respiration parameters and the two "
                                f"organs' E_RMS; this objective has {dim} dimensions and {n_objectives} objective(s); "
                                "give the blocks as coordinates, e.g. \"0-1:0;2-3:1\", or \"none\"")
        return respiration_blocks()
    blocks, seen = [], []
    for k, (part, index, col) in enumerate(_block_parts(text), 1):
        bad = [i for i in index if not 0 <= i < dim]
        if bad:
            raise SettingsError(f"blocks: coordinate {bad[0]} in {part.strip()!r} is outside 0..{dim - 1} "
                                f"(this objective has {dim} dimensions)")
        if col is not None and not 0 <= col < n_objectives:
            raise SettingsError(f"blocks: column {col} in {part.strip()!r} is outside 0..{n_objectives - 1} "
                                f"(this objective has {n_objectives} objective(s))")
        seen.extend(index)
        blocks.append(Block(f"block {k}", sorted(set(index)), col))
    rest = sorted(set(range(dim)) - set(seen))
    if rest:
        blocks.append(Block("rest", rest, None))
    small = [b for b in blocks if len(b.index) < 2]
    if small:
        raise SettingsError(f"blocks {text!r}: {small[0].name} has the one coordinate {small[0].index.tolist()}; "
                            "pycma's CMA-ES needs at least 2 per block: join it to another block")
    return blocks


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


LIMITS_SCALES = ("linear", "sqrt", "log")
LOG_RATIO = 100.0  # limits_scale "log": the cube's coordinate of a limit is log(1 + 99 u) / log(100)


class LimitsScale:
    """The scale the material limits are searched on: the search's coordinate ``w`` in
    [0, 1] of a limit and the problem's unit-cube coordinate ``u`` of it (0: a limit of
    0, rigid; 1: its upper bound); the other coordinates pass through.

    - ``linear``: ``u = w``;
    - ``sqrt``: ``u = w**2`` (the square root of the limit is searched linearly: the
      near-rigid quarter of the range takes half of the search's);
    - ``log``: ``u = (100**w - 1) / 99`` (the limit plus 1% of its range on a log scale).

    index : the limits' coordinates among the problem's ``d`` (0-based)."""

    def __init__(self, kind: str, index):
        if kind not in LIMITS_SCALES:
            raise SettingsError(f"limits_scale: {kind!r} is not one of {', '.join(LIMITS_SCALES)}")
        self.kind, self.index = kind, np.asarray(index, dtype=np.intp)

    def _columns(self, cols) -> np.ndarray:
        return np.isin(np.asarray(cols), self.index)

    def to_u(self, W: np.ndarray, cols) -> np.ndarray:
        """``(m, len(cols))`` search coordinates of the problem's coordinates ``cols`` ->
        their unit-cube coordinates."""
        U = np.array(np.atleast_2d(W), dtype=np.float64)
        mask = self._columns(cols)
        if self.kind == "sqrt":
            U[:, mask] = U[:, mask] ** 2
        elif self.kind == "log":
            U[:, mask] = np.clip(np.expm1(U[:, mask] * math.log(LOG_RATIO)) / (LOG_RATIO - 1.0), 0.0, 1.0)
        return U

    def to_w(self, U: np.ndarray, cols) -> np.ndarray:
        """The inverse of :meth:`to_u` (``u`` clipped to [0, 1] first)."""
        W = np.array(np.atleast_2d(U), dtype=np.float64)
        mask = self._columns(cols)
        u = np.clip(W[:, mask], 0.0, 1.0)
        if self.kind == "sqrt":
            W[:, mask] = np.sqrt(u)
        elif self.kind == "log":
            W[:, mask] = np.log1p(u * (LOG_RATIO - 1.0)) / math.log(LOG_RATIO)
        return W


def respiration_limits() -> list[int]:
    """The coordinates of every deformed organ's material limits (compression, stretch,
    shear) among the 15 respiration parameters."""
    from ..model.parameters import INDEX, limit_names
    from ..organs import DEFORMED

    return sorted(INDEX[n] for organ in DEFORMED for n in limit_names(organ))


class _Cube:
    """The identity parametrization."""

    def __init__(self, dim: int):
        self.dim = dim

    def to_u(self, Z):
        return np.atleast_2d(Z)

    def to_z(self, U):
        return np.atleast_2d(U)


class _Scaled:
    """A chart of all coordinates followed by the limits' scale: ``to_u`` the chart's
    cube coordinates mapped through :class:`LimitsScale`."""

    def __init__(self, chart, scale: LimitsScale, d: int):
        self.chart, self.scale, self.cols, self.dim = chart, scale, np.arange(d), chart.dim

    def to_u(self, Z):
        return self.scale.to_u(self.chart.to_u(Z), self.cols)

    def to_z(self, U):
        return self.chart.to_z(self.scale.to_w(U, self.cols))


class _BlockChart:
    """One block's coordinates ``z`` ``(b,)`` inside the full cube: the other coordinates
    are those of ``base`` ``(d,)`` (unit cube); ``scale`` maps the block's limits."""

    def __init__(self, block: Block, base: np.ndarray, scale: LimitsScale | None = None):
        self.block, self.base, self.dim = block, np.array(base, dtype=np.float64), len(block.index)
        self.scale = scale

    def to_u(self, Z):
        Z = np.atleast_2d(Z)
        U = np.repeat(self.base[None, :], Z.shape[0], axis=0)
        U[:, self.block.index] = Z if self.scale is None else self.scale.to_u(Z, self.block.index)
        return U

    def to_z(self, U):
        Z = np.atleast_2d(U)[:, self.block.index]
        return Z if self.scale is None else self.scale.to_w(Z, self.block.index)


class _Search:
    """One CMA-ES of a stage, and what the stage's end rules read from it: its best
    fitness and point, the stall count (generations in which neither the best nor the
    generation's median fitness improved by more than the tolerance), its step size
    when the stage began, its evaluations, and why it ended (None: it goes on)."""

    def __init__(self, cma: CMARun):
        self.cma = cma
        self.best, self.best_z, self.best_u = math.inf, None, None
        self.best_ref = self.median_ref = math.inf
        self.stall = 0
        self.sigma_start = cma.sigma
        self.evals = 0
        self.ended: str | None = None

    def tell(self, Z: np.ndarray, U: np.ndarray, fitness: np.ndarray, stall_tol: float) -> None:
        self.cma.tell(fitness)
        self.evals += len(fitness)
        i = int(np.argmin(fitness))
        if fitness[i] < self.best:
            self.best, self.best_z, self.best_u = float(fitness[i]), Z[i].copy(), U[i].copy()
        median = float(np.median(fitness))
        better = False
        if self.best < self.best_ref - stall_tol:
            self.best_ref, better = self.best, True
        if median < self.median_ref - stall_tol:
            self.median_ref, better = median, True
        self.stall = 0 if better else self.stall + 1


class StagedCMA(Optimizer):
    """CMA-ES in stages: smooth membership with narrowing ramps, then the problem's
    own model, optionally a polish, with IPOP restarts of the whole plan; optionally
    block by block (module docstring)."""

    name = "staged-cma"
    summary = ("CMA-ES (pycma) through a continuation from smooth to the problem's own membership, "
               "with an optional polish and IPOP restarts, on fixed weights")
    batch = True
    deterministic = False
    multi_objective = False
    adaptive_fitness = False
    fair_fitness = "evolved"
    equal_evaluations = False
    #: the budget the recovery measurements chose it at (docs/method.md section 8)
    default_budget = 6000
    settings_table = (
        Setting("population_size", int, 22,
                "lambda of the first plan; none: pycma's 4 + 3 ln(d) (12 for 15 dimensions)", low=2, optional=True),
        Setting("sigma0", float, 0.25, "initial step size of each plan, as a fraction of each parameter's range",
                low=0.0, high=1.0, low_open=True),
        Setting("ramps", str, "8,2;none",
                "smooth stages' ramp widths (mm), widest first, before the problem's own model; none: no smooth "
                "stage; with blocks, one list per block separated by ';' (e.g. \"8,2;none\") or one for all"),
        Setting("stage_budget", float, 0.25,
                "at most this share of the run's budget per smooth stage", low=0.0, high=1.0, low_open=True),
        Setting("stage_shrink", float, 4.0,
                "a smooth stage ends once pycma's step size has shrunk by this factor since the stage began",
                low=1.0, low_open=True),
        Setting("stall_generations", int, 10,
                "a stage ends when neither its best nor its generations' median fitness improved by more than "
                "stall_tol in this many generations", low=1),
        Setting("stall_tol", float, 0.005, "improvement that counts against stalling (fitness units: mm of E_RMS)",
                low=0.0),
        Setting("carry", str, "state",
                "what the next stage keeps: state = pycma's distribution (mean, step, covariance); restart = a "
                "new distribution at the best point with step carry_sigma",
                choices=("state", "restart")),
        Setting("carry_sigma", float, 0.05, "carry=restart: the new stage's step size (fraction of the ranges)",
                low=0.0, high=1.0, low_open=True),
        Setting("polish_sigma", float, 0.05,
                "after the own stage, a CMA-ES of this step from the best point on the own model; none: no polish",
                low=0.0, high=1.0, low_open=True, optional=True),
        Setting("starts", int, 1,
                "independent CMA-ES searches from random points in each plan's first stage; the best goes on",
                low=1),
        Setting("restarts", int, 9, "restarts of the whole plan (IPOP) once it has ended; 0: stop then", low=0),
        Setting("incpopsize", float, 2.0, "factor on the population per restart", low=1.0),
        Setting("parametrization", str, "cube",
                "cube = the 15 parameters' unit cube; normal-angles = the plane normal as two angles (14 dimensions)",
                choices=("cube", "normal-angles")),
        Setting("block_sigma", str, "none",
                "block fits: each block's initial step (fraction of the ranges), one per block separated by ';', "
                "none = sigma0 (e.g. \"none;0.08;none\": the second block refines from the best so far); or "
                "none for all"),
        Setting("limits_scale", str, "linear",
                "the scale the material limits are searched on: linear; sqrt = their square root (near-rigid "
                "limits get more of the search); log = the limit plus 1% of its range on a log scale",
                choices=LIMITS_SCALES),
        Setting("limits_start", float, None,
                "block fits: every plan starts with the material limits at this unit-cube coordinate (0: rigid, "
                "0.5: a quarter of rest length), held there by blocks that do not search them; none: at random",
                low=0.0, high=1.0, optional=True),
        Setting("blocks", str, "auto",
                "fit block by block: none = all coordinates in every stage; respiration = the diaphragm's 11 "
                "parameters on its E_RMS, then the liver's 4 on its E_RMS; auto = respiration for the 15 "
                "parameters and two organs, else none; or coordinates per block with the objective column, "
                "e.g. \"0-2,14:1;3-13:0\""),
    )

    # -- life cycle -------------------------------------------------------------

    def _setup(self) -> None:
        s = self.settings
        blocks = "none" if s["blocks"] == "auto" and s["parametrization"] != "cube" else s["blocks"]
        self._blocks = parse_blocks(blocks, self.dim, self.n_objectives)
        self._ramps = self._block_ramps(s["ramps"], len(self._blocks))
        self._block_sigma = self._block_sigmas(s["block_sigma"], len(self._blocks))
        if self._blocks and s["parametrization"] != "cube":
            raise SettingsError(f"{self.label()}: blocks {s['blocks']!r} search the unit cube's coordinates; "
                                f"parametrization {s['parametrization']!r} cannot be combined with them (use "
                                "parametrization=\"cube\" or blocks=\"none\")")
        self._full_chart = NormalAngles(self.bounds) if s["parametrization"] == "normal-angles" else _Cube(self.dim)
        self._scale = None
        for name, plain in (("limits_scale", "linear"), ("limits_start", None)):
            if s[name] != plain:
                from ..model.parameters import N_PARAMETERS

                if self.dim != N_PARAMETERS:
                    raise SettingsError(f"{self.label()}: {name} {s[name]!r} is for the {N_PARAMETERS} respiration "
                                        f"parameters (their material limits); this objective has {self.dim} "
                                        f"dimensions: leave {name} at its default")
        if s["limits_start"] is not None and not self._blocks:
            raise SettingsError(f"{self.label()}: limits_start {s['limits_start']!r} sets the material limits of each "
                                "plan's start for a block fit; blocks is none: give blocks, e.g. \"respiration\", or "
                                "leave limits_start at none")
        if s["limits_scale"] != "linear":
            self._scale = LimitsScale(s["limits_scale"], respiration_limits())
            self._full_chart = _Scaled(self._full_chart, self._scale, self.dim)
        self._chart = self._full_chart
        self._popsize0 = s["population_size"]
        self._block_best: dict[int, float] = {}  # per block, the best block fitness of all plans
        self._restart = 0
        self._stage_count = 0          # stages begun, over all plans
        self._own = None               # (u, F, fitness) of the best on the own model
        self._carry_z = None           # best point of the last stage (z), evaluated again next stage
        self._last_end = None          # why the previous stage ended (recorded once)
        self._begin_plan()

    def _check_settings(self, values: dict) -> None:
        parts = str(values["ramps"]).split(";")
        for part in parts:
            parse_ramps(part)
        if len(parts) > 1 and str(values["blocks"]).strip() in ("", "none"):  # auto may resolve to blocks
            raise SettingsError(f"{self.label()}: ramps {values['ramps']!r} gives ramps per block (\";\"), but "
                                "blocks is none; give one list of ramps, e.g. \"8,2\"")
        if str(values["blocks"]).strip() not in ("", "none", "respiration", "auto"):  # the syntax; the ranges at setup
            _block_parts(str(values["blocks"]).strip())
        for part in str(values["block_sigma"]).split(";"):  # the entries; their number at setup
            if part.strip() not in ("", "none"):
                _step(part.strip(), str(values["block_sigma"]))

    def _popsize(self, dim: int) -> int:
        """The population of a plan's first stage searching ``dim`` coordinates (IPOP)."""
        return int(round((self._popsize0 or default_population(dim)) * self.settings["incpopsize"] ** self._restart))

    def _per_block(self, name: str, text: str, n_blocks: int, parse, what: str, hint: str) -> list:
        """The ``;``-separated entries of setting ``name``, each parsed, one per block: one
        entry serves every block (and a fit without blocks, which takes the first entry
        when ``blocks = "auto"`` found none). SettingsError when the count differs."""
        parts = [parse(part.strip()) for part in str(text).split(";")]
        if len(parts) == 1 or n_blocks == 0:
            return parts[:1] * max(n_blocks, 1)
        if len(parts) != n_blocks:
            raise SettingsError(f"{self.label()}: {name} {text!r} gives {len(parts)} {what} for {n_blocks} blocks; "
                                f"{hint}")
        return parts

    def _block_ramps(self, text: str, n_blocks: int) -> list[tuple[float, ...]]:
        """The smooth stages' ramps of each block (one list for a fit without blocks)."""
        return self._per_block("ramps", text, n_blocks, parse_ramps, "lists of ramps", "give one per block, or one for all")

    def _block_sigmas(self, text: str, n_blocks: int) -> list[float]:
        """Each block's initial step (``none``: ``sigma0``)."""
        if not n_blocks and str(text).strip() not in ("", "none"):
            raise SettingsError(f"{self.label()}: block_sigma {text!r} gives steps per block, but blocks is none; "
                                "give sigma0 instead")
        steps = self._per_block("block_sigma", text, n_blocks,
                                lambda part: None if part in ("", "none") else _step(part, text), "step(s)",
                                "give one per block (none: sigma0), e.g. \"none;0.08;none\"")
        return [self.settings["sigma0"] if step is None else step for step in steps]

    def _stages(self, block: int | None) -> list[tuple]:
        ramps = self._ramps[0 if block is None else block]
        return [("smooth", r, block) for r in ramps] + [("own", None, block)]

    def _begin_plan(self) -> None:
        s = self.settings
        if self._blocks:
            self._plan = [st for b in range(len(self._blocks)) for st in self._stages(b)]
        else:
            self._plan = self._stages(None)
        if s["polish_sigma"] is not None:
            self._plan.append(("polish", None, None))
        self._index = 0
        if self._blocks:  # a new random point in the first block; the others from the best so far
            start = self.rng.random(self.dim)  # uniform on the search's scale
            if self._scale is not None:
                start = self._scale.to_u(start[None, :], np.arange(self.dim))[0]
            base = start if self._own is None else self._own[0].copy()
            base[self._blocks[0].index] = start[self._blocks[0].index]
            if s["limits_start"] is not None:
                base[respiration_limits()] = s["limits_start"]
            self._chart = _BlockChart(self._blocks[0], base, self._scale)
        popsize = self._popsize(self._chart.dim)
        searches = [CMARun(self._chart.to_z(base[None, :])[0] if self._blocks and k == 0
                           else self.rng.random(self._chart.dim), self._block_sigma[0] if self._blocks else s["sigma0"],
                           popsize=popsize, rng=self.rng)
                    for k in range(s["starts"])]
        self._begin_stage(searches, carry=None)

    def _begin_stage(self, searches, carry) -> None:
        self._stage_count += 1
        self._searches = [_Search(c) for c in searches]
        self._carry_z = carry
        self._fresh = True  # the best tracker is reset at this stage's first ask

    @property
    def _kind(self) -> str:
        return self._plan[self._index][0]

    @property
    def _block(self) -> Block | None:
        b = self._plan[self._index][2]
        return None if b is None else self._blocks[b]

    def model_overrides(self) -> dict | None:
        """The model settings of the current stage: smooth membership with the stage's
        ramp, or None (the problem's own) for the own stage and the polish."""
        kind, ramp, _ = self._plan[self._index]
        return {"membership": "smooth", "ramp_mm": ramp} if kind == "smooth" else None

    # -- ask / tell -------------------------------------------------------------

    def _ask(self, max_n):
        if self._fresh:
            self._fresh = False
            if self._own is None:  # scores of another model are not comparable: start the tracker afresh
                self._best_u, self._best_F, self._best_fit = None, None, math.inf
        blocks = [] if self._carry_z is None else [self._carry_z[None, :]]
        self._extra = len(blocks)
        self._rows = []
        start = self._extra
        for search in self._searches:
            if search.ended is None:
                Z = search.cma.ask()
                blocks.append(Z)
                self._rows.append((search, start, start + len(Z)))
                start += len(Z)
        Z = np.vstack(blocks)
        self._asked_z = Z
        U = self._chart.to_u(Z)
        return U if max_n is None else U[:max_n]

    def _tell(self, U, F, fitness):
        kind, ramp, _ = self._plan[self._index]
        block = self._block
        self._told_stage = {"stage": int(self._stage_count), "stage_kind": kind, "ramp_mm": ramp,
                            "restart": int(self._restart), "block": None if block is None else block.name,
                            "limits_scale": self.settings["limits_scale"],
                            "limits_start": self.settings["limits_start"]}
        searched = fitness if block is None or block.column is None else F[:, block.column]
        n = U.shape[0]
        i = int(np.argmin(fitness))
        if self._kind != "smooth" and (self._own is None or fitness[i] < self._own[2]):
            self._own = (U[i].copy(), F[i].copy(), float(fitness[i]))
        self._last_end = None
        if n == self._asked_z.shape[0]:  # a generation cut short by the budget is not told: the run ends
            self._carry_z = None
            for search, a, b in self._rows:
                search.tell(self._asked_z[a:b], U[a:b], searched[a:b], self.settings["stall_tol"])
                search.ended = self._search_end(search)
            lead = self._leader()
            self._told_stage.update(sigma=lead.cma.sigma, popsize=int(lead.cma.popsize),
                                    axis_ratio=lead.cma.axis_ratio,
                                    searches=len(self._rows))
            if all(s.ended is not None for s in self._searches):
                self._next_stage(lead.ended if len(self._searches) == 1 else
                                 f"all {len(self._searches)} searches ended; the best goes on ({lead.ended})")
        if self._own is not None:  # the reported best is the best on the problem's own model
            self._best_u, self._best_F, self._best_fit = self._own[0].copy(), self._own[1].copy(), self._own[2]

    def _block_improved(self, block: int, lead: "_Search") -> bool:
        """Whether the block that just ended beat (by ``stall_tol``) the best of that block
        in earlier plans; only a plan's first block can fail (the later ones go on from
        it). Records its best."""
        before = self._block_best.get(block, math.inf)
        self._block_best[block] = min(before, lead.best)
        return block != 0 or lead.best < before - self.settings["stall_tol"]

    def _leader(self) -> "_Search":
        return min(self._searches, key=lambda s: s.best)

    def _search_end(self, search: "_Search") -> str | None:
        s = self.settings
        stop = search.cma.stop()
        if stop:
            return "pycma: " + ", ".join(f"{k}={v}" for k, v in stop.items())
        if search.stall >= s["stall_generations"]:
            return (f"stalled: best and median improved by less than {s['stall_tol']:g} in "
                    f"{s['stall_generations']} generations")
        if self._kind == "smooth" and search.cma.sigma <= search.sigma_start / s["stage_shrink"]:
            return f"step shrunk by {s['stage_shrink']:g} (to {search.cma.sigma:.3g})"
        if self._kind == "smooth" and self.budget is not None and search.evals >= s["stage_budget"] * self.budget:
            return f"stage budget: {search.evals} evaluations"
        return None

    def _next_stage(self, why: str) -> None:
        s = self.settings
        self._last_end = why
        lead = self._leader()
        best_z = lead.best_z
        done = self._plan[self._index][2]
        self._index += 1
        if self._index < len(self._plan) and done is not None and self._plan[self._index][2] != done:
            if not self._block_improved(done, lead):
                self._last_end = f"{why}; no better than an earlier plan's {self._blocks[done].name} block: restart"
                self._index = len(self._plan)
        if self._index >= len(self._plan):
            if self._restart >= s["restarts"]:
                self._index -= 1
                self._stop_reason = f"converged: the plan ended ({why}) after {self._restart} restart(s)"
                return
            self._restart += 1
            self._begin_plan()
            return
        popsize = lead.cma.popsize
        if self._plan[self._index][2] != done:  # the next block (or the polish on all coordinates)
            base = lead.best_u
            block = self._block
            self._chart = self._full_chart if block is None else _BlockChart(block, base, self._scale)
            if self._kind == "polish":
                own_z = self._chart.to_z(self._own[0][None, :])[0]
                self._begin_stage([CMARun(own_z, s["polish_sigma"], popsize=self._popsize(self.dim), rng=self.rng)],
                                  carry=own_z)
                return
            z = self._chart.to_z(base[None, :])[0]
            sigma = self._block_sigma[self._plan[self._index][2]]
            self._begin_stage([CMARun(z, sigma, popsize=self._popsize(self._chart.dim), rng=self.rng)], carry=z)
            return
        if self._kind == "polish":
            own_z = self._chart.to_z(self._own[0][None, :])[0]
            self._begin_stage([CMARun(own_z, s["polish_sigma"], popsize=popsize, rng=self.rng)], carry=own_z)
        elif s["carry"] == "restart":
            self._begin_stage([CMARun(best_z, s["carry_sigma"], popsize=popsize, rng=self.rng)], carry=best_z)
        else:
            self._begin_stage([lead.cma], carry=best_z)

    # -- statistics -------------------------------------------------------------

    def info(self) -> dict:
        """The stage the last batch ran in (index over all plans, kind, ramp, restart, the
        block's name or None for all coordinates, the limits' scale and start),
        why that stage ended with this batch (None: it goes on), and its CMA-ES's step
        size, population and axis ratio (of the search with the best fitness, when a
        plan's first stage runs several), and how many searches the batch held."""
        told = getattr(self, "_told_stage", None) or {}
        return {"stage": None, "stage_kind": None, "ramp_mm": None, "restart": None, "block": None,
                "limits_scale": None, "limits_start": None, "sigma": None, "popsize": None,
                "axis_ratio": None, "searches": None, **told, "stage_end": self._last_end}


def stage_summary(history) -> list[dict]:
    """The stages of a staged run from its history entries (``info`` with ``stage``):
    per stage its index, kind, ramp (mm), restart, block (its name; None: all
    coordinates, or a run without blocks), the evaluations at its end, the
    best errors then (``best_rms_mm``) and why it ended (None: the run ended in it).
    An empty list for a history without stages."""
    out: list[dict] = []
    for entry in history:
        info = entry.get("info") or {}
        if "stage" not in info:
            return []
        if not out or out[-1]["stage"] != info["stage"]:
            out.append({"stage": info["stage"], "kind": info.get("stage_kind"), "ramp_mm": info.get("ramp_mm"),
                        "restart": info.get("restart"), "block": info.get("block"), "start_evaluations": None,
                        "ended": None})
        out[-1]["end_evaluations"] = entry.get("evaluations")
        out[-1]["best_rms_mm"] = entry.get("best_rms_mm")
        if info.get("stage_end"):
            out[-1]["ended"] = info["stage_end"]
    for prev, cur in zip([None] + out[:-1], out):
        cur["start_evaluations"] = 0 if prev is None else prev["end_evaluations"]
    return out
