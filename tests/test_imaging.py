"""Reading label volumes: geometry, the field of view, 4D phases and their names."""

from __future__ import annotations

import dataclasses

import numpy as np
import SimpleITK as sitk

from respfit.imaging import ImageGeometry, read_labels, scan_inputs

from synthetic import oblique_direction


def oblique_geometry() -> ImageGeometry:
    return ImageGeometry((20, 15, 9), (1.5, 2.0, 3.0), (-10.0, 5.0, 30.0), oblique_direction(25.0))


def sitk_image(geometry: ImageGeometry, array=None) -> sitk.Image:
    nx, ny, nz = geometry.size
    image = sitk.GetImageFromArray(np.zeros((nz, ny, nx), np.uint8) if array is None else array)
    image.SetSpacing(geometry.spacing)
    image.SetOrigin(geometry.origin)
    image.SetDirection(geometry.direction)
    return image


def test_the_field_of_view_corners_are_the_voxel_centres_simpleitk_gives():
    geometry = oblique_geometry()
    image = sitk_image(geometry)
    corners = geometry.voxel_centre_corners()
    nx, ny, nz = geometry.size
    for k, corner in enumerate(corners):
        index = [(nx - 1) * (k & 1), (ny - 1) * ((k >> 1) & 1), (nz - 1) * ((k >> 2) & 1)]
        np.testing.assert_allclose(corner, image.TransformIndexToPhysicalPoint(index), atol=1e-9)
    extent = geometry.extent_json()
    np.testing.assert_allclose(extent["voxel_centres_box_mm"]["min"], corners.min(axis=0))
    np.testing.assert_allclose(extent["voxel_centres_box_mm"]["max"], corners.max(axis=0))
    assert ImageGeometry.from_json(extent) == geometry  # the grid defines the box exactly


def test_index_from_world_inverts_world_from_index():
    geometry = oblique_geometry()
    index = np.random.default_rng(0).uniform(-2, 20, size=(50, 3))
    np.testing.assert_allclose(geometry.index_from_world(geometry.world_from_index(index)), index, atol=1e-9)


def test_a_4d_phase_is_named_by_the_users_file_and_phase_and_read_from_its_staged_copy(tmp_path):
    geometry = ImageGeometry((6, 5, 4), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))
    phases = np.stack([np.full((4, 5, 6), k + 1, np.uint8) for k in range(3)])
    image = sitk.JoinSeries([sitk_image(geometry, phases[k]) for k in range(3)])
    path = tmp_path / "ct4d.nii.gz"
    sitk.WriteImage(image, str(path))
    sources = scan_inputs([path])
    assert [s.where for s in sources] == [f"{path} phase {k}" for k in range(3)]
    assert int(read_labels(sources[2]).max()) == 3
    staged = tmp_path / "copy.mha"
    sitk.WriteImage(sitk_image(geometry, phases[1]), str(staged))
    copy = dataclasses.replace(sources[2], staged=staged)
    assert int(read_labels(copy).max()) == 2 and copy.where == f"{path} phase 2"  # read the copy, named the user's
    single = tmp_path / "inhale.nii.gz"
    sitk.WriteImage(sitk_image(geometry, phases[0]), str(single))
    assert scan_inputs([single])[0].where == str(single)


def test_an_empty_or_unreadable_file_is_said_in_plain_words(tmp_path):
    import pytest

    from respfit.errors import InputError

    empty = tmp_path / "inhale.nii.gz"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=r"inhale.nii.gz: is empty \(0 bytes\); give a label volume"):
        scan_inputs([empty])
    junk = tmp_path / "notes.txt"
    junk.write_text("not an image")
    with pytest.raises(InputError, match="notes.txt: cannot be read as an image \\(no image reader recognises its "
                                         "format\\)") as err:
        scan_inputs([junk])
    assert "ImageIO" not in str(err.value)
