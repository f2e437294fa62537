"""The baseline every fit must beat besides no motion: the best rigid translation of
each organ.

Per organ, the reference surface moved by one translation ``t`` (3 parameters, world
mm), chosen to minimise the same E_RMS the fit minimises (the problem's own metric,
quadrature and field-of-view rule included) against the target surface. A respiration
model that moves an organ no better than a translation has not earned its 15
parameters: on real breathing the diaphragm's dome deforms, the liver slides and
tilts, and a translation cannot follow either.

The minimisation is Powell's method from two starts (no translation, and the shift of
the area-weighted centroids of the reference and target surfaces), the better kept:
deterministic, a few hundred metric evaluations (a fraction of a second) per organ.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rigid_translation"]

#: Powell's stopping tolerances: the translation to 1 micrometre, E_RMS to 1e-6 mm.
XTOL_MM = 1e-3
FTOL_MM = 1e-6


def _centroid(surface) -> np.ndarray:
    """(3,) the area-weighted centroid of a surface's triangles, world mm."""
    area = surface.triangle_areas
    return (area[:, None] * surface.vertices[surface.faces].mean(axis=1)).sum(axis=0) / max(area.sum(), 1e-12)


def rigid_translation(problem) -> dict:
    """Per objective organ of a :class:`respfit.problem.RespirationProblem`: the best
    translation of its reference surface onto the target, ``{"translation_mm": [tx,
    ty, tz], "rms_mm", "mean_mm", "hausdorff_mm", "fov_excluded_fraction"}`` (the
    errors as :meth:`~respfit.problem.RespirationProblem.identity_report` gives them)."""
    from scipy.optimize import minimize

    out = {}
    for organ in problem.objective_names:
        metric = problem.metrics[organ]
        rest = problem.model.surfaces[organ].vertices

        def rms(t, metric=metric, rest=rest):
            return metric.rms(rest + np.asarray(t, dtype=np.float64))

        starts = (np.zeros(3), _centroid(problem.targets[organ]) - _centroid(problem.model.surfaces[organ]))
        best = min((minimize(rms, x0, method="Powell", options={"xtol": XTOL_MM, "ftol": FTOL_MM})
                    for x0 in starts), key=lambda r: float(r.fun))
        t = np.asarray(best.x, dtype=np.float64)
        e = metric.error(rest + t)
        out[organ] = {"translation_mm": [float(v) for v in t], "rms_mm": e.rms, "mean_mm": e.mean,
                      "hausdorff_mm": e.max, "fov_excluded_fraction": e.excluded_fraction}
    return out
