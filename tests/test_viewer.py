"""respfit show's index.html and its 3D view, in a real browser (headless Chromium)."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest

from browser import chromium_path, open_page
from export_fixtures import phantom_fit  # noqa: F401 - a fixture
from respfit.cli import main


@pytest.fixture(scope="module")
def report(phantom_fit):
    folder, fit = phantom_fit
    out = folder / "fit-report"
    assert main(["-q", "show", str(fit), "-o", str(out)]) == 0
    return folder, fit, out


def test_index_links_only_files_in_the_folder(report):
    folder, fit, out = report
    page = (out / "index.html").read_text()
    sources = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert {"vendor/three.min.js", "view-data.js", "viewer.js", "convergence.png", "exhale/error_maps.png"} <= set(sources)
    for s in sources:
        assert "://" not in s and (out / s).is_file(), s  # no network, nothing outside the folder
    assert "three.js authors" in (out / "vendor" / "three-LICENSE.txt").read_text()
    # without an export, the page says how to get Dice and HD95
    assert "respfit export" in page and "not computed yet" in page


def test_show_picks_up_the_export_summary(phantom_fit, tmp_path):
    folder, fit = phantom_fit
    export = fit.with_name(fit.stem + "-export")
    assert main(["-q", "export", str(fit), "-o", str(export), "--force"]) == 0
    assert main(["-q", "show", str(fit), "-o", str(tmp_path / "r")]) == 0
    page = (tmp_path / "r" / "index.html").read_text()
    assert "Dice and HD95 from" in page and "exhale" in page and "diaphragm" in page


def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image as mpimg

    return mpimg.imread(io.BytesIO(png), format="png")[..., :3]


@pytest.mark.skipif(chromium_path() is None, reason="no Chromium on this machine (apt-get install chromium; .ci/run "
                                                    "installs it)")
def test_the_3d_view_renders_and_answers_its_controls(report):
    folder, fit, out = report
    with open_page((out / "index.html").as_uri()) as page:
        assert page.wait_for("window.respfitViewer && (window.respfitViewer.ready || "
                             "window.respfitViewer.errors.length > 0)")
        assert page.evaluate("window.respfitViewer.errors") == []
        box = page.evaluate("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                            " return [r.left, r.top, r.width, r.height]; })()")
        page.pipe.pump(0.5)
        x, y, w, h = (int(v) for v in box)
        view = _pixels(page.screenshot())[y + 2:y + h - 2, x + 2:x + w - 2]
        background = np.array([0xf4, 0xf4, 0xf4]) / 255.0
        drawn = np.abs(view - background).max(axis=2) > 0.05
        assert 0.02 < drawn.mean() < 0.9  # the organs are drawn, not a blank canvas
        reference = page.evaluate("window.respfitViewer.status()")
        exhale = page.evaluate("window.respfitViewer.setState('exhale')")
        lift = np.subtract(exhale["organs"]["liver"]["centroid_mm"], reference["organs"]["liver"]["centroid_mm"])
        assert np.linalg.norm(lift) > 1.0  # the state moves the organs
        coloured = page.evaluate("window.respfitViewer.setColour('error')")
        assert coloured["organs"]["liver"]["colour0"] != exhale["organs"]["liver"]["colour0"]
        page.pipe.pump(0.3)
        error_view = _pixels(page.screenshot())[y + 2:y + h - 2, x + 2:x + w - 2]
        assert np.abs(error_view - view).max() > 0.2  # the picture changed colour
        hidden = page.evaluate("window.respfitViewer.setOrganVisible('diaphragm', false)")
        assert hidden["organs"]["diaphragm"]["visible"] is False
        page.evaluate("window.respfitViewer.play()")
        t0 = page.evaluate("window.respfitViewer.status().t")
        page.pipe.pump(0.6)
        assert page.evaluate("window.respfitViewer.status().t") != t0  # playing advances the cycle
        page.evaluate("window.respfitViewer.pause()")
        problems = [p for p in page.problems if "GL Driver Message" not in p]  # SwiftShader's notes on read-backs
        assert problems == []
