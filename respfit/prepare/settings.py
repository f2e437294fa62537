"""The settings of ``prepare`` (recorded in every bundle's manifest) and the named
tetrahedra presets of ``respfit prepare --tetrahedra``."""

from __future__ import annotations

from dataclasses import dataclass, field

from .. import organs
from ..errors import InputError

#: Organs that get tetrahedra (ribs are only the fixed boundary: docs/method.md section 2).
TETRAHEDRAL_ORGANS = organs.TETRAHEDRAL
#: Organs whose surface only the reference state needs: another state's ribs are
#: meshed when they can be, never an error (:func:`respfit.prepare.jobs.state_surfaces`).
REFERENCE_ONLY_ORGANS = organs.REFERENCE_ONLY


def _each(value) -> dict:
    """``{organ: value}`` for every tetrahedral organ."""
    return {o: value for o in TETRAHEDRAL_ORGANS}


#: Tetrahedra settings by name (``respfit prepare --tetrahedra NAME``).
#:
#: - "fast", the default: gmsh fills each organ's surface decimated to 500 vertices,
#:   interior elements up to 25 mm (about 560 + 580 nodes on phantom A; a model of about
#:   1 ms per simulation). Deterministic. On the rough TotalSegmentator example (3 mm
#:   voxels) 99% of the liver's surface vertices lie within 1.3 mm of its tetrahedra.
#: - "fine": the same at 1,000 boundary vertices and 15 mm.
#: - "ftetwild": fTetWild, 25 mm, each organ's envelope and coarsening from
#:   :data:`respfit.organs.ORGANS` (the liver coarsened: about 480 + 740 nodes); not
#:   deterministic (wildmeshing/fTetWild#72), and on the same real example 99% within
#:   3.4 mm only. Also the fallback when gmsh cannot mesh a decimated surface.
TETRAHEDRA_PRESETS = {
    "fast": {"tet_mesher": "gmsh", "tet_edge_mm": _each(25.0), "tet_boundary_vertices": _each(500)},
    "fine": {"tet_mesher": "gmsh", "tet_edge_mm": _each(15.0), "tet_boundary_vertices": _each(1000)},
    "ftetwild": {"tet_mesher": "ftetwild", "tet_edge_mm": _each(25.0),
                 "tet_epsilon": {o: organs.organ(o).ftetwild_epsilon for o in TETRAHEDRAL_ORGANS},
                 "tet_coarsen": {o: organs.organ(o).ftetwild_coarsen for o in TETRAHEDRAL_ORGANS}},
}
#: The mesher names of ``PrepareSettings.tet_mesher``.
TET_MESHERS = ("gmsh", "ftetwild")


def _preset(key: str, name: str = "fast") -> dict:
    return dict(TETRAHEDRA_PRESETS[name][key])


@dataclass(frozen=True)
class PrepareSettings:
    """Every setting of ``prepare``, recorded in the manifest.

    target_vertices : vertices per liver and diaphragm surface (reached within 2%).
    rib_target_vertices : vertices of the whole rib surface (all bones together).
    sigma_voxels : Gaussian anti-aliasing of the binary mask, in voxels per axis.
    taubin_steps : Taubin lambda/mu step pairs after decimation.
    min_rib_volume_mm3 : rib pieces smaller than this are dropped as noise.
    min_organ_volume_mm3 : a liver or diaphragm mask smaller than this is an error.
    rib_keep_near_mm : rib pieces under ``min_rib_volume_mm3`` are kept all the same
      where they come within this distance of the diaphragm's surface (the organ
      anchored to the ribs): the model fixes the diaphragm's nodes within ``D_ribs``
      (0 to 30 mm) of the ribs, so that is where a rib attachment must not be lost.
    diaphragm_thickness_mm, diaphragm_max_gap_mm : derivation of an unlabelled
      diaphragm (:func:`respfit.meshing.diaphragm.derive_diaphragm`).
    diaphragm_voxels_across : the derivation grid has at least this many voxels across
      the sheet's thickness (1.25 mm for the default 5 mm; the label grid when finer).
    tet_mesher : "gmsh" (default; deterministic) or "ftetwild" (see
      :data:`TETRAHEDRA_PRESETS`). The prepared surface is embedded in the tetrahedra,
      so their boundary need not follow it exactly; the ChainMail model's cost is
      proportional to its links, so these settings set the speed of a fit.
    tet_edge_mm : largest interior edge (gmsh) or ideal edge length (fTetWild) per
      organ, mm.
    tet_boundary_vertices : gmsh only: the surface is decimated to about this many
      vertices per organ before it is filled (500: about 560 + 580 nodes on phantom A,
      1 ms per simulation, fitted errors as with fTetWild's meshes within the spread
      of seeds; 99% of the surface within 0.6 mm (liver) and 2 mm (the thin diaphragm)
      of the tetrahedra).
    tet_epsilon : fTetWild only: its envelope per organ (or one value for every
      organ), as a fraction of the bounding-box diagonal (liver 5e-3, diaphragm 4e-3:
      the thin dome at 5e-3 leaves surface vertices up to 7 mm outside its
      tetrahedra). fTetWild is not deterministic: two runs give a few percent more or
      fewer nodes, and change the model about as much as these settings do.
    tet_coarsen : fTetWild only: per organ, let it remove nodes as far as quality and
      envelope allow (on for the liver: about 480 instead of 630 nodes; off for the
      diaphragm, where it leaves surface vertices up to 8.5 mm outside).
    tet_stop_energy : fTetWild stops optimising when the AMIPS energy falls below this
      (its default 10; 20 saves about 40% of the time at a similar minimum dihedral).
    tet_p99_outside_mm, tet_max_outside_mm, tet_min_dihedral_deg : what gmsh's
      tetrahedra must meet: 99% of the surface vertices within ``tet_p99_outside_mm``
      of their tetrahedra, none beyond ``tet_max_outside_mm``, no dihedral angle under
      ``tet_min_dihedral_deg``. Where the decimated surface misses them, gmsh meshes
      it again at more boundary vertices (:func:`respfit.meshing.tetra.tetrahedralize_checked`).
    """

    target_vertices: int = 2000
    rib_target_vertices: int = 4000
    sigma_voxels: float = 0.8
    taubin_steps: int = 10
    min_rib_volume_mm3: float = 50.0
    min_organ_volume_mm3: float = 1000.0
    diaphragm_thickness_mm: float = 5.0
    diaphragm_max_gap_mm: float = 15.0
    diaphragm_voxels_across: int = 4
    rib_keep_near_mm: float = 30.0
    tet_mesher: str = TETRAHEDRA_PRESETS["fast"]["tet_mesher"]
    tet_edge_mm: dict = field(default_factory=lambda: _preset("tet_edge_mm"))
    tet_boundary_vertices: dict = field(default_factory=lambda: _preset("tet_boundary_vertices"))
    tet_epsilon: dict | float = field(default_factory=lambda: _preset("tet_epsilon", "ftetwild"))
    tet_coarsen: dict = field(default_factory=lambda: _preset("tet_coarsen", "ftetwild"))
    tet_stop_energy: float = 10.0
    tet_p99_outside_mm: float = 2.0
    tet_max_outside_mm: float = 5.0
    tet_min_dihedral_deg: float = 5.0

    def validate(self) -> "PrepareSettings":
        if not 100 <= self.target_vertices <= 200_000:
            raise InputError(f"--target-vertices must be between 100 and 200000, got {self.target_vertices}")
        if not 100 <= self.rib_target_vertices <= 400_000:
            raise InputError(f"rib target vertices must be between 100 and 400000, got {self.rib_target_vertices}")
        if self.sigma_voxels < 0 or self.taubin_steps < 0:
            raise InputError("anti-aliasing sigma and Taubin steps must not be negative")
        if not 0 < self.diaphragm_thickness_mm <= 50:  # also refuses NaN
            raise InputError(f"--diaphragm-thickness must be above 0 and at most 50 mm, got {self.diaphragm_thickness_mm}")
        if not 0 <= self.diaphragm_max_gap_mm <= 200:
            raise InputError(f"diaphragm max gap must be 0 to 200 mm, got {self.diaphragm_max_gap_mm}")
        if not 1 <= self.diaphragm_voxels_across <= 20:
            raise InputError(f"diaphragm voxels across must be 1 to 20, got {self.diaphragm_voxels_across}")
        if not 0 <= self.rib_keep_near_mm <= 200:
            raise InputError(f"rib keep-near distance must be 0 to 200 mm, got {self.rib_keep_near_mm}")
        if not (0 < self.tet_p99_outside_mm <= self.tet_max_outside_mm and 0 <= self.tet_min_dihedral_deg < 60):
            raise InputError("tetrahedra targets: need 0 < p99 outside <= max outside (mm) and a minimum dihedral "
                             f"of 0 to 60 degrees, got {self.tet_p99_outside_mm}, {self.tet_max_outside_mm}, "
                             f"{self.tet_min_dihedral_deg}")
        eps = self.tet_epsilon if isinstance(self.tet_epsilon, dict) else {"every organ": self.tet_epsilon}
        for organ, value in eps.items():
            if not 1e-4 <= float(value) <= 5e-2:
                raise InputError(f"tetrahedron envelope epsilon for {organ} must be 1e-4 to 5e-2, got {value}")
        if self.tet_mesher not in TET_MESHERS:
            raise InputError(f"tetrahedra mesher: got {self.tet_mesher!r}, expected one of {', '.join(TET_MESHERS)}")
        for organ, count in self.tet_boundary_vertices.items():
            if not 50 <= int(count) <= 20_000:
                raise InputError(f"tetrahedra boundary vertices for {organ} must be 50 to 20000, got {count}")
        for organ, edge in self.tet_edge_mm.items():
            if not 0.5 <= float(edge) <= 50:
                raise InputError(f"tetrahedron edge length for {organ} must be 0.5 to 50 mm, got {edge}")
        return self

    @classmethod
    def with_tetrahedra(cls, preset: str, **settings) -> "PrepareSettings":
        """Settings with the tetrahedra of a named preset (:data:`TETRAHEDRA_PRESETS`)."""
        if preset not in TETRAHEDRA_PRESETS:
            raise InputError(f"--tetrahedra: got {preset!r}, expected one of {', '.join(TETRAHEDRA_PRESETS)}")
        return cls(**{k: (dict(v) if isinstance(v, dict) else v) for k, v in TETRAHEDRA_PRESETS[preset].items()},
                   **settings)

    def check_tetrahedral_organs(self, organs) -> None:
        """Every organ to tetrahedralise has an edge length, gmsh's boundary vertex count
        (with the gmsh mesher) and fTetWild's envelope (fTetWild is gmsh's fallback)."""
        for organ in organs:
            if organ not in self.tet_edge_mm:
                raise InputError(f"tetrahedron edge length: no value for {organ} "
                                 f"(given for {sorted(self.tet_edge_mm)})")
            if self.tet_mesher == "gmsh" and organ not in self.tet_boundary_vertices:
                raise InputError(f"tetrahedra boundary vertices: no value for {organ} "
                                 f"(given for {sorted(self.tet_boundary_vertices)})")
            if isinstance(self.tet_epsilon, dict) and organ not in self.tet_epsilon:
                raise InputError(f"tetrahedron envelope epsilon: no value for {organ} "
                                 f"(given for {sorted(self.tet_epsilon)})")

    def epsilon_for(self, organ: str) -> float:
        """fTetWild's envelope for ``organ`` (fraction of its bounding-box diagonal)."""
        if isinstance(self.tet_epsilon, dict):
            return float(self.tet_epsilon[organ])
        return float(self.tet_epsilon)
