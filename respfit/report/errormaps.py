"""Error maps: per-vertex distances to the target on a surface, as meshes and pictures.

An error map is a surface whose vertices carry their distance to the target (mm).
:func:`write_error_map` writes it as a binary PLY (world mm): a float64 scalar
property ``distance_mm`` (repeated as ``quality``, the scalar MeshLab reads) and
vertex colours from blue (no error) through cyan, green and yellow to red (the map's
maximum), as in the source's figure 7. Vertices left out of the comparison (beyond
the target image's border: the field-of-view rule, :mod:`respfit.field_of_view`)
carry NaN and are grey. MeshLab and ParaView show the colours, 3D Slicer and
ParaView the scalar.

:func:`render_error_maps` draws several maps as one PNG (matplotlib, no screen): a
grid of panels (e.g. rows "before" and "after", one column per organ) on one colour
scale with a colour bar in mm, each face coloured by the mean error of its three
vertices, seen from the front of the patient (anterior, patient's left on the right).
"""

from __future__ import annotations

import io
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from .._io import atomic_write_bytes
from ..errors import InputError
from ..geometry import Surface

#: Camera of the rendered maps (degrees): from anterior (-y in LPS), slightly above
#: and to the patient's right, so the dome and the liver's front are both visible.
VIEW_ELEVATION = 15.0
VIEW_AZIMUTH = -75.0


def error_colours(distances: np.ndarray, vmax: float) -> np.ndarray:
    """(n,) distances (mm) -> (n, 3) uint8 RGB: hue 240 deg (blue) at 0 to 0 deg (red)
    at ``vmax`` and above, full saturation and value; NaN (left out) grey."""
    d = np.asarray(distances, dtype=np.float64)
    left_out = np.isnan(d)
    d = np.where(left_out, 0.0, d)
    t = np.clip(d / vmax, 0.0, 1.0) if vmax > 0 else np.zeros(len(d))
    hue = (1.0 - t) * 4.0  # sextants: 4 = blue, 3 = cyan, 2 = green, 1 = yellow, 0 = red
    i = np.floor(hue).astype(int)
    f = hue - i
    rgb = np.empty((len(t), 3))
    # standard HSV -> RGB with s = v = 1, only sextants 0..4 occur
    table = {0: (1, f, 0), 1: (1 - f, 1, 0), 2: (0, 1, f), 3: (0, 1 - f, 1), 4: (0, 0, 1)}
    for k, (r, g, b) in table.items():
        sel = i == k
        for c, val in enumerate((r, g, b)):
            rgb[sel, c] = val[sel] if isinstance(val, np.ndarray) else val
    rgb[left_out] = 0.5
    return np.round(rgb * 255).astype(np.uint8)


def error_colormap():
    """The colours of :func:`error_colours` as a matplotlib colormap over [0, 1]."""
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(error_colours(np.linspace(0.0, 1.0, 256), 1.0) / 255.0, name="respfit-error")
    return cmap.with_extremes(bad=(0.5, 0.5, 0.5, 1.0))  # NaN: left out by the field-of-view rule


def write_error_map(path: str | os.PathLike, surface: Surface, distances: np.ndarray, *,
                    vmax: float | None = None) -> None:
    """Write ``surface`` with per-vertex ``distances`` (mm) as scalar and colours.

    ``vmax`` (mm) is the distance shown red (default: the largest distance), so that
    several maps can share one scale.
    """
    from ..patient import write_surface

    d = np.asarray(distances, dtype=np.float64)
    vmax = float(np.nanmax(d, initial=0.0)) if vmax is None else float(vmax)
    rgb = error_colours(d, vmax)
    with tempfile.TemporaryDirectory(prefix="respfit-map-") as tmp:
        tmp_file = os.path.join(tmp, "map.ply")
        write_surface(tmp_file, surface, point_data={
            "distance_mm": d, "quality": d,  # MeshLab reads "quality" as the vertex scalar
            "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]})
        with open(tmp_file, "rb") as handle:
            atomic_write_bytes(path, handle.read())


@dataclass(frozen=True)
class MapPanel:
    """One panel of a rendered error map: ``surface`` (world mm), its per-vertex
    ``distances`` ``(n,)`` mm, and the ``title`` above it."""

    surface: Surface
    distances: np.ndarray
    title: str = ""


def shared_vmax(maps) -> float:
    """The largest distance (mm) over an iterable of ``(surface, distances)`` pairs
    or :class:`MapPanel`: the red end of one shared colour scale."""
    out = 0.0
    for m in maps:
        d = m.distances if isinstance(m, MapPanel) else m[1]
        if len(d):
            out = max(out, float(np.nanmax(d, initial=0.0)))
    return out


def _face_shading(vertices: np.ndarray, faces: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """(m,) brightness in [0.55, 1]: Lambert shading of each face under a light at the
    camera (either side of a face lit alike, so open sheets read too)."""
    t = vertices[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    norm = np.linalg.norm(n, axis=1)
    norm[norm == 0] = 1.0
    return 0.55 + 0.45 * np.abs(n @ eye) / norm


def render_error_maps(path: str | os.PathLike, panels, *, vmax: float | None = None, ncols: int | None = None,
                      title: str = "", dpi: int = 110) -> float:
    """Render ``panels`` (a sequence of :class:`MapPanel`, filled row by row into
    ``ncols`` columns; a ``None`` entry leaves its cell empty) as one PNG at ``path``.

    All panels share one colour scale, blue 0 mm to red ``vmax`` mm (default: the
    largest distance of the panels), shown by one colour bar; the panels of a column
    share one box (world mm), so sizes compare within a column. Returns the ``vmax`` used.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    panels = list(panels)
    real = [p for p in panels if p is not None]
    if not real:
        raise InputError(f"render_error_maps {path}: no panels to draw")
    for p in real:
        if len(p.distances) != len(p.surface.vertices):
            raise InputError(f"render_error_maps {path}: panel {p.title!r} has {len(p.distances)} distances "
                             f"for {len(p.surface.vertices)} vertices")
    vmax = shared_vmax(real) if vmax is None else float(vmax)
    ncols = ncols or len(panels)
    nrows = -(-len(panels) // ncols)
    cmap = error_colormap()
    norm = Normalize(0.0, vmax if vmax > 0 else 1.0)
    el, az = np.radians(VIEW_ELEVATION), np.radians(VIEW_AZIMUTH)
    eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    # one box per column, so an organ's "before" and "after" are drawn at one scale
    limits = {}
    for k, p in enumerate(panels):
        if p is not None:
            lo, hi = p.surface.vertices.min(axis=0), p.surface.vertices.max(axis=0)
            if k % ncols in limits:
                lo, hi = np.minimum(lo, limits[k % ncols][0]), np.maximum(hi, limits[k % ncols][1])
            limits[k % ncols] = (lo, hi)
    fig = plt.figure(figsize=(3.6 * ncols + 0.9, 3.4 * nrows + (0.4 if title else 0.0)))
    for k, p in enumerate(panels):
        if p is None:
            continue
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        v, f = p.surface.vertices, p.surface.faces
        d = np.asarray(p.distances, dtype=np.float64)
        rgba = cmap(norm(d[f].mean(axis=1)))
        rgba[:, :3] *= _face_shading(v, f, eye)[:, None]
        # edges in the face colour hide the seams between faces
        ax.add_collection3d(Poly3DCollection(v[f], facecolors=rgba, edgecolors=rgba, linewidths=0.2))
        lo, hi = limits[k % ncols]
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-6)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=VIEW_ELEVATION, azim=VIEW_AZIMUTH)
        ax.set_axis_off()
        ax.set_title(p.title, fontsize=10)
    fig.subplots_adjust(left=0.0, right=0.86, bottom=0.02, top=0.9 if title else 0.95, wspace=0.0, hspace=0.08)
    cax = fig.add_axes((0.89, 0.15, 0.025, 0.7))
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), cax=cax)
    bar.set_label("distance to target (mm)")
    if title:
        fig.suptitle(title, fontsize=11)
    save_figure(fig, path, dpi=dpi)
    return vmax


def save_figure(fig, path: str | os.PathLike, *, dpi: int = 110) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def run_error_maps(run: dict, *, bundle: str | os.PathLike | None = None, source: str = "run") -> tuple[dict, dict]:
    """The error maps of one RUN record (respfit-fit/2), before and after the fit.

    The problem is rebuilt from the run's own ``problem`` spec (its bundle, model
    settings, ranges and metric rule), so the maps show the model the run fitted;
    ``bundle`` replaces the spec's bundle path (a moved bundle; its manifest must still
    be the recorded one); ``source`` names the run in errors. Returns ``(before,
    after)``, each ``{organ: (Surface, distances (n,) mm)}``: before with no motion,
    after at the run's ``best_vector``.
    """
    from ..problem import ProblemSpec, build_problem

    spec = dict(run["problem"])
    if bundle is not None:
        spec["bundle"] = str(bundle)
    problem = build_problem(ProblemSpec.from_dict(spec, source=source))
    try:
        return problem.error_surfaces(None), problem.error_surfaces(np.asarray(run["best_vector"], dtype=np.float64))
    finally:
        close = getattr(problem, "close", None)
        if close is not None:
            close()


def before_after_panels(before: dict, after: dict, organs, run: dict) -> list[MapPanel]:
    """Panels for :func:`render_error_maps` with ``ncols=len(organs)``: the first row
    before (no motion), the second after the fit, one column per organ. Each title
    holds the organ and the E_RMS the run record reports (``run``: its ``identity``
    and ``best`` errors; the area-weighted RMS of the summary, not a plain mean over
    vertices), so figure and summary agree; the colours are the vertex distances."""
    panels = []
    for label, maps, errors in (("no motion", before, run["identity"]), ("fitted", after, run["best"])):
        for organ in organs:
            surface, d = maps[organ]
            panels.append(MapPanel(surface, np.asarray(d, dtype=np.float64),
                                   f"{organ}, {label}\nE_RMS {errors[organ]['rms_mm']:.2f} mm"))
    return panels
