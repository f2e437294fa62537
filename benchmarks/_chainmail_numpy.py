"""A vectorised numpy implementation of respfit's ChainMail solve, the same arithmetic
as :func:`respfit.model.chainmail.solve_unchecked` (spreading and relaxation
vectorised over all links, the inherently sequential placement a Python loop): the
reference benchmarks/model.py measures the numba kernel against. Not part of the
product: the tests check the kernel against their own plain oracle."""

from __future__ import annotations

import numpy as np

from respfit.model import chainmail as cm
from respfit.model.chainmail import SPREAD_MOMENTUM, SPREAD_OMEGA, LinkGraph


_correction_np = cm.link_corrections


def _bfs_order_np(graph: LinkGraph, hard: np.ndarray) -> np.ndarray:
    """The BFS order of ``respfit.model.chainmail._levels`` (hard nodes in index order, then discovery
    order scanning each node's CSR neighbours), level by level in numpy."""
    n = graph.n_nodes
    seen = hard.copy()
    frontier = np.flatnonzero(hard)
    out = [frontier]
    indptr, nbr = graph.indptr, graph.neighbours
    while len(frontier):
        starts, ends = indptr[frontier], indptr[frontier + 1]
        counts = ends - starts
        idx = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        cand = nbr[idx]
        cand = cand[~seen[cand]]
        _, first = np.unique(cand, return_index=True)
        frontier = cand[np.sort(first)]
        seen[frontier] = True
        out.append(frontier)
    return np.concatenate(out) if n else np.zeros(0, dtype=np.int64)


def _solve_numpy(graph, lim_e, lo, hi, rad, weight, target, placement_iterations, spread_sweeps, sweeps, eps2, eps_reg,
                 momentum, soft2):
    n = graph.n_nodes
    hard = weight >= 1.0
    free = ~hard
    order = _bfs_order_np(graph, hard)
    indptr, nbr, ue = graph.indptr, graph.neighbours, graph.entry_directions
    lo_e, hi_e, rad_e = lim_e[:, 0], lim_e[:, 1], lim_e[:, 2]
    x = graph.rest.copy()
    x[hard] = target[hard]
    soft = (weight > 0) & free
    kappa = np.zeros(n)
    kappa[soft] = weight[soft] / (1.0 - weight[soft])
    # placement: inherently sequential (each node reads the nodes placed before it, and
    # each projection the result of the previous one), so this part is a Python loop
    placed = hard.copy()
    for j in order:
        if hard[j]:
            continue
        e = np.arange(indptr[j], indptr[j + 1])
        e = e[placed[nbr[e]]]
        y = graph.rest[j].copy()
        xi = x[nbr[e]]
        for _ in range(placement_iterations):
            m = 0
            for k in range(len(e)):
                c, v = _correction_np((y - xi[k])[None, :], ue[e[k]][None, :], lo_e[e[k]:e[k] + 1],
                                      hi_e[e[k]:e[k] + 1], rad_e[e[k]:e[k] + 1])
                if v[0] > eps2:
                    y = y + c[0]
                    m += 1
            if m == 0:
                break
        placed[j] = True
        x[j] = weight[j] * target[j] + (1.0 - weight[j]) * y
    level_out = ~np.isin(np.arange(n), order)
    out = level_out & soft
    x[out] = weight[out, None] * target[out] + (1.0 - weight[out, None]) * graph.rest[out]
    # sweeps over the links with a non-hard end, vectorised; per-node sums by bincount
    links = graph.links
    act = ~(hard[links[:, 0]] & hard[links[:, 1]])
    la, lb = links[act, 0], links[act, 1]
    u, llo, lhi, lrad = graph.directions[act], lo[act], hi[act], rad[act]

    def link_corrections(pos):
        c, v = _correction_np(pos[lb] - pos[la], u, llo, lhi, lrad)
        bad = v > eps2
        return c * bad[:, None], v, bad

    def node_sums(ca, cb):
        return np.stack([np.bincount(la, weights=ca[:, k], minlength=n) + np.bincount(lb, weights=cb[:, k], minlength=n)
                         for k in range(3)], axis=1)

    # spreading (Jacobi, mean correction of the violated links, soft counts)
    share_b = np.where(hard[la], 1.0, 0.5)[:, None]
    share_a = np.where(hard[lb], 1.0, 0.5)[:, None]
    spread_done = 0
    still = 0
    xp = x.copy()
    for _ in range(spread_sweeps):
        c, v, bad = link_corrections(x)
        w = np.where(bad, np.minimum(1.0, v / soft2), 0.0)
        g = node_sums(-share_a * c, share_b * c)
        m = np.maximum(1.0, np.bincount(la, weights=w, minlength=n) + np.bincount(lb, weights=w, minlength=n))
        new = x.copy()
        new[free] = x[free] + SPREAD_OMEGA * g[free] / m[free, None] + SPREAD_MOMENTUM * (x[free] - xp[free])
        spread_done += 1
        still = still + 1 if np.array_equal(new, x) else 0
        xp, x = x, new
        if still == 2:
            break
    # relaxation: a fixed number of accelerated, regularised Jacobi gradient steps
    deg = np.diff(indptr).astype(np.float64)
    step = np.zeros(n)
    has = deg > 0
    step[has] = 1.0 / ((graph.lipschitz + eps_reg + kappa[has]) * deg[has])
    x0 = x.copy()
    y = x.copy()
    done = 0
    for _ in range(sweeps):
        c, _v, _bad = link_corrections(y)
        g = node_sums(-c, c)
        g -= (eps_reg * deg)[:, None] * (y - x0)
        g += np.where((kappa > 0)[:, None], (kappa * deg)[:, None] * (target - y), 0.0)
        xn = x.copy()
        xn[free] = y[free] + step[free, None] * g[free]
        yn = xn + momentum * (xn - x)
        done += 1
        if np.array_equal(xn, x) and np.array_equal(yn, y):
            break
        x, y = xn, yn
    return x, spread_done, done


def solve_unchecked(graph: LinkGraph, weight, target, lo, hi, rad, opts: cm.SolverSettings) -> cm.ChainMailResult:
    """:func:`respfit.model.chainmail.solve_unchecked`, in numpy."""
    eps_reg = opts.regularisation
    q = eps_reg / (graph.lipschitz + eps_reg)
    momentum = (1.0 - np.sqrt(q)) / (1.0 + np.sqrt(q))
    lim_e = cm._entry_limits(graph.link_of, lo, hi, rad)
    x, spread, done = _solve_numpy(graph, lim_e, lo, hi, rad, weight, target, opts.placement_iterations,
                                   opts.spread_sweeps, opts.sweeps, cm.VIOLATION_EPS**2, eps_reg, momentum,
                                   cm.SPREAD_SOFTNESS_MM**2)
    hard = weight >= 1.0
    worst, worst_hard, count = cm._residual_numba(x, graph.links, graph.directions, lo, hi, rad, hard,
                                                  cm.VIOLATION_EPS**2)
    disp = x - graph.rest
    n_moved = int(np.count_nonzero((np.einsum("ij,ij->i", disp, disp) > cm.MOVED_EPS**2) & ~hard))
    return cm.ChainMailResult(positions=x, residual=float(worst), residual_hard=float(worst_hard),
                              n_violated=int(count), n_moved=n_moved, spread_sweeps=int(spread), sweeps=int(done))


class NumpyKernel:
    """Stands in for respfit.model.chainmail inside respiration.py (see benchmarks/model.py)."""

    solve_unchecked = staticmethod(solve_unchecked)
