"""The default fit on real 4D CT (DIR-Lab, 2 mm, threshold labels, the scanned field of
view from the CT): at end-exhale the diaphragm comes below half its no-motion E_RMS and
below the best rigid translation, and the liver below no motion."""

from __future__ import annotations

from pathlib import Path

import pytest

from respfit.fit import FitPlan, fit
from respfit.prepare import prepare

DIRLAB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dirlab-4dct"
CASES = ("case_001", "case_002", "case_003", "case_005")

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]


@pytest.fixture(scope="module", params=CASES)
def fitted(request, tmp_path_factory):
    """One patient's T00 -> T50 bundle, prepared with its CT, fitted with the defaults."""
    case = request.param
    labels, ct = DIRLAB / case / "labels", DIRLAB / case / "ct"
    files = [labels / "T00.nii.gz", labels / "T50.nii.gz", ct / "T00.nii.gz", ct / "T50.nii.gz"]
    if not all(f.is_file() for f in files):
        pytest.skip(f"real data not present: {labels.parent} is absent (only in the developers' checkout, "
                    "not a user's fresh clone)")
    out = tmp_path_factory.mktemp(case)
    bundle = prepare(files[:2], out / "bundle", ct=files[2:])
    return case, fit(bundle.path, output=out / "fit.json", plan=FitPlan(seed=0), workers=1)


def test_the_default_fit_beats_no_motion_and_a_rigid_translation(fitted):
    case, result = fitted
    organs = result["summary"]["T50"]["organs"]
    dia, liver = organs["diaphragm"], organs["liver"]
    assert dia["rms_mm_mean"] < 0.5 * dia["identity_rms_mm"], (case, dia)
    assert dia["rms_mm_mean"] < dia["rigid_rms_mm"], (case, dia)
    assert liver["rms_mm_mean"] < liver["identity_rms_mm"], (case, liver)
    assert result["summary"]["T50"]["worse_than_no_motion"] == []
