"""NSGA-II from pymoo as a respfit optimiser plugin (entry point ``nsga2``).

pymoo's ``NSGA2`` runs through its ask/tell interface
(``algorithm.setup(problem, ...)``, ``pop = algorithm.ask()``, the objective rows set
as the population's ``F``, ``algorithm.tell(infills=pop)``) on the unit cube
``[0, 1]^d`` that respfit maps onto the bounds. It searches the raw objective rows:
no weighting enters the search. respfit's base class keeps the best candidate
under the scalarisation the run is given (the compromise), and :meth:`front`
returns the final population's non-dominated set.

The run's budget is the only stopping rule (pymoo's termination is switched off);
pymoo draws every random number from its own ``numpy.random.Generator``, seeded
from the run's generator, and the whole algorithm object pickles.
"""

from __future__ import annotations

import numpy as np
from respfit.optimizers import Optimizer, OptimizerError, Setting

__all__ = ["NSGA2"]
__version__ = "0.1.0"


def _unit_cube_problem(dim: int, n_objectives: int):
    from pymoo.core.problem import Problem

    return Problem(n_var=dim, n_obj=n_objectives, xl=0.0, xu=1.0)


class NSGA2(Optimizer):
    """NSGA-II (pymoo): SBX crossover, polynomial mutation, rank-and-crowding survival.

    Generation 0 is ``population_size`` uniform samples; each later generation asks
    for ``offspring`` children (fewer when pymoo drops duplicates, or when the budget
    cuts the last generation short; a cut generation is still told to pymoo). When
    pymoo can make no new child at all (every one a duplicate: the population has
    converged to a point), the run stops with a "converged" reason; the next
    generation is therefore asked of pymoo as soon as the last one is told.
    """

    name = "nsga2"
    summary = "NSGA-II (pymoo ask/tell) on the raw objectives; front() is the final non-dominated set"
    batch = True
    deterministic = False
    multi_objective = True
    adaptive_fitness = False
    fair_fitness = "plain"   # the compromise is chosen under the plain alpha-weighted sum
    equal_evaluations = False
    settings_table = (
        Setting("population_size", int, 100, "individuals kept per generation (pymoo pop_size)", low=2),
        Setting("offspring", int, None, "children per generation (pymoo n_offsprings); none: population_size",
                low=1, optional=True),
        Setting("crossover_eta", float, 15.0, "SBX crossover distribution index (larger: children nearer parents)",
                low=0.0, low_open=True),
        Setting("crossover_prob", float, 0.9, "probability that a pair of parents is crossed (SBX)",
                low=0.0, high=1.0),
        Setting("mutation_eta", float, 20.0, "polynomial mutation distribution index", low=0.0, low_open=True),
        Setting("eliminate_duplicates", bool, True, "drop children identical to existing individuals"),
    )

    def _setup(self) -> None:
        from pymoo.algorithms.moo.nsga2 import NSGA2 as PymooNSGA2
        from pymoo.core.termination import NoTermination
        from pymoo.operators.crossover.sbx import SBX
        from pymoo.operators.mutation.pm import PM

        s = self.settings
        self._problem = _unit_cube_problem(self.dim, self.n_objectives)
        self._algorithm = PymooNSGA2(
            pop_size=s["population_size"], n_offsprings=s["offspring"],
            crossover=SBX(eta=s["crossover_eta"], prob=s["crossover_prob"]), mutation=PM(eta=s["mutation_eta"]),
            eliminate_duplicates=s["eliminate_duplicates"])
        self._algorithm.setup(self._problem, termination=NoTermination(), seed=int(self.rng.integers(0, 2**32 - 1)),
                              verbose=False)
        self._pop = None
        self._next = None  # the next generation, asked of pymoo when the last one was told

    def _ask(self, max_n):
        pop, self._next = (self._next if self._next is not None else self._algorithm.ask()), None
        if pop is None or len(pop) == 0:  # pragma: no cover - _tell stops the run before this
            raise OptimizerError(f"{self.label()}: pymoo made no candidates")
        if max_n is not None and len(pop) > max_n:
            pop = pop[:max_n]
        self._pop = pop
        return np.asarray(pop.get("X"), dtype=np.float64)

    def _tell(self, U, F, fitness):
        from pymoo.core.evaluator import Evaluator
        from pymoo.problems.static import StaticProblem

        pop, self._pop = self._pop, None
        Evaluator().eval(StaticProblem(self._problem, F=np.array(F, dtype=np.float64)), pop)
        self._algorithm.tell(infills=pop)
        self._next = self._algorithm.ask()  # None or empty: no child that is not a duplicate
        if self._next is None or len(self._next) == 0:
            self._next = None
            self._stop_reason = ("converged: pymoo made no new offspring (every child a duplicate of the "
                                 "population)")

    def _front(self):
        opt = getattr(self._algorithm, "opt", None)
        if opt is None or len(opt) == 0:
            return np.zeros((0, self.dim)), np.zeros((0, self.n_objectives))
        return np.array(opt.get("X"), dtype=np.float64), np.array(opt.get("F"), dtype=np.float64)

    @property
    def algorithm(self):
        """pymoo's NSGA2 object (read only: do not ask or tell it)."""
        return self._algorithm

    def info(self) -> dict:
        opt = getattr(self._algorithm, "opt", None)
        pop = getattr(self._algorithm, "pop", None)
        return {"front_size": 0 if opt is None else int(len(opt)),
                "population": 0 if pop is None else int(len(pop))}
