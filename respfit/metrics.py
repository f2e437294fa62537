"""The surface errors of docs/method.md section 4: E_RMS, mean, Hausdorff, symmetric.

    E_RMS(G_S, G_R) = sqrt( (1/area(G_S)) * integral over p in G_S of d(p, G_R)^2 dS )

one-sided (simulated G_S to real G_R) and area-weighted, as in the source. Two
pieces, each built once and reused for every evaluation of a fit, come from their
own modules: the exact distances (:class:`respfit.distance.SurfaceDistance`, one per
target surface) and the sample points of a quadrature rule
(:class:`respfit.quadrature.Quadrature`, one per simulated-surface connectivity).
:class:`SurfaceMetric` joins them: ``rms(vertices)`` is the per-evaluation call of the
fitting problem, ``error(vertices)`` gives rms, mean and Hausdorff.

With a :class:`respfit.field_of_view.FieldOfView` (the target organ touches its
image's border), the sample points of the simulated surface outside the kept region
get zero weight and E_RMS is normalised by the area kept (docs/method.md section 4);
``SurfaceError.excluded_fraction`` is the share of the area left out. Without one
the computation is the fused compiled pass, unchanged.

Frames and units: every point array is (n, 3) float64, world mm (LPS); distances
are mm, areas mm^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _distance as kernels
from .distance import SurfaceDistance
from ._validation import known_keys
from .errors import InputError, SettingsError
from .geometry import Surface, check_vertices
from .quadrature import DEFAULT_RULE, Quadrature

__all__ = [
    "SurfaceError",
    "SurfaceMetric",
    "SymmetricError",
    "surface_error",
    "symmetric_error",
    "vertex_distances",
]


# ---------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class SurfaceError:
    """One-sided errors of a surface against a target (docs/method.md section 4), mm.

    rms : E_RMS, the area-weighted root mean square distance.
    mean : the area-weighted mean distance.
    max : the Hausdorff (one-sided) distance, max over sample points and the vertices
      that faces use.
    area : area of the measured surface, mm^2 (the part kept, with a field of view);
    n_samples : quadrature points used. excluded_fraction : the share of the surface's
    area left out by the field-of-view rule (0 without one).
    """

    rms: float
    mean: float
    max: float
    area: float
    n_samples: int
    excluded_fraction: float = 0.0


@dataclass(frozen=True)
class SymmetricError:
    """Errors both ways between surfaces a and b, mm.

    rms, mean, max : the larger of the two one-sided values (the convention of Metro
    and MESH for the symmetric Hausdorff distance, applied to all three).
    a_to_b, b_to_a : the one-sided :class:`SurfaceError` of each direction.
    """

    rms: float
    mean: float
    max: float
    a_to_b: SurfaceError
    b_to_a: SurfaceError


class SurfaceMetric:
    """Errors of a moving surface (fixed faces, moving vertices) against one target.

    E_RMS as docs/method.md section 4 defines it: one-sided (simulated G_S to real G_R),
    area-weighted over G_S by a quadrature rule on its triangles (not over vertices
    alone), every distance exact. Build one per (organ, target state) of a fitting
    problem; :meth:`rms` is the per-evaluation call.

    faces : (m, 3) int64 faces of the simulated surface G_S (they never change).
    target : the real surface G_R, or a :class:`SurfaceDistance` already built for it
      (share one between metrics of the same target).
    rule, subdivisions : the quadrature rule (:class:`Quadrature`).
    distance_options : settings of :class:`SurfaceDistance` when ``target`` is a Surface.
    field_of_view : a :class:`respfit.field_of_view.FieldOfView` of the target, or
      None: the part of the surface outside it is left out (see the module text).

    Per evaluation only the sample points and triangle areas of the current vertices
    are computed, fused with the distance queries in one compiled pass (without a
    field of view; with one, the samples are clipped first, in numpy).
    """

    def __init__(self, faces, target, *, rule: str = DEFAULT_RULE,
                 subdivisions: int = 1, distance_options: dict | None = None, field_of_view=None):
        from .field_of_view import FieldOfView

        if field_of_view is not None and not isinstance(field_of_view, FieldOfView):
            raise InputError(f"field_of_view: expected a respfit.field_of_view.FieldOfView or None, "
                             f"got {type(field_of_view).__name__}")
        self.quadrature = Quadrature(faces, rule=rule, subdivisions=subdivisions)
        self.distance = _as_distance(target, distance_options)
        self.field_of_view = field_of_view

    def _moments(self, vertices, with_vertices: bool):
        """(area kept mm^2, integral of d^2, integral of d, max d, excluded fraction)."""
        q = self.quadrature
        v = check_vertices(vertices, q.faces)
        if self.field_of_view is not None:
            return self._clipped_moments(v, with_vertices)
        area, s2, s1, dmax = kernels.surface_moments(v, q.faces, q.face, q.bary, q.share_start, q.share_face,
                                                q.share_weight, with_vertices, q.used_vertices, *self.distance._args())
        if not area > 0.0:
            raise InputError("vertices: the surface has zero area; E_RMS is undefined")
        return area, s2, s1, dmax, 0.0

    def _clipped_moments(self, v: np.ndarray, with_vertices: bool):
        """The moments over the samples inside the field of view (zero weight for the
        rest). If the rule would leave out the whole surface, nothing is left out."""
        points, weights = self.quadrature.sample(v)
        total = float(weights.sum())
        if not total > 0.0:
            raise InputError("vertices: the surface has zero area; E_RMS is undefined")
        keep = self.field_of_view.inside(points)
        if not keep.any():
            keep[:] = True
        w = weights[keep]
        d = self.distance.distance(points[keep])
        area = float(w.sum())
        s2, s1, dmax = float(w @ (d * d)), float(w @ d), float(d.max(initial=0.0))
        if with_vertices:
            used = v[self.quadrature.used_vertices]
            inside = used[self.field_of_view.inside(used)]
            if len(inside):
                dmax = max(dmax, float(self.distance.distance(inside).max()))
        return area, s2, s1, dmax, (1.0 - area / total) if area < total else 0.0

    def rms(self, vertices) -> float:
        """E_RMS (mm) of the surface with these vertices ((n, 3) world mm): the fast path."""
        area, s2, _, _, _ = self._moments(vertices, False)
        return math.sqrt(max(s2, 0.0) / area)

    def error(self, vertices) -> SurfaceError:
        """E_RMS, mean and Hausdorff (max over sample points and the vertices faces use,
        those kept by the field of view), mm, and the fraction of area left out."""
        area, s2, s1, dmax, excluded = self._moments(vertices, True)
        return SurfaceError(rms=math.sqrt(max(s2, 0.0) / area), mean=s1 / area, max=dmax,
                            area=area, n_samples=self.quadrature.n_samples, excluded_fraction=excluded)

    def vertex_distances(self, vertices) -> np.ndarray:
        """Distance (n,) mm of every vertex to the target (for error-map meshes); NaN
        for the vertices a field of view leaves out (not compared)."""
        v = check_vertices(vertices, self.quadrature.faces)
        d = self.distance.distance(v)
        if self.field_of_view is not None:
            d[~self.field_of_view.inside(v)] = np.nan
        return d

    def sample_distances(self, vertices) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample points (U, 3) world mm, their area weights (U,) mm^2 and their
        distances (U,) mm: the terms of the E_RMS sum, for inspection and checks."""
        points, weights = self.quadrature.sample(vertices)
        return points, weights, self.distance.distance(points)


_DISTANCE_OPTIONS = ("cell_size", "margin", "leaf_size", "far_field")


def _distance_options(options: dict | None) -> dict:
    if options is not None and not isinstance(options, dict):
        raise SettingsError(f"distance_options: expected a dict of SurfaceDistance settings, got {type(options).__name__}")
    options = dict(options or {})
    known_keys("distance_options", options, tuple(_DISTANCE_OPTIONS), what="setting", error=SettingsError)
    return options


def _as_distance(target, options) -> SurfaceDistance:
    if isinstance(target, SurfaceDistance):
        if options:
            raise SettingsError("distance_options: only used when target is a Surface, not a SurfaceDistance")
        return target
    if isinstance(target, Surface):
        return SurfaceDistance(target, **_distance_options(options))
    raise InputError(f"target: expected a Surface or a SurfaceDistance, got {type(target).__name__}")


def surface_error(simulated: Surface, target, *, rule: str = DEFAULT_RULE,
                  subdivisions: int = 1, distance_options: dict | None = None) -> SurfaceError:
    """One-sided errors of ``simulated`` against ``target`` (a Surface or a
    SurfaceDistance): E_RMS, mean, Hausdorff, mm. For repeated evaluations build a
    :class:`SurfaceMetric` once instead."""
    if not isinstance(simulated, Surface):
        raise InputError(f"simulated: expected a respfit.geometry.Surface, got {type(simulated).__name__}")
    metric = SurfaceMetric(simulated.faces, _as_distance(target, distance_options),
                           rule=rule, subdivisions=subdivisions)
    return metric.error(simulated.vertices)


def symmetric_error(a: Surface, b: Surface, *, rule: str = DEFAULT_RULE,
                    subdivisions: int = 1, distance_options: dict | None = None) -> SymmetricError:
    """Errors both ways between surfaces ``a`` and ``b`` (builds an accelerator for
    each: for reports, not for the fitting loop, which uses the one-sided E_RMS)."""
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, Surface):
            raise InputError(f"{name}: expected a respfit.geometry.Surface, got {type(s).__name__}")
    kw = dict(rule=rule, subdivisions=subdivisions, distance_options=distance_options)
    ab = surface_error(a, b, **kw)
    ba = surface_error(b, a, **kw)
    return SymmetricError(rms=max(ab.rms, ba.rms), mean=max(ab.mean, ba.mean), max=max(ab.max, ba.max),
                          a_to_b=ab, b_to_a=ba)


def vertex_distances(surface: Surface, target, *, distance_options: dict | None = None) -> np.ndarray:
    """Distance (n,) mm of every vertex of ``surface`` to ``target`` (a Surface or a
    SurfaceDistance): the scalar of an error-map mesh."""
    if not isinstance(surface, Surface):
        raise InputError(f"surface: expected a respfit.geometry.Surface, got {type(surface).__name__}")
    return _as_distance(target, distance_options).distance(surface.vertices)
