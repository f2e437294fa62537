"""Link violations of a simulation (respfit.model.violations) against the solver's own report."""

from __future__ import annotations

import numpy as np
import pytest

from respfit.errors import InputError
from respfit.model.parameters import DEFAULT_SPACE, INDEX
from respfit.model.respiration import RespirationModel
from respfit.model.violations import link_residuals, link_violations, rms_mm


@pytest.fixture(scope="module")
def model(toy_bundle):
    return RespirationModel.from_patient(toy_bundle)


def _params(**values):
    x = DEFAULT_SPACE.from_unit(np.full(15, 0.5))
    for k, v in values.items():
        x[INDEX[k]] = v
    return x


def test_no_motion_violates_nothing(model):
    x = _params(force_x=0.0, force_y=0.0, force_z=0.0, plane_c=1.0, plane_d=10.0, d_ribs=20.0)
    v = link_violations(model, x)
    assert v["all"] == {"links": sum(g.n_links for g in model.graphs.values()), "violated_fraction": 0.0,
                        "max_mm": 0.0, "rms_mm": 0.0}
    assert rms_mm(link_residuals(model, x)["liver"]) == 0.0 and rms_mm([]) == rms_mm(None) == 0.0


def test_largest_violation_is_the_solvers_residual(model):
    """Conflicting hard constraints (a large tendon displacement next to rib-fixed
    nodes): the per-link residuals reproduce the solver's reported residuals."""
    x = _params(force_z=25.0, d_ribs=20.0, plane_c=1.0, plane_d=10.0, diaphragm_stretch=0.0, liver_stretch=0.0)
    sim = model.run(x)
    res = link_residuals(model, x, sim)
    v = link_violations(model, x, sim, tolerance_mm=1e-9)
    for organ in ("liver", "diaphragm"):
        d = sim.diagnostics[organ]
        graph = model.graphs[organ]
        assert res[organ].shape == (graph.n_links,)
        assert v[organ]["max_mm"] == pytest.approx(max(d["residual_mm"], d["residual_hard_mm"]), rel=1e-9)
        assert v[organ]["violated_fraction"] * graph.n_links >= d["violated_links"]
    assert v["diaphragm"]["max_mm"] > 1.0 and 0.0 < v["all"]["violated_fraction"] < 1.0
    r = np.concatenate([res["liver"], res["diaphragm"]])
    assert v["all"]["rms_mm"] == pytest.approx(np.sqrt(np.mean(r ** 2)), rel=1e-12)
    assert rms_mm(res["liver"]) == v["liver"]["rms_mm"]  # the penalty's per-organ term
    assert link_violations(model, x) == link_violations(model, x, sim)  # runs the same simulation itself


def test_bad_input(model):
    with pytest.raises(InputError, match="tolerance_mm"):
        link_violations(model, _params(), tolerance_mm=-1.0)
    with pytest.raises(InputError, match=r"\(15,\)"):
        link_residuals(model, np.zeros((2, 15)))
    other = model.run(_params())
    bad = type(other)(surfaces=other.surfaces, nodes={"liver": other.nodes["liver"][:-1],
                                                      "diaphragm": other.nodes["diaphragm"]}, diagnostics={})
    with pytest.raises(InputError, match="give the simulation of this model"):
        link_residuals(model, _params(), bad)
