"""The 15-parameter respiration model (docs/method.md section 3), built once per patient.

From the reference (inhale) geometry of a patient bundle and a parameter vector
``p`` (:mod:`respfit.model.parameters`) the model produces the simulated liver and
diaphragm surfaces. For each simulation:

1. **Diaphragm boundary conditions.** The plane ``n . (X - C) + d = 0`` with
   ``n = (a, b, c) / |(a, b, c)|`` and ``C`` the diaphragm's centroid (volume centroid
   of its tetrahedra; docs/method.md **Decision**: ``d`` relative to the centroid) splits
   the diaphragm's tetrahedral nodes into the tendon (``n . (X - C) + d > 0``) and
   the muscle. Tendon nodes are displaced by ``F = (F_x, F_y, F_z)``. Diaphragm nodes
   closer than ``D_ribs`` to the rib surface are fixed. **Decision (conflicts):** a
   node that is both tendon and rib-fixed is fixed (fixed wins): the rib attachment
   is anatomical, the plane is a fitted abstraction. A plane normal of length below
   1e-9 defines no plane: no tendon (a valid, poor simulation).
2. **Diaphragm ChainMail** (:mod:`respfit.model.chainmail`) with the diaphragm's
   compression, stretch and shear limits moves the muscle.
3. **Liver attachment.** docs/method.md **Decision (attachment):** a liver node closer than
   ``D_diaph`` to the reference diaphragm surface follows that surface's
   displacement at its nearest point, interpolated on the nearest triangle with the
   barycentric coordinates of that point (the surface's displacement comes from
   the deformed diaphragm nodes through the surface-in-tetrahedra embedding).
4. **Liver ChainMail** with the liver's limits moves the other liver nodes.
5. The prepared surfaces' vertices follow their tetrahedra (the bundle's embedding).

Everything that depends on the patient only is computed once in the constructor:
link graphs and rest vectors, the diaphragm centroid, each diaphragm node's distance
to the ribs, each liver node's distance to the diaphragm with its nearest triangle
and barycentric coordinates, the embeddings.

Membership (``membership=``): ``"hard"`` (default, the source's sets, so the result is
piecewise in the plane, ``D_ribs`` and ``D_diaph``) or ``"smooth"``: weights that ramp
linearly over ``ramp_mm`` inside each threshold (tendon weight ``clip(s / ramp, 0, 1)``
for signed plane distance ``s``; fixed weight ``clip((D_ribs - dist) / ramp, 0, 1)``;
attachment weight ``clip((D_diaph - dist) / ramp, 0, 1)``). A diaphragm node's hard
weight is ``W = 1 - (1 - w_fixed)(1 - w_tendon)`` and its target displacement
``(1 - w_fixed) w_tendon F / W`` (fixed still wins at ``w_fixed = 1``); partially
weighted nodes are soft nodes of the ChainMail solve. Both settings give the same
result when no node falls inside a ramp.

Both ChainMail solves follow docs/method.md's **Decision (well-posedness)** as implemented in
:mod:`respfit.model.chainmail`: placement in breadth-first order from the hard nodes, a
fixed 10 spreading sweeps, a fixed 16 relaxation sweeps (doubling them changes no node
by more than 0.01 mm); the diagnostics report the residual. Cost per simulation on one
core, phantom case A: about 0.95 ms with the default preparation (gmsh, 25 mm: 558 +
576 nodes), about 2.6 ms with fTetWild's 15 mm tetrahedra at a 3e-3 envelope (1,335 +
1,173 nodes), about 5.5 to 6 ms with 20 mm tetrahedra at the older 1e-3 envelope (3,018
+ 2,090 nodes); the membership sets, the embedding and attachment gathers are numba loops
(tens of microseconds), the rest is the two solves.

Frames and units: world (LPS) millimetres throughout.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np

from .. import organs as organ_table
from .._jit import kernel
from .._validation import choice, known_keys, number
from ..errors import BundleError, InputError, SettingsError
from ..geometry import Embedding, Surface, TetMesh
from . import chainmail as cm
from .parameters import DEFAULT_SPACE, INDEX, N_PARAMETERS, ParameterSpace, limit_names

#: The organs the model deforms, in the one order every layer above uses (objective
#: columns, records, CSV columns, weights, plots): :data:`respfit.organs.DEFORMED`.
ORGANS = organ_table.DEFORMED
#: The driven organ (tendon plane, rib attachment: the diaphragm), the boundary organ
#: it is anchored to (the ribs), and the organ attached to it (the liver): the chain of
#: docs/method.md section 3, read from :mod:`respfit.organs`.
DRIVEN = organ_table.DRIVEN
ANCHOR = organ_table.organ(DRIVEN).anchor
FOLLOWERS = organ_table.followers(DRIVEN)
if len(FOLLOWERS) != 1 or set(ORGANS) != {DRIVEN, *FOLLOWERS}:
    raise RuntimeError("respfit.organs: the 15-parameter model deforms one driven organ and one organ attached "
                      f"to it; the table gives driven {DRIVEN}, attached {FOLLOWERS}, deformed {ORGANS}")
(FOLLOWER,) = FOLLOWERS
MEMBERSHIPS = ("hard", "smooth")
#: Default ramp width of the smooth-membership setting, mm.
DEFAULT_RAMP_MM = 4.0
#: Plane normals shorter than this define no plane (no tendon).
MIN_NORMAL = 1e-9
SETTING_NAMES = ("membership", "ramp_mm") + cm.SETTING_NAMES


@dataclass(frozen=True)
class ModelSettings:
    """Settings of :class:`RespirationModel`: ``membership`` ("hard" | "smooth"),
    ``ramp_mm`` (> 0, the smooth ramp width) and the ChainMail solver settings
    (:class:`respfit.model.chainmail.SolverSettings`)."""

    membership: str = "hard"
    ramp_mm: float = DEFAULT_RAMP_MM
    solver: cm.SolverSettings = field(default_factory=cm.SolverSettings)

    def __post_init__(self):
        choice("membership", self.membership, MEMBERSHIPS, error=SettingsError)
        object.__setattr__(self, "ramp_mm", number("ramp_mm", self.ramp_mm, low=0.0, low_open=True,
                                                   meaning="mm", error=SettingsError))

    @classmethod
    def from_mapping(cls, options: dict | None) -> "ModelSettings":
        """From a dict of options (None: the defaults), as fit() and the fitting problem
        take them; anything but a dict is an InputError."""
        if options is not None and not isinstance(options, dict):
            raise InputError(f"model_settings: expected a dict of model settings, got {type(options).__name__}")
        return cls.from_options(**(options or {}))

    @classmethod
    def from_options(cls, **options) -> "ModelSettings":
        """From keyword options (names in :data:`SETTING_NAMES`); an unknown name is an
        error that names the closest valid one and lists them all."""
        known_keys("model settings", options, SETTING_NAMES, what="setting", error=SettingsError)
        solver = cm.SolverSettings.from_options(**{k: v for k, v in options.items() if k in cm.SETTING_NAMES})
        return cls(membership=options.get("membership", "hard"), ramp_mm=options.get("ramp_mm", DEFAULT_RAMP_MM),
                   solver=solver)


@dataclass(frozen=True, eq=False)
class Simulation:
    """One simulation: ``surfaces`` organ -> (n, 3) float64 deformed prepared-surface
    vertices (world mm); ``nodes`` organ -> (N, 3) deformed tetrahedral nodes;
    ``diagnostics`` organ -> dict (see :meth:`RespirationModel.run`)."""

    surfaces: dict
    nodes: dict
    diagnostics: dict


@kernel(nogil=True)
def _embed_numba(nodes, emb_nodes, emb_bary):
    """(m, 3) points ``sum_k bary[:, k] * nodes[emb_nodes[:, k]]`` (k = 0..3), summed
    in that order."""
    m = emb_nodes.shape[0]
    out = np.empty((m, 3))
    for v in range(m):
        i0, i1, i2, i3 = emb_nodes[v, 0], emb_nodes[v, 1], emb_nodes[v, 2], emb_nodes[v, 3]
        w0, w1, w2, w3 = emb_bary[v, 0], emb_bary[v, 1], emb_bary[v, 2], emb_bary[v, 3]
        for c in range(3):
            out[v, c] = ((0.0 + w0 * nodes[i0, c]) + w1 * nodes[i1, c]) + w2 * nodes[i2, c] + w3 * nodes[i3, c]
    return out


@kernel(nogil=True)
def _attachment_target(rest, attached, att_vertices, att_bary, disp):
    """Liver targets (n, 3): rest positions, plus for attached nodes the displacement
    ``disp`` (diaphragm surface vertices, (v, 3) mm) interpolated at their nearest point."""
    out = rest.copy()
    for j in range(rest.shape[0]):
        if attached[j]:
            for k in range(3):
                w = att_bary[j, k]
                i = att_vertices[j, k]
                for c in range(3):
                    out[j, c] += w * disp[i, c]
    return out


@kernel(nogil=True)
def _hard_membership(dia_rel, dia_nodes, rib_distance, unit_normal, has_plane, d, d_ribs, force,
                     liver_distance, d_diaph):
    """The hard sets in one pass (the source's rule; see :meth:`RespirationModel._membership`):
    diaphragm weights (N_d,) and targets (N_d, 3), the counts of fixed, tendon and
    tendon-but-fixed nodes, and the liver attachment weights (N_l,)."""
    nd = dia_rel.shape[0]
    weight = np.zeros(nd)
    target = dia_nodes.copy()
    n_fixed = 0
    n_tendon = 0
    n_conflict = 0
    for j in range(nd):
        fixed = rib_distance[j] < d_ribs
        side = has_plane and (dia_rel[j, 0] * unit_normal[0] + dia_rel[j, 1] * unit_normal[1]
                              + dia_rel[j, 2] * unit_normal[2] + d) > 0.0
        if fixed:
            n_fixed += 1
            weight[j] = 1.0
            if side:
                n_conflict += 1
        elif side:  # Decision: fixed wins
            n_tendon += 1
            weight[j] = 1.0
            for c in range(3):
                target[j, c] += force[c]
    nl = liver_distance.shape[0]
    w_a = np.zeros(nl)
    for j in range(nl):
        if liver_distance[j] < d_diaph:
            w_a[j] = 1.0
    return weight, target, n_fixed, n_tendon, n_conflict, w_a


def _barycentric_on_triangles(points, a, b, c):
    """(n, 3) barycentric coordinates of points lying on triangles (a, b, c)."""
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)  # degenerate triangle: fall back to vertex a
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.stack([1.0 - v - w, v, w], axis=1)
    bary = np.clip(bary, 0.0, 1.0)
    return bary / bary.sum(axis=1, keepdims=True)


def _closest_on_surface(surface: Surface, points: np.ndarray):
    """Exact distances (n,) mm, nearest triangle (n,) and barycentric coordinates
    (n, 3) of the nearest point, from ``points`` (n, 3) to ``surface``."""
    from ..distance import SurfaceDistance

    sd = SurfaceDistance(surface, cell_size=8.0, margin=5.0)
    dist, q, tri = sd.closest(points)
    f = surface.faces[tri]
    v = surface.vertices
    return dist, tri, _barycentric_on_triangles(q, v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])


def _check_embedding(organ, mesh: TetMesh, surface: Surface, emb: Embedding):
    if len(emb.tet) != len(surface.vertices):
        raise BundleError(f"{organ}: the embedding holds {len(emb.tet)} vertices, the reference surface has "
                          f"{len(surface.vertices)}; re-run respfit prepare")
    if len(emb.tet) and (emb.tet.min() < 0 or emb.tet.max() >= len(mesh.tets)):
        raise BundleError(f"{organ}: the embedding refers to tetrahedra outside the mesh ({len(mesh.tets)} tetrahedra)")


class RespirationModel:
    """The respiration model of one patient (see the module docstring).

    Build it with :meth:`from_patient` (a loaded bundle) or :meth:`from_meshes`; then
    :meth:`simulate` (one parameter vector -> surfaces), :meth:`simulate_batch`
    ((n, 15) -> stacked surfaces) or :meth:`run` (surfaces, nodes and diagnostics).
    """

    organs = ORGANS

    def __init__(self, *, tetmeshes: dict, surfaces: dict, embeddings: dict, anchor: Surface,
                 settings: ModelSettings | None = None, space: ParameterSpace | None = None):
        t0 = time.perf_counter()
        self.settings = settings or ModelSettings()
        self.space = space or DEFAULT_SPACE
        for organ in ORGANS:
            for what, table in (("tetrahedral mesh", tetmeshes), ("surface", surfaces), ("embedding", embeddings)):
                if organ not in table:
                    raise InputError(f"respiration model: no {what} for {organ!r}")
            _check_embedding(organ, tetmeshes[organ], surfaces[organ], embeddings[organ])
        self.tetmeshes = {o: tetmeshes[o] for o in ORGANS}
        self.surfaces = {o: surfaces[o] for o in ORGANS}
        self.embeddings = {o: embeddings[o] for o in ORGANS}
        #: the anchor's surface (the ribs), world mm
        self.anchor = anchor
        self.graphs = {o: cm.LinkGraph.from_tetmesh(self.tetmeshes[o]) for o in ORGANS}
        # embedding as (n, 4) node indices and weights, for one gather per simulation
        self._emb_nodes = {o: np.ascontiguousarray(self.tetmeshes[o].tets[self.embeddings[o].tet], dtype=np.int64)
                           for o in ORGANS}
        self._emb_bary = {o: np.ascontiguousarray(self.embeddings[o].bary, dtype=np.float64) for o in ORGANS}
        self._driven_rest_surface = self._embed(DRIVEN, self.tetmeshes[DRIVEN].nodes)
        dia = self.tetmeshes[DRIVEN]
        vol = np.abs(dia.signed_volumes)
        centres = dia.nodes[dia.tets].mean(axis=1)
        #: Diaphragm centroid (3,), world mm: the origin of the plane offset d.
        self.centroid = (vol[:, None] * centres).sum(axis=0) / vol.sum()
        self._dia_rel = dia.nodes - self.centroid
        #: (N_d,) distance of each diaphragm node to the rib surface (the anchor), mm.
        self.anchor_distance, _, _ = _closest_on_surface(anchor, dia.nodes)
        dsurf = self.surfaces[DRIVEN]
        #: (N_l,) distance of each liver node to the reference diaphragm surface, mm,
        #: with the nearest triangle and the barycentric coordinates of the nearest point.
        self.attachment_distance, tri, bary = _closest_on_surface(dsurf, self.tetmeshes[FOLLOWER].nodes)
        self._att_vertices = np.ascontiguousarray(dsurf.faces[tri], dtype=np.int64)  # (N_l, 3) surface vertex ids
        self._att_bary = np.ascontiguousarray(bary, dtype=np.float64)  # (N_l, 3)
        self.build_seconds = time.perf_counter() - t0

    # -- construction ----------------------------------------------------------

    @staticmethod
    def check_patient(patient) -> None:
        """A BundleError unless the bundle has what the model needs: tetrahedra of
        the organs it deforms, and the anchor's (rib) surface (checked before any work)."""
        if ANCHOR not in patient.organs:
            raise BundleError(f"bundle {getattr(patient, 'path', '')}: no {ANCHOR!r} surface; the respiration "
                              f"model fixes the {DRIVEN} to the {ANCHOR} (organs present: {', '.join(patient.organs)})")
        missing = [o for o in ORGANS if o not in patient.tet_organs]
        if missing:
            raise BundleError(f"bundle {getattr(patient, 'path', '')}: no tetrahedra for {', '.join(missing)}; the "
                              f"respiration model deforms {' and '.join(ORGANS)} (it has "
                              f"{', '.join(patient.tet_organs) or 'none'})")

    @classmethod
    def from_patient(cls, patient, *, space: ParameterSpace | None = None, **settings) -> "RespirationModel":
        """The model of a loaded bundle (:func:`respfit.patient.load_patient`): the
        reference state's liver and diaphragm (tetrahedra, surfaces, embeddings) and
        its rib surface. ``settings``: see :class:`ModelSettings` and
        :data:`SETTING_NAMES` (membership, ramp_mm, sweeps, spread_sweeps, ...)."""
        opts = ModelSettings.from_options(**settings)
        ref = patient.reference
        cls.check_patient(patient)
        return cls(
            tetmeshes={o: patient.tetmesh(o) for o in ORGANS},
            surfaces={o: patient.surface(ref, o) for o in ORGANS},
            embeddings={o: patient.embedding(o) for o in ORGANS},
            anchor=patient.surface(ref, ANCHOR),
            settings=opts, space=space,
        )

    # -- one simulation ----------------------------------------------------------

    def with_settings(self, settings: ModelSettings) -> "RespirationModel":
        """This model with other :class:`ModelSettings`: the settings are read per
        simulation only, so the patient's geometry (meshes, link graphs, embeddings,
        distances to the ribs and the diaphragm) is shared, not rebuilt."""
        if not isinstance(settings, ModelSettings):
            raise InputError(f"settings: expected a ModelSettings, got {type(settings).__name__}")
        variant = copy.copy(self)
        variant.settings = settings
        return variant

    def _membership(self, p):
        """Hard weights and targets of both organs' nodes for parameters ``p`` (15,)."""
        normal = p[[INDEX["plane_a"], INDEX["plane_b"], INDEX["plane_c"]]]
        norm = float(np.sqrt(normal @ normal))
        force = p[[INDEX["force_x"], INDEX["force_y"], INDEX["force_z"]]]
        d_ribs, d_diaph, d = p[INDEX["d_ribs"]], p[INDEX["d_diaph"]], p[INDEX["plane_d"]]
        has_plane = norm >= MIN_NORMAL  # no plane: no tendon
        nodes = self.tetmeshes[DRIVEN].nodes
        if self.settings.membership == "hard":
            weight, target, n_fixed, n_tendon, n_conflict, w_a = _hard_membership(
                self._dia_rel, nodes, self.anchor_distance, normal / norm if has_plane else normal, has_plane,
                float(d), float(d_ribs), force, self.attachment_distance, float(d_diaph))
            counts = {"fixed": n_fixed, "tendon": n_tendon, "tendon_fixed_conflicts": n_conflict}
            return weight, target, counts, w_a
        ramp = self.settings.ramp_mm
        nd = len(self._dia_rel)
        s = self._dia_rel @ (normal / norm) + d if has_plane else np.full(nd, -np.inf)
        w_t = np.clip(s / ramp, 0.0, 1.0)
        w_f = np.clip((d_ribs - self.anchor_distance) / ramp, 0.0, 1.0)
        weight = 1.0 - (1.0 - w_f) * (1.0 - w_t)
        scale = np.divide((1.0 - w_f) * w_t, weight, out=np.zeros(nd), where=weight > 0)
        fixed, tendon_raw = w_f >= 1.0, w_t > 0.0
        tendon = (w_t > 0.0) & (w_f < 1.0)
        target = nodes + scale[:, None] * force
        counts = {"fixed": int(np.count_nonzero(fixed)), "tendon": int(np.count_nonzero(tendon)),
                  "tendon_fixed_conflicts": int(np.count_nonzero(tendon_raw & fixed)),
                  "soft": int(np.count_nonzero((weight > 0) & (weight < 1)))}
        w_a = np.clip((d_diaph - self.attachment_distance) / ramp, 0.0, 1.0)
        return weight, target, counts, w_a

    def run(self, params) -> Simulation:
        """Simulate one parameter vector ((15,), validated: finite and physically
        valid; ranges are the optimiser's business). Diagnostics per organ:
        ``fixed``, ``tendon``, ``tendon_fixed_conflicts`` (diaphragm), ``attached``
        (liver), ``soft`` (smooth membership), ``moved`` (non-hard nodes displaced by
        more than 1e-6 mm), ``residual_mm`` (largest violation of a link with a
        non-hard end), ``residual_hard_mm`` (largest violation of a link between two
        hard nodes), ``violated_links``, ``spread_sweeps``, ``sweeps``."""
        p = self.space.validate(params, within_ranges=False)
        if p.ndim != 1:
            raise InputError(f"parameters: expected one ({N_PARAMETERS},) vector, got shape {p.shape}; use simulate_batch")
        return self._run(p)

    def _limits(self, organ, p):
        c, s, h = (p[INDEX[name]] for name in limit_names(organ))
        L = self.graphs[organ].lengths
        return (1.0 - c) * L, (1.0 + s) * L, h * L

    def _run(self, p) -> Simulation:
        opts = self.settings.solver
        weight, target, dcounts, w_a = self._membership(p)
        g = self.graphs[DRIVEN]
        res_d = cm.solve_unchecked(g, weight, target, *self._limits(DRIVEN, p), opts)
        dia_nodes = res_d.positions
        dia_surface = self._embed(DRIVEN, dia_nodes)
        # liver attachment: displacement of the diaphragm surface at each nearest point
        # (relative to the embedded rest nodes, so that no motion gives exactly zero)
        disp = dia_surface - self._driven_rest_surface
        gl = self.graphs[FOLLOWER]
        ltarget = _attachment_target(gl.rest, w_a > 0, self._att_vertices, self._att_bary, disp)
        res_l = cm.solve_unchecked(gl, np.ascontiguousarray(w_a), ltarget, *self._limits(FOLLOWER, p), opts)
        liver_surface = self._embed(FOLLOWER, res_l.positions)
        diag_d = dict(dcounts)
        diag_l = {"attached": int(np.count_nonzero(w_a >= 1.0))}
        if self.settings.membership == "smooth":
            diag_l["soft"] = int(np.count_nonzero((w_a > 0) & (w_a < 1)))
        for diag, res in ((diag_d, res_d), (diag_l, res_l)):
            diag.update(moved=res.n_moved, residual_mm=res.residual, residual_hard_mm=res.residual_hard,
                        violated_links=res.n_violated, spread_sweeps=res.spread_sweeps, sweeps=res.sweeps)
        return Simulation(surfaces={DRIVEN: dia_surface, FOLLOWER: liver_surface},
                          nodes={DRIVEN: dia_nodes, FOLLOWER: res_l.positions},
                          diagnostics={DRIVEN: diag_d, FOLLOWER: diag_l})

    def _embed(self, organ, nodes):
        return _embed_numba(nodes, self._emb_nodes[organ], self._emb_bary[organ])

    def simulate(self, params) -> dict:
        """Deformed prepared surfaces for one parameter vector: organ -> (n, 3)
        float64, world mm (vertex order and faces as in the bundle's reference surface)."""
        return self.run(params).surfaces

    def simulate_batch(self, params) -> dict:
        """(m, 15) parameter vectors -> organ -> (m, n, 3) float64 surface vertices."""
        p = self.space.validate(params, within_ranges=False)
        if p.ndim != 2:
            raise InputError(f"parameters: expected an (m, {N_PARAMETERS}) batch, got shape {p.shape}")
        out = {o: np.empty((len(p), len(self.surfaces[o].vertices), 3)) for o in ORGANS}
        for k in range(len(p)):
            sim = self._run(p[k])
            for o in ORGANS:
                out[o][k] = sim.surfaces[o]
        return out

    def simulated_surfaces(self, params) -> dict:
        """organ -> :class:`respfit.geometry.Surface` (the reference faces, deformed vertices)."""
        return {o: self.surfaces[o].with_vertices(v) for o, v in self.simulate(params).items()}

    def __repr__(self) -> str:
        sizes = ", ".join(f"{o}: {self.graphs[o].n_nodes} nodes / {len(self.surfaces[o].vertices)} vertices" for o in ORGANS)
        return f"RespirationModel({sizes}, membership={self.settings.membership!r})"


__all__ = ["RespirationModel", "ModelSettings", "Simulation", "ORGANS", "DRIVEN", "FOLLOWER", "ANCHOR", "MEMBERSHIPS",
           "SETTING_NAMES", "N_PARAMETERS"]
