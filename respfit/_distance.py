"""Numba kernels for exact point-to-triangle-surface distances.

Private to :mod:`respfit.metrics`, which validates every input before calling here.
All kernels are single-threaded (the fitting problem parallelises over candidates
with processes) and visit points and candidates in a fixed order, so results are
bit-identical from run to run. Declared with :func:`respfit._jit.kernel` (``njit`` with
``cache=True``, cached in the user's cache folder), so numba compiles once per machine.

Triangle table ``tri`` : (m, 12) float64, per triangle ``a`` (3), ``ab = b - a`` (3),
``ac = c - a`` (3), ``ab.ab``, ``ab.ac``, ``ac.ac``; world mm.

The accelerator is a forest of octrees over a regular grid of top cells (edge ``h``,
origin ``lo``, ``dims`` cells per axis). Node ``i < prod(dims)`` is the top cell
``(ix, iy, iz)`` with ``i = (ix * ny + iy) * nz + iz``. ``node[i] >= 0`` is the index
of the first of an interior node's 8 children (child ``bx + 2 by + 4 bz``, a bit set
for the upper half along that axis); ``node[i] < 0`` is a leaf whose candidate list
starts at ``k = -node[i] - 1`` in ``stream`` (int32): ``stream[k]`` candidates follow,
three words each: the triangle index, the float32 bits of ``lb`` (a lower bound of
its distance to the leaf's centre c; the list is sorted by it), and ``g``, the unit
vector from the triangle's closest point to c, as three bytes (component * 127 + 128). Nodes and lists are laid out depth-first, so that
cells near in space are near in memory (the queries are memory-bound).

Completeness of a leaf's list (centre ``c``, half-diagonal ``r``): for any point
``p`` of the cell, with ``T*`` its nearest triangle and ``T0`` the nearest to ``c``,
``d(c, T*) <= d(p, T*) + r <= d(p, T0) + r <= d(c, T0) + 2 r``. So the triangles with
``d(c, T) <= d(c, T0) + 2 r`` hold the nearest triangle of every point of the cell.
The query then stops scanning once ``lb(T) - |p - c| >= best``, since
``d(p, T) >= d(c, T) - |p - c|``, and skips a candidate when
``lb(T) + g(T).(p - c) >= best``: the distance to a triangle (a convex set) is a
convex function, so it lies above its tangent plane at c (less ``_G_ERR * |p - c|``
for the quantisation of g).

A batch of queries runs in two passes (:func:`_nearest`): every point's leaf, then the
scans, reading ahead the list head of a later query so that the cache misses of the
lists overlap with work (15 to 20% faster; the results are those of one pass).
"""

from __future__ import annotations

import numpy as np

from ._jit import kernel

#: bound on |g' - g| for the 8-bit gradient g' of a unit vector g: sqrt(3) * 0.5 / 127
#: = 0.00682, plus the float32 rounding of g before quantisation
_G_ERR = 0.0069


@kernel(error_model="numpy")
def _closest_on_edges(px, py, pz, tri, t):
    """Closest point on the three edges of triangle ``t`` (for degenerate ones)."""
    best = np.inf
    bx = by = bz = 0.0
    for k in range(3):
        if k == 0:  # a -> b
            sx, sy, sz = tri[t, 0], tri[t, 1], tri[t, 2]
            ex, ey, ez = tri[t, 3], tri[t, 4], tri[t, 5]
        elif k == 1:  # a -> c
            sx, sy, sz = tri[t, 0], tri[t, 1], tri[t, 2]
            ex, ey, ez = tri[t, 6], tri[t, 7], tri[t, 8]
        else:  # b -> c
            sx, sy, sz = tri[t, 0] + tri[t, 3], tri[t, 1] + tri[t, 4], tri[t, 2] + tri[t, 5]
            ex, ey, ez = tri[t, 6] - tri[t, 3], tri[t, 7] - tri[t, 4], tri[t, 8] - tri[t, 5]
        ee = ex * ex + ey * ey + ez * ez
        lam = 0.0
        if ee > 0.0:
            lam = min(max(((px - sx) * ex + (py - sy) * ey + (pz - sz) * ez) / ee, 0.0), 1.0)
        qx, qy, qz = sx + lam * ex, sy + lam * ey, sz + lam * ez
        d2 = (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2
        if d2 < best:
            best = d2
            bx, by, bz = qx, qy, qz
    return best, bx, by, bz


@kernel(error_model="numpy", inline="always")
def _closest(px, py, pz, tri, t):
    """Closest point of triangle ``t`` to ``p`` (Ericson, Real-Time Collision
    Detection, section 5.1.5: Voronoi regions of the vertices, edges and face).
    A degenerate triangle (flagged by :func:`triangle_table`) is its three edges.
    Returns (squared distance mm^2, qx, qy, qz)."""
    if tri[t, 9] < 0.0:
        return _closest_on_edges(px, py, pz, tri, t)
    ax = tri[t, 0]
    ay = tri[t, 1]
    az = tri[t, 2]
    abx = tri[t, 3]
    aby = tri[t, 4]
    abz = tri[t, 5]
    acx = tri[t, 6]
    acy = tri[t, 7]
    acz = tri[t, 8]
    apx = px - ax
    apy = py - ay
    apz = pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        qx, qy, qz = ax, ay, az
    else:
        d3 = d1 - tri[t, 9]  # ab . (p - b)
        d4 = d2 - tri[t, 10]  # ac . (p - b)
        if d3 >= 0.0 and d4 <= d3:  # vertex b
            qx, qy, qz = ax + abx, ay + aby, az + abz
        else:
            vc = d1 * d4 - d3 * d2
            if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
                v = d1 / (d1 - d3)
                qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
            else:
                d5 = d1 - tri[t, 10]  # ab . (p - c)
                d6 = d2 - tri[t, 11]  # ac . (p - c)
                if d6 >= 0.0 and d5 <= d6:  # vertex c
                    qx, qy, qz = ax + acx, ay + acy, az + acz
                else:
                    vb = d5 * d2 - d1 * d6
                    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ac
                        w = d2 / (d2 - d6)
                        qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
                    else:
                        va = d3 * d6 - d5 * d4
                        e1 = d4 - d3
                        e2 = d5 - d6
                        if va <= 0.0 and e1 >= 0.0 and e2 >= 0.0:  # edge bc
                            w = e1 / (e1 + e2)
                            bx, by, bz = ax + abx, ay + aby, az + abz
                            qx = bx + w * (acx - abx)
                            qy = by + w * (acy - aby)
                            qz = bz + w * (acz - abz)
                        else:
                            den = va + vb + vc  # = |ab x ac|^2 > 0 (not flagged)
                            v = vb / den
                            w = vc / den
                            qx = ax + v * abx + w * acx
                            qy = ay + v * aby + w * acy
                            qz = az + v * abz + w * acz
    dx = px - qx
    dy = py - qy
    dz = pz - qz
    return dx * dx + dy * dy + dz * dz, qx, qy, qz


@kernel(error_model="numpy")
def triangle_table(vertices, faces):
    """(m, 12) float64 triangle table (see the module docstring) of a surface;
    ``ab.ab`` is set to -1 to flag a degenerate triangle."""
    m = faces.shape[0]
    tri = np.empty((m, 12))
    for t in range(m):
        i, j, k = faces[t, 0], faces[t, 1], faces[t, 2]
        for d in range(3):
            a = vertices[i, d]
            tri[t, d] = a
            tri[t, 3 + d] = vertices[j, d] - a
            tri[t, 6 + d] = vertices[k, d] - a
        tri[t, 9] = tri[t, 3] * tri[t, 3] + tri[t, 4] * tri[t, 4] + tri[t, 5] * tri[t, 5]
        tri[t, 10] = tri[t, 3] * tri[t, 6] + tri[t, 4] * tri[t, 7] + tri[t, 5] * tri[t, 8]
        tri[t, 11] = tri[t, 6] * tri[t, 6] + tri[t, 7] * tri[t, 7] + tri[t, 8] * tri[t, 8]
        # degenerate (zero or next to zero area, sin(angle) < 1e-7): flagged by a
        # negative ab.ab and treated as its three edges (an error below 1e-7 of its
        # size), where the face formula would divide by ~0
        den = tri[t, 9] * tri[t, 11] - tri[t, 10] * tri[t, 10]
        if not den > 1e-14 * tri[t, 9] * tri[t, 11]:
            tri[t, 9] = -1.0
    return tri


@kernel(error_model="numpy")
def cell_candidates(centres, r, parent, pstart, pcount, ptri, tri, slack, capacity):
    """Candidate lists of cells from their parents' lists.

    centres : (k, 3) cell centres, mm; r : half-diagonal of every cell, mm;
    parent : (k,) index into ``pstart``/``pcount`` of each cell's parent list (whose
    cell contains this one, so it holds every candidate of this cell);
    ptri : the parents' concatenated candidate triangles.
    Returns start (k,), count (k,), dmin (k,) (distance of the nearest triangle to the
    centre, mm), cand_tri (int32), cand_lb (float32, sorted per cell) and cand_g
    ((n, 3) float32): per candidate, ``lb`` <= d(c, T) (rounded down, less a small
    slack) and the unit vector ``g`` from T's closest point to c (zero if c lies on T).
    """
    k = centres.shape[0]
    start = np.empty(k, np.int64)
    count = np.empty(k, np.int64)
    dmin = np.empty(k)
    cand_tri = np.empty(capacity, np.int32)
    cand_lb = np.empty(capacity, np.float32)
    cand_g = np.empty((capacity, 3), np.float32)
    maxp = 0
    for i in range(pcount.shape[0]):
        maxp = max(maxp, pcount[i])
    dist = np.empty(maxp)
    grad = np.empty((maxp, 3))
    pos = 0
    for i in range(k):
        cx, cy, cz = centres[i, 0], centres[i, 1], centres[i, 2]
        s0 = pstart[parent[i]]
        n = pcount[parent[i]]
        best = np.inf
        for j in range(n):
            d2, qx, qy, qz = _closest(cx, cy, cz, tri, ptri[s0 + j])
            d = np.sqrt(d2)
            dist[j] = d
            if d > 0.0:
                grad[j, 0] = (cx - qx) / d
                grad[j, 1] = (cy - qy) / d
                grad[j, 2] = (cz - qz) / d
            else:
                grad[j, 0] = 0.0
                grad[j, 1] = 0.0
                grad[j, 2] = 0.0
            if d < best:
                best = d
        limit = best + 2.0 * r + slack
        sel = np.empty(n, np.int64)
        ns = 0
        for j in range(n):
            if dist[j] <= limit:
                sel[ns] = j
                ns += 1
        sel = sel[:ns]
        order = np.argsort(dist[sel], kind="mergesort")
        start[i] = pos
        count[i] = ns
        dmin[i] = best
        for j in range(ns):
            jj = sel[order[j]]
            cand_tri[pos] = ptri[s0 + jj]
            # float32 rounded down, less a slack for the float32 rounding of g, so
            # that lb + g.(p - c) stays a lower bound of d(p, T)
            # (|g float32 - g| <= 1.1e-7, |p - c| <= r); may be slightly negative
            x = dist[jj] * (1.0 - 1e-6) - 1e-6 * r
            lb = np.float32(x)
            if lb > x:
                lb = np.float32(x - 1e-7 * (1.0 + abs(x)))
            cand_lb[pos] = lb
            cand_g[pos, 0] = grad[jj, 0]
            cand_g[pos, 1] = grad[jj, 1]
            cand_g[pos, 2] = grad[jj, 2]
            pos += 1
    return start, count, dmin, cand_tri[:pos], cand_lb[:pos], cand_g[:pos]


@kernel(error_model="numpy")
def _brute(px, py, pz, tri, tmin, tmax):
    """Exact nearest triangle by scanning every triangle, skipping those whose
    bounding box is farther than the best so far. Returns (d2, t)."""
    best = np.inf
    bt = -1
    for t in range(tri.shape[0]):
        dx = max(tmin[t, 0] - px, 0.0, px - tmax[t, 0])
        dy = max(tmin[t, 1] - py, 0.0, py - tmax[t, 1])
        dz = max(tmin[t, 2] - pz, 0.0, pz - tmax[t, 2])
        if dx * dx + dy * dy + dz * dz > best:
            continue
        d2, qx, qy, qz = _closest(px, py, pz, tri, t)
        if d2 < best:
            best = d2
            bt = t
    return best, bt


#: How many queries ahead :func:`_nearest` touches the candidate list (measured: 2 to
#: 16 are equally good, 15 to 18% faster than none on 6,000-point surfaces).
_LOOK_AHEAD = 4


@kernel(error_model="numpy")
def _leaves(points, lo, h, dims, node, leaf, centre):
    """Pass 1 of :func:`_nearest`: each point's leaf list offset into ``leaf`` (n,)
    (-1 outside the grid) and the leaf's centre into ``centre`` (n, 3)."""
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        fx = (px - lo[0]) / h
        fy = (py - lo[1]) / h
        fz = (pz - lo[2]) / h
        if not (fx >= 0.0 and fy >= 0.0 and fz >= 0.0 and fx < dims[0] and fy < dims[1] and fz < dims[2]):
            leaf[i] = -1
            continue
        ix = int(fx)
        iy = int(fy)
        iz = int(fz)
        ox = lo[0] + ix * h
        oy = lo[1] + iy * h
        oz = lo[2] + iz * h
        s = h
        v = node[(ix * dims[1] + iy) * dims[2] + iz]
        while v >= 0:
            s *= 0.5
            b = 0
            if px >= ox + s:
                ox += s
                b += 1
            if py >= oy + s:
                oy += s
                b += 2
            if pz >= oz + s:
                oz += s
                b += 4
            v = node[v + b]
        leaf[i] = -v - 1
        centre[i, 0] = ox + 0.5 * s
        centre[i, 1] = oy + 0.5 * s
        centre[i, 2] = oz + 0.5 * s


@kernel(error_model="numpy")
def _nearest(points, tri, tmin, tmax, lo, h, dims, node, stream, stream_f, d2_out, t_out):
    """Squared distance (mm^2) and nearest triangle of every point, into d2_out (n,)
    and t_out (n,). Points outside the grid take the exact brute-force path.

    Two passes: every point's leaf first (the octree's nodes are small and stay in
    cache), then the candidate scans, each reading the head of the candidate list and
    first triangle of the query :data:`_LOOK_AHEAD` places on, so that their cache
    misses (the lists are most of the structure's memory) overlap with this query's
    work. The reads only warm the cache; the results are those of one pass.
    Returns the sum of the words read ahead (kept so they are not optimised away)."""
    n = points.shape[0]
    leaf = np.empty(n, np.int64)
    centre = np.empty((n, 3))
    _leaves(points, lo, h, dims, node, leaf, centre)
    touched = 0
    for i in range(n):
        ia = i + _LOOK_AHEAD
        if ia < n and leaf[ia] >= 0 and stream[leaf[ia]] > 0:
            ka = leaf[ia]
            touched += stream[ka] + stream[ka + 1] + stream[ka + 2] + int(tri[stream[ka + 1], 0])
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        k = leaf[i]
        if k < 0:
            d2, bt = _brute(px, py, pz, tri, tmin, tmax)
            d2_out[i] = d2
            t_out[i] = bt
            continue
        cx = centre[i, 0]
        cy = centre[i, 1]
        cz = centre[i, 2]
        e = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
        best = np.inf
        bt = -1
        slack_g = _G_ERR * e
        for j in range(stream[k]):
            w = k + 1 + 3 * j
            lb = stream_f[w + 1]
            lbe = lb - e
            if lbe > 0.0 and lbe * lbe >= best:  # sorted by lb: no later candidate is nearer
                break
            # d(., T) is convex: d(p, T) >= d(c, T) + g . (p - c), g its gradient at c,
            # here quantised to 8 bits per component (error <= _G_ERR)
            g = stream[w + 2]
            gx = (g & 0xFF) - 128
            gy = ((g >> 8) & 0xFF) - 128
            gz = ((g >> 16) & 0xFF) - 128
            sb = lb + (gx * (px - cx) + gy * (py - cy) + gz * (pz - cz)) * (1.0 / 127.0) - slack_g
            if sb > 0.0 and sb * sb >= best:
                continue
            t = stream[w]
            d2, qx, qy, qz = _closest(px, py, pz, tri, t)
            bt = t if d2 < best else bt  # selects, not branches: the outcome is unpredictable
            best = min(best, d2)
        d2_out[i] = best
        t_out[i] = bt
    return touched


@kernel(error_model="numpy")
def query_points(points, tri, tmin, tmax, lo, h, dims, node, stream, stream_f, want_closest):
    """Distances (n,) mm, nearest triangles (n,) int64 and closest points (n, 3) mm
    (an empty (0, 3) array unless ``want_closest``)."""
    n = points.shape[0]
    dist = np.empty(n)
    tids = np.empty(n, np.int64)
    _nearest(points, tri, tmin, tmax, lo, h, dims, node, stream, stream_f, dist, tids)
    for i in range(n):
        dist[i] = np.sqrt(dist[i])
    closest = np.zeros((n if want_closest else 0, 3))
    if want_closest:
        for i in range(n):
            d2, qx, qy, qz = _closest(points[i, 0], points[i, 1], points[i, 2], tri, tids[i])
            closest[i, 0] = qx
            closest[i, 1] = qy
            closest[i, 2] = qz
    return dist, tids, closest


@kernel(error_model="numpy")
def surface_moments(vertices, faces, face, bary, share_start, share_face, share_weight, with_vertices, used,
                    tri, tmin, tmax, lo, h, dims, node, stream, stream_f):
    """Area integrals over a moving surface (see metrics.Quadrature for the sample
    arrays). vertices : (n, 3) mm of the measured surface; faces : (m, 3).
    Returns (area mm^2, integral of d^2 mm^4, integral of d mm^3, max d over samples
    (and over the vertices ``used`` by faces if ``with_vertices``) mm).
    """
    m = faces.shape[0]
    areas = np.empty(m)
    area = 0.0
    for f in range(m):
        i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
        ux = vertices[j, 0] - vertices[i, 0]
        uy = vertices[j, 1] - vertices[i, 1]
        uz = vertices[j, 2] - vertices[i, 2]
        vx = vertices[k, 0] - vertices[i, 0]
        vy = vertices[k, 1] - vertices[i, 1]
        vz = vertices[k, 2] - vertices[i, 2]
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        a = 0.5 * np.sqrt(nx * nx + ny * ny + nz * nz)
        areas[f] = a
        area += a
    n = face.shape[0]
    points = np.empty((n, 3))
    for u in range(n):
        f = face[u]
        i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
        l0, l1, l2 = bary[u, 0], bary[u, 1], bary[u, 2]
        for c in range(3):
            points[u, c] = l0 * vertices[i, c] + l1 * vertices[j, c] + l2 * vertices[k, c]
    d2 = np.empty(n)
    tids = np.empty(n, np.int64)
    _nearest(points, tri, tmin, tmax, lo, h, dims, node, stream, stream_f, d2, tids)
    s2 = 0.0
    s1 = 0.0
    dmax2 = 0.0
    for u in range(n):
        w = 0.0
        for c in range(share_start[u], share_start[u + 1]):
            w += areas[share_face[c]] * share_weight[c]
        s2 += w * d2[u]
        s1 += w * np.sqrt(d2[u])
        dmax2 = max(dmax2, d2[u])
    if with_vertices:  # the vertices that faces use (others are not on the surface)
        nv = used.shape[0]
        pv = np.empty((nv, 3))
        for i in range(nv):
            for c in range(3):
                pv[i, c] = vertices[used[i], c]
        d2v = np.empty(nv)
        tv = np.empty(nv, np.int64)
        _nearest(pv, tri, tmin, tmax, lo, h, dims, node, stream, stream_f, d2v, tv)
        for i in range(nv):
            dmax2 = max(dmax2, d2v[i])
    return area, s2, s1, np.sqrt(dmax2)


@kernel(error_model="numpy")
def pack_tree(child, n_top, start, count, cand_tri, cand_lb, cand_g):
    """Lay the octree out depth-first, so that cells near in space are near in memory.

    child : (N,) first-child index in level-order numbering (-1 for a leaf); the
    first ``n_top`` nodes are the top cells. start, count : each leaf's slice of
    cand_tri / cand_lb. Returns node (N,) int32 and stream (int32): node[i] >= 0 is
    the first of the 8 children of an interior node; node[i] < 0 a leaf whose list
    starts at stream[-node[i] - 1] = count, followed by count (triangle, lower bound)
    pairs (the bound's float32 bits).
    """
    N = child.shape[0]
    n_leaf = 0
    total = 0
    for i in range(N):
        if child[i] < 0:
            n_leaf += 1
            total += count[i]
    node = np.empty(N, np.int32)
    stream = np.empty(n_leaf + 3 * total, np.int32)
    lb_bits = cand_lb.view(np.int32)
    stack_old = np.empty(64 * 8, np.int64)
    stack_new = np.empty(64 * 8, np.int64)
    nxt = n_top
    pos = 0
    for top in range(n_top):
        sp = 0
        stack_old[0] = top
        stack_new[0] = top
        sp = 1
        while sp > 0:
            sp -= 1
            old = stack_old[sp]
            new = stack_new[sp]
            if child[old] < 0:
                node[new] = -(pos + 1)
                c = count[old]
                stream[pos] = c
                s0 = start[old]
                for j in range(c):
                    w = pos + 1 + 3 * j
                    stream[w] = cand_tri[s0 + j]
                    stream[w + 1] = lb_bits[s0 + j]
                    packed = 0
                    for d in range(3):
                        q = int(np.round(cand_g[s0 + j, d] * 127.0)) + 128  # 1 .. 255
                        packed |= q << (8 * d)
                    stream[w + 2] = packed
                pos += 1 + 3 * c
            else:
                block = nxt
                nxt += 8
                node[new] = block
                for b in range(7, -1, -1):  # push in reverse so child 0 is visited first
                    stack_old[sp] = child[old] + b
                    stack_new[sp] = block + b
                    sp += 1
    return node, stream


@kernel(error_model="numpy")
def check_tree(node, n_top, stream, n_triangles):
    """True if a (restored) packed tree is internally consistent: every child block
    and list lies inside its array and every triangle index is valid."""
    N = node.shape[0]
    if n_top > N:
        return False
    for i in range(N):
        v = node[i]
        if v >= 0:
            if v < n_top or v + 8 > N:
                return False
        else:
            k = -v - 1
            if k >= stream.shape[0]:
                return False
            c = stream[k]
            if c < 1 or k + 1 + 3 * c > stream.shape[0]:
                return False
            for j in range(c):
                t = stream[k + 1 + 3 * j]
                if t < 0 or t >= n_triangles:
                    return False
    return True
