"""Surface extraction over generated thin masks: closed, manifold, outward, near the raw
surface, whatever the voxel size (0.7 to 5 mm, anisotropic too) and the target vertex
count (respfit.meshing.surface.mesh_mask)."""

from __future__ import annotations

import numpy as np
import pytest

from respfit.imaging import ImageGeometry
from respfit.meshing import surface as surf

from synthetic import oblique_direction, world_grid

IDENTITY = (1, 0, 0, 0, 1, 0, 0, 0, 1)


def grid(spacing, extent_mm=(100.0, 90.0, 40.0), direction=IDENTITY) -> ImageGeometry:
    """A grid of about ``extent_mm`` (x, y, z) centred on the world origin."""
    size = tuple(int(np.ceil(e / s)) + 1 for e, s in zip(extent_mm, spacing))
    origin = tuple(-(n - 1) * s / 2 for n, s in zip(size, spacing))
    return ImageGeometry(size, tuple(float(s) for s in spacing), origin, direction)


def tilted_plate(geometry: ImageGeometry, thickness_mm: float, normal=(0.2, 0.3, 1.0), radius_mm=40.0):
    """A disc of ``thickness_mm`` through the origin, tilted off the grid's axes."""
    p = world_grid(geometry)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    height = p @ n
    in_plane = np.linalg.norm(p - height[..., None] * n, axis=-1)
    return (np.abs(height) <= thickness_mm / 2) & (in_plane <= radius_mm)


def rib_arc(geometry: ImageGeometry, tube_mm: float, ring_mm=35.0):
    """Half a horizontal ring of tube radius ``tube_mm``: a rib."""
    p = world_grid(geometry)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ring = np.hypot(np.hypot(x, y) - ring_mm, z - 0.3 * x) <= tube_mm
    return ring & (y > 0)


def check(mask, geometry, target, *, pieces=False):
    made = surf.mesh_mask(mask, geometry, target_vertices=target, pieces=pieces)
    final = made.surface
    quality = surf.mesh_quality(final)
    assert quality["closed"] and quality["manifold"] and quality["consistently_oriented"], quality
    assert surf.is_closed_outward(final)  # no component encloses a negative volume
    voxel = max(geometry.spacing)
    distance = surf.distance_to_raw(final, made.raw)
    edge = np.sqrt(4 * final.area / (np.sqrt(3) * len(final.faces)))  # mean edge were the faces equilateral
    assert distance["rms_mm"] < 0.5 * voxel + 0.1 * edge, distance
    if not pieces:
        assert distance["hausdorff_mm"] < 1.5 * voxel + edge, distance
    return made, quality, distance


SPACINGS = [(0.7, 0.7, 0.7), (2.0, 2.0, 2.0), (5.0, 5.0, 5.0), (0.7, 0.7, 2.5), (1.0, 1.0, 5.0)]


@pytest.mark.parametrize("spacing", SPACINGS, ids=lambda s: "x".join(f"{v:g}" for v in s))
@pytest.mark.parametrize("voxels_thick", [1.0, 2.0, 3.0])
def test_a_thin_plate_gives_a_closed_outward_surface_at_any_voxel_size(spacing, voxels_thick):
    geometry = grid(spacing)
    thickness = voxels_thick * max(spacing)
    mask = tilted_plate(geometry, thickness, radius_mm=40.0 if max(spacing) < 5 else 45.0)
    mask, _ = surf.select_components(mask, geometry.voxel_volume, keep="largest")
    made, quality, _ = check(mask, geometry, 2000)
    assert quality["components"] == 1  # one piece
    if voxels_thick >= 2:
        # no holes (a tilted plate one voxel thick has some, between its voxels), and
        # about as thick as asked (the anti-aliased contour rounds the rim)
        assert quality["genus"] == 0
        assert made.surface.volume == pytest.approx(mask.sum() * geometry.voxel_volume, rel=0.3)


@pytest.mark.parametrize("target", [100, 300, 2000, 20000])
def test_a_thin_plate_is_closed_at_every_target_vertex_count(target):
    geometry = grid((2.0, 2.0, 2.0))
    mask = tilted_plate(geometry, 5.0)  # 2.5 voxels: the derived diaphragm's case
    made, quality, _ = check(mask, geometry, target)
    assert quality["genus"] == 0
    if target < len(made.raw.vertices):
        assert quality["vertices"] <= max(1.1 * target, 100)


@pytest.mark.parametrize("spacing", [(0.7, 0.7, 0.7), (2.0, 2.0, 2.0), (3.0, 3.0, 3.0), (0.7, 0.7, 2.5)],
                         ids=lambda s: "x".join(f"{v:g}" for v in s))
@pytest.mark.parametrize("tube_voxels", [0.6, 1.0, 2.0])
@pytest.mark.parametrize("target", [200, 4000])
def test_a_rib_like_arc_is_never_lost(spacing, tube_voxels, target):
    geometry = grid(spacing, (84.0, 84.0, 70.0), direction=oblique_direction(20.0))
    mask = rib_arc(geometry, tube_voxels * max(spacing))
    mask, components = surf.select_components(mask, geometry.voxel_volume, keep="all")
    made, quality, _ = check(mask, geometry, target, pieces=True)
    assert quality["components"] >= components.kept  # every piece has a surface
    assert sum(made.pieces_by_sigma_voxels.values()) == components.kept


def test_a_one_voxel_plate_is_contoured_with_less_blur_in_one_piece():
    geometry = grid((2.0, 2.0, 2.0))
    mask = np.zeros(tuple(reversed(geometry.size)), bool)
    mask[20, 10:40, 10:50] = True  # one slice: the default blur erases it
    surface, sigma = surf.marching_cubes_world(mask, geometry, one_piece=True)
    assert sigma < 0.8 and surf.count_components(surface) == 1
    assert surf.is_closed_outward(surface)


def test_a_bridge_the_blur_would_cut_keeps_the_piece_whole():
    geometry = grid((2.0, 2.0, 2.0))
    mask = np.zeros(tuple(reversed(geometry.size)), bool)
    mask[15:25, 10:20, 10:20] = True
    mask[15:25, 10:20, 40:50] = True
    mask[20, 15, 20:40] = True  # a one-voxel bridge between two blocks
    default, _ = surf.marching_cubes_world(mask, geometry)
    assert surf.count_components(default) == 2  # the default blur cuts it...
    whole, sigma = surf.marching_cubes_world(mask, geometry, one_piece=True)
    assert surf.count_components(whole) == 1 and sigma < 0.8  # ...less blur keeps it


def test_fast_simplification_is_replaced_where_it_breaks_the_topology():
    geometry = grid((2.0, 2.0, 2.0))
    raw, _ = surf.marching_cubes_world(tilted_plate(geometry, 4.0), geometry)
    fast = surf._to_vertex_count(surf._fast_simplification, raw, 150, surf.euler_characteristic(raw), 0.02, 4)
    decimated, how = surf.decimate_checked(raw, 150)
    assert surf._same_topology(raw, decimated)
    assert how == ("fast-simplification" if surf._same_topology(raw, fast) else "pymeshlab")


def test_a_cavity_in_a_one_piece_organ_is_filled():
    mask = np.zeros((30, 30, 30), bool)
    mask[5:25, 5:25, 5:25] = True
    mask[12:18, 12:18, 12:18] = False  # an enclosed hole
    out, report = surf.select_components(mask, 8.0, keep="largest")
    assert out[15, 15, 15] and report.cavities_filled_mm3 == 216 * 8.0
    assert report.kept_volume_mm3 == 20 ** 3 * 8.0


def test_small_pieces_near_a_surface_are_kept():
    geometry = grid((2.0, 2.0, 2.0), (120.0, 120.0, 120.0))
    mask = np.zeros(tuple(reversed(geometry.size)), bool)
    mask[10:20, 10:20, 10:20] = True  # 8000 mm^3
    mask[30, 30, 30] = True  # 8 mm^3, near the point below
    mask[5, 45, 55] = True  # 8 mm^3, far from it
    near = geometry.world_from_index(np.array([[32.0, 30.0, 30.0]]))  # 4 mm from the second piece
    out, report = surf.select_components(mask, geometry.voxel_volume, keep="all", min_volume_mm3=50.0,
                                         geometry=geometry, near_points=near, near_mm=10.0)
    assert out[30, 30, 30] and not out[5, 45, 55]
    assert report.kept == 2 and report.kept_near == 1 and report.dropped == [8.0]


def test_an_empty_mask_is_the_refusal():
    with pytest.raises(surf.MeshingError, match="the mask is empty"):
        surf.mesh_mask(np.zeros((5, 5, 5), bool), grid((1.0, 1.0, 1.0)), target_vertices=500)
