"""respfit.report.errormaps: colours, PLY maps and rendered PNG maps on synthetic surfaces."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from report_records import sphere
from respfit.errors import InputError
from respfit.report import (MapPanel, before_after_panels, error_colours, render_error_maps, shared_vmax,
                            write_error_map)
from respfit.report.errormaps import error_colormap


def test_colours_run_from_blue_to_red():
    rgb = error_colours(np.array([0.0, 2.5, 5.0, 9.0]), 5.0)
    assert tuple(rgb[0]) == (0, 0, 255) and tuple(rgb[2]) == (255, 0, 0) and tuple(rgb[3]) == (255, 0, 0)
    assert tuple(rgb[1]) == (0, 255, 0)  # halfway: green
    cmap = error_colormap()
    assert np.allclose(cmap(0.0)[:3], (0, 0, 1)) and np.allclose(cmap(1.0)[:3], (1, 0, 0))


def test_ply_map_holds_distances_and_colours(tmp_path):
    import meshio

    s = sphere(20.0, n=8)
    d = np.linspace(0, 4, len(s.vertices))
    write_error_map(tmp_path / "m.ply", s, d, vmax=8.0)
    mesh = meshio.read(tmp_path / "m.ply")
    assert np.allclose(mesh.point_data["distance_mm"], d)
    assert mesh.point_data["red"].max() < 255  # 4 mm of 8 mm never red


def _png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24]), len(data)


def test_rendered_maps_share_one_scale_and_show_the_colours(tmp_path):
    import matplotlib.image as mpimg

    small, big = sphere(30.0), sphere(40.0)
    before = {"diaphragm": (small, np.full(len(small.vertices), 6.0)), "liver": (big, np.full(len(big.vertices), 6.0))}
    after = {"diaphragm": (small, np.zeros(len(small.vertices))), "liver": (big, np.zeros(len(big.vertices)))}
    run = {"identity": {"diaphragm": {"rms_mm": 6.04}, "liver": {"rms_mm": 5.96}},
           "best": {"diaphragm": {"rms_mm": 0.01}, "liver": {"rms_mm": 0.02}}}
    panels = before_after_panels(before, after, ["diaphragm", "liver"], run)
    assert [p.title.split("\n")[0] for p in panels] == ["diaphragm, no motion", "liver, no motion",
                                                        "diaphragm, fitted", "liver, fitted"]
    # the titles say the run's E_RMS, as the summary does (not a plain mean over vertices)
    assert [p.title.split("\n")[1] for p in panels] == ["E_RMS 6.04 mm", "E_RMS 5.96 mm", "E_RMS 0.01 mm",
                                                        "E_RMS 0.02 mm"]
    assert shared_vmax(panels) == 6.0
    vmax = render_error_maps(tmp_path / "maps.png", panels, ncols=2, title="patient")
    assert vmax == 6.0
    (w, h), size = _png(tmp_path / "maps.png")
    assert w > 600 and h > 500 and size > 20_000
    img = mpimg.imread(tmp_path / "maps.png")[..., :3]
    top, bottom = img[: h // 2, : int(w * 0.8)], img[h // 2:, : int(w * 0.8)]
    # the no-motion row is red (6 mm = the scale's top), the fitted row blue, both shaded
    reddish = (top[..., 0] > 0.4) & (top[..., 1] < 0.2) & (top[..., 2] < 0.2)
    bluish = (bottom[..., 2] > 0.4) & (bottom[..., 0] < 0.2) & (bottom[..., 1] < 0.2)
    assert reddish.mean() > 0.1 and bluish.mean() > 0.1
    assert not ((top[..., 2] > 0.4) & (top[..., 0] < 0.2)).any()


def test_render_refuses_mismatched_distances(tmp_path):
    s = sphere(10.0, n=6)
    with pytest.raises(InputError, match="3 distances for"):
        render_error_maps(tmp_path / "x.png", [MapPanel(s, np.zeros(3), "bad")])
    with pytest.raises(InputError, match="no panels"):
        render_error_maps(tmp_path / "x.png", [None])
    assert not list(tmp_path.iterdir())
