"""The breathing as a ParaView time series: ``breathing.pvd`` and its ``.vtu`` pieces.

One time step per frame (the fitted states, or the frames of ``--frames``), at its
cycle fraction ``t`` in [0, 1); per step four pieces (meshio writes each as a VTK XML
unstructured grid, zlib-compressed): ``<organ>_surface`` (the prepared surface,
triangles) and ``<organ>_tetra`` (the tetrahedra), moved to the frame, with point
data ``displacement_mm`` (3-vector, from the reference, world LPS mm) and on the
surfaces ``error_mm`` (distance to the state's segmented surface; NaN where the
field-of-view rule leaves it out, and between fitted states). ParaView opens the
``.pvd``: the pieces are its ``part`` numbers, the steps its time.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np


def write_pvd(folder: str | os.PathLike, motion, frames, *, name: str = "breathing") -> list[Path]:
    """Write ``folder/<name>.pvd`` and ``folder/<name>/*.vtu``. ``frames``: a list of
    ``(label, t, weights (n_states,), error organ -> (n,) mm or None)``. Returns the
    files written."""
    import meshio

    folder = Path(folder)
    pieces = folder / name
    pieces.mkdir(parents=True, exist_ok=True)
    written = []
    datasets = []
    for label, t, weights, errors in frames:
        nodes = motion.nodes_at(weights)
        vertices = motion.vertices_at(weights)
        part = 0
        for organ in motion.organs:
            surface = motion.surfaces[organ]
            n = len(surface.vertices)
            error = errors[organ] if errors is not None else np.full(n, np.nan)
            for kind, points, rest, cells in (
                    ("surface", vertices[organ], surface.vertices, [("triangle", surface.faces.astype(np.int64))]),
                    ("tetra", nodes[organ], motion.rest_nodes[organ], [("tetra", motion.tets[organ])])):
                data = {"displacement_mm": np.asarray(points - rest, dtype=np.float64)}
                if kind == "surface":
                    data["error_mm"] = np.asarray(error, dtype=np.float64)
                file = pieces / f"{label}_{organ}_{kind}.vtu"
                meshio.write_points_cells(str(file), np.asarray(points, dtype=np.float64), cells, point_data=data,
                                          file_format="vtu", binary=True, compression="zlib")
                written.append(file)
                datasets.append(f'    <DataSet timestep="{t:.6f}" group="" part="{part}" name={quoteattr(f"{organ}_{kind}")} '
                                f'file={quoteattr(f"{name}/{file.name}")}/>')
                part += 1
    pvd = folder / f"{name}.pvd"
    pvd.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
                   "  <Collection>\n" + "\n".join(datasets) + "\n  </Collection>\n</VTKFile>\n", encoding="utf-8")
    return [pvd, *written]
