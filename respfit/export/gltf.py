"""The breathing as an animated glTF 2.0 binary (``breathing.glb``), with pygltflib.

What the file holds (trimesh writes glTF too, but not morph targets or their
animation, hence pygltflib, which writes the format's objects as they are):

- **scene 0, "organs"**: per organ (liver, diaphragm) a mesh of the prepared
  reference surface, smooth vertex normals, in its organ colour
  (the organs table's colour, :mod:`respfit.organs`; a PBR material, both sides lit);
- **scene 1, "error"**: the same meshes coloured per vertex by their distance to the
  segmented surface (``COLOR_0``, blue 0 mm to red at ``error_vmax_mm``; grey where the
  field-of-view rule leaves the surface out), under a white material;
- **one morph target per fitted state** (``mesh.extras.targetNames`` names them, the
  convention Blender and three.js read): the displacement of every vertex to the
  state (``POSITION``), the change of its normal, and in scene 1 the change of its
  colour to that state's error colours (``COLOR_0``; viewers that do not morph colours
  keep the first colours);
- **animation "breathing"**: the morph weights over one cycle of
  :data:`CYCLE_SECONDS`, keyframes at the states in cycle order (or at the frames of
  ``--frames``, :mod:`respfit.export.motion`), linear between them, back to the
  reference at the end, so a looping player breathes without a jump.

Coordinates: vertices are stored in world LPS millimetres, as every other respfit
file; each scene's root node carries the matrix that turns them into glTF's frame
(metres, +Y up, +Z the front): glTF ``(X, Y, Z) = 0.001 * (x, z, -y)`` LPS, i.e. X to
the patient's left, Y superior, Z anterior.
"""

from __future__ import annotations

import os

import numpy as np

#: Length of one breathing cycle in the animation, seconds.
CYCLE_SECONDS = 4.0
#: LPS mm -> glTF metres, +Y up (column-major, as glTF stores a node's matrix).
LPS_TO_GLTF = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]]) \
    @ np.diag([0.001, 0.001, 0.001, 1.0])


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """(n, 3) sRGB in [0, 1] -> linear RGB (glTF's ``COLOR_0`` is linear)."""
    c = np.asarray(rgb, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals, dtype=np.float64)


class _Blob:
    """The binary buffer and its views and accessors."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.data = bytearray()

    def add(self, array: np.ndarray, kind: str, *, target=None, minmax: bool = False) -> int:
        import pygltflib as g

        array = np.ascontiguousarray(array)
        component = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint16): g.UNSIGNED_SHORT,
                     np.dtype(np.uint32): g.UNSIGNED_INT}[array.dtype]
        while len(self.data) % 4:
            self.data.append(0)
        offset = len(self.data)
        self.data.extend(array.tobytes())
        self.gltf.bufferViews.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=array.nbytes, target=target))
        count = array.shape[0] if kind != "SCALAR" or array.ndim == 1 else array.size
        accessor = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=int(count),
                              type=kind)
        if minmax:
            flat = array.reshape(int(count), -1)
            accessor.min = [float(v) for v in flat.min(axis=0)]
            accessor.max = [float(v) for v in flat.max(axis=0)]
        self.gltf.accessors.append(accessor)
        return len(self.gltf.accessors) - 1


def write_glb(path: str | os.PathLike, motion, keyframes: np.ndarray, weights: np.ndarray, *, error_colours,
              vmax: float) -> None:
    """Write ``breathing.glb`` for a :class:`respfit.export.motion.FittedMotion`.

    keyframes : (K,) cycle fractions in [0, 1], increasing, ending at 1.
    weights : (K, n_states) morph weights at the keyframes.
    error_colours : organ -> list of (n, 3) uint8 sRGB per state (cycle order), and
    ``"reference"`` -> organ -> (n, 3) uint8, the colours of the base mesh.
    vmax : the error (mm) shown red, recorded in the asset's extras.
    """
    import pygltflib as g

    from .._io import atomic_write_bytes
    from ..organs import organ as row

    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="respfit"), scene=0)
    blob = _Blob(gltf)
    names = [s.state for s in motion.states]
    gltf.materials.append(g.Material(name="error colours", doubleSided=True, pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=0.7)))
    for organ in motion.organs:
        rgb = [float(v) for v in srgb_to_linear(np.asarray([row(organ).colour]))[0]]
        gltf.materials.append(g.Material(name=organ, doubleSided=True, pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[*rgb, 1.0], metallicFactor=0.0, roughnessFactor=0.6)))
    organ_nodes, error_nodes = [], []
    for m_index, organ in enumerate(motion.organs, start=1):
        surface = motion.surfaces[organ]
        base = surface.vertices
        faces = surface.faces
        index_type = np.uint16 if len(base) < 65535 else np.uint32
        indices = blob.add(faces.astype(index_type).ravel(), "SCALAR", target=g.ELEMENT_ARRAY_BUFFER)
        position = blob.add(base.astype(np.float32), "VEC3", target=g.ARRAY_BUFFER, minmax=True)
        n0 = _normals(base, faces)
        normal = blob.add(n0.astype(np.float32), "VEC3", target=g.ARRAY_BUFFER)
        c0 = srgb_to_linear(error_colours["reference"][organ] / 255.0)
        colour = blob.add(c0.astype(np.float32), "VEC3", target=g.ARRAY_BUFFER)
        shape_targets, error_targets = [], []
        for k, s in enumerate(motion.states):
            dp = blob.add((s.vertices[organ] - base).astype(np.float32), "VEC3", target=g.ARRAY_BUFFER, minmax=True)
            dn = blob.add((_normals(s.vertices[organ], faces) - n0).astype(np.float32), "VEC3",
                          target=g.ARRAY_BUFFER)
            dc = blob.add((srgb_to_linear(error_colours[organ][k] / 255.0) - c0).astype(np.float32), "VEC3",
                          target=g.ARRAY_BUFFER)
            shape_targets.append(g.Attributes(POSITION=dp, NORMAL=dn))
            error_targets.append(g.Attributes(POSITION=dp, NORMAL=dn, COLOR_0=dc))
        zero = [0.0] * len(names)
        gltf.meshes.append(g.Mesh(name=organ, weights=zero, extras={"targetNames": names}, primitives=[g.Primitive(
            attributes=g.Attributes(POSITION=position, NORMAL=normal), indices=indices, material=m_index,
            targets=shape_targets)]))
        gltf.nodes.append(g.Node(name=organ, mesh=len(gltf.meshes) - 1))
        organ_nodes.append(len(gltf.nodes) - 1)
        gltf.meshes.append(g.Mesh(name=f"{organ} error", weights=zero, extras={"targetNames": names},
                                  primitives=[g.Primitive(attributes=g.Attributes(POSITION=position, NORMAL=normal,
                                                                                  COLOR_0=colour),
                                                          indices=indices, material=0, targets=error_targets)]))
        gltf.nodes.append(g.Node(name=f"{organ} error", mesh=len(gltf.meshes) - 1))
        error_nodes.append(len(gltf.nodes) - 1)
    matrix = [float(v) for v in LPS_TO_GLTF.T.ravel()]  # column-major
    for label, children in (("organs", organ_nodes), ("error", error_nodes)):
        gltf.nodes.append(g.Node(name=f"patient ({label}; meshes in LPS mm)", matrix=matrix, children=children))
        gltf.scenes.append(g.Scene(name=label, nodes=[len(gltf.nodes) - 1]))
    times = blob.add((np.asarray(keyframes, dtype=np.float64) * CYCLE_SECONDS).astype(np.float32), "SCALAR",
                     minmax=True)
    values = blob.add(np.asarray(weights, dtype=np.float32).ravel(), "SCALAR")
    gltf.animations.append(g.Animation(
        name="breathing", samplers=[g.AnimationSampler(input=times, output=values, interpolation="LINEAR")],
        channels=[g.AnimationChannel(sampler=0, target=g.AnimationChannelTarget(node=n, path="weights"))
                  for n in organ_nodes + error_nodes]))
    gltf.asset.extras = {"respfit": {
        "states": names, "reference": motion.reference, "cycle_seconds": CYCLE_SECONDS,
        "error_vmax_mm": float(vmax), "units": "vertices in world LPS mm; the scenes' root nodes turn them into "
                                               "glTF metres, +Y superior, +Z anterior"}}
    gltf.buffers.append(g.Buffer(byteLength=len(blob.data)))
    gltf.set_binary_blob(bytes(blob.data))
    atomic_write_bytes(path, b"".join(gltf.save_to_bytes()))
