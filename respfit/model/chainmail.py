"""The generalised 3D ChainMail kernel on an unstructured tetrahedral mesh.

Links are the edges of the tetrahedral mesh (:attr:`respfit.geometry.TetMesh.edges`).
Link ``e = (a, b)`` has the rest vector ``r = X_b - X_a`` (length ``L``, direction
``u``). The current offset ``d = x_b - x_a`` is allowed in the cylinder

    (1 - c) L <= d . u <= (1 + s) L      and      |d - (d . u) u| <= h L

(docs/method.md section 3, **Decision**: along/perpendicular to the rest direction; Gibson's
per-axis box on a regular lattice is its special case). The nearest allowed offset is
found by clamping the along component and the perpendicular length separately, which
is the exact Euclidean projection onto the cylinder.

**Decision (well-posedness)**, as implemented here. Every node has a hard weight
``W`` in [0, 1] and a target position: ``W == 1`` is a hard node (a sponsor placed at
its target, or a fixed node whose target is its rest position; hard nodes never
move), ``W == 0`` a free node, ``0 < W < 1`` a soft node (only in the optional
smooth-membership setting of the respiration model). The solve has four stages:

1. *Order.* Breadth-first order over the rest links from the hard nodes (hard nodes
   by index, then discovery order, neighbours by index). It depends only on the rest
   mesh and the hard set, never on positions. Nodes with no path to a hard node are
   not reached and stay at rest.
2. *Placement (the ChainMail propagation).* In that order each non-hard node starts
   at its rest position and is moved onto the allowed region of each of its links to
   already placed nodes in turn (cyclic projections, ``placement_iterations`` passes,
   stopping once none is violated): the nearest-point move of ChainMail, so looser
   limits propagate less far. A soft node ends at ``W * target + (1 - W) * placed``.
3. *Spreading.* A fixed number (``spread_sweeps``, :data:`DEFAULT_SPREAD_SWEEPS` = 10)
   of order-independent Jacobi sweeps: every non-hard node moves by
   :data:`SPREAD_OMEGA` (1.5, over-relaxed) times the mean correction of its violated
   links (all of it toward a hard neighbour, half toward a non-hard one, which moves
   the other half), plus :data:`SPREAD_MOMENTUM` (0.5) times its move in the previous
   sweep (heavy ball). In the mean a link counts
   ``min(1, (violation / SPREAD_SOFTNESS_MM)^2)`` and the count is at least 1, so the
   step is continuous in the positions (a plain count would jump when a link starts
   to be violated). These sweeps are part of the model's definition, like the
   placement: they are not run to convergence, so changing their count changes the
   model where hard constraints conflict, as changing the placement rule would
   (measured on the demo phantom: 10 -> 20 sweeps moves nodes by 1.4 mm median, 3.4 mm
   at most over 30 random vectors); the doubling criterion applies to the relaxation.
4. *Relaxation.* A fixed number (``sweeps``, :data:`DEFAULT_SWEEPS` = 16) of
   order-independent Jacobi (degree-preconditioned gradient) sweeps with constant
   Nesterov momentum on the strongly convex energy
   ``E(x) = 1/2 sum_links dist(x_j - x_i, allowed)^2 + eps/2 sum_nodes deg_j |x_j - x0_j|^2
   (+ 1/2 sum kappa_j deg_j |x_j - target_j|^2`` for soft nodes,
   ``kappa = W / (1 - W)``), with ``x0`` the spread placement and ``eps`` =
   :data:`REGULARISATION` = 0.5. E has one minimiser; with ``q = eps / (lambda + eps)``
   (``lambda`` <= 2 the largest eigenvalue of the degree-normalised graph Laplacian,
   computed once per mesh) the momentum is ``(1 - sqrt q) / (1 + sqrt q)`` and the error
   contracts by about ``1 - sqrt q`` (about 0.5) per sweep, independent of mesh size;
   the fixed count meets the stated tolerance: doubling the relaxation sweeps changes no
   node by more than :data:`DOUBLING_TOLERANCE_MM` = 0.01 mm (measured over 201
   parameter vectors, 200 of them uniform random, on demo-phantom bundles of 2,500 and
   5,100 nodes: at most 0.0016 and 0.0024 mm; tested on conflicting constraints in
   tests/test_chainmail.py). Without the ``eps`` term the minimisers form a set when
   hard constraints conflict, and sweeps drift along it without end; the price of the
   term is that a link the placement and spreading left violated keeps part of its
   violation even when the constraints do not conflict (bounded in the tests by
   :data:`FEASIBLE_TOLERANCE_MM` = 0.1 mm; measured 0.0004 to 0.063 mm on twelve small
   fTetWild meshes, 0.05 to 0.75 mm after a single breadth-first pass). A sweep that
   changes nothing ends the relaxation early (every later sweep would change nothing
   either), so the result is that of the fixed count.

The residual (largest remaining link violation, mm) is reported separately for links
with at least one non-hard end and for links between two hard nodes (set by the
boundary conditions alone; no node can act on it). With conflicting hard constraints
the relaxation spreads the conflict over the free nodes between them (least squares,
pulled toward the ChainMail placement).

Why these counts (measured on the demo phantom): a relaxation run to convergence at a
weak pull (eps = 0.02) needs 45 to 110 sweeps and about 40 ms per simulation at 3,018
+ 2,090 nodes; the pull of 0.5 conditions the problem so that 16 sweeps are converged
to the tolerance above (0.02 needs about 80 for the same; 12 sweeps at 0.5 leave up
to 0.013 mm after momentum spreading). The spreading decides the feasible residual
(the relaxation at 0.5 removes little of it): worst over twelve meshes, 8 plain
sweeps 0.16 mm, 16 plain 0.11, 16 over-relaxed 0.082, 10 over-relaxed with momentum
0.063. Placement passes beyond 4 change nothing measurable. The pull is part of the
model: with conflicting constraints a stronger pull spreads the conflict over fewer
nodes.

:func:`solve` is numba-compiled; a plain Python reference lives in
``tests/test_chainmail.py`` (the two agree to 1e-9 mm) and a vectorised numpy one in
``benchmarks/_chainmail_numpy.py`` (for measurement).

Cost: one pass of placement, then 26 sweeps over the links with a non-hard end,
packed once per solve into contiguous records (each link's correction is computed once
and added to both ends, in link order, so each node sums its links in neighbour order
as the oracle does): about 6 to 7 ns per link and sweep on an x86-64 core. After its
first sweep each stage evaluates only the links that were violated then or that touch
a node that has moved since (an exact work list: the other links join nodes still
where they started, so they add nothing); measured, it makes the relaxation 1.2 to 2.9
times faster and the spreading up to 1.9 times. Liver + diaphragm of phantom case A at
the default preparation (gmsh, 25 mm: 558 + 576 nodes, 2,617 + 2,860 links): about
0.95 ms per simulation on one core (1,055 per second over 200 uniform random vectors);
with fTetWild at 15 mm and a 3e-3 envelope (1,335 + 1,173 nodes,
7,294 + 5,659 links) about 2.6 ms; at 20 mm edges and a 1e-3 envelope (3,018 + 2,090
nodes) about 5.5 to 6 ms. The time is proportional to the number of links
(benchmarks/model.py prints it per stage).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._jit import kernel
from .._validation import known_keys, number, whole_number
from ..errors import InputError, SettingsError

#: The fixed number of relaxation sweeps (part of the model's definition). With the
#: pull :data:`REGULARISATION` the sweeps contract the distance to the relaxation's
#: unique solution by about 0.5 per sweep, so this many meet the doubling criterion
#: (:data:`DOUBLING_TOLERANCE_MM`).
DEFAULT_SWEEPS = 16
#: The fixed number of Jacobi spreading sweeps between placement and relaxation (part of
#: the model's definition, not run to convergence).
DEFAULT_SPREAD_SWEEPS = 10
#: Weight of the pull toward the spread placement (anchor) in the relaxation energy, per
#: link of the node: makes the relaxation problem strongly convex, so that it has one
#: solution and the sweeps converge to it at a rate that does not depend on mesh size.
REGULARISATION = 0.5
#: Stated tolerance (mm) of the doubling criterion: doubling the relaxation sweeps
#: changes no node by more than this (the spreading sweeps are part of the model's
#: definition, like the placement, and are not doubled).
DOUBLING_TOLERANCE_MM = 0.01
#: Stated tolerance (mm) of "every link within its limits" when the hard constraints
#: do not conflict: the relaxation's pull toward the placement can leave a link that the
#: placement and spreading left violated slightly outside.
FEASIBLE_TOLERANCE_MM = 0.1
#: Cyclic-projection passes per node in the placement stage.
DEFAULT_PLACEMENT_ITERATIONS = 4
#: A link whose violation is at most this (mm) counts as satisfied.
VIOLATION_EPS = 1e-9
#: In the spreading's mean, a violated link counts min(1, (violation / this)^2), so the
#: mean does not jump when a link starts to be violated (mm).
SPREAD_SOFTNESS_MM = 0.01
#: Over-relaxation of the spreading step (the mean correction times this): measured,
#: it leaves about 25% smaller feasible residuals than 1.0 does.
SPREAD_OMEGA = 1.5
#: Heavy-ball momentum of the spreading sweeps: x_new = x + omega * mean correction
#: + SPREAD_MOMENTUM * (x - x_previous); measured, 10 such sweeps leave smaller feasible
#: residuals than 16 without it.
SPREAD_MOMENTUM = 0.5
#: A non-hard node displaced by more than this (mm) counts as moved.
MOVED_EPS = 1e-6



@dataclass(frozen=True, eq=False)
class LinkGraph:
    """Everything about an organ's links that depends only on the rest geometry.

    rest : (n, 3) float64, rest node positions, world mm.
    links : (k, 2) int64, unique undirected links ``a < b``.
    rest_vectors : (k, 3) float64, ``X_b - X_a`` in mm; lengths : (k,) mm;
    directions : (k, 3) unit vectors.
    indptr, neighbours, link_of, sign : CSR adjacency (both directions): the entries
    ``indptr[j]:indptr[j+1]`` list node ``j``'s neighbours ``i``, the link id and
    ``sign`` = +1 if ``j`` is the link's second end (so ``x_j - x_i`` is ``+d``);
    ``entry_directions`` (2k, 3): the rest direction of ``x_j - x_i`` per entry.
    lipschitz : the largest eigenvalue of ``D^-1 L`` (graph Laplacian L, degrees D),
    times 1.01; it bounds the curvature of the relaxation energy in the degree-scaled
    metric and so sets the relaxation's step (computed once, deterministically).
    """

    rest: np.ndarray
    links: np.ndarray
    rest_vectors: np.ndarray
    lengths: np.ndarray
    directions: np.ndarray
    indptr: np.ndarray
    neighbours: np.ndarray
    link_of: np.ndarray
    sign: np.ndarray
    entry_directions: np.ndarray
    lipschitz: float

    @classmethod
    def from_tetmesh(cls, mesh) -> "LinkGraph":
        """Links of a :class:`respfit.geometry.TetMesh` (its ``edges``)."""
        return cls.from_links(mesh.nodes, mesh.edges)

    @classmethod
    def from_links(cls, rest, links) -> "LinkGraph":
        """From rest positions ((n, 3), world mm) and links ((k, 2) node indices)."""
        rest = np.ascontiguousarray(rest, dtype=np.float64)
        links = np.ascontiguousarray(links, dtype=np.int64)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise InputError(f"ChainMail rest nodes: expected an (n, 3) array, got shape {rest.shape}")
        if links.ndim != 2 or links.shape[1] != 2:
            raise InputError(f"ChainMail links: expected a (k, 2) array, got shape {links.shape}")
        n = len(rest)
        if links.size and (links.min() < 0 or links.max() >= n):
            raise InputError(f"ChainMail links: node indices must lie in [0, {n}), got [{links.min()}, {links.max()}]")
        links = np.sort(links, axis=1)
        links = np.unique(links, axis=0) if len(links) else links.reshape(0, 2)
        if np.any(links[:, 0] == links[:, 1]):
            raise InputError("ChainMail links: a link joins a node to itself")
        vec = rest[links[:, 1]] - rest[links[:, 0]]
        length = np.linalg.norm(vec, axis=1)
        if np.any(length <= 0):
            raise InputError("ChainMail links: a link has zero rest length (duplicate nodes in the mesh)")
        k = len(links)
        # CSR: each link appears once from each end, sorted by (node, neighbour).
        src = np.concatenate([links[:, 1], links[:, 0]])
        dst = np.concatenate([links[:, 0], links[:, 1]])
        lid = np.concatenate([np.arange(k), np.arange(k)])
        sgn = np.concatenate([np.ones(k), -np.ones(k)])
        o = np.lexsort((dst, src))
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
        neighbours = np.ascontiguousarray(dst[o])
        return cls(
            rest=rest,
            links=links,
            rest_vectors=vec,
            lengths=length,
            directions=vec / length[:, None],
            indptr=indptr,
            neighbours=neighbours,
            link_of=np.ascontiguousarray(lid[o]),
            sign=np.ascontiguousarray(sgn[o]),
            entry_directions=np.ascontiguousarray(sgn[o][:, None] * (vec / length[:, None])[lid[o]]),
            lipschitz=_laplacian_bound(indptr, neighbours),
        )

    @property
    def n_nodes(self) -> int:
        return len(self.rest)

    @property
    def n_links(self) -> int:
        return len(self.links)


def _laplacian_bound(indptr, neighbours) -> float:
    """1.01 * largest eigenvalue of D^-1 L (<= 2), by Lanczos from a fixed start vector."""
    from scipy.sparse import csr_matrix, diags, identity
    from scipy.sparse.linalg import ArpackNoConvergence, eigsh

    n = len(indptr) - 1
    deg = np.diff(indptr).astype(np.float64)
    if n < 3 or len(neighbours) == 0:
        return 2.0
    adj = csr_matrix((np.ones(len(neighbours)), neighbours, indptr), shape=(n, n))
    inv = diags(np.where(deg > 0, 1.0 / np.sqrt(np.maximum(deg, 1.0)), 0.0))
    sym = identity(n) - inv @ adj @ inv
    try:
        lam = float(eigsh(sym, k=1, which="LA", v0=np.cos(np.arange(n) * 0.7) + 1.5, tol=1e-6,
                          return_eigenvectors=False)[0])
    except ArpackNoConvergence:
        return 2.0
    return min(2.0, 1.01 * lam + 1e-6)


@dataclass(frozen=True, eq=False)
class ChainMailResult:
    """Outcome of one ChainMail solve.

    positions : (n, 3) float64, world mm.
    residual : largest violation (mm) of a link with at least one non-hard end.
    residual_hard : largest violation (mm) of a link between two hard nodes (set by the
    boundary conditions; no node can act on it).
    n_violated : links with a non-hard end violated by more than ``VIOLATION_EPS``.
    n_moved : non-hard nodes displaced by more than ``MOVED_EPS`` mm.
    spread_sweeps, sweeps : spreading and relaxation sweeps actually run (fewer than
    asked only when nothing moved any more).
    """

    positions: np.ndarray
    residual: float
    residual_hard: float
    n_violated: int
    n_moved: int
    spread_sweeps: int
    sweeps: int


def link_limits(graph: LinkGraph, compression, stretch, shear):
    """Per-link (lower, upper, radius) arrays in mm from c, s, h.

    ``compression``, ``stretch``, ``shear``: scalars (one organ) or (k,) arrays (one
    value per link), fractions of the rest length. Lower = (1 - c) L, upper = (1 + s) L,
    radius = h L. Raises :class:`InputError` for c outside [0, 1] or s, h < 0.
    """
    k = graph.n_links
    out = []
    for name, value in (("compression", compression), ("stretch", stretch), ("shear", shear)):
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (k,)) if np.ndim(value) == 0 else np.asarray(value, dtype=np.float64)
        if arr.shape != (k,):
            raise InputError(f"ChainMail {name}: expected a scalar or ({k},) per-link array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InputError(f"ChainMail {name}: contains NaN or inf")
        out.append(arr)
    c, s, h = out
    if np.any(c < 0) or np.any(c > 1):
        raise InputError(f"ChainMail compression must lie in [0, 1] (fraction of rest length), got [{c.min()}, {c.max()}]")
    if np.any(s < 0):
        raise InputError(f"ChainMail stretch must be >= 0 (fraction of rest length), got minimum {s.min()}")
    if np.any(h < 0):
        raise InputError(f"ChainMail shear must be >= 0 (fraction of rest length), got minimum {h.min()}")
    L = graph.lengths
    return (1.0 - c) * L, (1.0 + s) * L, h * L


# --------------------------------------------------------------------------- numba


@kernel(inline="always", error_model="numpy")
def _correction(dx, dy, dz, ux, uy, uz, lo, hi, rad):
    """Correction (proj(d) - d) of offset d onto the cylinder along u, and its squared length."""
    a = dx * ux + dy * uy + dz * uz
    px = dx - a * ux
    py = dy - a * uy
    pz = dz - a * uz
    p2 = px * px + py * py + pz * pz
    da = 0.0
    if a < lo:
        da = lo - a
    elif a > hi:
        da = hi - a
    f = 0.0
    v2 = da * da
    if p2 > rad * rad:
        p = np.sqrt(p2)
        f = rad / p - 1.0
        v2 += (p - rad) * (p - rad)
    cx = da * ux + f * px
    cy = da * uy + f * py
    cz = da * uz + f * pz
    return cx, cy, cz, v2


@kernel(nogil=True, error_model="numpy")
def _levels(indptr, neighbours, hard):
    """BFS hop level from the hard nodes (0), -1 when unreachable; and the order."""
    n = len(hard)
    level = np.full(n, -1, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    tail = 0
    for j in range(n):
        if hard[j]:
            level[j] = 0
            queue[tail] = j
            tail += 1
    head = 0
    while head < tail:
        j = queue[head]
        head += 1
        for e in range(indptr[j], indptr[j + 1]):
            i = neighbours[e]
            if level[i] < 0:
                level[i] = level[j] + 1
                queue[tail] = i
                tail += 1
    return level, queue[:tail]


@kernel(nogil=True, error_model="numpy")
def _entry_limits(link_of, lo, hi, rad):
    m = len(link_of)
    out = np.empty((m, 3))
    for e in range(m):
        l = link_of[e]
        out[e, 0] = lo[l]
        out[e, 1] = hi[l]
        out[e, 2] = rad[l]
    return out


@kernel(nogil=True, error_model="numpy")
def _place(rest, indptr, neighbours, link_of, sign, pos, P, weight, target, hard, order, level, placement_iterations,
           eps2):
    """Stage 2 in BFS order: each non-hard node starts at rest and is moved onto the
    allowed region of each of its links to already placed nodes in turn. Link data
    from the packed records ``P`` (``pos``: link id -> record; every link a non-hard
    node reads has a record), direction ``sign * u`` for the offset ``x_j - x_i``."""
    n = rest.shape[0]
    x = rest.copy()
    for j in range(n):
        if hard[j]:
            for c in range(3):
                x[j, c] = target[j, c]
    placed = hard.copy()
    for q in range(len(order)):
        j = order[q]
        if hard[j]:
            continue
        yx = rest[j, 0]
        yy = rest[j, 1]
        yz = rest[j, 2]
        for it in range(placement_iterations):
            m = 0
            for e in range(indptr[j], indptr[j + 1]):
                i = neighbours[e]
                if not placed[i]:
                    continue
                r = pos[link_of[e]]
                sg = sign[e]
                cx, cy, cz, v = _correction(yx - x[i, 0], yy - x[i, 1], yz - x[i, 2],
                                            sg * P[r, 0], sg * P[r, 1], sg * P[r, 2], P[r, 3], P[r, 4], P[r, 5])
                if v > eps2:
                    yx += cx
                    yy += cy
                    yz += cz
                    m += 1
            if m == 0:
                break
        w = weight[j]
        placed[j] = True
        x[j, 0] = w * target[j, 0] + (1.0 - w) * yx
        x[j, 1] = w * target[j, 1] + (1.0 - w) * yy
        x[j, 2] = w * target[j, 2] + (1.0 - w) * yz
    for j in range(n):  # soft nodes out of reach of every hard node
        if level[j] < 0 and weight[j] > 0.0:
            w = weight[j]
            for c in range(3):
                x[j, c] = w * target[j, c] + (1.0 - w) * rest[j, c]
    return x


@kernel(nogil=True, error_model="numpy")
def _active_links(links, hard):
    """Ids of the links with at least one non-hard end (the only ones a sweep reads)."""
    k = links.shape[0]
    act = np.empty(k, dtype=np.int64)
    na = 0
    for l in range(k):
        if not (hard[links[l, 0]] and hard[links[l, 1]]):
            act[na] = l
            na += 1
    return act[:na]


@kernel(nogil=True, error_model="numpy")
def _pack(links, directions, lo, hi, rad, hard, act):
    """The active links, packed for the sweeps (one contiguous record each, in link
    order): ends (na, 2) int32 and (na, 8) float64 rows (u_x, u_y, u_z, lo, hi, rad,
    share of the second end, share of the first end; the spreading's share is 1 toward
    a hard neighbour, 0.5 toward a non-hard one), and (k,) link id -> record (-1 for a
    link between two hard nodes)."""
    na = len(act)
    ab = np.empty((na, 2), dtype=np.int32)
    P = np.empty((na, 8))
    pos = np.full(links.shape[0], -1, dtype=np.int64)
    for q in range(na):
        l = act[q]
        pos[l] = q
        a = links[l, 0]
        b = links[l, 1]
        ab[q, 0] = a
        ab[q, 1] = b
        P[q, 0] = directions[l, 0]
        P[q, 1] = directions[l, 1]
        P[q, 2] = directions[l, 2]
        P[q, 3] = lo[l]
        P[q, 4] = hi[l]
        P[q, 5] = rad[l]
        P[q, 6] = 1.0 if hard[a] else 0.5
        P[q, 7] = 1.0 if hard[b] else 0.5
    return ab, P, pos


@kernel(nogil=True, error_model="numpy")
def _wake(j, indptr, link_of, pos, use):
    """Node j has moved: from now on every sweep evaluates its links."""
    for e in range(indptr[j], indptr[j + 1]):
        r = pos[link_of[e]]
        if r >= 0:
            use[r] = True


@kernel(nogil=True, error_model="numpy")
def _spread(x, ab, P, hard, spread_sweeps, eps2, soft2, omega, beta, indptr, link_of, pos):
    """Stage 3, in place: ``spread_sweeps`` Jacobi sweeps with heavy-ball momentum
    ``beta``; returns the sweeps run (fewer only when two sweeps in a row changed
    nothing: then every later one would change nothing either). Per link (a, b), in
    link order (so each node sums its links in neighbour-index order, as the per-node
    rule of the oracle does).

    Exact work list: after the first sweep, a link is evaluated only if it was violated
    in the first sweep or one of its ends has moved since the start; any other link
    joins two nodes still at their starting positions, so it is still not violated and
    would add nothing (the result is bit-identical to evaluating every link)."""
    n = x.shape[0]
    g = np.zeros((n, 3))
    cnt = np.zeros(n)
    xp = x.copy()
    done = 0
    still = 0
    na = ab.shape[0]
    use = np.ones(na, dtype=np.bool_)
    live = np.zeros(n, dtype=np.bool_)
    for sweep in range(spread_sweeps):
        g[:] = 0.0
        cnt[:] = 0.0
        for q in range(na):
            if not use[q]:
                continue
            a = ab[q, 0]
            b = ab[q, 1]
            cx, cy, cz, v = _correction(x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2],
                                        P[q, 0], P[q, 1], P[q, 2], P[q, 3], P[q, 4], P[q, 5])
            if v > eps2:
                # all of the correction toward a hard end, half toward a non-hard one
                sb = P[q, 6]
                sa = P[q, 7]
                g[b, 0] += sb * cx
                g[b, 1] += sb * cy
                g[b, 2] += sb * cz
                g[a, 0] -= sa * cx
                g[a, 1] -= sa * cy
                g[a, 2] -= sa * cz
                w = min(1.0, v / soft2)
                cnt[a] += w
                cnt[b] += w
            elif sweep == 0:
                use[q] = False
        moved = False
        for j in range(n):
            if hard[j]:
                continue
            m = max(1.0, cnt[j])
            mj = False
            for c in range(3):
                nx = x[j, c] + omega * g[j, c] / m + beta * (x[j, c] - xp[j, c])
                if nx != x[j, c]:
                    mj = True
                xp[j, c] = x[j, c]
                x[j, c] = nx
            if mj:
                moved = True
                if not live[j]:
                    live[j] = True
                    _wake(j, indptr, link_of, pos, use)
        done += 1
        still = 0 if moved else still + 1
        if still == 2:
            break
    return done


@kernel(nogil=True, error_model="numpy")
def _relax(x, degree, ab, P, hard, kappa, target, sweeps, eps2, eps_reg, lipschitz, momentum, indptr, link_of, pos):
    """Stage 4, in place: ``sweeps`` accelerated, degree-preconditioned Jacobi gradient
    steps on the pulled energy (anchor x0 = x on entry). Returns the sweeps run (fewer
    only when a sweep changed nothing: then every later one would too). The same exact
    work list as :func:`_spread` (a node still at x0 with y = x0 has no pull, and its
    links to such nodes no correction)."""
    n = x.shape[0]
    x0 = x.copy()
    y = x.copy()
    g = np.zeros((n, 3))
    step = np.zeros(n)
    for j in range(n):
        if degree[j] > 0:
            step[j] = 1.0 / ((lipschitz + eps_reg + kappa[j]) * degree[j])
    na = ab.shape[0]
    use = np.ones(na, dtype=np.bool_)
    live = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        if kappa[j] > 0.0:  # soft nodes are pulled toward their target from the start
            live[j] = True
    done = 0
    for sweep in range(sweeps):
        g[:] = 0.0
        for q in range(na):
            if not use[q]:
                continue
            a = ab[q, 0]
            b = ab[q, 1]
            cx, cy, cz, v = _correction(y[b, 0] - y[a, 0], y[b, 1] - y[a, 1], y[b, 2] - y[a, 2],
                                        P[q, 0], P[q, 1], P[q, 2], P[q, 3], P[q, 4], P[q, 5])
            if v > eps2:
                g[b, 0] += cx
                g[b, 1] += cy
                g[b, 2] += cz
                g[a, 0] -= cx
                g[a, 1] -= cy
                g[a, 2] -= cz
            elif sweep == 0 and not (live[a] or live[b]):
                use[q] = False
        moved = False
        for j in range(n):
            if hard[j]:
                continue
            r = eps_reg * degree[j]
            kk = kappa[j] * degree[j]
            mj = False
            for c in range(3):
                gc = g[j, c] - r * (y[j, c] - x0[j, c])
                if kk > 0.0:
                    gc += kk * (target[j, c] - y[j, c])
                xn = y[j, c] + step[j] * gc
                yn = xn + momentum * (xn - x[j, c])
                if xn != x[j, c] or yn != y[j, c]:
                    mj = True
                y[j, c] = yn
                x[j, c] = xn
            if mj:
                moved = True
                if not live[j]:
                    live[j] = True
                    _wake(j, indptr, link_of, pos, use)
        done += 1
        if not moved:
            break
    return done


@kernel(nogil=True, error_model="numpy")
def _solve_numba(rest, indptr, neighbours, link_of, sign, links, directions, lo, hi, rad, weight, target,
                 placement_iterations, spread_sweeps, sweeps, eps2, eps_reg, lipschitz, momentum, soft2, moved2, omega,
                 beta):
    n = rest.shape[0]
    hard = weight >= 1.0
    level, order = _levels(indptr, neighbours, hard)
    kappa = np.zeros(n)
    degree = np.zeros(n)
    for j in range(n):
        degree[j] = indptr[j + 1] - indptr[j]
        if not hard[j] and weight[j] > 0.0:
            kappa[j] = weight[j] / (1.0 - weight[j])
    ab, P, pos = _pack(links, directions, lo, hi, rad, hard, _active_links(links, hard))
    x = _place(rest, indptr, neighbours, link_of, sign, pos, P, weight, target, hard, order, level, placement_iterations,
               eps2)
    spread_done = _spread(x, ab, P, hard, spread_sweeps, eps2, soft2, omega, beta, indptr, link_of, pos)
    done = _relax(x, degree, ab, P, hard, kappa, target, sweeps, eps2, eps_reg, lipschitz, momentum, indptr, link_of,
                  pos)
    worst, worst_hard, count = _residual_numba(x, links, directions, lo, hi, rad, hard, eps2)
    n_moved = 0
    for j in range(n):
        if not hard[j]:
            dx = x[j, 0] - rest[j, 0]
            dy = x[j, 1] - rest[j, 1]
            dz = x[j, 2] - rest[j, 2]
            if dx * dx + dy * dy + dz * dz > moved2:
                n_moved += 1
    return x, spread_done, done, worst, worst_hard, count, n_moved


@kernel(nogil=True, error_model="numpy")
def _residual_numba(x, links, directions, lo, hi, rad, hard, eps2):
    """Largest violation (mm) of links with a non-hard end, of hard-hard links, and
    the number of the former violated by more than sqrt(eps2)."""
    worst = 0.0
    worst_hard = 0.0
    count = 0
    for l in range(links.shape[0]):
        a = links[l, 0]
        b = links[l, 1]
        _, _, _, v2 = _correction(x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2],
                                  directions[l, 0], directions[l, 1], directions[l, 2], lo[l], hi[l], rad[l])
        if hard[a] and hard[b]:
            if v2 > worst_hard:
                worst_hard = v2
        else:
            if v2 > worst:
                worst = v2
            if v2 > eps2:
                count += 1
    return np.sqrt(worst), np.sqrt(worst_hard), count


def link_corrections(d, u, lo, hi, rad):
    """Vectorised :func:`_correction`, in numpy: for link offsets ``d`` (m, 3), rest
    directions ``u`` (m, 3) and limits ``lo, hi, rad`` (m,) mm, the corrections (m, 3)
    onto each allowed region and the squared violations (m,) mm^2."""
    a = np.einsum("ij,ij->i", d, u)
    perp = d - a[:, None] * u
    p2 = np.einsum("ij,ij->i", perp, perp)
    da = np.clip(a, lo, hi) - a
    over = p2 > rad * rad
    f = np.zeros_like(p2)
    p = np.sqrt(p2[over])
    f[over] = rad[over] / p - 1.0
    v2 = da * da
    v2[over] += (p - rad[over]) ** 2
    c = da[:, None] * u + f[:, None] * perp
    return c, v2


# --------------------------------------------------------------------------- API


def _prepare_inputs(graph: LinkGraph, weight, target):
    n = graph.n_nodes
    weight = np.ascontiguousarray(weight, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    if weight.shape != (n,):
        raise InputError(f"ChainMail weight: expected shape ({n},), got {weight.shape}")
    if target.shape != (n, 3):
        raise InputError(f"ChainMail target: expected shape ({n}, 3), got {target.shape}")
    if not (np.all(np.isfinite(weight)) and np.all(np.isfinite(target))):
        raise InputError("ChainMail weight/target: contain NaN or inf")
    if np.any(weight < 0) or np.any(weight > 1):
        raise InputError(f"ChainMail weight must lie in [0, 1] (1 = hard), got [{weight.min()}, {weight.max()}]")
    return weight, target


@dataclass(frozen=True)
class SolverSettings:
    """The documented iteration counts of :func:`solve` (see the module docstring).

    sweeps : the fixed number of relaxation sweeps (:data:`DEFAULT_SWEEPS`);
    spread_sweeps : the fixed number of Jacobi spreading sweeps (:data:`DEFAULT_SPREAD_SWEEPS`);
    placement_iterations : cyclic projections per node in the placement;
    regularisation : eps, the pull toward the spread placement in the relaxation
    (:data:`REGULARISATION`).
    """

    sweeps: int = DEFAULT_SWEEPS
    spread_sweeps: int = DEFAULT_SPREAD_SWEEPS
    placement_iterations: int = DEFAULT_PLACEMENT_ITERATIONS
    regularisation: float = REGULARISATION

    def __post_init__(self):
        for name, minimum in (("sweeps", 0), ("spread_sweeps", 0), ("placement_iterations", 1)):
            object.__setattr__(self, name, whole_number(f"ChainMail {name}", getattr(self, name), low=minimum,
                                                        error=SettingsError))
        object.__setattr__(self, "regularisation", number("ChainMail regularisation", self.regularisation, low=0.0,
                                                          high=1.0, low_open=True, error=SettingsError))

    @classmethod
    def from_options(cls, **options) -> "SolverSettings":
        """The documented defaults with ``options`` (names as in :data:`SETTING_NAMES`);
        an unknown name is a :class:`SettingsError` naming the closest valid one."""
        known_keys("ChainMail settings", options, SETTING_NAMES, what="setting", error=SettingsError)
        return cls(**options)


SETTING_NAMES = ("sweeps", "spread_sweeps", "placement_iterations", "regularisation")


def solve(
    graph: LinkGraph,
    *,
    weight,
    target,
    compression,
    stretch,
    shear,
    **solver,
) -> ChainMailResult:
    """Deform an organ by ChainMail (see the module docstring for the algorithm).

    graph : the organ's :class:`LinkGraph`.
    weight : (n,) float64 in [0, 1]; 1 = hard (sponsor or fixed), 0 = free,
    in between = soft (smooth-membership setting).
    target : (n, 3) float64, world mm: where hard nodes go (their rest position for
    fixed nodes); soft nodes are pulled toward it; ignored for free nodes.
    compression, stretch, shear : c, s, h, fractions of rest length; scalars or (k,)
    per-link arrays.
    solver : keyword settings of :class:`SolverSettings` (sweeps, spread_sweeps,
    placement_iterations, regularisation).
    """
    opts = SolverSettings.from_options(**solver)
    weight, target = _prepare_inputs(graph, weight, target)
    lo, hi, rad = (np.ascontiguousarray(a) for a in link_limits(graph, compression, stretch, shear))
    return solve_unchecked(graph, weight, target, lo, hi, rad, opts)


def solve_unchecked(graph: LinkGraph, weight, target, lo, hi, rad, opts: SolverSettings) -> ChainMailResult:
    """:func:`solve` without input validation (the respiration model's hot path).
    ``weight`` (n,) and ``target`` (n, 3) float64 C-contiguous; ``lo, hi, rad``: (k,)
    float64 C-contiguous per-link limits in mm from :func:`link_limits`."""
    eps_reg = opts.regularisation
    q = eps_reg / (graph.lipschitz + eps_reg)
    momentum = (1.0 - np.sqrt(q)) / (1.0 + np.sqrt(q))
    x, spread, done, worst, worst_hard, count, n_moved = _solve_numba(
        graph.rest, graph.indptr, graph.neighbours, graph.link_of, graph.sign, graph.links, graph.directions,
        lo, hi, rad, weight, target, opts.placement_iterations, opts.spread_sweeps, opts.sweeps, VIOLATION_EPS**2,
        eps_reg, graph.lipschitz, momentum, SPREAD_SOFTNESS_MM**2, MOVED_EPS**2, SPREAD_OMEGA, SPREAD_MOMENTUM)
    return ChainMailResult(positions=x, residual=float(worst), residual_hard=float(worst_hard),
                           n_violated=int(count), n_moved=int(n_moved), spread_sweeps=int(spread), sweeps=int(done))
