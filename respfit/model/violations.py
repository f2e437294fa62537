"""How far a simulation leaves the ChainMail links outside their limits.

A fitted parameter set is a simulation the model *reached*, not necessarily one it
*satisfies*: when hard constraints conflict (a tendon node displaced next to a
rib-fixed one, attached liver nodes that the diaphragm pulls apart) the solve spreads
the conflict over the links and reports the residual (docs/method.md section 3,
**Decision (well-posedness)**). This module measures that residual over every link of
both organs, for results and for the penalty a fitness may add (``rms_mm`` per organ).

Per link ``(a, b)`` with rest length ``L`` and direction ``u`` the violation is the
distance (mm) from the current offset ``x_b - x_a`` to its allowed cylinder
``(1 - c) L <= d . u <= (1 + s) L``, ``|d - (d . u) u| <= h L``
(:mod:`respfit.model.chainmail`), 0 inside it.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .._validation import number
from . import chainmail as cm
from .parameters import INDEX, N_PARAMETERS, limit_names

__all__ = ["DEFAULT_TOLERANCE_MM", "link_residuals", "link_violations", "rms_mm"]

#: A link violated by at most this (mm) counts as within its limits: the relaxation's
#: stated feasible tolerance (``chainmail.FEASIBLE_TOLERANCE_MM``).
DEFAULT_TOLERANCE_MM = cm.FEASIBLE_TOLERANCE_MM


def link_residuals(model, params, simulation=None) -> dict[str, np.ndarray]:
    """Organ -> ``(k,)`` violation (mm) of each link of the organ's link graph.

    model : a :class:`~respfit.model.respiration.RespirationModel`; params : the (15,)
    vector that was simulated; simulation : its :class:`Simulation` (run here if None).
    """
    p = model.space.validate(params, within_ranges=False)
    if p.ndim != 1:
        raise InputError(f"link_residuals: expected one ({N_PARAMETERS},) parameter vector, got shape {p.shape}")
    sim = model.run(p) if simulation is None else simulation
    out = {}
    for organ, graph in model.graphs.items():
        x = np.asarray(sim.nodes[organ], dtype=np.float64)
        if x.shape != graph.rest.shape:
            raise InputError(f"link_residuals: {organ} simulation has nodes of shape {x.shape}, the model "
                             f"{graph.rest.shape}; give the simulation of this model")
        lo, hi, rad = cm.link_limits(graph, *(p[INDEX[name]] for name in limit_names(organ)))
        d = x[graph.links[:, 1]] - x[graph.links[:, 0]]
        _, v2 = cm.link_corrections(d, graph.directions, lo, hi, rad)
        out[organ] = np.sqrt(v2)
    return out


def link_violations(model, params, simulation=None, *, tolerance_mm: float = DEFAULT_TOLERANCE_MM) -> dict:
    """Per organ and for both together: ``links`` (count), ``violated_fraction`` (links
    violated by more than ``tolerance_mm``), ``max_mm`` (largest violation) and
    ``rms_mm`` (RMS of the violations over all links, 0 for a feasible simulation).

    Returns ``{organ: {...} for each deformed organ, "all": {...}}`` of numbers.
    """
    number("link_violations: tolerance_mm", tolerance_mm, low=0.0, meaning="mm")
    res = link_residuals(model, params, simulation)
    out = {o: _summary(r, tolerance_mm) for o, r in res.items()}
    out["all"] = _summary(np.concatenate(list(res.values())), tolerance_mm)
    return out


def rms_mm(residuals) -> float:
    """The RMS (mm) of ``(k,)`` link violations; 0 for none (or None): the violation
    penalty's per-organ term (:class:`respfit.problem.RespirationProblem`)."""
    if residuals is None or len(residuals) == 0:
        return 0.0
    r = np.asarray(residuals, dtype=np.float64)
    return float(np.sqrt(np.mean(r * r)))


def _summary(r: np.ndarray, tol: float) -> dict:
    n = int(r.size)
    return {"links": n, "violated_fraction": float(np.count_nonzero(r > tol) / n) if n else 0.0,
            "max_mm": float(r.max()) if n else 0.0, "rms_mm": rms_mm(r)}
