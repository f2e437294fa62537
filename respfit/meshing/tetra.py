"""Tetrahedral meshes of organ interiors and the embedding of the prepared surface in them.

Two meshers. :func:`tetrahedralize_coarse` (gmsh): the prepared surface is decimated
to a coarse closed surface (about ``boundary_vertices``; fast-simplification), whose
interior gmsh fills with tetrahedra (Delaunay, then gmsh's and Netgen's optimisers);
deterministic, a tenth of a second per organ. :func:`tetrahedralize` (fTetWild)
re-meshes the boundary: the tetrahedral mesh's boundary lies within an
envelope (``epsilon`` times the bounding-box diagonal) of the input surface but does
not keep its vertices. So the prepared surface is *embedded*: each of its vertices
is given the tetrahedron that holds it and barycentric coordinates there
(:func:`embed`), and the model moves the surface with the tetrahedra.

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


def tetrahedralize_coarse(surface: Surface, *, edge_length_mm: float, boundary_vertices: int) -> TetMesh:
    """Tetrahedra filling ``surface`` (closed, world mm) decimated to about
    ``boundary_vertices`` vertices, interior elements up to ``edge_length_mm``: gmsh's
    Delaunay mesher on one thread, then its own and Netgen's optimisation.
    Deterministic (same surface, same mesh, bit for bit). Raises :class:`MeshingError`
    if gmsh cannot mesh the coarse surface (for example if decimation made it
    self-intersect). Inside a caller's own gmsh session it meshes in a model of its
    own, removed afterwards, and leaves the session running (the mesh options it sets
    stay set)."""
    import gmsh

    from .surface import decimate

    coarse = decimate(surface, int(boundary_vertices))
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
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
        try:
            gmsh.model.mesh.generate(3)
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
    return _positive(np.asarray(coords, dtype=np.float64).reshape(-1, 3), tets)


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


def embed(points: np.ndarray, mesh: TetMesh, *, candidates: int = 16) -> tuple[Embedding, np.ndarray]:
    """Embed points (n, 3, world mm) in ``mesh``; also return, per point, an estimate
    of its distance (mm) outside the tetrahedral mesh (0 for points inside).

    For each point the candidate tetrahedra are those with the nearest centroids; it
    is assigned the one whose smallest barycentric coordinate is largest (the one
    that holds it, or the nearest for points just outside the re-meshed boundary,
    where coordinates are slightly negative); points left outside their candidates
    are searched again among 8 times as many. Reconstruction is exact either way.
    """
    points = np.asarray(points, dtype=np.float64)
    corners_all = mesh.nodes[mesh.tets]
    tree = cKDTree(corners_all.mean(axis=1))
    tet, coords, score = _best_candidates(points, corners_all, tree, candidates)
    retry = np.flatnonzero(score < -1e-9)
    if len(retry):
        t2, c2, s2 = _best_candidates(points[retry], corners_all, tree, 8 * candidates)
        better = s2 > score[retry]
        tet[retry[better]], coords[retry[better]], score[retry[better]] = t2[better], c2[better], s2[better]
    if not np.isfinite(coords).all():
        raise MeshingError("degenerate tetrahedra: barycentric coordinates are not finite")
    # Distance outside: from the point to its tetrahedron's point with clipped coordinates.
    clipped = np.clip(coords, 0.0, None)
    clipped /= clipped.sum(axis=1, keepdims=True)
    inside_point = np.einsum("nk,nkd->nd", clipped, corners_all[tet])
    outside = np.where(score >= -1e-12, 0.0, np.linalg.norm(points - inside_point, axis=1))
    return Embedding(tet, coords), outside
