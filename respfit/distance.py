"""Exact point-to-surface distances: the accelerator behind every error measure.

    d(p, G_R) = min over p' in G_R of |p - p'|

Every distance is exact (the closest point on a triangle, Ericson's region method),
never interpolated. :class:`SurfaceDistance` is built once per *target* surface: an
adaptive octree over the target's bounding box plus a margin stores, per leaf cell,
every triangle that can be nearest to some point of the cell (a provably complete
list); points outside the box take an exact brute-force path. The compiled kernels
are in :mod:`respfit._distance`. The model uses it too (distances to the ribs and the
diaphragm), which is why it is not part of :mod:`respfit.metrics`.

Frames and units: every point array is (n, 3) float64, world mm (LPS); distances mm.
"""

from __future__ import annotations

import hashlib
import math
import time

import numpy as np

from . import _distance as kernels
from .errors import InputError, SettingsError
from ._validation import number, whole_number
from .geometry import Surface, check_points

__all__ = ["SurfaceDistance"]


def _positive(name: str, value, *, allow_zero: bool = False) -> float:
    return number(name, value, low=0.0, low_open=not allow_zero, meaning="mm", error=SettingsError)



# ---------------------------------------------------------------------------
# The accelerator


_TOP_CELL_MM = 32.0  # edge of the top cells is cell_size * 2^L >= this
_MAX_TOP_CELLS = 50_000_000  # a margin beyond this many top cells is a settings error
_ARRAY_NAMES = ("lo", "dims", "h", "node", "stream")
_FORMAT = 3


class SurfaceDistance:
    """Exact distances from points to one target surface, built once per target.

    target : the surface G_R ((n, 3) world mm vertices, (m, 3) faces).
    cell_size : edge of the finest cells, mm (default 1).
    margin : the grid covers the target's bounding box grown by this, mm (default 30;
      simulated surfaces stay near their target). Points outside it still get exact
      distances, by a slower scan of all triangles (bounding-box pruned).
    leaf_size : a cell is split (down to ``cell_size``) while it has more candidates
      than this (default 32: with the tangent-plane bound long lists are cheap, and a
      shallower tree is faster and smaller than with 8 or 64).
    far_field : beyond this distance from the target (mm, default 2), the finest cell
      allowed grows in proportion to the distance (cell_size * d / far_field), which
      bounds memory; far queries scan longer lists but stay exact.

    The structure (see :mod:`respfit._distance`) is a grid of top cells, each an
    octree whose leaves hold every triangle whose distance to the leaf's centre c is
    at most (distance of the nearest triangle to c) + 2 r, r the leaf's
    half-diagonal: a complete list of the triangles that can be nearest to any point
    of the leaf. Each query descends to its leaf and computes exact distances to the
    candidates, nearest-to-centre first, skipping those whose tangent-plane bound
    (the distance to a triangle is convex) exceeds the best so far and stopping once
    no remaining one can be nearer. Points outside the grid are scanned against every
    triangle (bounding-box pruned), so every answer is exact. A degenerate target
    triangle (sin of its smallest angle below 1e-7) counts as its three edges.

    Cost, measured by ``benchmarks/metric.py`` for a 3,996-triangle liver-sized
    target: about 0.3 to 0.5 s to build and 17 MB with the defaults; E_RMS of a
    2,000-vertex surface near the target (5,994 queries) about 0.7 to 1 ms on one
    core of a shared 2-core machine, about 1.2 ms 10 mm away; inside a fit
    (the model's work between queries evicts the structure from the cache) about
    1 to 1.5 ms.
    ``build_seconds``, ``nbytes`` and ``stats`` report it per instance. Rebuilding per
    problem is cheap; :meth:`to_arrays` and :meth:`from_arrays` store and restore the
    structure if a cache is wanted.

    Instances are picklable (plain arrays), for process pools.
    """

    def __init__(self, target: Surface, *, cell_size: float = 1.0, margin: float = 30.0,
                 leaf_size: int = 32, far_field: float = 2.0, _arrays: dict | None = None):
        if not isinstance(target, Surface):
            raise InputError(f"target: expected a respfit.geometry.Surface, got {type(target).__name__}")
        if len(target.faces) == 0:
            raise InputError("target: the surface has no triangles")
        self.target = target
        self.cell_size = _positive("cell_size", cell_size)
        self.margin = _positive("margin", margin, allow_zero=True)
        self.leaf_size = whole_number("leaf_size", leaf_size, error=SettingsError)
        self.far_field = _positive("far_field", far_field)
        v, f = target.vertices, target.faces
        self._tri = kernels.triangle_table(v, f)
        t = v[f]
        self._tmin = np.ascontiguousarray(t.min(axis=1))
        self._tmax = np.ascontiguousarray(t.max(axis=1))
        t0 = time.perf_counter()
        if _arrays is None:
            arrays = self._build()
        else:
            arrays = _arrays
        self._lo = np.ascontiguousarray(arrays["lo"], dtype=np.float64)
        self._dims = np.ascontiguousarray(arrays["dims"], dtype=np.int64)
        self._h = float(arrays["h"])
        self._node = np.ascontiguousarray(arrays["node"], dtype=np.int32)
        self._stream = np.ascontiguousarray(arrays["stream"], dtype=np.int32)
        self._stream_f = self._stream.view(np.float32)
        self.build_seconds = time.perf_counter() - t0

    def __getstate__(self):
        state = dict(self.__dict__)
        del state["_stream_f"]  # a view of _stream: rebuilt on load, not copied
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._stream_f = self._stream.view(np.float32)

    # -- construction -------------------------------------------------------

    def _grid(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The top grid for the target and settings: origin lo (3,) mm, dims (3,), edge h mm."""
        v = self.target.vertices
        levels = max(0, math.ceil(math.log2(_TOP_CELL_MM / self.cell_size)))
        h = self.cell_size * 2.0**levels
        lo = v.min(axis=0) - self.margin
        hi = v.max(axis=0) + self.margin
        cells = np.maximum(1.0, np.ceil((hi - lo) / h))
        if float(np.prod(cells)) > _MAX_TOP_CELLS:
            raise SettingsError(f"margin: got {self.margin:g} mm, which makes a grid of {np.prod(cells):.3g} top "
                                f"cells around a {np.ptp(v, axis=0).max():.0f} mm target; use a margin of at most "
                                "a few hundred mm (points outside the grid still get exact distances)")
        dims = cells.astype(np.int64)
        lo = lo - 0.5 * (dims * h - (hi - lo))  # centre the padded grid on the box
        return lo, dims, h

    def _build(self) -> dict:
        v = self.target.vertices
        m = len(self.target.faces)
        lo, dims, h = self._grid()
        slack = 1e-9 * (1.0 + float(np.abs(v).max()))  # rounding in centres and distances

        idx = np.indices(dims).reshape(3, -1).T  # C order = (ix * ny + iy) * nz + iz
        origins = lo + idx * h
        parent = np.zeros(len(origins), np.int64)
        pstart = np.zeros(1, np.int64)
        pcount = np.full(1, m, np.int64)
        ptri = np.arange(m, dtype=np.int32)
        size = h
        offsets = np.array([[(b >> 0) & 1, (b >> 1) & 1, (b >> 2) & 1] for b in range(8)], dtype=np.float64)
        # per level: child pointer, leaf counts, and the leaves' lists only (interior
        # cells' lists are kept just long enough to seed their children)
        child, counts, tris, lbs, gs = [], [], [], [], []
        n_first = 0
        while True:
            r = size * math.sqrt(3.0) / 2.0
            start, count, dmin, ctri, clb, cg = self._cells(origins + 0.5 * size, r, parent,
                                                              pstart, pcount, ptri, slack)
            child_size = 0.5 * size
            refine = (
                (count > self.leaf_size)
                & (child_size >= self.cell_size * (1.0 - 1e-9))
                & (child_size >= self.cell_size * dmin / self.far_field)
            )
            n_first += len(count)
            ch = np.full(len(count), -1, np.int64)
            ch[refine] = n_first + 8 * np.arange(int(refine.sum()))
            child.append(ch)
            counts.append(np.where(refine, 0, count))
            leaf = ~refine
            keep = np.repeat(start[leaf], count[leaf]) + _ranges(count[leaf])
            tris.append(ctri[keep])
            lbs.append(clb[keep])
            gs.append(cg[keep])
            if not refine.any():
                break
            sel = np.flatnonzero(refine)
            keep = np.repeat(start[sel], count[sel]) + _ranges(count[sel])
            ptri = ctri[keep]
            pcount = count[sel]
            pstart = np.concatenate([[0], np.cumsum(pcount)[:-1]]).astype(np.int64)
            origins = (origins[sel][:, None, :] + offsets[None] * child_size).reshape(-1, 3)
            parent = np.repeat(np.arange(len(sel)), 8)
            size = child_size
            del start, count, dmin, ctri, clb, cg, keep

        counts = np.concatenate(counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        node, stream = kernels.pack_tree(np.concatenate(child), int(np.prod(dims)), starts, counts,
                                    np.concatenate(tris), np.concatenate(lbs), np.ascontiguousarray(np.concatenate(gs)))
        return {"lo": lo, "dims": dims, "h": h, "node": node, "stream": stream}

    def _cells(self, centres, r, parent, pstart, pcount, ptri, slack, chunk_entries=1 << 21):
        """Candidate lists of cells, computed in chunks so that the scratch space
        (a parent's list per cell) stays bounded."""
        need = pcount[parent]
        bounds = [0]
        acc = 0
        for i, n in enumerate(need.tolist()):
            if acc and acc + n > chunk_entries:
                bounds.append(i)
                acc = 0
            acc += n
        bounds.append(len(need))
        parts = []
        offset = 0
        for a, b in zip(bounds[:-1], bounds[1:]):
            start, count, dmin, ctri, clb, cg = kernels.cell_candidates(
                centres[a:b], r, parent[a:b], pstart, pcount, ptri, self._tri, slack, int(need[a:b].sum()))
            parts.append((start + offset, count, dmin, ctri.copy(), clb.copy(), cg.copy()))
            offset += len(ctri)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(6))

    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(self.target.vertices.tobytes())
        h.update(self.target.faces.tobytes())
        h.update(repr((_FORMAT, self.cell_size, self.margin, self.leaf_size, self.far_field)).encode())
        return h.hexdigest()

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The built structure as plain arrays (for ``numpy.savez``), with the
        settings and a fingerprint of the target so that :meth:`from_arrays` refuses a
        structure built for another surface."""
        return {
            "lo": self._lo, "dims": self._dims, "h": np.float64(self._h), "node": self._node, "stream": self._stream,
            "settings": np.array([self.cell_size, self.margin, self.leaf_size, self.far_field]),
            "fingerprint": np.array(self._fingerprint()),
        }

    @classmethod
    def from_arrays(cls, target: Surface, arrays) -> "SurfaceDistance":
        """Restore a structure saved with :meth:`to_arrays` for the same ``target``
        (an InputError if the arrays are incomplete or were built for another
        surface or other settings)."""
        missing = [k for k in (*_ARRAY_NAMES, "settings", "fingerprint") if k not in arrays]
        if missing:
            raise InputError(f"SurfaceDistance.from_arrays: missing arrays {missing}; save with to_arrays()")
        try:
            cs, mg, ls, ff = (float(x) for x in np.asarray(arrays["settings"]))
        except (TypeError, ValueError):
            raise InputError("SurfaceDistance.from_arrays: malformed 'settings' (expected 4 numbers); "
                             "rebuild with SurfaceDistance(target)") from None
        out = cls(target, cell_size=cs, margin=mg, leaf_size=int(ls), far_field=ff,
                  _arrays={k: arrays[k] for k in _ARRAY_NAMES})
        if str(np.asarray(arrays["fingerprint"])) != out._fingerprint():
            raise InputError(
                "SurfaceDistance.from_arrays: the arrays were built for another target surface "
                "(fingerprint mismatch); rebuild with SurfaceDistance(target)"
            )
        lo, dims, h = out._grid()
        if not (np.array_equal(out._lo, lo) and np.array_equal(out._dims, dims) and out._h == h):
            raise InputError("SurfaceDistance.from_arrays: the grid (lo, dims, h) is not the one these settings "
                             "give for this target; rebuild with SurfaceDistance(target)")
        if not kernels.check_tree(out._node, int(np.prod(out._dims)), out._stream, len(target.faces)):
            raise InputError("SurfaceDistance.from_arrays: inconsistent arrays; rebuild with SurfaceDistance(target)")
        return out

    # -- queries ------------------------------------------------------------

    @property
    def nbytes(self) -> int:
        """Memory held by the structure (octree, candidate lists, triangle table), bytes."""
        return sum(a.nbytes for a in (self._node, self._stream, self._tri, self._tmin, self._tmax))

    @property
    def stats(self) -> dict:
        """Size of the structure: nodes, leaves, candidate entries, mean and max per
        leaf, top grid dimensions, bytes, build seconds."""
        leaves = self._node < 0
        c = self._stream[-self._node[leaves] - 1]
        return {"nodes": len(self._node), "leaves": int(leaves.sum()), "entries": int(c.sum()),
                "mean_per_leaf": float(c.mean()), "max_per_leaf": int(c.max()),
                "top_dims": tuple(int(x) for x in self._dims), "nbytes": self.nbytes,
                "build_seconds": self.build_seconds}

    def _args(self):
        return (self._tri, self._tmin, self._tmax, self._lo, self._h, self._dims, self._node,
                self._stream, self._stream_f)

    def distance(self, points) -> np.ndarray:
        """Exact distance (n,) float64 mm from each point ((n, 3) world mm) to the target."""
        p = check_points("points", points)
        d, _, _ = kernels.query_points(p, *self._args(), False)
        return d

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distances (n,) mm, closest points on the target (n, 3) world mm and the
        index (n,) int64 of the target triangle holding each (the first found on ties)."""
        p = check_points("points", points)
        d, t, q = kernels.query_points(p, *self._args(), True)
        return d, q, t


def _ranges(counts: np.ndarray) -> np.ndarray:
    """concatenate(arange(c) for c in counts), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    ends = np.cumsum(counts)
    return np.arange(total) - np.repeat(ends - counts, counts)
