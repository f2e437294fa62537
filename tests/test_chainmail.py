"""The ChainMail kernel against a plain reference implementation, and its properties.

The oracle below is written for reading, not speed: Python lists and floats, a full
Jacobi sweep over every node, no work lists. It follows the algorithm of
respfit/model/chainmail.py's module docstring step by step; the kernel (numba) must
match it to 1e-9 mm on every test mesh.
"""

from __future__ import annotations

import math
from collections import deque

from pathlib import Path

import numpy as np
import pytest

from respfit.errors import InputError, SettingsError
from respfit.geometry import TetMesh
from respfit.model import chainmail as cm

# --------------------------------------------------------------------------- oracle


def oracle_solve(rest, links, weight, target, c, s, h, *, lipschitz, placement_iterations=cm.DEFAULT_PLACEMENT_ITERATIONS,
                 spread_sweeps=cm.DEFAULT_SPREAD_SWEEPS, sweeps=cm.DEFAULT_SWEEPS, regularisation=cm.REGULARISATION):
    """Reference ChainMail solve. c, s, h: per-link lists. Returns (n, 3) positions."""
    n = len(rest)
    X = [list(map(float, p)) for p in rest]
    T = [list(map(float, p)) for p in target]
    W = [float(w) for w in weight]
    hard = [w >= 1.0 for w in W]
    nbrs = [[] for _ in range(n)]
    for l, (a, b) in enumerate(links):
        nbrs[int(a)].append((int(b), l))
        nbrs[int(b)].append((int(a), l))
    for lst in nbrs:
        lst.sort()

    rest_dir = {}  # (j, i) -> unit rest direction of x_j - x_i, rest length
    for j in range(n):
        for i, _ in nbrs[j]:
            r = [X[j][k] - X[i][k] for k in range(3)]
            length = math.sqrt(sum(v * v for v in r))
            rest_dir[j, i] = ([v / length for v in r], length)

    def correction(j, i, l, xj, xi):
        """What link l asks of node j (offset x_j - x_i onto its allowed cylinder)."""
        u, length = rest_dir[j, i]
        d = [xj[k] - xi[k] for k in range(3)]
        along = sum(d[k] * u[k] for k in range(3))
        perp = [d[k] - along * u[k] for k in range(3)]
        perp_len = math.sqrt(sum(v * v for v in perp))
        lo, hi, rad = (1 - c[l]) * length, (1 + s[l]) * length, h[l] * length
        along_ok = min(max(along, lo), hi)
        perp_ok = [v * rad / perp_len for v in perp] if perp_len > rad else perp
        allowed = [along_ok * u[k] + perp_ok[k] for k in range(3)]
        corr = [allowed[k] - d[k] for k in range(3)]
        return corr, math.sqrt(sum(v * v for v in corr))

    eps = cm.VIOLATION_EPS
    # 1. breadth-first order from the hard nodes
    order, seen = [], [False] * n
    queue = deque()
    for j in range(n):
        if hard[j]:
            seen[j] = True
            queue.append(j)
    while queue:
        j = queue.popleft()
        order.append(j)
        for i, _ in nbrs[j]:
            if not seen[i]:
                seen[i] = True
                queue.append(i)
    # 2. placement
    x = [p[:] for p in X]
    for j in range(n):
        if hard[j]:
            x[j] = T[j][:]
    placed = hard[:]
    for j in order:
        if hard[j]:
            continue
        y = X[j][:]
        for _ in range(placement_iterations):
            moved = False
            for i, l in nbrs[j]:
                if placed[i]:
                    corr, v = correction(j, i, l, y, x[i])
                    if v > eps:
                        y = [y[k] + corr[k] for k in range(3)]
                        moved = True
            if not moved:
                break
        x[j] = [W[j] * T[j][k] + (1 - W[j]) * y[k] for k in range(3)]
        placed[j] = True
    for j in range(n):
        if not seen[j] and 0 < W[j] < 1:
            x[j] = [W[j] * T[j][k] + (1 - W[j]) * X[j][k] for k in range(3)]
    # 3. spreading: over-relaxed mean correction plus heavy-ball momentum
    prev = [p[:] for p in x]
    for _ in range(spread_sweeps):
        new = [p[:] for p in x]
        for j in range(n):
            if hard[j]:
                continue
            total, m = [0.0, 0.0, 0.0], 0.0
            for i, l in nbrs[j]:
                corr, v = correction(j, i, l, x[j], x[i])
                if v > eps:
                    share = 1.0 if hard[i] else 0.5
                    total = [total[k] + share * corr[k] for k in range(3)]
                    m += min(1.0, (v / cm.SPREAD_SOFTNESS_MM) ** 2)  # soft count of violated links
            new[j] = [x[j][k] + cm.SPREAD_OMEGA * total[k] / max(1.0, m) + cm.SPREAD_MOMENTUM * (x[j][k] - prev[j][k])
                      for k in range(3)]
        prev, x = x, new
    # 4. relaxation: a fixed number of accelerated Jacobi gradient steps
    q = regularisation / (lipschitz + regularisation)
    beta = (1 - math.sqrt(q)) / (1 + math.sqrt(q))
    x0 = [p[:] for p in x]
    y = [p[:] for p in x]
    kappa = [W[j] / (1 - W[j]) if 0 < W[j] < 1 else 0.0 for j in range(n)]
    for _ in range(sweeps):
        new = [p[:] for p in x]
        for j in range(n):
            if hard[j]:
                continue
            deg = len(nbrs[j])
            g = [0.0, 0.0, 0.0]
            for i, l in nbrs[j]:
                corr, v = correction(j, i, l, y[j], y[i])
                if v > eps:
                    g = [g[k] + corr[k] for k in range(3)]
            g = [g[k] - regularisation * deg * (y[j][k] - x0[j][k]) for k in range(3)]
            if kappa[j] > 0:
                g = [g[k] + kappa[j] * deg * (T[j][k] - y[j][k]) for k in range(3)]
            step = 1.0 / ((lipschitz + regularisation + kappa[j]) * deg)
            new[j] = [y[j][k] + step * g[k] for k in range(3)]
        y = [[new[j][k] + beta * (new[j][k] - x[j][k]) for k in range(3)] for j in range(n)]
        x = new
    return np.array(x)


# --------------------------------------------------------------------------- meshes


@pytest.fixture(scope="session")
def meshes():
    """Three irregular tetrahedral meshes (sphere, box, cylinder; a few hundred nodes
    each, mm), made once by fTetWild and stored (tests/data/make_chainmail_meshes.py):
    fTetWild varies from run to run, and the thresholds below were measured on these."""
    with np.load(Path(__file__).with_name("data") / "chainmail_meshes.npz") as data:
        return {name: TetMesh(data[f"{name}_nodes"], data[f"{name}_tets"]) for name in ("sphere", "box", "cylinder")}


def _scenario(mesh: TetMesh, kind: str):
    """weight (n,), target (n, 3), and per-link c, s, h for a named test scenario."""
    X = mesh.nodes
    k = len(mesh.edges)
    x = X[:, 0]
    lo, hi = x.min(), x.max()
    weight = np.zeros(len(X))
    target = X.copy()
    push = x > hi - 0.25 * (hi - lo)
    c = s = h = np.full(k, 0.15)
    if kind == "push":  # sponsors on one side translated: no conflict
        weight[push] = 1.0
        target[push] += [-6.0, 2.0, 1.0]
    elif kind == "conflict":  # and fixed nodes on the other side: conflict
        fixed = x < lo + 0.25 * (hi - lo)
        weight[push | fixed] = 1.0
        target[push] += [-12.0, 3.0, 0.0]
        c, s, h = np.full(k, 0.05), np.full(k, 0.2), np.full(k, 0.1)
    elif kind == "soft":  # smooth weights, per-link limits
        t = (x - lo) / (hi - lo)
        weight = np.clip((t - 0.5) / 0.4, 0.0, 1.0)
        target = X + np.outer(np.ones(len(X)), [0.0, -8.0, 4.0])
        rng = np.random.default_rng(7)
        c, s, h = (rng.uniform(0.05, 0.3, k) for _ in range(3))
    else:  # pragma: no cover
        raise ValueError(kind)
    return weight, target, c, s, h


# --------------------------------------------------------------------------- tests


def test_link_graph_matches_the_tetrahedra(meshes):
    mesh = meshes["sphere"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    assert np.array_equal(g.links, mesh.edges)
    # CSR: every link appears once from each end, with the right rest direction
    src = np.repeat(np.arange(g.n_nodes), np.diff(g.indptr))
    assert len(src) == 2 * g.n_links
    r = mesh.nodes[src] - mesh.nodes[g.neighbours]
    assert np.allclose(g.entry_directions, r / np.linalg.norm(r, axis=1, keepdims=True), atol=1e-12)
    # the step bound is 1.01 x the largest eigenvalue of the degree-normalised Laplacian
    n = g.n_nodes
    A = np.zeros((n, n))
    A[g.links[:, 0], g.links[:, 1]] = A[g.links[:, 1], g.links[:, 0]] = 1.0
    deg = A.sum(1)
    lam = np.linalg.eigvalsh(np.eye(n) - A / np.sqrt(np.outer(deg, deg))).max()
    assert g.lipschitz == pytest.approx(1.01 * lam, abs=1e-4)
    assert 1.0 < g.lipschitz <= 2.0


ALL_CASES = [(m, k) for m in ("sphere", "box", "cylinder") for k in ("push", "conflict", "soft")]
DEFAULT_CASES = [("sphere", "soft"), ("box", "push"), ("cylinder", "conflict")]


@pytest.mark.parametrize("name, kind", [c if c in DEFAULT_CASES else pytest.param(*c, marks=pytest.mark.slow)
                                        for c in ALL_CASES])
def test_the_kernel_matches_the_oracle(meshes, name, kind):
    mesh = meshes[name]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, c, s, h = _scenario(mesh, kind)
    ref = oracle_solve(mesh.nodes, g.links, weight, target, c, s, h, lipschitz=g.lipschitz)
    fast = cm.solve(g, weight=weight, target=target, compression=c, stretch=s, shear=h)
    moved = np.abs(ref - mesh.nodes).max()
    assert moved > 0.5  # the scenario does something
    assert np.abs(fast.positions - ref).max() < 1e-9
    assert fast.sweeps == cm.DEFAULT_SWEEPS and fast.spread_sweeps == cm.DEFAULT_SPREAD_SWEEPS  # the fixed counts


def test_zero_displacement_leaves_every_node_in_place(meshes):
    mesh = meshes["box"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight = np.zeros(g.n_nodes)
    weight[::7] = 1.0
    r = cm.solve(g, weight=weight, target=mesh.nodes, compression=0.1, stretch=0.1, shear=0.1)
    assert np.array_equal(r.positions, mesh.nodes)
    assert r.n_moved == 0 and r.residual == 0.0


def test_all_sponsors_translate_rigidly(meshes):
    mesh = meshes["cylinder"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    shift = np.array([3.0, -7.5, 12.25])
    r = cm.solve(g, weight=np.ones(g.n_nodes), target=mesh.nodes + shift, compression=0.2, stretch=0.2, shear=0.2)
    assert np.abs(r.positions - (mesh.nodes + shift)).max() < 1e-12


def test_rigid_links_carry_a_translation_to_every_free_node(meshes):
    # c = s = h = 0: the only allowed offsets are the rest vectors, so sponsors that
    # translate drag the whole organ rigidly
    mesh = meshes["sphere"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    shift = np.array([-4.0, 1.0, 2.0])
    weight = (mesh.nodes[:, 2] > 12).astype(float)
    r = cm.solve(g, weight=weight, target=mesh.nodes + shift, compression=0.0, stretch=0.0, shear=0.0)
    assert np.abs(r.positions - (mesh.nodes + shift)).max() < 1e-9
    assert r.residual < 1e-9


def test_without_conflicts_every_free_link_ends_within_its_limits(meshes):
    single = []
    for name in ("sphere", "box", "cylinder"):
        mesh = meshes[name]
        g = cm.LinkGraph.from_tetmesh(mesh)
        weight, target, *_ = _scenario(mesh, "push")
        kw = dict(weight=weight, target=target, compression=0.1, stretch=0.1, shear=0.1)
        single_pass = cm.solve(g, **kw, spread_sweeps=0, sweeps=0)
        r = cm.solve(g, **kw)
        single.append(single_pass.residual)
        # the full solve ends with every link within its limits, up to the stated
        # tolerance that the relaxation's pull toward the placement costs
        # (chainmail.FEASIBLE_TOLERANCE_MM; measured 0.0004 to 0.063 mm on twelve such meshes,
        # 0.05 to 0.75 mm after a single breadth-first pass, at least 10 times more)
        assert r.residual <= cm.FEASIBLE_TOLERANCE_MM, (name, r.residual, r.n_violated)
        assert r.residual <= max(single_pass.residual / 5, 1e-9), (name, r.residual, single_pass.residual)
    # a single breadth-first pass is not enough on an irregular mesh
    assert max(single) > 0.1, single


@pytest.mark.parametrize("name", ["box", "sphere"])
def test_with_conflicts_doubling_the_sweeps_changes_no_node_by_more_than_the_tolerance(meshes, name):
    mesh = meshes[name]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, c, s, h = _scenario(mesh, "conflict")
    kw = dict(weight=weight, target=target, compression=c, stretch=s, shear=s)
    base = cm.solve(g, **kw)
    doubled = cm.solve(g, **kw, sweeps=2 * cm.DEFAULT_SWEEPS)
    far = cm.solve(g, **kw, sweeps=16 * cm.DEFAULT_SWEEPS)  # the relaxation's solution, to ~1e-12 mm
    few = cm.solve(g, **kw, sweeps=2)
    assert base.residual > 1.0  # a real conflict: 12 mm to bridge
    assert (base.sweeps, doubled.sweeps) == (cm.DEFAULT_SWEEPS, 2 * cm.DEFAULT_SWEEPS)
    assert np.abs(doubled.positions - base.positions).max() <= cm.DOUBLING_TOLERANCE_MM
    assert np.abs(far.positions - base.positions).max() <= cm.DOUBLING_TOLERANCE_MM
    assert far.residual == pytest.approx(base.residual, abs=1e-3)
    # the check can fail: two sweeps are not converged
    assert np.abs(few.positions - far.positions).max() > cm.DOUBLING_TOLERANCE_MM


def test_fixed_and_sponsor_nodes_never_move(meshes):
    mesh = meshes["cylinder"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, c, s, h = _scenario(mesh, "conflict")
    r = cm.solve(g, weight=weight, target=target, compression=c, stretch=s, shear=h)
    hard = weight == 1
    assert np.array_equal(r.positions[hard], target[hard])
    fixed = hard & np.all(target == mesh.nodes, axis=1)
    assert fixed.sum() > 10 and np.array_equal(r.positions[fixed], mesh.nodes[fixed])


def test_looser_limits_propagate_less_far(meshes):
    mesh = meshes["box"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, *_ = _scenario(mesh, "push")
    free = weight == 0
    reach = []
    for lim in (0.02, 0.1, 0.3):
        r = cm.solve(g, weight=weight, target=target, compression=lim, stretch=lim, shear=lim)
        disp = np.linalg.norm(r.positions - mesh.nodes, axis=1)[free]
        reach.append((int((disp > 2.0).sum()), float(disp.mean())))
    # nodes dragged by more than 2 mm, and the mean drag, fall as the limits loosen
    assert reach[0][0] >= reach[1][0] >= reach[2][0] and reach[0][0] > reach[2][0], reach
    assert reach[0][1] > reach[1][1] > reach[2][1], reach


def test_small_target_changes_give_small_changes(meshes):
    mesh = meshes["sphere"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, c, s, h = _scenario(mesh, "conflict")
    a = cm.solve(g, weight=weight, target=target, compression=c, stretch=s, shear=h).positions
    nudged = target.copy()
    nudged[(weight == 1) & (target[:, 0] != mesh.nodes[:, 0])] += [0.0, 0.0, 0.25]
    b = cm.solve(g, weight=weight, target=nudged, compression=c, stretch=s, shear=h).positions
    change = np.abs(b - a).max()
    assert 0 < change <= 0.3  # measured ~0.25: a 0.25 mm nudge moves nodes by at most about as much


def test_same_input_same_bits(meshes):
    mesh = meshes["box"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    weight, target, c, s, h = _scenario(mesh, "soft")
    a = cm.solve(g, weight=weight, target=target, compression=c, stretch=s, shear=h)
    b = cm.solve(g, weight=weight, target=target, compression=c, stretch=s, shear=h)
    assert np.array_equal(a.positions, b.positions)


def test_bad_inputs_are_clear_errors(meshes):
    mesh = meshes["sphere"]
    g = cm.LinkGraph.from_tetmesh(mesh)
    n = g.n_nodes
    ok = dict(weight=np.zeros(n), target=mesh.nodes, compression=0.1, stretch=0.1, shear=0.1)
    with pytest.raises(InputError, match=r"weight: expected shape"):
        cm.solve(g, **{**ok, "weight": np.zeros(n + 1)})
    with pytest.raises(InputError, match=r"weight must lie in \[0, 1\]"):
        cm.solve(g, **{**ok, "weight": np.full(n, 1.5)})
    with pytest.raises(InputError, match="NaN or inf"):
        cm.solve(g, **{**ok, "target": np.full((n, 3), np.nan)})
    with pytest.raises(InputError, match="compression must lie in"):
        cm.solve(g, **{**ok, "compression": 1.5})
    with pytest.raises(InputError, match="stretch must be >= 0"):
        cm.solve(g, **{**ok, "stretch": -0.1})
    with pytest.raises(SettingsError, match="unknown setting 'sweep' \\(did you mean 'sweeps'\\?\\); "
                                             "valid settings: sweeps, spread_sweeps"):
        cm.solve(g, **ok, sweep=3)
    with pytest.raises(InputError, match="zero rest length"):
        cm.LinkGraph.from_links(np.zeros((2, 3)), [[0, 1]])
