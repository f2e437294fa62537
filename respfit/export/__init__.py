"""A fit's motion, out: displacement fields, animated meshes, a ParaView series.

:func:`export` (``respfit export FIT.json``) writes, per fitted state, the forward and
backward displacement fields on the reference CT grid (NIfTI vector images, world
LPS mm, read by SimpleITK, 3D Slicer, elastix, plastimatch) with the model's mask;
``breathing.glb`` (glTF 2.0, one morph target per state and a looping animation);
``breathing.pvd`` (ParaView); and ``export.json``: the inversion error of the backward
field, how well the forward field reproduces the simulated surfaces, and Dice and
HD95 of the reference labels warped into each state beside no motion.

Modules: :mod:`.motion` (the fit's states in cycle order, frames), :mod:`.raster`
(tetrahedra onto voxels), :mod:`.fields` (forward, backward, extension, inversion
error), :mod:`.nifti` (streaming NIfTI writer), :mod:`.overlap` (labels, warping,
Dice, HD95), :mod:`.gltf`, :mod:`.paraview`, :mod:`.pipeline`. The formats, frames and
sign conventions: docs/export.md.
"""

from __future__ import annotations

from .pipeline import SUMMARY, ExportOptions, export, load_summary

__all__ = ["ExportOptions", "SUMMARY", "export", "load_summary"]
