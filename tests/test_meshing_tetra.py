"""gmsh's tetrahedra checked against the targets, boundary slivers, and the exact
distance of surface vertices outside their tetrahedra (respfit.meshing.tetra)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from respfit.geometry import Surface, TetMesh
from respfit.meshing import tetra


def sphere(radius=40.0, subdivisions=4) -> Surface:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Surface(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))


def unit_cube_tets(size=10.0) -> TetMesh:
    """A cube [0, size]^3 split into six tetrahedra (Kuhn)."""
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float) * size
    tets = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])
    return tetra._positive(corners, tets)


def test_outside_is_the_distance_to_the_nearest_tetrahedron():
    mesh = unit_cube_tets()
    points = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 12.0], [13.0, 14.0, 5.0], [-1.0, 5.0, 5.0]])
    embedding, outside = tetra.embed(points, mesh)
    assert outside == pytest.approx([0.0, 2.0, 5.0, 1.0], abs=1e-9)  # inside; above a face; off an edge
    corners = mesh.nodes[mesh.tets[embedding.tet]]
    assert np.allclose(np.einsum("nk,nkd->nd", embedding.bary, corners), points)  # reconstruction is exact


def test_the_checked_mesher_meets_the_targets_and_is_deterministic():
    surface = sphere()
    mesh, quality, attempts = tetra.tetrahedralize_checked(surface, edge_length_mm=25.0, boundary_vertices=500)
    assert attempts[-1]["meets_targets"] and quality["boundary_vertices"] == 500
    assert quality["p99_outside_mm"] <= 2.0 and quality["max_outside_mm"] <= 5.0
    assert quality["min_dihedral_deg"] >= 5.0
    again, _, _ = tetra.tetrahedralize_checked(surface, edge_length_mm=25.0, boundary_vertices=500)
    assert np.array_equal(mesh.nodes, again.nodes) and np.array_equal(mesh.tets, again.tets)


def test_targets_out_of_reach_give_the_best_mesh_and_every_attempt():
    surface = sphere(subdivisions=3)  # 642 vertices
    mesh, quality, attempts = tetra.tetrahedralize_checked(surface, edge_length_mm=25.0, boundary_vertices=400,
                                                           min_dihedral_deg=59.0)
    assert not any(a["meets_targets"] for a in attempts)
    assert [a["boundary_vertices"] for a in attempts][-1] == len(surface.vertices)  # up to the surface itself
    assert {a["algorithm"] for a in attempts} == set(tetra.GMSH_ALGORITHMS)
    near = [a for a in attempts if a["p99_outside_mm"] <= 2.0 and a["max_outside_mm"] <= 5.0]
    assert near and round(quality["min_dihedral_deg"], 3) == max(a["min_dihedral_deg"] for a in near)
    assert len(mesh.nodes) >= 400  # peeling is capped: the mesh is not eaten


def test_a_boundary_sliver_is_peeled_and_the_rest_kept():
    mesh = unit_cube_tets()
    apex = np.array([[5.0, 5.0, 10.05]])  # just above the top face's centre: a flat tetrahedron
    top = [4, 5, 7]  # one triangle of the top face (z = 10)
    sliver = TetMesh(np.vstack([mesh.nodes, apex]), np.vstack([mesh.tets, [top + [8]]]))
    sliver = tetra._positive(sliver.nodes, sliver.tets)
    assert tetra.min_dihedral_angles(sliver).min() < 5.0
    assert tetra.peel_boundary_slivers(sliver, 5.0).tets.shape == sliver.tets.shape  # 1 of 7 is over the 1% cap
    peeled = tetra.peel_boundary_slivers(sliver, 5.0, max_share=0.2)
    assert len(peeled.tets) == 6 and tetra.min_dihedral_angles(peeled).min() >= 5.0
