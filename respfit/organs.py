"""The one table of organs: what respfit knows of each, in one order.

Every layer reads this table instead of naming organs itself: the label maps (the
default label values of each preset), ``prepare`` (which organs become surfaces, which
get tetrahedra, which only the reference state needs), the respiration model (which
organs it deforms and how each is driven), the fitting problem (the objective columns
and the organ the source's alpha weighs), the phantoms and the optimisers' conformance
suite.

Roles in the model (docs/method.md section 3):

- ``driven``: deformed by ChainMail, its motion imposed by the tendon plane's
  displacement and fixed where it lies within ``D_ribs`` of its anchor (the
  diaphragm, anchored to the ribs);
- ``follower``: deformed by ChainMail, its nodes within the attachment distance of the
  organ it follows moving with that organ's surface (the liver, following the
  diaphragm);
- ``boundary``: a fixed surface only (the ribs): no tetrahedra;
- ``helper``: never meshed; its labels only help derive an organ that is not labelled
  (the lung bases and the abdominal organs around the diaphragm).

The table's order is the one order of every list of organs (objective columns, result
records, CSV columns, weights, plots): the deformed organs in the order the model
solves them, which is the source fitness's term order.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Organ", "ORGANS", "NAMES", "DEFORMED", "MESHED", "TETRAHEDRAL", "REFERENCE_ONLY", "HELPERS",
           "ALPHA_ORGAN", "DRIVEN", "organ", "followers", "in_words"]

ROLES = ("driven", "follower", "boundary", "helper")


@dataclass(frozen=True)
class Organ:
    """One row of the table.

    name : the organ's name in label maps, bundles, results and CLI options.
    role : one of :data:`ROLES` (see the module docstring).
    follows : for a ``follower``, the organ whose surface it is attached to.
    anchor : for the ``driven`` organ, the ``boundary`` organ it is fixed to.
    respfit_labels, totalsegmentator_labels : its label values in the two label-map
      presets (empty: the preset has none; TotalSegmentator v2 "total" has no diaphragm).
    derived_between : (organs above, organs below): when it is not labelled, ``prepare``
      derives it as the sheet between them (:mod:`respfit.meshing.diaphragm`).
    keep_pieces : "largest" connected component, or "all" pieces above the noise volume.
    ftetwild_epsilon, ftetwild_coarsen : fTetWild's envelope (fraction of the bounding
      box's diagonal) and coarsening for this organ (tetrahedral organs only).
    colour : sRGB in [0, 1] for figures and 3D views.
    """

    name: str
    role: str
    follows: str | None = None
    anchor: str | None = None
    respfit_labels: tuple[int, ...] = ()
    totalsegmentator_labels: tuple[int, ...] = ()
    derived_between: tuple[tuple[str, ...], tuple[str, ...]] | None = None
    keep_pieces: str = "largest"
    ftetwild_epsilon: float | None = None
    ftetwild_coarsen: bool = False
    colour: tuple[float, float, float] = (0.6, 0.6, 0.6)

    @property
    def deformed(self) -> bool:
        """Moved by the model's ChainMail (it has tetrahedra and is an objective)."""
        return self.role in ("driven", "follower")

    @property
    def meshed(self) -> bool:
        """Becomes a surface in a bundle."""
        return self.role != "helper"

    @property
    def reference_only(self) -> bool:
        """Only the reference state's surface is needed (another state's is meshed when
        it can be, never an error)."""
        return self.role == "boundary"


#: The organs, in the one order (see the module docstring). TotalSegmentator v2
#: "total": liver 5; ribs left 1-12 = 92-103, right 1-12 = 104-115, costal cartilages
#: 117; lower lung lobes left 11, right 14; spleen 1, stomach 6.
ORGANS: tuple[Organ, ...] = (
    Organ("diaphragm", "driven", anchor="ribs", respfit_labels=(2,),
          derived_between=(("lung_bases",), ("liver", "abdomen")),
          ftetwild_epsilon=4e-3, ftetwild_coarsen=False, colour=(0.85, 0.33, 0.31)),
    Organ("liver", "follower", follows="diaphragm", respfit_labels=(1,), totalsegmentator_labels=(5,),
          ftetwild_epsilon=5e-3, ftetwild_coarsen=True, colour=(0.55, 0.27, 0.18)),
    Organ("ribs", "boundary", respfit_labels=(3,), totalsegmentator_labels=tuple(range(92, 116)) + (117,),
          keep_pieces="all", colour=(0.93, 0.91, 0.84)),
    Organ("lung_bases", "helper", respfit_labels=(4,), totalsegmentator_labels=(11, 14), colour=(0.6, 0.75, 0.9)),
    Organ("abdomen", "helper", totalsegmentator_labels=(1, 6), colour=(0.7, 0.6, 0.5)),
)

_BY_NAME = {o.name: o for o in ORGANS}

#: Every organ name, in the table's order.
NAMES: tuple[str, ...] = tuple(o.name for o in ORGANS)
#: The organs the model deforms (tetrahedra, objective columns), in the order it solves them.
DEFORMED: tuple[str, ...] = tuple(o.name for o in ORGANS if o.deformed)
#: The organs that become surfaces in a bundle.
MESHED: tuple[str, ...] = tuple(o.name for o in ORGANS if o.meshed)
#: The organs that get tetrahedra (the reference state's only).
TETRAHEDRAL: tuple[str, ...] = DEFORMED
#: The organs whose surface only the reference state needs.
REFERENCE_ONLY: tuple[str, ...] = tuple(o.name for o in ORGANS if o.reference_only)
#: The organs used only to derive an unlabelled one.
HELPERS: tuple[str, ...] = tuple(o.name for o in ORGANS if o.role == "helper")
#: The organ driven by the tendon plane (the diaphragm).
DRIVEN: str = next(o.name for o in ORGANS if o.role == "driven")
#: The organ whose term alpha weighs in the source's fitness (docs/method.md section 5):
#: the driven organ, the diaphragm.
ALPHA_ORGAN: str = DRIVEN


def organ(name: str) -> Organ:
    """The table's row for ``name`` (a KeyError names the known organs)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown organ {name!r}; known organs: {', '.join(NAMES)}") from None


def in_words(names) -> str:
    """Organ names as a message says them: ``("lung_bases",)`` -> ``lung bases``,
    ``("liver", "abdomen")`` -> ``liver/abdomen``."""
    return "/".join(n.replace("_", " ") for n in names)


def followers(of: str) -> tuple[str, ...]:
    """The organs attached to organ ``of``, in the table's order."""
    return tuple(o.name for o in ORGANS if o.follows == of)


def _check_table() -> None:
    for o in ORGANS:
        if o.role not in ROLES:
            raise ValueError(f"organ {o.name}: role {o.role!r} is not one of {ROLES}")
        if (o.role == "follower") != (o.follows is not None) or (o.follows and not _BY_NAME[o.follows].deformed):
            raise ValueError(f"organ {o.name}: a follower follows a deformed organ, and only a follower follows one")
        if o.anchor is not None and _BY_NAME[o.anchor].role != "boundary":
            raise ValueError(f"organ {o.name}: its anchor must be a boundary organ")
        for side in o.derived_between or ():
            for name in side:
                organ(name)
        if o.deformed and (o.ftetwild_epsilon is None):
            raise ValueError(f"organ {o.name}: a deformed organ needs its fTetWild envelope")
    deformed = [o.name for o in ORGANS if o.deformed]
    for o in ORGANS:  # an organ is solved after the one it follows
        if o.follows is not None and deformed.index(o.follows) > deformed.index(o.name):
            raise ValueError(f"organ {o.name}: follows {o.follows}, which comes after it in the table")
    if sum(o.role == "driven" for o in ORGANS) != 1:
        raise ValueError("the table needs exactly one driven organ")


_check_table()
