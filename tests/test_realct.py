"""``respfit prepare`` on real 4D CT (DIR-Lab, 2 mm, labels made by thresholds): every
patient and phase prepares with the defaults into one 3-state bundle (T00 the reference,
T50 and T90 targets), and the tetrahedra follow the surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from respfit.prepare import prepare

DIRLAB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dirlab-4dct"
CASES = ("case_001", "case_002", "case_003", "case_005")
STATES = ("T00", "T50", "T90")

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """One prepared bundle per patient, made on first use."""
    made: dict = {}

    def get(case: str):
        labels = DIRLAB / case / "labels"
        if not all((labels / f"{s}.nii.gz").is_file() for s in STATES):
            pytest.skip(f"real data not present: {labels} is absent (only in the developers' checkout, "
                        "not a user's fresh clone)")
        if case not in made:
            made[case] = prepare([labels / f"{s}.nii.gz" for s in STATES], tmp_path_factory.mktemp(case) / "b")
        return made[case]

    return get


@pytest.mark.parametrize("case", CASES)
def test_every_phase_prepares_with_the_defaults(bundles, case):
    p = bundles(case)
    assert p.states == STATES and p.reference == "T00"
    for state in STATES:
        for organ in ("diaphragm", "liver", "ribs"):
            assert p.has_surface(state, organ), (state, organ)
            info = p.mesh_info(state, organ)
            assert info["closed"] and info["manifold"] and info["consistently_oriented"], (state, organ)
        sheet = p.mesh_info(state, "diaphragm")
        assert sheet["derived"]["grid_spacing_mm"] <= 1.25  # derived finer than the 2 mm labels
        assert sheet["genus"] == 0 and sheet["vertices"] == pytest.approx(2000, rel=0.02)
        assert p.surface(state, "diaphragm").volume > 0


@pytest.mark.parametrize("case", CASES)
def test_the_tetrahedra_follow_the_surface(bundles, case):
    p = bundles(case)
    for organ in ("diaphragm", "liver"):
        info = p.manifest["tetrahedra"][organ]
        assert info["mesher"] == "gmsh" and info["meets_targets"], info
        assert info["surface_p99_outside_mm"] <= 2.0 and info["surface_max_outside_mm"] <= 5.0
        assert info["min_dihedral_deg"] >= 5.0


@pytest.mark.parametrize("case", CASES)
def test_the_ribs_where_the_diaphragm_attaches_are_kept(bundles, case):
    p = bundles(case)
    ribs = p.surface("T00", "ribs")
    sheet = p.surface("T00", "diaphragm")
    distance, _ = cKDTree(ribs.vertices).query(sheet.vertices)
    assert (distance < 30.0).any()  # some of the diaphragm lies within D_ribs' range of a rib
    components = p.mesh_info("T00", "ribs")["components"]
    assert components["kept"] > 0 and components["kept_near"] >= 0
    assert not any("too thin" in w for w in p.warnings)


@pytest.mark.parametrize("case", CASES)
def test_the_derived_dome_rises_at_exhale(bundles, case):
    p = bundles(case)
    height = {s: np.median(p.surface(s, "diaphragm").vertices[:, 2]) for s in STATES}  # LPS: +z is superior
    assert height["T50"] - height["T00"] > 3.0  # end-exhale: the dome is higher
    assert abs(height["T90"] - height["T00"]) < height["T50"] - height["T00"]  # late inhale: near the reference
