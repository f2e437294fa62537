"""A small real fit for the export and viewer tests: phantom A at a quarter scale,
prepared and fitted briefly (a few seconds once the kernels are cached)."""

from __future__ import annotations

import pytest

from respfit.cli import main


@pytest.fixture(scope="session")
def phantom_fit(tmp_path_factory):
    """``(folder, fit.json)``: phantom A (``--scale 0.25``), its bundle, a 300-evaluation fit."""
    folder = tmp_path_factory.mktemp("export-fit")
    assert main(["-q", "phantom", "--scale", "0.25", "-o", str(folder / "phantom")]) == 0
    assert main(["-q", "prepare", str(folder / "phantom" / "inhale.nii.gz"), str(folder / "phantom" / "exhale.nii.gz"),
                 "-o", str(folder / "bundle"), "--workers", "1"]) == 0
    fit = folder / "fit.json"
    assert main(["-q", "fit", str(folder / "bundle"), "--budget", "300", "--workers", "1", "-o", str(fit)]) == 0
    return folder, fit
