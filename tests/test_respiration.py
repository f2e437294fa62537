"""The respiration model on a small stand-in patient (and, marked slow, a phantom bundle).

The stand-in (tests/data/model_standin.npz, made by tests/data/make_model_standin.py)
is a liver-like ellipsoid under a domed diaphragm sheet with rib hoops around the
dome's rim, tetrahedralised by fTetWild, with the same attributes as a loaded bundle.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from respfit.errors import InputError, SettingsError
from respfit.geometry import Embedding, Surface, TetMesh
from respfit.model.parameters import DEFAULT_SPACE, INDEX
from respfit.model.respiration import RespirationModel

DATA = Path(__file__).parent / "data" / "model_standin.npz"


class StandInPatient:
    """The bundle API the model reads (reference, organs, surface, tetmesh, embedding)."""

    reference = "inhale"
    states = ("inhale",)
    organs = ("liver", "diaphragm", "ribs")
    tet_organs = ("liver", "diaphragm")

    def __init__(self, path=DATA):
        self._d = dict(np.load(path))

    def surface(self, state, organ):
        return Surface(self._d[f"{organ}_surface_vertices"], self._d[f"{organ}_surface_faces"])

    def tetmesh(self, organ):
        return TetMesh(self._d[f"{organ}_nodes"], self._d[f"{organ}_tets"])

    def embedding(self, organ):
        return Embedding(self._d[f"{organ}_embed_tet"], self._d[f"{organ}_embed_bary"])


HAND = dict(liver_compression=0.1, liver_stretch=0.1, liver_shear=0.1, diaphragm_compression=0.2,
            diaphragm_stretch=0.2, diaphragm_shear=0.2, plane_a=0.0, plane_b=0.0, plane_c=1.0, plane_d=-20.0,
            d_ribs=8.0, force_x=0.0, force_y=2.0, force_z=-12.0, d_diaph=10.0)


def params(**changes):
    return DEFAULT_SPACE.from_dict({**HAND, **changes})


@pytest.fixture(scope="module")
def patient():
    return StandInPatient()


@pytest.fixture(scope="module")
def model(patient):
    return RespirationModel.from_patient(patient)


@pytest.fixture(scope="module")
def smooth_model(patient):
    return RespirationModel.from_patient(patient, membership="smooth", ramp_mm=4.0)


def _max_change(a: dict, b: dict) -> float:
    return max(float(np.abs(a[o] - b[o]).max()) for o in a)


def test_zero_displacement_leaves_every_node_in_place(model, patient):
    sim = model.run(params(force_y=0.0, force_z=0.0))
    for organ in ("liver", "diaphragm"):
        assert np.array_equal(sim.nodes[organ], patient.tetmesh(organ).nodes)
        assert np.abs(sim.surfaces[organ] - patient.surface("inhale", organ).vertices).max() < 1e-9
        assert sim.diagnostics[organ]["moved"] == 0
    assert sim.diagnostics["diaphragm"]["tendon"] > 0 and sim.diagnostics["liver"]["attached"] > 0


def test_tendon_moves_by_F_and_rib_fixed_nodes_stay(model, patient):
    p = params()
    sim = model.run(p)
    X = patient.tetmesh("diaphragm").nodes
    n = np.array([0.0, 0.0, 1.0])
    tendon = (X - model.centroid) @ n + HAND["plane_d"] > 0
    fixed = model.anchor_distance < HAND["d_ribs"]
    assert tendon.sum() > 10 and fixed.sum() > 10 and not (tendon & fixed).any()
    F = np.array([0.0, 2.0, -12.0])
    assert np.array_equal(sim.nodes["diaphragm"][tendon], X[tendon] + F)
    assert np.array_equal(sim.nodes["diaphragm"][fixed], X[fixed])
    d = sim.diagnostics["diaphragm"]
    assert (d["tendon"], d["fixed"], d["tendon_fixed_conflicts"]) == (tendon.sum(), fixed.sum(), 0)
    # the muscle between them moved, toward the tendon's displacement
    muscle = ~tendon & ~fixed
    dz = sim.nodes["diaphragm"][muscle, 2] - X[muscle, 2]
    assert d["moved"] > 0.5 * muscle.sum() and dz.min() < -3.0 and dz.max() < 0.5


def test_fixed_wins_over_tendon(model, patient):
    sim = model.run(params(plane_d=500.0))  # every node on the tendon side
    X = patient.tetmesh("diaphragm").nodes
    fixed = model.anchor_distance < HAND["d_ribs"]
    d = sim.diagnostics["diaphragm"]
    assert d["tendon_fixed_conflicts"] == fixed.sum() > 0
    assert d["tendon"] == len(X) - fixed.sum()
    assert np.array_equal(sim.nodes["diaphragm"][fixed], X[fixed])


def _nearest_on_triangles(point, tri):
    """Brute force: nearest point of triangles (m, 3, 3) to ``point`` by dense sampling
    of barycentric coordinates; returns (distance, triangle index)."""
    t = np.linspace(0, 1, 41)
    u, v = np.meshgrid(t, t)
    keep = u + v <= 1
    bary = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], axis=1)  # (s, 3)
    pts = np.einsum("sk,mkd->msd", bary, tri)
    dist = np.linalg.norm(pts - point, axis=2).min(axis=1)
    return dist.min(), int(dist.argmin())


def test_attached_liver_nodes_follow_the_diaphragm_surface_at_their_nearest_point(model, patient):
    sim = model.run(params())
    L = patient.tetmesh("liver").nodes
    dsurf = patient.surface("inhale", "diaphragm")
    attached = model.attachment_distance < HAND["d_diaph"]
    assert sim.diagnostics["liver"]["attached"] == attached.sum() > 20
    disp = sim.surfaces["diaphragm"] - dsurf.vertices
    expect = np.einsum("nk,nkd->nd", model._att_bary, disp[model._att_vertices])
    got = sim.nodes["liver"] - L
    assert np.abs(got[attached] - expect[attached]).max() < 1e-12
    # and the precomputed nearest points are right (checked by brute force on a sample)
    tris = dsurf.vertices[dsurf.faces]
    for j in np.flatnonzero(attached)[:: max(1, attached.sum() // 12)]:
        dist, _ = _nearest_on_triangles(L[j], tris)
        assert model.attachment_distance[j] <= dist + 1e-9 and dist - model.attachment_distance[j] < 0.05
        q = np.einsum("k,kd->d", model._att_bary[j], dsurf.vertices[model._att_vertices[j]])
        assert np.linalg.norm(q - L[j]) == pytest.approx(model.attachment_distance[j], abs=1e-9)
    # liver nodes away from the diaphragm moved too (pushed through ChainMail), and less
    free_moved = np.linalg.norm(got[~attached], axis=1)
    assert sim.diagnostics["liver"]["moved"] > 0 and free_moved.max() > 1.0


@pytest.mark.parametrize("changes, check", [
    (dict(plane_d=-60.0), "no tendon"),            # the plane misses the diaphragm
    (dict(plane_a=0.0, plane_b=0.0, plane_c=0.0), "no tendon"),  # no plane at all
    (dict(plane_d=500.0), "all tendon"),
    (dict(d_ribs=1000.0), "all fixed"),
    (dict(d_ribs=0.0, d_diaph=0.0), "nothing fixed or attached"),
    (dict(force_x=25.0, force_y=-25.0, force_z=-25.0, diaphragm_compression=0.0, diaphragm_stretch=0.0,
          diaphragm_shear=0.0, liver_compression=0.0, liver_stretch=0.0, liver_shear=0.0), "rigid extreme"),
])
def test_edges_of_the_space_give_valid_simulations(model, patient, changes, check):
    sim = model.run(params(**changes))
    d = sim.diagnostics
    for organ in ("liver", "diaphragm"):
        assert np.all(np.isfinite(sim.surfaces[organ]))
        assert sim.surfaces[organ].shape == patient.surface("inhale", organ).vertices.shape
        assert np.isfinite(d[organ]["residual_mm"])
    rest = {o: patient.surface("inhale", o).vertices for o in ("liver", "diaphragm")}
    if check == "no tendon":
        assert d["diaphragm"]["tendon"] == 0 and _max_change(sim.surfaces, rest) < 1e-9
    elif check == "all tendon":
        assert d["diaphragm"]["tendon"] + d["diaphragm"]["fixed"] == len(patient.tetmesh("diaphragm").nodes)
    elif check == "all fixed":
        assert d["diaphragm"]["fixed"] == len(patient.tetmesh("diaphragm").nodes)
        assert _max_change(sim.surfaces, rest) < 1e-9
    elif check == "nothing fixed or attached":
        assert d["diaphragm"]["fixed"] == 0 and d["liver"]["attached"] == 0
        assert np.abs(sim.surfaces["liver"] - rest["liver"]).max() < 1e-9
    elif check == "rigid extreme":
        assert d["diaphragm"]["residual_mm"] > 1.0  # conflicts reported, not hidden


def test_small_parameter_changes_give_small_geometry_changes(model):
    base = model.simulate(params())
    nudges = {"force_z": 0.25, "force_x": 0.25, "diaphragm_stretch": 0.005, "liver_shear": 0.005}
    for name, step in nudges.items():
        moved = model.simulate(params(**{name: HAND[name] + step}))
        change = _max_change(base, moved)
        # measured: F nudges move vertices by about the nudge, limit nudges by ~0.1 mm
        assert 0 < change <= 0.5, (name, change)


def test_smooth_membership_ramps_the_tendon_weight(model, smooth_model, patient):
    """Inside the ramp, nodes are soft (pulled toward rest + F with weight w / (1 - w));
    past it they are tendon exactly. Ruggedness of both settings is measured in
    benchmarks/model.py (the propagation order still changes when a node's weight
    reaches 1, so the smooth setting does not remove every jump)."""
    p = params(d_ribs=0.0, plane_d=-12.0)
    sim = smooth_model.run(p)
    X = patient.tetmesh("diaphragm").nodes
    s = (X - smooth_model.centroid)[:, 2] - 12.0
    core, ramp = s >= smooth_model.settings.ramp_mm, (s > 0) & (s < smooth_model.settings.ramp_mm)
    F = np.array([0.0, 2.0, -12.0])
    assert core.sum() > 5 and ramp.sum() > 5
    assert np.array_equal(sim.nodes["diaphragm"][core], X[core] + F)
    assert sim.diagnostics["diaphragm"]["soft"] == ramp.sum()
    dz = sim.nodes["diaphragm"][ramp, 2] - X[ramp, 2]
    assert np.all(dz < 0) and np.all(dz > F[2] - 1e-9)
    # the hard model puts the ramp nodes on the tendon (s > 0) outright
    hard = model.run(p)
    assert np.array_equal(hard.nodes["diaphragm"][ramp], X[ramp] + F)


def test_smooth_and_hard_agree_when_no_node_is_inside_a_ramp(patient):
    # no plane, nothing attached, nothing fixed: both settings give the rest shape; with
    # a plane that leaves every node far from it, both put the same nodes on the tendon
    hard = RespirationModel.from_patient(patient)
    smooth = RespirationModel.from_patient(patient, membership="smooth", ramp_mm=1e-6)
    p = params(plane_d=-20.0, d_ribs=0.0, d_diaph=0.0)
    a, b = hard.simulate(p), smooth.simulate(p)
    assert _max_change(a, b) < 1e-6


def test_batch_matches_single_runs_and_is_deterministic(model):
    rng = np.random.default_rng(11)
    batch = DEFAULT_SPACE.from_unit(rng.uniform(size=(3, 15)))
    out = model.simulate_batch(batch)
    for k in range(3):
        single = model.simulate(batch[k])
        for organ in ("liver", "diaphragm"):
            assert np.array_equal(out[organ][k], single[organ])
    again = model.simulate_batch(batch)
    assert all(np.array_equal(out[o], again[o]) for o in out)


def test_bad_parameters_and_settings_are_clear_errors(model, patient):
    with pytest.raises(InputError, match=r"shape \(15,\) or \(n, 15\)"):
        model.simulate(np.zeros(14))
    bad = params()
    bad[INDEX["liver_compression"]] = 2.0
    with pytest.raises(InputError, match="liver_compression"):
        model.simulate(bad)
    with pytest.raises(InputError, match="use simulate_batch"):
        model.run(np.tile(params(), (2, 1)))
    with pytest.raises(SettingsError, match="did you mean .sweeps.*valid settings: membership, ramp_mm, sweeps"):
        RespirationModel.from_patient(patient, sweep=3)
    with pytest.raises(SettingsError, match="membership"):
        RespirationModel.from_patient(patient, membership="fuzzy")
    with pytest.raises(SettingsError, match="ramp_mm"):
        RespirationModel.from_patient(patient, membership="smooth", ramp_mm=0.0)


# --------------------------------------------------------------------------- phantom


@pytest.fixture(scope="module")
def phantom_bundle(tmp_path_factory):
    from respfit.phantom import make_phantom
    from respfit.prepare import prepare

    root = tmp_path_factory.mktemp("phantom")
    make_phantom(root / "A", case="A")
    return prepare([root / "A" / "inhale.nii.gz", root / "A" / "exhale.nii.gz"], root / "bundle", workers=1)


PHANTOM_HAND = dict(HAND, plane_d=-5.0, d_ribs=10.0, force_x=2.5, force_y=4.5, force_z=15.0, d_diaph=15.0)


@pytest.mark.slow
def test_on_a_phantom_the_dome_moves_toward_exhale_and_the_liver_follows(phantom_bundle):
    from respfit.distance import SurfaceDistance

    patient = phantom_bundle
    model = RespirationModel.from_patient(patient)
    p = DEFAULT_SPACE.from_dict(PHANTOM_HAND)
    sim = model.run(p)
    for organ in ("diaphragm", "liver"):
        target = SurfaceDistance(patient.surface("exhale", organ))
        before = target.distance(patient.surface("inhale", organ).vertices).mean()
        after = target.distance(sim.surfaces[organ]).mean()
        assert after < 0.8 * before, (organ, before, after)


@pytest.mark.slow
def test_simulate_command_writes_ply_surfaces(phantom_bundle, tmp_path):
    from respfit.cli import main
    from respfit.model.parameters import save_params
    from respfit.patient import read_surface

    pfile = save_params(tmp_path / "p.json", DEFAULT_SPACE.from_dict(PHANTOM_HAND))
    out = tmp_path / "sim"
    assert main(["simulate", str(phantom_bundle.path), "--params", str(pfile), "-o", str(out)]) == 0
    model = RespirationModel.from_patient(phantom_bundle)
    expect = model.simulate(DEFAULT_SPACE.from_dict(PHANTOM_HAND))
    for organ in ("liver", "diaphragm"):
        s = read_surface(out / f"{organ}.ply")
        assert np.array_equal(s.vertices, expect[organ])
        assert np.array_equal(s.faces, phantom_bundle.surface("inhale", organ).faces)
    assert (out / "diagnostics.json").is_file()
    assert main(["simulate", str(phantom_bundle.path), "--params", str(pfile), "-o", str(out)]) == 2  # exists


def test_simulate_command_reports_a_missing_bundle(tmp_path, capsys):
    from respfit.cli import main

    pfile = tmp_path / "p.json"
    from respfit.model.parameters import save_params

    save_params(pfile, params())
    code = main(["simulate", str(tmp_path / "absent"), "--params", str(pfile), "-o", str(tmp_path / "out")])
    assert code == 2
    assert "respfit simulate: error:" in capsys.readouterr().err
