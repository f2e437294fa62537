"""One CMA-ES run (pycma's ``CMAEvolutionStrategy``) on the unit cube, from a given
mean and step size, drawing its randomness from a numpy Generator.

This is the engine the staged fit (:mod:`respfit.optimizers.staged`) runs in each of
its stages; it is not an optimiser of its own (the ``cma`` plugin is the registered
CMA-ES with restarts). pycma's ``seed`` option seeds numpy's global random state,
which a checkpoint does not hold, so pycma gets its normal samples from the run's
generator through its ``randn`` option (with ``seed=nan``); in ask/tell that is its
only source of randomness, and the whole object pickles.

Bounds: pycma's ``BoundTransform`` on ``[0, 1]^d``, so every solution it asks for is
inside the cube.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CMARun", "default_population"]


def default_population(dim: int) -> int:
    """pycma's default population size ``4 + floor(3 ln d)`` (12 for d = 15)."""
    return 4 + int(3 * math.log(dim))


class _Normal:
    """pycma's ``randn(lam, N)``: standard normal draws from a numpy Generator (picklable)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __call__(self, *shape):
        return self.rng.standard_normal(shape)


class CMARun:
    """One pycma CMA-ES run on ``[0, 1]^d``.

    mean : ``(d,)`` start (inside the cube). sigma : initial step size (unit-cube
    units). popsize : lambda. rng : the run's generator. options : further pycma
    options (e.g. ``tolx``).
    """

    def __init__(self, mean, sigma: float, *, popsize: int, rng: np.random.Generator, options: dict | None = None):
        import cma

        mean = np.clip(np.asarray(mean, dtype=np.float64), 0.0, 1.0)
        opts = {"bounds": [0.0, 1.0], "BoundaryHandler": cma.BoundTransform, "seed": math.nan,
                "randn": _Normal(rng), "popsize": int(popsize),
                "verbose": -9, "verb_disp": 0, "verb_log": 0, "verb_time": False, **dict(options or {})}
        self.es = cma.CMAEvolutionStrategy(mean, float(sigma), opts)
        self.popsize = int(self.es.sp.popsize)
        self._raw = None

    def ask(self) -> np.ndarray:
        """``(popsize, d)`` solutions in the cube."""
        self._raw = np.array(self.es.ask(), dtype=np.float64)
        return np.clip(self._raw, 0.0, 1.0)

    def tell(self, fitness) -> None:
        """The fitness ``(popsize,)`` of the last :meth:`ask`'s solutions, in order."""
        raw, self._raw = self._raw, None
        self.es.tell(list(raw), [float(f) for f in fitness])

    def stop(self) -> dict:
        """pycma's termination criteria that fired (empty: go on)."""
        return dict(self.es.stop())

    @property
    def sigma(self) -> float:
        return float(self.es.sigma)

    @property
    def mean(self) -> np.ndarray:
        """``(d,)`` the distribution's mean (in the cube)."""
        return np.clip(np.array(self.es.mean, dtype=np.float64), 0.0, 1.0)

    @property
    def axis_ratio(self) -> float | None:
        D = self.es.D
        return None if D is None else float(np.max(D) / np.min(D))

    @property
    def scale(self) -> float:
        """sigma times the largest standard deviation factor: the widest spread of the
        distribution along any axis (unit-cube units)."""
        D = self.es.D
        return self.sigma * (1.0 if D is None else float(np.max(D)))
