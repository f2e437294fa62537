"""True parameters for model-motion phantoms, drawn from a seed.

``draw_true_parameters(k)`` gives the 15 parameters (name -> value) of draw ``k``:
one seed, one set, on every machine. They are drawn across the default ranges but
inside the part of them where the model makes a breathing motion (a tendon at the
dome's top that moves mostly superiorly, part of the diaphragm fixed to the ribs, part
of the liver attached), so that every draw is a motion worth recovering; a draw from
the whole box would often give no tendon, or a diaphragm fixed everywhere. Every
value lies inside the default ranges, at least 5% of each range from its bounds:

- ChainMail limits (compression, stretch, shear of both organs): uniform 0.05 to 0.40;
- the plane normal: tilted from +z (superior) by up to 25 degrees toward a uniform
  azimuth, length uniform 0.5 to 0.9 (the model normalises it; the length only moves
  where the three components sit in their ranges);
- plane offset d: uniform -20 to 5 mm (with a near-vertical normal the tendon is the
  diaphragm above 5 to 20 mm over its centroid: roughly its upper 15 to 50%);
- D_ribs: uniform 4 to 16 mm; D_diaph: uniform 6 to 30 mm;
- the tendon displacement F: x uniform -5 to 5 mm, y 0 to 8 mm (posterior), z 8 to
  20 mm (superior), as the analytic phantoms' motions from inhale to exhale.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from ..errors import InputError

__all__ = ["draw_true_parameters", "DRAW_RANGES"]

#: The uniform intervals of the parameters drawn directly (name -> (low, high)).
DRAW_RANGES = {
    "liver_compression": (0.05, 0.40), "liver_stretch": (0.05, 0.40), "liver_shear": (0.05, 0.40),
    "diaphragm_compression": (0.05, 0.40), "diaphragm_stretch": (0.05, 0.40), "diaphragm_shear": (0.05, 0.40),
    "plane_d": (-20.0, 5.0), "d_ribs": (4.0, 16.0), "d_diaph": (6.0, 30.0),
    "force_x": (-5.0, 5.0), "force_y": (0.0, 8.0), "force_z": (8.0, 20.0),
}
#: Largest tilt of the plane normal from +z (degrees) and the range of its length.
MAX_TILT_DEG = 25.0
NORMAL_LENGTH = (0.5, 0.9)


def draw_true_parameters(draw: int) -> dict[str, float]:
    """The 15 true parameters (name -> value, in the parameters' units) of draw
    ``draw`` (a whole number >= 0), rounded to 4 decimals (see the module docstring)."""
    if isinstance(draw, bool) or not isinstance(draw, numbers.Integral) or draw < 0:
        raise InputError(f"parameter draw: expected a whole number >= 0 (the draw's seed), got {draw!r}")
    from ..model.parameters import NAMES

    rng = np.random.default_rng(np.random.SeedSequence(int(draw), spawn_key=(0x7275,)))
    values = {n: float(rng.uniform(lo, hi)) for n, (lo, hi) in DRAW_RANGES.items()}
    tilt = math.radians(MAX_TILT_DEG) * float(rng.uniform(0.0, 1.0))
    azimuth = 2.0 * math.pi * float(rng.uniform(0.0, 1.0))
    length = float(rng.uniform(*NORMAL_LENGTH))
    values.update(plane_a=length * math.sin(tilt) * math.cos(azimuth),
                  plane_b=length * math.sin(tilt) * math.sin(azimuth), plane_c=length * math.cos(tilt))
    return {n: round(values[n], 4) for n in NAMES}
