"""Tetrahedral meshes of organ interiors and the embedding of the prepared surface in them.

Two meshers. :func:`tetrahedralize_coarse` (gmsh): the prepared surface is decimated
to a coarse closed surface (about ``boundary_vertices``; pymeshlab's topology-preserving
quadric edge collapse, then edge flips that remove caps), whose interior gmsh fills with
tetrahedra (Delaunay, then gmsh's and Netgen's optimisers); slivers left on the boundary
are peeled off (:func:`peel_boundary_slivers`). Deterministic, about a second per
organ. :func:`tetrahedralize_checked` measures the result against targets (how far
the surface lies outside, the smallest dihedral angle) and meshes again at more
boundary vertices, up to the prepared surface itself, where they are missed.
:func:`tetrahedralize` (fTetWild) re-meshes the boundary: the tetrahedral mesh's
boundary lies within an envelope (``epsilon`` times the bounding-box diagonal) of the
input surface but does not keep its vertices. So the prepared surface is *embedded*:
each of its vertices is given the tetrahedron that holds it, or the nearest one, and
barycentric coordinates there (:func:`embed`), and the model moves the surface with the
tetrahedra.

Either way the prepared surface is embedded, not the boundary of the tetrahedra.

fTetWild also varies from run to run, even on one thread (wildmeshing/fTetWild#72),
and writes
``__tracked_surface.stl`` into the working directory; :func:`tetrahedralize` runs
it in a private temporary directory. The bundle is the fixed artefact every later
step reads.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import Embedding, Surface, TetMesh
from .surface import MeshingError


@contextlib.contextmanager
def _private_cwd():
    previous = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="respfit-tetwild-") as tmp:
        os.chdir(tmp)
        try:
            yield tmp
        finally:
            os.chdir(previous)


def tetrahedralize(surface: Surface, *, edge_length_mm: float, epsilon: float = 1e-3,
                   stop_energy: float = 10.0, coarsen: bool = False, threads: int = 1) -> TetMesh:
    """Tetrahedral mesh of the interior of a closed ``surface`` (world mm).

    ``edge_length_mm`` is fTetWild's ideal edge length; ``epsilon`` its envelope, as
    a fraction of the bounding-box diagonal; ``stop_energy`` ends its optimisation
    (AMIPS energy); ``coarsen`` lets it remove nodes as long as quality and envelope
    allow (fewer nodes than the edge length alone gives). Tetrahedra are returned positively
    oriented (VTK ordering); unreferenced nodes are removed.
    """
    import pytetwild

    with _private_cwd():
        # writable copies: nanobind refuses the surface's read-only arrays
        nodes, tets = pytetwild.tetrahedralize(
            np.array(surface.vertices), surface.faces.astype(np.int32), edge_length_abs=float(edge_length_mm),
            epsilon=float(epsilon), stop_energy=float(stop_energy), coarsen=bool(coarsen), num_threads=int(threads),
            vtk_ordering=True, quiet=True)
    tets = np.asarray(tets, dtype=np.int64)
    if len(tets) == 0:
        raise MeshingError("fTetWild produced no tetrahedra (is the surface closed and not too thin?)")
    return _positive(nodes, tets)


def _positive(nodes: np.ndarray, tets: np.ndarray) -> TetMesh:
    """Drop unreferenced nodes and orient every tetrahedron positively."""
    tets = np.asarray(tets, dtype=np.int64)
    used = np.unique(tets)
    remap = np.full(len(nodes), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    mesh = TetMesh(np.asarray(nodes, dtype=np.float64)[used], remap[tets])
    flip = mesh.signed_volumes < 0
    if flip.any():
        t = mesh.tets.copy()
        t[flip] = t[flip][:, [1, 0, 2, 3]]
        mesh = TetMesh(mesh.nodes, t)
    return mesh


def coarse_boundary(surface: Surface, boundary_vertices: int) -> Surface:
    """``surface`` (closed) decimated to about ``boundary_vertices`` vertices for gmsh:
    pymeshlab's quadric edge collapse with the topology kept (fast-simplification can
    join the two sides of a thin sheet), then edge flips that remove caps (triangles
    with an angle near 180 degrees, whose tetrahedra would be slivers)."""
    from . import surface as surf

    if len(surface.vertices) <= boundary_vertices:
        return surface
    coarse = surf.decimate_topology_kept(surface, int(boundary_vertices))
    ms = surf._meshset(coarse)
    ms.meshing_remove_t_vertices(method="Edge Flip", threshold=10.0, repeat=True)
    flipped = surf._from_meshset(ms)
    return flipped if surf.is_closed_outward(flipped) else coarse


#: gmsh's 3D algorithms by name (``Mesh.Algorithm3D``).
GMSH_ALGORITHMS = {"delaunay": 1, "frontal": 4}


def tetrahedralize_coarse(surface: Surface, *, edge_length_mm: float, boundary_vertices: int,
                          min_dihedral_deg: float = 5.0, algorithm: str = "delaunay") -> TetMesh:
    """Tetrahedra filling ``surface`` (closed, world mm) decimated to about
    ``boundary_vertices`` vertices (:func:`coarse_boundary`; the surface itself when it
    has no more), interior elements up to ``edge_length_mm``: gmsh's ``algorithm``
    (:data:`GMSH_ALGORITHMS`; Delaunay by default, Frontal slower and sometimes better
    shaped) on one thread, then its own and Netgen's optimisation (tetrahedra of quality under 0.6
    optimised), and Netgen's once more; then boundary slivers under ``min_dihedral_deg`` peeled off.
    Deterministic (same surface, same mesh, bit for bit). Raises :class:`MeshingError`
    if gmsh cannot mesh the coarse surface (for example if decimation made it
    self-intersect). Inside a caller's own gmsh session it meshes in a model of its
    own, removed afterwards, and leaves the session running (the mesh options it sets
    stay set)."""
    import gmsh

    coarse = coarse_boundary(surface, int(boundary_vertices))
    v, f = coarse.vertices, coarse.faces
    owns = not gmsh.isInitialized()  # a caller's own gmsh session is left running
    if owns:
        gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("respfit-organ")
        s = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, s, np.arange(1, len(v) + 1).tolist(), v.ravel().tolist())
        gmsh.model.mesh.addElementsByType(s, 2, [], (f + 1).ravel().tolist())
        gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop([s])])
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", float(edge_length_mm))
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.Algorithm3D", GMSH_ALGORITHMS[algorithm])
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
        gmsh.option.setNumber("Mesh.OptimizeThreshold", 0.6)
        try:
            gmsh.model.mesh.generate(3)
            gmsh.model.mesh.optimize("Netgen")
        except Exception as exc:  # gmsh raises a bare Exception with its log line
            raise MeshingError(f"gmsh could not fill the {len(v)}-vertex coarse surface: {exc}") from None
        tags, coords, _ = gmsh.model.mesh.getNodes()
        types, _, elements = gmsh.model.mesh.getElements(3)
    finally:
        gmsh.model.remove()
        if owns:
            gmsh.finalize()
    if 4 not in list(types):  # 4: linear tetrahedron
        raise MeshingError(f"gmsh produced no tetrahedra for the {len(v)}-vertex coarse surface")
    tags = np.asarray(tags, dtype=np.int64)
    index = np.empty(int(tags.max()) + 1, dtype=np.int64)
    index[tags] = np.arange(len(tags))
    tets = index[np.asarray(elements[list(types).index(4)], dtype=np.int64)].reshape(-1, 4)
    return peel_boundary_slivers(_positive(np.asarray(coords, dtype=np.float64).reshape(-1, 3), tets),
                                 min_dihedral_deg)


#: The four faces of a tetrahedron (n0..n3), each opposite one node.
_TET_FACES = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))


def boundary_faces(mesh: TetMesh) -> tuple[np.ndarray, np.ndarray]:
    """The faces of ``mesh`` that belong to one tetrahedron only: (f, 3) node indices
    and the (f,) tetrahedron each belongs to."""
    t = mesh.tets
    faces = np.concatenate([t[:, list(k)] for k in _TET_FACES])
    owner = np.tile(np.arange(len(t)), 4)
    _, inverse, counts = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return faces[once], owner[once]


def peel_boundary_slivers(mesh: TetMesh, min_dihedral_deg: float, *, rounds: int = 10,
                          max_share: float = 0.01) -> TetMesh:
    """``mesh`` without the tetrahedra on its boundary (with a boundary face) whose
    smallest dihedral angle is under ``min_dihedral_deg``, repeated while a round
    exposes more (at most ``rounds``, and no more than ``max_share`` of the tetrahedra
    in all: slivers are few, and a high threshold must not eat the mesh). A sliver on a
    thin boundary triangle has next to no volume: peeling it moves the boundary by its
    thickness. Interior slivers stay."""
    budget = int(max_share * len(mesh.tets))
    for _ in range(rounds):
        if min_dihedral_deg <= 0 or not len(mesh.tets):
            break
        bad = min_dihedral_angles(mesh) < min_dihedral_deg
        if not bad.any():
            break
        on_boundary = np.zeros(len(mesh.tets), dtype=bool)
        on_boundary[boundary_faces(mesh)[1]] = True
        peel = bad & on_boundary
        if not peel.any() or int(peel.sum()) > budget:
            break
        budget -= int(peel.sum())
        mesh = _positive(mesh.nodes, mesh.tets[~peel])
    return mesh


def tetrahedra_quality(mesh: TetMesh, surface: Surface) -> dict:
    """How well ``mesh`` carries ``surface``: its embedding (:func:`embed`), and the
    99th percentile and maximum distance (mm) of the surface's vertices outside the
    tetrahedra, with the smallest dihedral angle (degrees)."""
    embedding, outside = embed(surface.vertices, mesh)
    dihedral = min_dihedral_angles(mesh)
    return {"embedding": embedding, "outside": outside,
            "p99_outside_mm": float(np.percentile(outside, 99)) if len(outside) else 0.0,
            "max_outside_mm": float(outside.max(initial=0.0)), "min_dihedral_deg": float(dihedral.min()),
            "p1_dihedral_deg": float(np.percentile(dihedral, 1))}


def tetrahedralize_checked(surface: Surface, *, edge_length_mm: float, boundary_vertices: int,
                           p99_outside_mm: float = 2.0, max_outside_mm: float = 5.0,
                           min_dihedral_deg: float = 5.0, growth: float = 1.25) -> tuple[TetMesh, dict, list]:
    """:func:`tetrahedralize_coarse` at ``boundary_vertices`` (Delaunay, then Frontal),
    then at ``growth`` times as many, and so on up to the surface's own vertices, until
    the tetrahedra meet the targets (99% of the surface within ``p99_outside_mm``, none
    beyond ``max_outside_mm``, no dihedral angle under ``min_dihedral_deg``). Returns
    the first mesh that meets them, or else the best tried (the outside targets first,
    then the smallest dihedral angle), its :func:`tetrahedra_quality`, and every
    attempt (boundary vertices, algorithm, nodes, the measures or gmsh's error).
    Deterministic. MeshingError when gmsh meshes none of them."""
    counts, n = [], int(boundary_vertices)
    while n < len(surface.vertices):
        counts.append(n)
        n = int(round(n * growth))
    counts.append(len(surface.vertices))
    attempts, best = [], None
    for count in counts:
        for algorithm in GMSH_ALGORITHMS:
            try:
                mesh = tetrahedralize_coarse(surface, edge_length_mm=edge_length_mm, boundary_vertices=count,
                                             min_dihedral_deg=min_dihedral_deg, algorithm=algorithm)
            except MeshingError as exc:
                attempts.append({"boundary_vertices": count, "algorithm": algorithm, "error": str(exc)})
                continue
            quality = tetrahedra_quality(mesh, surface)
            meets_outside = (quality["p99_outside_mm"] <= p99_outside_mm
                             and quality["max_outside_mm"] <= max_outside_mm)
            meets = meets_outside and quality["min_dihedral_deg"] >= min_dihedral_deg
            attempts.append({"boundary_vertices": count, "algorithm": algorithm, "nodes": int(len(mesh.nodes)),
                             "meets_targets": meets,
                             **{k: round(quality[k], 3) for k in ("p99_outside_mm", "max_outside_mm",
                                                                  "min_dihedral_deg")}})
            rank = (meets_outside, quality["min_dihedral_deg"])
            if best is None or rank > best[0]:
                best = rank, mesh, quality, count, algorithm
            if meets:
                return mesh, {**quality, "boundary_vertices": count, "algorithm": algorithm}, attempts
    if best is None:
        raise MeshingError("; ".join(a["error"] for a in attempts))
    _, mesh, quality, count, algorithm = best
    return mesh, {**quality, "boundary_vertices": count, "algorithm": algorithm}, attempts


def min_dihedral_angles(mesh: TetMesh) -> np.ndarray:
    """(m,) smallest dihedral angle of each tetrahedron, degrees."""
    p = mesh.nodes[mesh.tets]
    faces = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))  # face opposite node k, outward
    normals = []
    for a, b, c in faces:
        n = np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a])
        normals.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    angles = []
    for i in range(4):
        for j in range(i + 1, 4):
            cos = np.clip(-np.einsum("ij,ij->i", normals[i], normals[j]), -1.0, 1.0)
            angles.append(np.degrees(np.arccos(cos)))
    return np.min(np.stack(angles, axis=1), axis=1)


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 4) of points (n, 3) in tetrahedra corners (n, 4, 3)."""
    t = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0],
                  corners[:, 3] - corners[:, 0]], axis=2)  # (n, 3, 3): columns are edges
    rel = points - corners[:, 0]
    lam = np.linalg.solve(t, rel[..., None])[..., 0]
    return np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def _best_candidates(points, corners_all, tree, k):
    """For each point, among the k tetrahedra with nearest centroids, the one whose
    smallest barycentric coordinate is largest: (tet (n,), bary (n, 4), score (n,))."""
    k = min(k, len(corners_all))
    _, cand = tree.query(points, k=k)
    cand = cand.reshape(len(points), k)
    bary = barycentric(np.repeat(points, k, axis=0), corners_all[cand.ravel()]).reshape(len(points), k, 4)
    score = bary.min(axis=2)
    best = np.argmax(score, axis=1)
    rows = np.arange(len(points))
    return cand[rows, best], bary[rows, best], score[rows, best]


def _tet_distance(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(n,) distance (mm) from each point (n, 3) outside its tetrahedron (n, 4, 3) to
    it: to the nearest of its four faces (trimesh's closest point on a triangle)."""
    from trimesh.triangles import closest_point

    best = np.full(len(points), np.inf)
    for face in _TET_FACES:
        cp = closest_point(corners[:, list(face)], points)
        best = np.minimum(best, np.linalg.norm(points - cp, axis=1))
    return best


def embed(points: np.ndarray, mesh: TetMesh, *, candidates: int = 16) -> tuple[Embedding, np.ndarray]:
    """Embed points (n, 3, world mm) in ``mesh``; also return, per point, its distance
    (mm) outside the tetrahedral mesh (0 for points inside).

    For each point the candidate tetrahedra are those with the nearest centroids; it
    is assigned the one whose smallest barycentric coordinate is largest (the one that
    holds it). A point outside every candidate (just outside the re-meshed or
    decimated boundary) is searched again among 8 times as many, and given the
    nearest of them (its distance to the tetrahedron, point to face); its coordinates
    there are slightly negative and its motion extrapolated. Reconstruction is exact
    either way.
    """
    points = np.asarray(points, dtype=np.float64)
    corners_all = mesh.nodes[mesh.tets]
    tree = cKDTree(corners_all.mean(axis=1))
    tet, coords, score = _best_candidates(points, corners_all, tree, candidates)
    outside = np.zeros(len(points))
    retry = np.flatnonzero(score < -1e-9)
    if len(retry):
        k = min(8 * candidates, len(corners_all))
        _, cand = tree.query(points[retry], k=k)
        cand = cand.reshape(len(retry), k)
        flat = cand.ravel()
        reps = np.repeat(points[retry], k, axis=0)
        bary = barycentric(reps, corners_all[flat]).reshape(len(retry), k, 4)
        inside = bary.min(axis=2) >= -1e-9
        dist = np.where(inside, 0.0, _tet_distance(reps, corners_all[flat]).reshape(len(retry), k))
        pick = np.argmin(dist, axis=1)  # the first of equals: the nearest centroid among those holding it
        rows = np.arange(len(retry))
        tet[retry], coords[retry] = cand[rows, pick], bary[rows, pick]
        outside[retry] = dist[rows, pick]
    if not np.isfinite(coords).all():
        raise MeshingError("degenerate tetrahedra: barycentric coordinates are not finite")
    return Embedding(tet, coords), outside
