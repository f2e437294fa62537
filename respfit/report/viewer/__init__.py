"""``index.html`` of a fit's report folder: the summary, the plots and an interactive 3D view.

The page works offline from the folder (opened as ``file://``): every script is a
classic script beside it, no module, no network. :func:`write_index` writes

- ``index.html``: the summary text, Dice and HD95 of the export (or how to get them),
  the plots (convergence, per state error maps and Pareto front), and the 3D view;
- ``view-data.js``: ``window.RESPFIT_VIEW``, the view's data (:func:`view_data`);
- ``viewer.js``: the view (drag to rotate, wheel to zoom; organs on and off, a state,
  play the breathing cycle, colour by organ, fitted error or no-motion error);
- ``vendor/three.min.js`` with ``vendor/three-LICENSE.txt``: three.js (MIT), the part
  the view uses, vendored in this package (``vendor/README.md`` says how it is built).

The view data: per organ its faces, the reference vertices and per fitted state the
fitted vertices and per-vertex errors (mm, fitted and no motion; NaN left out by the
field-of-view rule), all world LPS mm as little-endian float32 / uint32 in base64;
the states' cycle fractions (:mod:`respfit.export.motion`), between which the view
interpolates linearly; ``vmax``, the error shown red.
"""

from __future__ import annotations

import base64
import html
import json
import os
import shutil
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).parent
#: The files copied beside index.html.
FILES = ("viewer.js", "vendor/three.min.js", "vendor/three-LICENSE.txt")
CYCLE_SECONDS = 4.0


def _b64(array: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()).decode()


def view_data(*, organs, reference: str, surfaces: dict, states: list, vmax: float) -> dict:
    """The view's data. ``surfaces``: organ -> reference :class:`respfit.geometry.Surface`;
    ``states``: ``[(name, t, {organ: (vertices (n, 3), error (n,), no_motion_error (n,))})]``
    in cycle order (``t`` in (0, 1))."""
    from ...export.gltf import srgb_to_linear
    from ...organs import organ as row

    out_organs = []
    for organ in organs:
        s = surfaces[organ]
        out_organs.append({
            "name": organ,
            "colour": [float(v) for v in srgb_to_linear(np.asarray([row(organ).colour]))[0]],
            "faces": _b64(s.faces, np.uint32), "rest": _b64(s.vertices, np.float32),
            "states": [{"positions": _b64(per[organ][0], np.float32), "error": _b64(per[organ][1], np.float32),
                        "no_motion_error": _b64(per[organ][2], np.float32)} for _, _, per in states]})
    return {"reference": reference, "states": [{"name": n, "t": float(t)} for n, t, _ in states],
            "organs": out_organs, "vmax": float(vmax), "cycle_seconds": CYCLE_SECONDS, "frame": "world LPS mm"}


_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1100px; }}
pre {{ background: #f6f6f6; padding: 0.8em; overflow-x: auto; font-size: 12px; }}
#view {{ width: 100%; height: 520px; border: 1px solid #ccc; position: relative; }}
#view-message {{ padding: 1em; color: #a00; }}
.controls {{ margin: 0.5em 0; display: flex; gap: 1.2em; align-items: center; flex-wrap: wrap; }}
#view-status {{ color: #555; font-size: 13px; }}
figure {{ margin: 1em 0; }} figure img {{ max-width: 100%; }}
</style>
</head>
<body>
<h1>{title}</h1>
<h2>3D view</h2>
<div class="controls">
<span id="view-organs"></span>
<label>state <select id="view-state"></select></label>
<button id="view-play" type="button">play</button>
<label>colour <select id="view-colour">
<option value="organ">organ</option><option value="error">fitted error</option>
<option value="no_motion">no-motion error</option></select></label>
<span id="view-status"></span>
</div>
<div id="view"><div id="view-message" hidden></div></div>
<p>Drag to rotate, wheel to zoom, right-drag to pan. Error colours: blue 0 mm to red {vmax:.1f} mm
(distance of each vertex to the segmented surface; grey: left out, beyond the image's border).
Seen from the front of the patient (anterior), superior up.</p>
{overlap}
<h2>Summary</h2>
<pre>{summary}</pre>
{figures}
<script src="{assets}vendor/three.min.js"></script>
<script src="view-data.js"></script>
<script src="{assets}viewer.js"></script>
</body>
</html>
"""


def write_assets(folder: str | os.PathLike) -> list[Path]:
    """Copy the view's script and the vendored three.js (with its licence) into
    ``folder``; returns the files written."""
    folder = Path(folder)
    written = []
    for name in FILES:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ASSETS / name, folder / name)
        written.append(folder / name)
    return written


def write_index(folder: str | os.PathLike, *, title: str, summary: str, figures, view: dict | None,
                overlap: str = "", assets: str | None = None) -> list[Path]:
    """Write index.html and the view's files into ``folder``; ``figures``: ``[(caption,
    path relative to folder)]``; ``view``: :func:`view_data` (None: no 3D view);
    ``overlap``: the Dice / HD95 text (or how to get it; empty: no such section);
    ``assets``: the relative folder that already holds :func:`write_assets`' files
    (e.g. ``"../"``, several pages sharing one copy; None: copied into ``folder``).
    Returns the files written."""
    from ..._io import atomic_write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = write_assets(folder) if assets is None else []
    data = json.dumps(view, separators=(",", ":"), allow_nan=False) if view is not None else "null"
    atomic_write_text(folder / "view-data.js", f"window.RESPFIT_VIEW = {data};\n")
    written.append(folder / "view-data.js")
    figs = "\n".join(f'<figure><img src="{html.escape(p)}" alt="{html.escape(c)}"><figcaption>{html.escape(c)}'
                     f"</figcaption></figure>" for c, p in figures)
    page = _PAGE.format(title=html.escape(title), summary=html.escape(summary),
                        figures=f"<h2>Plots</h2>\n{figs}" if figs else "",
                        overlap=f"<h2>Accuracy of the warped labels</h2>\n<pre>{html.escape(overlap)}</pre>"
                        if overlap else "", vmax=(view or {}).get("vmax", 0.0), assets=html.escape(assets or ""))
    atomic_write_text(folder / "index.html", page)
    written.append(folder / "index.html")
    return written


def write_report_index(folder: str | os.PathLike, out_dir: str | os.PathLike, *, result: dict, result_path,
                       patient, maps: dict, written, summary: str) -> list[Path]:
    """index.html of ``respfit show``'s folder (being built in ``folder``, to become
    ``out_dir``): ``maps`` is show's ``{state: (before, after)}`` error maps of each
    state's best run, ``written`` the files show wrote so far. The Dice and HD95 come
    from the fit's export summary where :func:`respfit.export.summary.find_summary`
    finds it. Returns the files written, under ``out_dir``."""
    from ...export.summary import find_summary, overlap_lines

    folder, out_dir = Path(folder), Path(out_dir)
    organs = list(result["objectives"])
    order = list(patient.states)
    states = []
    for state in sorted(maps, key=order.index):
        before, after = maps[state]
        states.append((state, order.index(state) / len(order),
                       {o: (after[o][0].vertices, after[o][1], before[o][1]) for o in organs}))
    vmax = max((float(np.nanmax(d, initial=0.0)) for _, _, per in states for o in organs for d in per[o][1:]),
               default=0.0)
    first_maps = next(iter(maps.values()))[0]
    view = view_data(organs=organs, reference=patient.reference, surfaces={o: first_maps[o][0] for o in organs},
                     states=states, vmax=vmax)
    export, note = find_summary(result_path)
    overlap = note if export is None else note + "\n" + "\n".join(overlap_lines(export))
    figures = [(p.relative_to(out_dir).as_posix().replace("/", ": ").removesuffix(".png"), p.relative_to(out_dir).as_posix())
               for p in written if p.suffix == ".png"]
    files = write_index(folder, title=f"respfit fit: {Path(result_path).name}", summary=summary, figures=figures,
                        view=view, overlap=overlap)
    return [out_dir / p.relative_to(folder) for p in files]
