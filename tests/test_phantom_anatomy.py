"""respfit.phantom.anatomy: the analytic organs of the synthetic patients, point by
point (the voxelised phantoms are tested in test_phantom.py)."""

from __future__ import annotations

import numpy as np
import pytest

from respfit.phantom import anatomy
from respfit.phantom.cases import CASES

ANAT = CASES["A"].anatomy


def _grid(box, n=40):
    """Flat float32 x, y, z of an n^3 grid over ``box`` (the evaluators take 1-D points)."""
    axes = [np.linspace(lo, hi, n, dtype=np.float32) for lo, hi in box]
    return [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]


def test_the_dome_surface_is_the_diaphragms_zero_level():
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.8, 0.8, 200) * ANAT.ax
    y = rng.uniform(-0.5, 0.5, 200) * ANAT.ay
    z = anatomy.dome_surface_z(ANAT, x, y)
    d = anatomy.diaphragm_distance(ANAT, x.astype(np.float32), y.astype(np.float32), z.astype(np.float32))
    assert np.abs(d).max() < 0.05  # mm: first-order distance, float32
    above = anatomy.diaphragm_distance(ANAT, *(v.astype(np.float32) for v in (x, y, z + 3.0)))
    below = anatomy.diaphragm_distance(ANAT, *(v.astype(np.float32) for v in (x, y, z - 3.0)))
    assert (above > 0).all() and (below < 0).all()


def test_the_sheet_has_its_thickness_and_the_liver_lies_under_it():
    ax, ay, _ = anatomy.dome_apex(ANAT, "right")  # where the sheet is level: its vertical extent is its thickness
    x = np.full(400, ax, dtype=np.float32)
    y = np.full(400, ay, dtype=np.float32)
    z0 = float(anatomy.dome_surface_z(ANAT, ax, ay))
    z = np.linspace(z0 - 10, z0 + 10, 400, dtype=np.float32)
    sheet = anatomy.diaphragm_inside(ANAT, x, y, z)
    thickness = sheet.sum() * (z[1] - z[0])
    assert thickness == pytest.approx(ANAT.thickness, abs=0.2)
    assert not (sheet & anatomy.liver_inside(ANAT, x, y, z)).any()


def test_every_organ_lies_inside_its_box():
    boxes = anatomy.organ_boxes(ANAT)
    for name in ("liver", "diaphragm", "ribs_left", "ribs_right"):
        box = boxes[name]
        pad = [(lo - 20, hi + 20) for lo, hi in box]
        x, y, z = _grid(pad)
        codes = anatomy.evaluate(ANAT, name, x, y, z)
        inside = codes > 0
        assert inside.any(), name
        for axis, (lo, hi) in zip((x, y, z), box):
            assert axis[inside].min() >= lo and axis[inside].max() <= hi, name


def test_ribs_are_one_code_per_rib_outside_the_diaphragms_rim():
    boxes = anatomy.organ_boxes(ANAT)
    x, y, z = _grid(boxes["ribs_left"], n=60)
    codes = anatomy.evaluate(ANAT, "ribs_left", x, y, z)
    found = set(np.unique(codes)) - {0}
    assert len(found) == len(anatomy.RIB_NUMBERS)
    rib = codes > 0
    assert (anatomy.rho(ANAT, x[rib], y[rib]) > 1.0).all()  # the ribs wrap around the rim


def test_an_unknown_evaluator_is_a_key_error():
    with pytest.raises(KeyError):
        anatomy.evaluate(ANAT, "kidney", np.zeros(1), np.zeros(1), np.zeros(1))
