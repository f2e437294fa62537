"""pycma's penalty boundary handling with the penalty measured from the sampled point.

``cma.BoundPenalty`` penalises the squared distance between a solution and its repair
into the bounds. ``CMAEvolutionStrategy.ask`` returns solutions already repaired, and
since pycma 4.0 ``BoundPenalty.__call__`` takes the told solution itself as the
unrepaired point whenever the genotype-phenotype map is the identity (its usual
state), so the penalty it adds is always 0: CMA-ES then sees the objective at the
repaired point only, flat in every direction that leaves the box, and its mean drifts
outside the bounds (on bbob's f10 in 10-D with bounds [-5, 5], 0 of 11 targets in 4
runs of 10,000 evaluations). This subclass measures the penalty from the sampled point
pycma archived for each solution (``archive[x]["geno"]`` mapped to the phenotype), as
pycma did before 4.0, so the penalty is the one pycma documents.

pycma's ``BoundPenalty.update`` scales the penalty weights by the spread of the
fitness values and raises ``ValueError("wrongful initialization, no feasible solution
sampled...")`` when no generation so far had any spread: on a plateau (a flat first
generation, all points repaired onto one corner, a stepped fitness) a run would end
in that error. Here the weights then stay as they are until a generation has spread.
"""

from __future__ import annotations

import cma
import numpy as np

__all__ = ["BoundPenalty"]


class BoundPenalty(cma.BoundPenalty):
    """``cma.BoundPenalty`` whose penalty is measured from each solution's sampled
    (unrepaired) point, found in pycma's archive of sent solutions."""

    def __call__(self, x, archive, gp):
        """The penalty of each solution in ``x`` (one solution or a list), as ``cma.BoundPenalty``."""
        single = np.isscalar(x[0])
        solutions = [x] if single else x
        if not self.has_bounds():
            return 0.0 if single else [0.0] * len(solutions)
        penalties = []
        for xi in solutions:
            sampled = gp.pheno(archive[xi]["geno"])  # before the repair ask applied
            penalties.append(float(np.sum(self.gamma * (self.repair(sampled) - sampled) ** 2) / len(sampled)))
        return penalties[0] if single else penalties

    def update(self, function_values, es):
        """pycma's weight update; skipped while no generation had a fitness spread to scale
        the weights by (pycma raises then)."""
        if not self.hist:
            values = sorted(function_values)
            n = 1 + len(values)
            spread = values[3 * n // 4] - values[n // 4]  # pycma's interquartile range
            if not (np.isfinite(spread) and spread > 0):
                return self
        return super().update(function_values, es)
