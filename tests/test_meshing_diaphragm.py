"""The derived diaphragm at coarse voxels (respfit.meshing.diaphragm): a 5 mm sheet from
2 and 3 mm labels, derived on a finer grid, meshable, one piece without holes."""

from __future__ import annotations

import numpy as np
import pytest

from respfit.errors import InputError
from respfit.imaging import ImageGeometry
from respfit.meshing import surface as surf
from respfit.meshing.diaphragm import derive_diaphragm

from synthetic import world_grid


def torso(spacing_mm: float, *, gap_mm: float = 3.0, dimple_mm: float = 0.0, apart_mm: float = 0.0):
    """(geometry, lung, liver): lung bases over a dome, a liver under it, ``gap_mm``
    apart; ``dimple_mm`` lowers the liver's top in a 15 mm disc off the dome's centre
    (a gap the sheet must bridge); ``apart_mm`` moves the liver that far down."""
    extent = (150.0, 120.0, 90.0)
    size = tuple(int(np.ceil(e / spacing_mm)) + 1 for e in extent)
    origin = tuple(-(n - 1) * spacing_mm / 2 for n in size)
    geometry = ImageGeometry(size, (spacing_mm,) * 3, origin, (1, 0, 0, 0, 1, 0, 0, 0, 1))
    p = world_grid(geometry)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    dome = 20.0 - (x * x + y * y) / 160.0
    rim = np.hypot(x / 60.0, y / 45.0) <= 1.0
    lung = rim & (z > dome + gap_mm / 2) & (z < dome + 40.0)
    top = dome - gap_mm / 2 - apart_mm - dimple_mm * (np.hypot(x - 20.0, y) <= 15.0)
    liver = rim & (z < top) & (z > -35.0)
    return geometry, lung, liver


@pytest.mark.parametrize("spacing", [2.0, 3.0])
def test_a_5mm_sheet_from_coarse_labels_is_derived_finer_and_meshes_in_one_piece(spacing):
    geometry, lung, liver = torso(spacing)
    sheet = derive_diaphragm(lung, liver, geometry, thickness_mm=5.0)
    assert sheet.spacing_mm <= 1.25 + 1e-9  # at least 4 voxels across 5 mm
    assert sheet.label_mask.shape == lung.shape and sheet.label_mask.any()
    made = surf.mesh_mask(sheet.mask, sheet.geometry, target_vertices=2000)
    quality = surf.mesh_quality(made.surface)
    assert quality["closed"] and quality["manifold"] and quality["components"] == 1 and quality["genus"] == 0
    assert made.sigma_voxels == 0.8  # thick enough on its grid for the default anti-aliasing
    # 5 mm thick: volume over half the area (both faces)
    assert 2 * made.surface.volume / made.surface.area == pytest.approx(5.0, rel=0.2)
    # between the organs: over the dome's centre, midway in the 3 mm gap
    centre = made.surface.vertices[np.hypot(made.surface.vertices[:, 0], made.surface.vertices[:, 1]) < 10]
    assert centre[:, 2].min() == pytest.approx(20.0 - 2.5, abs=spacing)
    assert centre[:, 2].max() == pytest.approx(20.0 + 2.5, abs=spacing)


def test_labels_fine_enough_are_derived_on_their_own_spacing():
    geometry, lung, liver = torso(1.25)
    sheet = derive_diaphragm(lung, liver, geometry, thickness_mm=5.0)
    assert sheet.spacing_mm == 1.25 and sheet.geometry.direction == geometry.direction


def test_a_hole_where_the_organs_part_more_than_the_gap_is_filled():
    geometry, lung, liver = torso(2.0, dimple_mm=25.0)
    sheet = derive_diaphragm(lung, liver, geometry, thickness_mm=5.0, max_gap_mm=15.0)
    assert sheet.holes_filled >= 1 and sheet.holes_filled_mm3 > 0
    made = surf.mesh_mask(sheet.mask, sheet.geometry, target_vertices=2000)
    assert surf.mesh_quality(made.surface)["genus"] == 0
    # the filled hole lies on the band midway between the lung and the dimple's floor
    v = made.surface.vertices
    over = v[np.hypot(v[:, 0] - 20.0, v[:, 1]) < 5.0]
    assert len(over) and over[:, 2].min() < 20.0 - 2.5  # below the sheet elsewhere: it dips into the gap


def test_organs_apart_by_more_than_the_gap_are_refused_with_their_distance():
    geometry, lung, liver = torso(3.0, apart_mm=30.0)
    with pytest.raises(InputError, match=r"never come within 15 mm of each other \(they come no closer than \d\d mm\); "
                                         r"--diaphragm-max-gap (\d\d) bridges that") as err:
        derive_diaphragm(lung, liver, geometry, thickness_mm=5.0, max_gap_mm=15.0)
    wider = float(str(err.value).split("--diaphragm-max-gap ")[1].split()[0])
    sheet = derive_diaphragm(lung, liver, geometry, thickness_mm=5.0, max_gap_mm=wider)  # the advice works
    assert sheet.mask.any()


def test_the_derivation_grid_is_capped():
    geometry, lung, liver = torso(2.0)
    capped = derive_diaphragm(lung, liver, geometry, thickness_mm=5.0, max_voxels=200_000)
    assert np.prod(capped.mask.shape) <= 200_000 * 1.01
    assert capped.spacing_mm > 1.25


def test_empty_organs_are_refused():
    geometry, lung, liver = torso(3.0)
    with pytest.raises(InputError, match="the lung bases or the abdominal organs are empty"):
        derive_diaphragm(lung, np.zeros_like(liver), geometry)
