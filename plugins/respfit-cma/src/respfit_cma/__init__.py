"""CMA-ES from pycma as a respfit optimiser plugin (entry point ``cma``).

pycma's ``cma.CMAEvolutionStrategy`` runs through its ask/tell interface on the unit
cube ``[0, 1]^d`` (respfit maps it affinely onto the bounds) with ``bounds=[0, 1]``
and pycma's boundary handling: ``boundary="penalty"`` (the default) evaluates each
solution repaired into the cube and adds pycma's adaptive penalty on the distance
(``BoundPenalty`` of :mod:`respfit_cma._bounds`: pycma's, with the penalty measured
where pycma 4 no longer measures it); ``boundary="transform"`` maps every solution
into the cube with ``cma.BoundTransform``. The transform lets the mean drift outside
the cube, where the map folds the landscape: on bbob's f10 (10-D rotated ellipsoid,
bounds [-5, 5], 10,000 evaluations, seeds 0-39) 6 of 40 runs crawled through the
whole budget with no termination criterion firing and 7 missed 1e-8, against 0 of 40
with the penalty, whose first runs also converged in 4,531 evaluations (median)
instead of 7,581.

Runs follow ``cma.fmin2``'s restart loop step for step:

- when pycma's termination criteria fire, the run's final mean is evaluated (fmin2's
  ``eval_final_mean``), then the next run starts;
- IPOP: each restart multiplies the population size by ``incpopsize`` and starts
  from a new point with the initial step ``sigma0``;
- BIPOP: IPOP restarts (the "large" regime) interleaved with "small" runs: the
  population ``popsize0 * incpopsize**(k u^2)``, the step ``sigma0 * 0.01**u``
  (``u ~ U[0, 1]`` from the run's generator) and an iteration limit of half the
  evaluations of all large runs so far, whenever the small runs have used fewer
  evaluations than the large ones. As in pycma, small runs do not count towards
  ``restarts``;
- every restart keeps the first run's population-dependent defaults (``maxiter``,
  ``tolstagnation``, ``CMA_mirrors``) and scales the first run's evaluated population
  option (``4 + 3 ln d``, 12.12 for d = 15: 12, 24, 48, 97, ... solutions), as fmin2
  passes each run's evaluated options to the next.

So with the same random draws a run evaluates bit for bit the points ``cma.fmin2``
evaluates on the unit cube, restarts included (tests/test_plugins_cma.py checks it),
as long as the one rule fmin2 does not have, ``stagnation`` below, does not fire.

Termination: pycma's criteria with pycma's defaults except ``tolfun``, which is
1e-6 (fitness units) instead of 1e-11. In a respiration fit the fitness is an RMS
distance in mm: on phantom A (scale 0.5) the first run had its best within 1.3e-6 mm
of its final value after 5,000 evaluations and spent 7,800 more making its fitness
range smaller than 1e-11 mm. ``tolfun`` needs the generation's fitness range and the
spread of the last ``10 + 30 d / popsize`` best values below it, so on a function
converging steadily it fires well below ``tolfun`` itself (on COCO's bbob suite the
1e-8 targets are still reached: benchmarks/bbob.py).

A run also ends when its best has not improved by more than ``tolfun`` for
``stagnation`` generations (default: pycma's ``tolstagnation`` of the first run, 579
for d = 15). pycma's own ``tolstagnation`` misses this while the population's median
still improves: on phantom A (seed 2) the first run's best came at evaluation 1,464
and the run went on converging elsewhere until tolfun ended it at 14,005; the rule
ends it at 8,413, and the second run improves on it. On bbob it changes no target
(benchmarks/bbob.py, 5 runs per function). Each run's facts (regime, population,
start evaluation, best, why it ended) are in :attr:`CMA.runs` and in every
generation's ``info()``.

Randomness: pycma's ``seed`` option seeds numpy's global random state, which a
checkpoint does not hold and other code may draw from. So pycma gets its normal
samples from the run's :class:`numpy.random.Generator` through pycma's ``randn``
option (with ``seed=nan``: "do nothing" to the global state); in ask/tell with
these options that is pycma's only source of randomness (tests/test_plugins_cma.py
checks that a run draws nothing from numpy's global generator). Swapping a private
global state in around each pycma call was measured at 0.2 ms per swap, more than
pycma's own work per generation at its default population, so it is not done.
The strategy object pickles, so respfit's checkpoints hold everything.
"""

from __future__ import annotations

import math

import numpy as np
from respfit.optimizers import Optimizer, Setting, SettingsError

__all__ = ["CMA"]
__version__ = "0.2.0"

#: pycma's options whose defaults depend on the population size; fmin2 evaluates them
#: for the first run and passes the values on to every restart.
FIRST_RUN_OPTIONS = ("maxiter", "tolstagnation", "CMA_mirrors")


class _Normal:
    """pycma's ``randn(lam, N)``: standard normal draws from a numpy Generator (picklable)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __call__(self, *shape):
        return self.rng.standard_normal(shape)


class CMA(Optimizer):
    """CMA-ES (pycma) with IPOP or BIPOP restarts, on fixed weights.

    Each generation asks pycma for ``popsize`` solutions; a generation cut short by
    the budget is evaluated but not told to pycma (the run ends with it). When a run
    ends, one generation of one candidate evaluates its final mean. The best
    candidate is the best evaluated one (tracked by respfit), over all restarts.
    """

    name = "cma"
    summary = "CMA-ES (pycma ask/tell) on the unit cube with pycma's bound handling; IPOP/BIPOP restarts as cma.fmin2"
    batch = True
    deterministic = False
    multi_objective = False
    adaptive_fitness = False  # pycma keeps fitness histories for its termination criteria
    fair_fitness = "evolved"
    equal_evaluations = False
    settings_table = (
        Setting("population_size", int, None,
                "lambda, solutions per generation of the first run; none: pycma's 4 + 3 ln(d) (12 for d = 15)",
                low=2, optional=True),
        Setting("sigma0", float, 0.25, "initial step size as a fraction of each parameter's range",
                low=0.0, high=1.0, low_open=True),
        Setting("start", str, "random",
                "mean of each (re)started run: uniform random from the seed, or the centre of the bounds",
                choices=("random", "center")),
        Setting("restarts", int, 9,
                "restarts after pycma's termination criteria fire (0: stop then); the budget ends the run anyway",
                low=0),
        Setting("restart_mode", str, "ipop",
                "ipop: growing population; bipop: ipop interleaved with small local runs (pycma's bipop)",
                choices=("ipop", "bipop")),
        Setting("incpopsize", float, 2.0, "factor on the population size per (large) restart", low=1.0, low_open=True),
        Setting("tolfun", float, 1e-6,
                "pycma's tolfun: a run ends when its generation's fitness values and its recent best ones "
                "each span less than this (fitness units; pycma's default is 1e-11)", low=0.0),
        Setting("stagnation", int, None,
                "a run also ends when its best fitness has not improved by more than tolfun for this many "
                "generations; none: pycma's tolstagnation of the first run, int(100 + 100 d^1.5 / popsize) "
                "(579 for d = 15), 0: never", low=0, optional=True),
        Setting("tolx", float, 1e-11,
                "pycma's tolx: a run ends when every coordinate's step is below this (fraction of the range)",
                low=0.0),
        Setting("boundary", str, "penalty",
                "pycma's bound handling: penalty (BoundPenalty: evaluate the solution repaired into the "
                "bounds, penalise the distance) or transform (cma.BoundTransform)",
                choices=("penalty", "transform")),
    )

    # -- life cycle -------------------------------------------------------------

    def _setup(self) -> None:
        import cma  # noqa: F401  (fail here, with the import error, rather than mid-run)

        self._normal = _Normal(self.rng)
        self._run = 0             # index of the current run (0: the first)
        self._small_runs = 0      # BIPOP small runs so far (they do not count as restarts)
        self._evals_small = []    # BIPOP: evaluations of each small run (and of the first)
        self._evals_large = []    # evaluations of each large run
        self._run_evals = 0       # evaluations of the current run
        self._regime = "first"    # "first", then "large" or (BIPOP) "small"
        self._raw = None          # the solutions pycma proposed (before the cube's clip)
        self._final_mean = None   # the ended run's final mean, to evaluate next
        self._runs = []           # one record per (re)start (see `runs`)
        self._first_options = {}
        self._es = self._new_strategy(popsize=self.settings["population_size"], sigma_factor=1.0, maxiter=None)
        # fmin2 scales the first run's popsize option as evaluated (4 + 3 ln d = 12.12 for
        # d = 15, so its restarts have 24, 48, 97, ... solutions), not the integer pycma uses
        self._popsize0 = float(self._es.opts["popsize"])
        self._first_options = {k: self._es.opts[k] for k in FIRST_RUN_OPTIONS}
        given = self.settings["stagnation"]
        self._stagnation = int(self._first_options["tolstagnation"]) if given is None else given

    def _new_strategy(self, *, popsize, sigma_factor: float, maxiter):
        import cma

        from ._bounds import BoundPenalty

        s = self.settings
        x0 = np.full(self.dim, 0.5) if s["start"] == "center" else self.rng.random(self.dim)
        options = {
            "bounds": [0.0, 1.0],
            "BoundaryHandler": cma.BoundTransform if s["boundary"] == "transform" else BoundPenalty,
            "seed": math.nan,          # randomness from the run's generator (module docstring)
            "randn": self._normal,
            "verbose": -9, "verb_disp": 0, "verb_log": 0, "verb_time": False,
            "tolfun": s["tolfun"], "tolx": s["tolx"],
            **self._first_options,
        }
        if popsize is not None:
            options["popsize"] = popsize
        if maxiter is not None:
            options["maxiter"] = maxiter
        es = cma.CMAEvolutionStrategy(x0, s["sigma0"] * sigma_factor, options)
        self._reference = (math.inf, 0)  # (the run's best when it last improved by more than tolfun, generation)
        self._runs.append({"run": self._run, "regime": self._regime, "popsize": int(es.sp.popsize),
                           "sigma0": float(s["sigma0"] * sigma_factor), "start_evaluation": int(self.evaluations),
                           "evaluations": 0, "best": None, "stop": None})
        return es

    def _ask(self, max_n):
        if self._final_mean is not None:
            return self._final_mean[None, :]
        raw = np.array(self._es.ask(), dtype=np.float64)
        self._raw = raw
        # BoundTransform and BoundPenalty both return points of the cube; the clip only
        # removes rounding beyond 0 and 1
        U = np.clip(raw, 0.0, 1.0)
        return U if max_n is None else U[:max_n]

    def _tell(self, U, F, fitness):
        self._run_evals += U.shape[0]
        record = self._runs[-1]
        record["evaluations"] = self._run_evals
        best = float(np.min(fitness))
        if record["best"] is None or best < record["best"]:
            record["best"] = best
        if self._final_mean is not None:
            self._final_mean = None
            self._start_next_run()
            return
        raw, self._raw = self._raw, None
        if U.shape[0] < raw.shape[0]:
            return  # a generation cut short by the budget: the run ends here
        es = self._es
        es.tell(list(raw), [float(f) for f in fitness])
        stop = dict(es.stop())
        reference, since = self._reference
        if best < reference - self.settings["tolfun"]:
            self._reference = (best, es.countiter)
        elif not stop and self._stagnation and es.countiter - since >= self._stagnation:
            stop = {"stagnation": self._stagnation}
        if stop:
            record["stop"] = ", ".join(f"{k}={v}" for k, v in stop.items())
            mean = es.to_phenotype(es.mean, copy=True, into_bounds=es.boundary_handler.repair)
            self._final_mean = np.clip(np.asarray(mean, dtype=np.float64), 0.0, 1.0)

    # -- restarts ---------------------------------------------------------------

    def _start_next_run(self) -> None:
        """After a run ended (and its final mean was evaluated): the next run, or stop."""
        s = self.settings
        # pycma's fmin counts the first run's evaluations with the small runs' (BIPOP budget)
        (self._evals_large if self._regime == "large" else self._evals_small).append(self._run_evals)
        self._run += 1
        if self._run - self._small_runs > s["restarts"]:
            ended = self._runs[-1]["stop"]
            self._stop_reason = f"converged: pycma ({ended}) after {self._run - 1} restart(s)"
            return
        inc = s["incpopsize"]
        maxiter = None
        if s["restart_mode"] == "bipop" and sum(self._evals_small) < max(1, sum(self._evals_large)):
            self._regime = "small"
            self._small_runs += 1
            sigma_factor = 0.01 ** float(self.rng.random())
            multiplier = inc ** (self._run - self._small_runs)
            popsize = int(self._popsize0 * multiplier ** (float(self.rng.random()) ** 2))
            maxiter = min(self._first_options["maxiter"], 0.5 * sum(self._evals_large) / popsize)
        else:
            self._regime = "large"
            sigma_factor = 1.0
            popsize = self._popsize0 * inc ** (self._run - self._small_runs)
        self._run_evals = 0
        self._es = self._new_strategy(popsize=popsize, sigma_factor=sigma_factor, maxiter=maxiter)

    def _check_settings(self, values: dict) -> None:
        if values["restart_mode"] == "bipop" and values["restarts"] == 0:
            raise SettingsError(f"{self.label()}: restart_mode='bipop' needs restarts >= 1 (it restarts by design)")

    # -- statistics -------------------------------------------------------------

    @property
    def runs(self) -> list[dict]:
        """One record per (re)started run, in order: ``run`` (index), ``regime`` (first,
        large, small), ``popsize``, ``sigma0`` (fraction of the range), ``start_evaluation``
        (evaluations before it), ``evaluations`` (its own, the final mean's included),
        ``best`` (its best fitness) and ``stop`` (pycma's termination criteria that ended
        it; None while it runs or when the budget ended it)."""
        return [dict(r) for r in self._runs]

    @property
    def strategy(self):
        """The current ``cma.CMAEvolutionStrategy`` (read only: do not ask or tell it)."""
        return self._es

    def info(self) -> dict:
        es = self._es
        run = self._runs[-1]
        ended = self._runs[-2]["stop"] if len(self._runs) > 1 else None
        return {"sigma": float(es.sigma), "popsize": int(es.sp.popsize), "run": int(self._run),
                "regime": self._regime, "axis_ratio": float(es.D.max() / es.D.min()) if es.D is not None else None,
                "run_start": run["start_evaluation"], "run_best": run["best"], "previous_stop": ended}
