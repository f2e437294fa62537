"""Phantom anatomy: implicit shapes of the organs at inhale, in a patient-local frame.

Frame: millimetres, axes as world LPS (+x patient left, +y posterior, +z superior),
origin at the centre of the lower rib cage at the mean height of the diaphragm's rim.
The world position of this origin is a per-case "table position" (see
:mod:`respfit.phantom.cases`). Every function here takes coordinates as three 1-D
``float32`` arrays ``x, y, z`` (local mm) and returns ``float32`` or ``bool``
arrays of the same length; everything is vectorised and evaluated only on the points
a caller passes (the voxeliser passes only points inside the organ's bounding box).

Shapes (all at inhale, the reference state):

- **Rib-cage footprint**: the elliptic cylinder ``rho(x, y) = 1`` with
  ``rho^2 = (x/ax)^2 + (y/ay)^2``; the diaphragm's rim sits on it.
- **Diaphragm**: mid-surface ``F = 0`` with
  ``F = rho^2 + ((z - zb)/H)^2 - 1`` over ``z >= zb``: a dome whose height ``H(x)``
  has two humps (right dome higher than the left, a saddle under the heart) and whose
  rim height ``zb(y) = -tilt * y/ay`` is low at the back and high at the front. The
  sheet is ``|F / |grad F|| <= thickness/2`` (first-order signed distance), so it is
  ``thickness`` mm thick everywhere, vertical near the rim where it lines the ribs
  (on grids too coarse for that, at least two voxels thick: :func:`diaphragm_inside`).
- **Liver**: smooth union of a right-lobe ellipsoid and a thinner left-lobe ellipsoid,
  cut by the underside of the diaphragm (its dome lies ``gap`` mm under the sheet),
  by the body wall (``rho <= liver_rho_max``), by an oblique inferior plane, and
  hollowed around the spine.
- **Ribs**: per side, tubes of radius ``rib_radius`` around curves
  ``(s Rx sin t, Ry cos t, z_head - drop t/pi)``, ``t`` from ``rib_t0`` (beside the
  spine) to the rib's own end angle; ``t = 0`` is posterior, ``t = pi`` anterior. All
  ribs of one case are parallel, so they never touch: each is its own component.
- **Lung bases**: above the sheet, inside the rib cage, below ``apex + lung_height``,
  split left/right by the mediastinum.
- **Spleen, stomach**: ellipsoids under the left dome (written only with the
  TotalSegmentator label map, which has classes for them).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

F32 = np.float32

#: Internal part codes of the label volume before a label map is applied.
CODE_LIVER = 1
CODE_DIAPHRAGM = 2
CODE_LUNG_RIGHT = 3
CODE_LUNG_LEFT = 4
CODE_SPLEEN = 5
CODE_STOMACH = 6
#: Rib codes: CODE_RIB0 + i for rib i of :func:`rib_table`.
CODE_RIB0 = 10

#: Rib numbers modelled (the lower ribs, 7 to 12), top to bottom.
RIB_NUMBERS = (7, 8, 9, 10, 11, 12)


@dataclass(frozen=True)
class Anatomy:
    """Shape parameters of one phantom patient (local frame, mm; angles in degrees)."""

    # Rib-cage footprint and diaphragm dome.
    ax: float
    ay: float
    rim_tilt: float          # zb = -rim_tilt * y / ay: rim high at the front, low at the back
    dome_base: float         # H = dome_base + right * bump(x - x_right) + left * bump(x - x_left)
    dome_right: float
    dome_left: float
    dome_x_right: float
    dome_x_left: float
    dome_sigma: float
    thickness: float = 5.0
    gap: float = 0.5         # liver (and other abdominal organs) under the sheet's underside
    # Liver: two lobes (centre x, y, z and semi-axes a, b, c), smooth union radius.
    liver_right: tuple[float, float, float, float, float, float] = (-65.0, 8.0, -25.0, 78.0, 88.0, 85.0)
    liver_left: tuple[float, float, float, float, float, float] = (15.0, -30.0, -5.0, 75.0, 50.0, 36.0)
    liver_blend: float = 25.0
    liver_rho_max: float = 0.94
    # Inferior plane z >= z0 + sx * x + sy * y (higher to the left and in front).
    liver_inferior: tuple[float, float, float] = (-80.0, 0.45, -0.35)
    # Spine: a vertical cylinder (centre y, radius) that the liver wraps around.
    spine_y: float = 78.0
    spine_radius: float = 26.0
    # Ribs.
    rib_radius: float = 5.0
    rib_drop: float = 90.0
    rib_head_lowest: float = -15.0
    rib_spacing: float = 24.0
    rib_t0: float = 12.0
    rib_t_end: tuple[float, ...] = (160.0, 150.0, 135.0, 120.0, 100.0, 75.0)
    rib_clearance: float = 1.5
    # Lungs.
    lung_height: float = 40.0
    mediastinum_x: float = 10.0
    mediastinum_half_width: float = 30.0
    # Abdomen (TotalSegmentator only).
    spleen: tuple[float, float, float, float, float, float] = (100.0, 50.0, -20.0, 28.0, 45.0, 50.0)
    stomach: tuple[float, float, float, float, float, float] = (68.0, -15.0, -38.0, 40.0, 38.0, 55.0)

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    # ---- derived geometry -------------------------------------------------------------
    @property
    def rib_rx(self) -> float:
        """Semi-axis (x) of the ribs' centre curves: inner surface just outside rho = 1.04."""
        return 1.04 * self.ax + self.rib_radius + self.rib_clearance

    @property
    def rib_ry(self) -> float:
        return 1.04 * self.ay + self.rib_radius + self.rib_clearance

    def rib_heads(self) -> np.ndarray:
        """(6,) head heights (z at t = 0) of ribs 7..12, mm."""
        n = len(RIB_NUMBERS)
        return self.rib_head_lowest + self.rib_spacing * np.arange(n - 1, -1, -1, dtype=np.float64)


def rib_table(anat: Anatomy) -> list[dict]:
    """One entry per rib: side (+1 left, -1 right), number, head z, end angle (rad)."""
    out = []
    heads = anat.rib_heads()
    for side_name, side in (("left", 1.0), ("right", -1.0)):
        for j, number in enumerate(RIB_NUMBERS):
            out.append({"side": side_name, "s": side, "number": number, "z_head": float(heads[j]),
                        "t_end": float(np.radians(anat.rib_t_end[j]))})
    return out


# ---- shared helpers ------------------------------------------------------------------

def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two signed distances (blend radius k mm)."""
    h = np.clip(F32(0.5) + F32(0.5 / k) * (b - a), F32(0.0), F32(1.0))
    return b + (a - b) * h - F32(k) * h * (F32(1.0) - h)


def ellipsoid_sdf(x, y, z, e) -> np.ndarray:
    """Approximate signed distance (mm, negative inside) to the axis-aligned ellipsoid
    ``e = (cx, cy, cz, a, b, c)``: ``k0 (k0 - 1) / k1`` with ``k0 = |p/r|``,
    ``k1 = |p/r^2|`` (exact on the surface, first order near it)."""
    cx, cy, cz, a, b, c = (F32(v) for v in e)
    px, py, pz = (x - cx) / a, (y - cy) / b, (z - cz) / c
    k0 = np.sqrt(px * px + py * py + pz * pz)
    qx, qy, qz = px / a, py / b, pz / c
    k1 = np.sqrt(qx * qx + qy * qy + qz * qz) + F32(1e-12)
    return k0 * (k0 - F32(1.0)) / k1


def rho(anat: Anatomy, x, y) -> np.ndarray:
    """Elliptic radius of the rib-cage footprint (1 on the diaphragm's rim)."""
    u = x / F32(anat.ax)
    v = y / F32(anat.ay)
    return np.sqrt(u * u + v * v)


def rim_height(anat: Anatomy, y) -> np.ndarray:
    return F32(-anat.rim_tilt / anat.ay) * y


def dome_height(anat: Anatomy, x):
    """H(x) and dH/dx of the dome (mm above the rim at rho = 0)."""
    s2 = F32(1.0 / anat.dome_sigma**2)
    dr = x - F32(anat.dome_x_right)
    dl = x - F32(anat.dome_x_left)
    er = F32(anat.dome_right) * np.exp(-dr * dr * s2)
    el = F32(anat.dome_left) * np.exp(-dl * dl * s2)
    h = F32(anat.dome_base) + er + el
    dh = F32(-2.0) * s2 * (er * dr + el * dl)
    return h, dh


def diaphragm_distance(anat: Anatomy, x, y, z, *, normal: bool = False):
    """First-order signed distance (mm) to the diaphragm's mid-surface: negative under the
    dome, positive above it. Meaningful for ``z >= zb``; large |d| is only a sign.
    With ``normal``, also the unit normal (nx, ny, nz) of the level set."""
    h, dh = dome_height(anat, x)
    zb = rim_height(anat, y)
    u = (z - zb) / h
    ax2 = F32(1.0 / anat.ax**2)
    ay2 = F32(1.0 / anat.ay**2)
    f = x * x * ax2 + y * y * ay2 + u * u - F32(1.0)
    gx = F32(2.0) * x * ax2 - F32(2.0) * u * u * dh / h
    gy = F32(2.0) * y * ay2 + F32(2.0) * u * F32(anat.rim_tilt / anat.ay) / h
    gz = F32(2.0) * u / h
    g = np.sqrt(gx * gx + gy * gy + gz * gz) + F32(1e-9)
    if normal:
        return f / g, (gx / g, gy / g, gz / g)
    return f / g


def dome_surface_z(anat: Anatomy, x, y) -> np.ndarray:
    """Height of the diaphragm's mid-surface above (x, y) (float64; NaN outside rho < 1)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r2 = (x / anat.ax) ** 2 + (y / anat.ay) ** 2
    s2 = 1.0 / anat.dome_sigma**2
    h = anat.dome_base + anat.dome_right * np.exp(-((x - anat.dome_x_right) ** 2) * s2) \
        + anat.dome_left * np.exp(-((x - anat.dome_x_left) ** 2) * s2)
    with np.errstate(invalid="ignore"):
        return -anat.rim_tilt * y / anat.ay + h * np.sqrt(1.0 - r2)


def _under_dome(anat: Anatomy, x, y, z) -> np.ndarray:
    """Points under the sheet's underside by at least ``gap`` mm (or below the rim)."""
    d = diaphragm_distance(anat, x, y, z)
    return (d < F32(-(anat.thickness / 2 + anat.gap))) | (z < rim_height(anat, y))


# ---- organs --------------------------------------------------------------------------

def diaphragm_inside(anat: Anatomy, x, y, z, spacing=None, warp=None) -> np.ndarray:
    """The sheet ``|d| <= half`` with ``half = max(thickness/2, 1.02 sum_i |n . E_i|)``.

    ``E_i`` are the edges of the grid's voxel (``spacing`` = (sx, sy, sz) mm) carried
    back to the inhale frame. So the sheet is never thinner than twice a standard
    digital plane (Andres), which is 6-connected: on a coarse grid (5 mm slices for a
    5 mm sheet), or where the motion shears the sheet, the voxelised sheet stays one
    connected piece at least two voxels thick along its normal, as a segmentation
    labels the partial-volume voxels (and as anti-aliased marching cubes needs it),
    instead of breaking into islands. On the full-size grids of A, C, D, E the sheet
    keeps its own 5 mm thickness (A: 5.1 mm where horizontal); case B's 5 mm slices
    make it two slices (about 10 mm) thick.

    ``warp`` = (avx, avy, avz, gx, gy, gz): the state's displacement direction a*v (mm)
    and grad w at the points, for the inverse Jacobian
    ``J^-1 = I - (a v)(grad w)^T / (1 + a v . grad w)`` of the motion (Sherman-Morrison).
    """
    if spacing is None:
        d = diaphragm_distance(anat, x, y, z)
        half = F32(anat.thickness / 2)
    else:
        d, (nx, ny, nz) = diaphragm_distance(anat, x, y, z, normal=True)
        sx, sy, sz = (F32(1.02 * v) for v in spacing)
        if warp is None:
            ex, ey, ez = np.abs(nx), np.abs(ny), np.abs(nz)
        else:
            avx, avy, avz, gx, gy, gz = warp
            m = (nx * avx + ny * avy + nz * avz) / (F32(1.0) + avx * gx + avy * gy + avz * gz)
            ex, ey, ez = np.abs(nx - m * gx), np.abs(ny - m * gy), np.abs(nz - m * gz)
        half = np.maximum(F32(anat.thickness / 2), ex * sx + ey * sy + ez * sz)
    return (np.abs(d) <= half) & (z >= rim_height(anat, y))


def liver_inside(anat: Anatomy, x, y, z) -> np.ndarray:
    d = _smin(ellipsoid_sdf(x, y, z, anat.liver_right), ellipsoid_sdf(x, y, z, anat.liver_left), anat.liver_blend)
    z0, sx, sy = anat.liver_inferior
    inside = (d <= 0) & (z >= F32(z0) + F32(sx) * x + F32(sy) * y)
    inside &= rho(anat, x, y) <= F32(anat.liver_rho_max)
    dy = y - F32(anat.spine_y)
    inside &= x * x + dy * dy > F32(anat.spine_radius**2)
    return inside & _under_dome(anat, x, y, z)


def _abdominal_inside(anat: Anatomy, e, x, y, z) -> np.ndarray:
    inside = ellipsoid_sdf(x, y, z, e) <= 0
    inside &= rho(anat, x, y) <= F32(anat.liver_rho_max)
    dy = y - F32(anat.spine_y)
    inside &= x * x + dy * dy > F32(anat.spine_radius**2)
    return inside & _under_dome(anat, x, y, z)


def spleen_inside(anat: Anatomy, x, y, z) -> np.ndarray:
    return _abdominal_inside(anat, anat.spleen, x, y, z)


def stomach_inside(anat: Anatomy, x, y, z) -> np.ndarray:
    return _abdominal_inside(anat, anat.stomach, x, y, z)


@functools.lru_cache(maxsize=64)
def _dome_apex(anat: Anatomy, side: str) -> tuple[float, float, float]:
    sign = -1.0 if side == "right" else 1.0
    xs = np.linspace(0.0, anat.ax * 0.95, 381) * sign
    ys = np.linspace(-anat.ay * 0.95, anat.ay * 0.95, 381)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    zs = dome_surface_z(anat, gx, gy)
    i = np.nanargmax(zs)
    x0, y0 = gx.flat[i], gy.flat[i]
    # Refine on a fine local grid (0.02 mm).
    fx, fy = np.meshgrid(x0 + np.linspace(-1.0, 1.0, 101), y0 + np.linspace(-1.0, 1.0, 101), indexing="ij")
    zf = dome_surface_z(anat, fx, fy)
    j = np.nanargmax(zf)
    return float(fx.flat[j]), float(fy.flat[j]), float(zf.flat[j])


def dome_apex(anat: Anatomy, side: str = "right") -> np.ndarray:
    """(3,) float64 local mm: the highest point of the diaphragm's mid-surface over the
    right (x < 0) or left side."""
    return np.array(_dome_apex(anat, side), dtype=np.float64)


def lung_inside(anat: Anatomy, x, y, z) -> np.ndarray:
    """Internal codes (uint8): CODE_LUNG_RIGHT / CODE_LUNG_LEFT / 0."""
    top = F32(float(dome_apex(anat)[2]) + anat.lung_height)
    d = diaphragm_distance(anat, x, y, z)
    inside = (d > F32(anat.thickness / 2)) & (z >= rim_height(anat, y)) & (z <= top)
    inside &= rho(anat, x, y) <= F32(0.97)
    xm = x - F32(anat.mediastinum_x)
    half = F32(anat.mediastinum_half_width) * (F32(1.0) + F32(0.5) * np.clip(-y / F32(anat.ay), F32(0.0), F32(1.0)))
    inside &= np.abs(xm) > half
    code = np.where(xm < 0, np.uint8(CODE_LUNG_RIGHT), np.uint8(CODE_LUNG_LEFT))
    return np.where(inside, code, np.uint8(0))


def ribs_codes(anat: Anatomy, side: float, x, y, z) -> np.ndarray:
    """Internal codes (uint8) of one side's ribs: CODE_RIB0 + rib index, or 0.

    The nearest point of a rib's curve is found in the horizontal plane (ellipse foot
    point, two Newton steps from the elliptic angle), clamped to the rib's angular
    extent (rounded ends); the curve's gentle descent is neglected in the foot point.
    """
    out = np.zeros(x.shape, dtype=np.uint8)
    rx, ry = F32(anat.rib_rx), F32(anat.rib_ry)
    # Only points near the ribs' ring can be inside a rib: |q - 1| <= d |grad q| with
    # |grad q| <= 1/min(rx, ry) near the ring (a factor 1.5 of margin).
    q = np.sqrt((x / rx) ** 2 + (y / ry) ** 2)
    near = np.flatnonzero(np.abs(q - F32(1.0)) <= F32(1.5 * (anat.rib_radius + 1.0) / min(anat.rib_rx, anat.rib_ry)))
    if near.size == 0:
        return out
    full_out, out = out, np.zeros(near.size, dtype=np.uint8)
    x, y, z = x[near], y[near], z[near]
    qx = F32(side) * x      # mirror the right side onto the left
    t = np.arctan2(qx / rx, y / ry)
    for _ in range(2):
        st, ct = np.sin(t), np.cos(t)
        px, py = rx * st - qx, ry * ct - y
        dpx, dpy = rx * ct, -ry * st
        f = px * dpx + py * dpy
        fp = dpx * dpx + dpy * dpy - (px * rx * st + py * ry * ct)
        t = t - f / np.where(np.abs(fp) > F32(1e-6), fp, F32(1e-6))
    r2 = F32(anat.rib_radius**2)
    t0 = F32(np.radians(anat.rib_t0))
    slope = F32(anat.rib_drop / np.pi)
    for i, rib in enumerate(rib_table(anat)):
        if rib["s"] != side:
            continue
        tc = np.clip(t, t0, F32(rib["t_end"]))
        dx = rx * np.sin(tc) - qx
        dy = ry * np.cos(tc) - y
        dz = F32(rib["z_head"]) - slope * tc - z
        hit = dx * dx + dy * dy + dz * dz <= r2
        out[hit] = CODE_RIB0 + i
    full_out[near] = out
    return full_out


# ---- bounding boxes (local mm, inhale) ------------------------------------------------

Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def _ell_box(e, pad: float = 1.0) -> Box:
    cx, cy, cz, a, b, c = e
    return ((cx - a - pad, cx + a + pad), (cy - b - pad, cy + b + pad), (cz - c - pad, cz + c + pad))


def _intersect(a: Box, b: Box) -> Box:
    return tuple((max(p[0], q[0]), min(p[1], q[1])) for p, q in zip(a, b))


def _union(a: Box, b: Box) -> Box:
    return tuple((min(p[0], q[0]), max(p[1], q[1])) for p, q in zip(a, b))


def organ_boxes(anat: Anatomy) -> dict[str, Box]:
    """Inhale bounding box of each evaluator, local mm, with a 1 mm margin."""
    t = anat.thickness
    apex_z = max(float(dome_apex(anat, "right")[2]), float(dome_apex(anat, "left")[2]))
    zb_lo = -abs(anat.rim_tilt)  # lowest point of the tilted rim
    wall = ((-anat.ax * anat.liver_rho_max - 1, anat.ax * anat.liver_rho_max + 1),
            (-anat.ay * anat.liver_rho_max - 1, anat.ay * anat.liver_rho_max + 1),
            (-1e9, apex_z + 1))
    cage = ((-anat.ax - t - 1, anat.ax + t + 1), (-anat.ay - t - 1, anat.ay + t + 1))
    liver = _intersect(_union(_ell_box(anat.liver_right), _ell_box(anat.liver_left)), wall)
    heads = anat.rib_heads()
    rr = anat.rib_radius + 1
    rib_z = (float(heads.min()) - anat.rib_drop * max(anat.rib_t_end) / 180.0 - rr, float(heads.max()) + rr)
    rib_y = (-anat.rib_ry - rr, anat.rib_ry + rr)
    return {
        "lungs": (cage[0], cage[1], (zb_lo - 1, apex_z + anat.lung_height + 1)),
        "diaphragm": (cage[0], cage[1], (zb_lo - 1, apex_z + t)),
        "stomach": _intersect(_ell_box(anat.stomach), wall),
        "spleen": _intersect(_ell_box(anat.spleen), wall),
        "liver": liver,
        "ribs_left": ((-rr, anat.rib_rx + rr), rib_y, rib_z),
        "ribs_right": ((-anat.rib_rx - rr, rr), rib_y, rib_z),
    }


def evaluate(anat: Anatomy, name: str, x, y, z, spacing=None, warp=None) -> np.ndarray:
    """Internal codes (uint8) of evaluator ``name`` at points x, y, z (local mm, inhale).

    ``spacing`` (sx, sy, sz) mm, the voxel size of the grid being voxelised, and
    ``warp`` keep the diaphragm sheet connected on coarse grids (see
    :func:`diaphragm_inside`)."""
    if name == "diaphragm":
        return np.where(diaphragm_inside(anat, x, y, z, spacing, warp), np.uint8(CODE_DIAPHRAGM), np.uint8(0))
    if name == "liver":
        return np.where(liver_inside(anat, x, y, z), np.uint8(CODE_LIVER), np.uint8(0))
    if name == "stomach":
        return np.where(stomach_inside(anat, x, y, z), np.uint8(CODE_STOMACH), np.uint8(0))
    if name == "spleen":
        return np.where(spleen_inside(anat, x, y, z), np.uint8(CODE_SPLEEN), np.uint8(0))
    if name == "lungs":
        return lung_inside(anat, x, y, z)
    if name == "ribs_left":
        return ribs_codes(anat, 1.0, x, y, z)
    if name == "ribs_right":
        return ribs_codes(anat, -1.0, x, y, z)
    raise KeyError(name)


#: Painting order: later evaluators win where two claim a voxel: the liver over the
#: stomach, the diaphragm over the organs it touches (only where a coarse grid widens
#: the sheet beyond its thickness); the others are disjoint by construction.
PAINT_ORDER = ("lungs", "stomach", "spleen", "liver", "diaphragm", "ribs_left", "ribs_right")
