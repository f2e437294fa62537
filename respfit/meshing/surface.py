"""Binary mask -> closed, manifold, outward surface of about N vertices, in world mm.

The steps (docs/method.md section 2), each a function here, and :func:`mesh_mask`
running them with the checks that make the result closed and manifold for any mask
that is not empty:

1. :func:`select_components` keeps the largest 6-connected component (liver,
   diaphragm; its enclosed cavities filled) or every component above a size (ribs;
   smaller pieces too where they lie near a given surface) and records what it dropped.
2. :func:`marching_cubes_world` crops to the mask's bounding box with a margin
   (zero-padded where the organ touches the volume border), anti-aliases the binary
   mask with a Gaussian of ``sigma_voxels`` (per index axis), subsamples axes much
   finer than the coarsest (thick-slice CT) and runs marching cubes at level 0.5;
   vertices are mapped to world millimetres with origin, spacing and direction matrix
   (``world = origin + D diag(spacing) index_xyz``). A mask too thin for that blur
   (nothing left at the level, or the one piece split in several) is contoured again
   with less blur, down to none (:data:`THIN_SIGMAS`, then 0: marching cubes of the
   binary mask, which keeps every voxel). Ribs go through
   :func:`marching_cubes_pieces`, which anti-aliases each piece on its own and
   contours a piece that the shared grid loses on a grid of its own, so no piece is
   lost. skimage returns (z, y, x) indices; reversing them to (x, y, z) with the
   default gradient direction gives outward winding when ``det(D) > 0``; faces are
   flipped when ``det(D) < 0``. Marching cubes on a zero-padded field gives a closed,
   manifold surface by construction; the next steps keep it so.
3. :func:`decimate`: fast-simplification's quadric decimation to a face count chosen
   from the Euler characteristic, ``F = 2V - 2 chi``, so that the vertex count lands
   within 2% of the target; its result is checked (closed, manifold, the input's Euler
   characteristic and component count), and where it fails (thin sheets and tubes, whose
   two sides it can join) pymeshlab's topology-preserving quadric edge collapse is used.
   :func:`taubin_smooth` (pymeshlab) moves vertices only, and :func:`repair`
   (pymeshlab: duplicates, null faces, non-manifold edges and vertices, small holes,
   coherent orientation; then each component oriented outward) is the last safety net.
4. :func:`mesh_quality` measures closed / manifold / genus / area / volume, and
   :func:`distance_to_raw` the RMS and Hausdorff distance to the raw marching-cubes
   surface.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import fast_simplification
import numpy as np
import pymeshlab
import scipy.ndimage as ndi
from skimage.measure import marching_cubes

from ..errors import RespfitError
from ..geometry import Surface
from ..imaging import ImageGeometry

_FACE_CONNECTIVITY = ndi.generate_binary_structure(3, 1)


class MeshingError(RespfitError):
    """A surface could not be made closed and manifold."""


@dataclass
class ComponentReport:
    """What :func:`select_components` kept and dropped (volumes in mm^3)."""

    kept: int = 0
    kept_volume_mm3: float = 0.0
    dropped: list[float] = field(default_factory=list)
    kept_near: int = 0
    cavities_filled_mm3: float = 0.0

    def to_json(self) -> dict:
        """``dropped``: pieces under the size limit (volumes largest first, at most 20);
        ``kept_near``: pieces under it kept because they lie near the given surface;
        ``cavities_filled_mm3``: enclosed cavities of a one-piece organ, filled."""
        return {"kept": self.kept, "kept_volume_mm3": round(self.kept_volume_mm3, 3),
                "dropped": len(self.dropped), "dropped_volume_mm3": [round(v, 3) for v in self.dropped[:20]],
                "dropped_total_mm3": round(float(sum(self.dropped)), 3),
                "kept_near": self.kept_near, "cavities_filled_mm3": round(self.cavities_filled_mm3, 3)}


def bounding_box(mask: np.ndarray) -> tuple[slice, slice, slice] | None:
    """Tight ``(z, y, x)`` slices around the True voxels, or None for an empty mask."""
    if not mask.any():
        return None
    box = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        box.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(box)


def sub_geometry(geometry: ImageGeometry, box) -> ImageGeometry:
    """The grid of the ``(z, y, x)`` slices ``box`` of ``geometry``: same spacing and
    direction, origin at the box's first voxel."""
    start_xyz = [box[2].start, box[1].start, box[0].start]
    origin = geometry.world_from_index(np.asarray([start_xyz], dtype=float))[0]
    size = (box[2].stop - box[2].start, box[1].stop - box[1].start, box[0].stop - box[0].start)
    return ImageGeometry(tuple(int(v) for v in size), geometry.spacing, tuple(float(v) for v in origin),
                         geometry.direction)


def _pieces_near(labels: np.ndarray, candidates: np.ndarray, box, geometry: ImageGeometry,
                 points: np.ndarray, reach_mm: float) -> np.ndarray:
    """Which of the pieces ``candidates`` (label ids in ``labels``, the mask's box
    ``box``) have a voxel centre within ``reach_mm`` of one of ``points`` (n, 3)."""
    from scipy.spatial import cKDTree

    near = np.zeros(len(candidates), dtype=bool)
    if not len(candidates) or not len(points):
        return near
    lookup = np.full(int(labels.max()) + 1, -1, dtype=np.int64)
    lookup[candidates] = np.arange(len(candidates))
    which = lookup[labels]
    zyx = np.nonzero(which >= 0)
    index_xyz = np.stack([zyx[2] + box[2].start, zyx[1] + box[1].start, zyx[0] + box[0].start], axis=1)
    dist, _ = cKDTree(points).query(geometry.world_from_index(index_xyz.astype(float)),
                                    distance_upper_bound=float(reach_mm))
    hit = np.isfinite(dist)
    near[np.unique(which[zyx][hit])] = True
    return near


def _cavities(piece: np.ndarray) -> np.ndarray | None:
    """The background voxels of a (z, y, x) box that no 6-connected path joins to the
    box's faces (cavities enclosed by ``piece``), or None when there are none. One
    labelling pass (``binary_fill_holes`` dilates until it converges, slow on large boxes)."""
    background, count = ndi.label(~piece, structure=_FACE_CONNECTIVITY)
    if count == 0:
        return None
    outside = np.zeros(count + 1, dtype=bool)
    for axis in range(3):
        for index in (0, -1):
            outside[np.unique(np.take(background, index, axis=axis))] = True
    outside[0] = True
    if outside.all():
        return None
    return ~outside[background]


def select_components(mask: np.ndarray, voxel_volume: float, *, keep: str, min_volume_mm3: float = 0.0,
                      geometry: ImageGeometry | None = None, near_points: np.ndarray | None = None,
                      near_mm: float = 0.0) -> tuple[np.ndarray, ComponentReport]:
    """Keep the ``"largest"`` component (its enclosed cavities filled: the organ is
    solid), or ``"all"`` components of at least ``min_volume_mm3``, and smaller ones
    with a voxel centre within ``near_mm`` of ``near_points`` ((n, 3) world mm;
    ``geometry`` maps the mask's voxels to world mm). ``mask`` is a (z, y, x) bool
    array; returns a new mask.

    Components are 6-connected (face neighbours), labelled within the mask's
    bounding box only.
    """
    report = ComponentReport()
    box = bounding_box(mask)
    if box is None:
        return mask, report
    labels, count = ndi.label(mask[box], structure=_FACE_CONNECTIVITY)
    sizes = np.bincount(labels.ravel())[1:] * voxel_volume
    if keep == "largest":
        keep_ids = np.array([int(np.argmax(sizes)) + 1])
    elif keep == "all":
        keep_ids = np.flatnonzero(sizes >= min_volume_mm3) + 1
        small = np.flatnonzero(sizes < min_volume_mm3) + 1
        if near_points is not None and near_mm > 0 and geometry is not None and len(small):
            near = _pieces_near(labels, small, box, geometry, np.asarray(near_points, dtype=float), near_mm)
            report.kept_near = int(near.sum())
            keep_ids = np.sort(np.concatenate([keep_ids, small[near]]))
    else:  # pragma: no cover - internal misuse
        raise ValueError(f"keep must be 'largest' or 'all', not {keep!r}")
    kept = np.zeros(count + 1, dtype=bool)
    kept[keep_ids] = True
    report.kept = int(kept.sum())
    report.kept_volume_mm3 = float(sizes[kept[1:]].sum())
    report.dropped = sorted((float(v) for v in sizes[~kept[1:]]), reverse=True)
    piece = kept[labels]
    del labels
    if keep == "largest":
        cavities = _cavities(piece)
        if cavities is not None:
            filled = float(np.count_nonzero(cavities)) * voxel_volume
            piece |= cavities
            report.cavities_filled_mm3 = filled
            report.kept_volume_mm3 += filled
    out = np.zeros_like(mask)
    out[box] = piece
    return out, report


def resample_factors(spacing_xyz, *, max_factor: int = 3) -> tuple[int, int, int]:
    """Integer subsampling per index axis (x, y, z) that brings fine axes closer to the
    coarsest: ``floor(max spacing / spacing)``, capped at ``max_factor``. For the
    source study's 1.08 x 1.08 x 2.5 mm grids: (2, 2, 1)."""
    coarsest = max(spacing_xyz)
    return tuple(int(min(max_factor, max(1, np.floor(coarsest / s + 1e-9)))) for s in spacing_xyz)


#: The index axes' faces of an image, in the order of :func:`border_faces`: (x, y, z)
#: are the index axes i, j, k (not world axes), ``min`` the face at index 0, ``max``
#: the face at index n - 1.
FACES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")


def border_faces(mask: np.ndarray) -> list[str]:
    """The image faces (:data:`FACES`) that the True voxels of a (z, y, x) mask touch."""
    box = bounding_box(mask)
    if box is None:
        return []
    out = []
    for axis_xyz, name in enumerate("xyz"):
        b, n = box[2 - axis_xyz], mask.shape[2 - axis_xyz]
        if b.start == 0:
            out.append(f"{name}_min")
        if b.stop == n:
            out.append(f"{name}_max")
    return out


def _contour_frame(geometry: ImageGeometry, sigma_voxels: float, margin: int, near_isotropic: bool):
    """Subsampling factors and Gaussian sigmas per (z, y, x) axis, and the padding, of
    :func:`marching_cubes_world`."""
    factors_zyx = tuple(reversed(resample_factors(geometry.spacing))) if near_isotropic else (1, 1, 1)
    sigmas = [max(sigma_voxels, 0.5 * f) if f > 1 else sigma_voxels for f in factors_zyx]
    pad = max(margin, max(int(np.ceil(3 * sg)) + 1 for sg in sigmas), max(factors_zyx) + 1)
    return factors_zyx, sigmas, pad


#: Gaussian sigmas (voxels) tried in turn on a mask, or a piece of the ribs, that the
#: default anti-aliasing would erase or split; then none (0), which keeps every voxel.
THIN_SIGMAS = (0.5, 0.3)


def _ladder(sigma_voxels: float, near_isotropic: bool) -> list[tuple[float, bool]]:
    """(sigma, subsample) in the order :func:`marching_cubes_world` tries them: the
    default, then each of :data:`THIN_SIGMAS` below it and 0, without subsampling."""
    rungs = [(float(sigma_voxels), near_isotropic)]
    rungs += [(float(s), False) for s in THIN_SIGMAS + (0.0,) if s < sigma_voxels]
    if rungs[-1] != (0.0, False):
        rungs.append((0.0, False))
    return rungs


def _to_world(verts_zyx: np.ndarray, faces: np.ndarray, factors_zyx, offset_zyx, geometry: ImageGeometry) -> Surface:
    index_xyz = (verts_zyx.astype(np.float64) * np.asarray(factors_zyx) + np.asarray(offset_zyx, dtype=float))[:, ::-1]
    faces = faces.astype(np.int64)
    if np.linalg.det(geometry.direction_matrix) < 0:
        faces = faces[:, ::-1]
    return Surface(geometry.world_from_index(index_xyz), faces)


def _contour_box(mask: np.ndarray, box, geometry: ImageGeometry, sigma_voxels: float, margin: int,
                 near_isotropic: bool) -> Surface | None:
    """Anti-aliased marching cubes of ``mask`` (its bounding box ``box``), or None when
    the field nowhere reaches the level."""
    factors_zyx, sigmas, pad = _contour_frame(geometry, sigma_voxels, margin, near_isotropic)
    shape = mask.shape
    lo = [max(b.start - pad, 0) for b in box]
    hi = [min(b.stop + pad, n) for b, n in zip(box, shape)]
    crop = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    before = [b.start - low for b, low in zip(box, lo)]
    after = [h - b.stop for b, h in zip(box, hi)]
    extra = [(pad - bf, pad - af) for bf, af in zip(before, after)]
    field_ = np.pad(crop.astype(np.float32), extra)
    offset_zyx = [low - e[0] for low, e in zip(lo, extra)]
    if max(sigmas) > 0:
        field_ = ndi.gaussian_filter(field_, sigma=sigmas, mode="constant", truncate=3.0)
    if max(factors_zyx) > 1:
        field_ = np.ascontiguousarray(field_[::factors_zyx[0], ::factors_zyx[1], ::factors_zyx[2]])
    if field_.max() <= 0.5:
        return None
    verts_zyx, faces, _, _ = marching_cubes(field_, level=0.5, allow_degenerate=False)
    return _to_world(verts_zyx, faces, factors_zyx, offset_zyx, geometry)


def count_components(surface: Surface) -> int:
    """Connected components of a triangle surface (through shared vertices)."""
    if not len(surface.faces):
        return 0
    return int(len(np.unique(_components(surface.faces, len(surface.vertices)))))


#: With ``one_piece``, a contour whose largest component holds at least this share of
#: the enclosed volume is kept as that component (the rest: crumbs the blur cut off, or
#: the wall of a cavity it closed); otherwise the next, thinner, anti-aliasing is tried.
ONE_PIECE_SHARE = 0.99


def _keep_components(surface: Surface, keep: np.ndarray) -> Surface:
    comp = _components(surface.faces, len(surface.vertices))
    return _compact(surface.vertices, surface.faces[keep[comp]])


def contour_one_piece(mask: np.ndarray, geometry: ImageGeometry, *, sigma_voxels: float = 0.8, margin: int = 3,
                      near_isotropic: bool = True, one_piece: bool = True) -> tuple[Surface, float, float]:
    """:func:`marching_cubes_world`, and the volume (mm^3) of the crumbs left out of a
    one-piece contour."""
    box = bounding_box(mask)
    if box is None:
        raise MeshingError("the mask is empty")
    last = None
    for sigma, subsample in _ladder(sigma_voxels, near_isotropic):
        surface = _contour_box(mask, box, geometry, sigma, margin, subsample)
        if surface is None:
            continue
        last = surface, sigma, 0.0
        if not one_piece:
            break
        volumes = _component_volumes(surface)
        if len(volumes) == 1:
            break
        largest = int(np.argmax(volumes))
        if volumes[largest] >= ONE_PIECE_SHARE * np.abs(volumes).sum():
            keep = np.zeros(len(volumes), dtype=bool)
            keep[largest] = True
            last = _keep_components(surface, keep), sigma, float(np.abs(volumes).sum() - volumes[largest])
            break
    return last  # the last rung, the binary mask itself, always has a surface


def marching_cubes_world(mask: np.ndarray, geometry: ImageGeometry, *, sigma_voxels: float = 0.8,
                         margin: int = 3, near_isotropic: bool = True,
                         one_piece: bool = False) -> tuple[Surface, float]:
    """Raw surface of a (z, y, x) bool mask in world mm, and the Gaussian sigma (voxels)
    that made it.

    The mask is cropped to its bounding box plus ``margin`` voxels (at least 3 sigma),
    zero-padded beyond the volume so the surface closes, smoothed with a Gaussian of
    ``sigma_voxels`` along each index axis, and contoured at 0.5. With
    ``near_isotropic``, axes much finer than the coarsest are subsampled after the
    Gaussian (:func:`resample_factors`; the Gaussian widened to at least half the
    factor so the subsampling does not alias): on thick-slice CT the raw surface then
    has a third to a quarter of the triangles, with no loss at the final ~2,000
    vertices, and decimation is that much faster.

    Where the field nowhere reaches the level (a mask about a voxel thick), or, with
    ``one_piece``, the surface falls apart into pieces of which none holds
    :data:`ONE_PIECE_SHARE` of the volume (a thin bridge blurred away), the mask is
    contoured again without subsampling and with each of :data:`THIN_SIGMAS` below
    ``sigma_voxels``, then with none: marching cubes of the binary mask itself, which
    has a surface wherever there is a voxel. A one-piece contour keeps its largest
    component (:func:`contour_one_piece` also says how much it left out).
    """
    surface, sigma, _ = contour_one_piece(mask, geometry, sigma_voxels=sigma_voxels, margin=margin,
                                          near_isotropic=near_isotropic, one_piece=one_piece)
    return surface, sigma


def _concatenate(surfaces: list[Surface]) -> Surface:
    offsets = np.cumsum([0] + [len(s.vertices) for s in surfaces[:-1]])
    return Surface(np.vstack([s.vertices for s in surfaces]),
                   np.vstack([s.faces + o for s, o in zip(surfaces, offsets)]))


def marching_cubes_pieces(mask: np.ndarray, geometry: ImageGeometry, *, sigma_voxels: float = 0.8,
                          thin_sigmas: tuple[float, ...] = THIN_SIGMAS, margin: int = 3,
                          near_isotropic: bool = True) -> tuple[Surface, dict]:
    """Raw surface of a mask of many thin pieces (the ribs), in world mm, like
    :func:`marching_cubes_world` but anti-aliased piece by piece.

    Each 6-connected piece is blurred on its own with ``sigma_voxels`` (widened on
    subsampled axes as :func:`marching_cubes_world` does); a piece whose field then
    nowhere reaches the contour level 0.5 on the contouring grid (a rib one slice
    thick on a coarse grid) is blurred again with each of ``thin_sigmas`` in turn
    (not widened). The pieces' fields are summed (the Gaussian is linear: with every
    piece at ``sigma_voxels`` this is the field of the whole mask) and contoured at
    0.5. A piece that none of these sigmas gives a surface on the shared grid (one
    lying between its subsampled samples) is contoured on a grid of its own at full
    resolution (:func:`marching_cubes_world`, down to no blur at all), and its surface
    added: no piece is lost.

    Returns the surface and how many pieces each sigma served (``{"0.8": 22, "0.5": 2,
    "0 (own grid)": 1}``).
    """
    box = bounding_box(mask)
    if box is None:
        raise MeshingError("the mask is empty")
    factors, sigmas0, pad = _contour_frame(geometry, sigma_voxels, margin, near_isotropic)
    frame_start = [b.start - pad for b in box]
    field_ = np.zeros([b.stop - b.start + 2 * pad for b in box], dtype=np.float32)
    labels, _ = ndi.label(mask[box], structure=_FACE_CONNECTIVITY)
    ladder = [sigmas0] + [[float(sg)] * 3 for sg in thin_sigmas if sg < sigma_voxels]
    used: dict[str, int] = {}
    own: list[Surface] = []
    for k, piece_box in enumerate(ndi.find_objects(labels), start=1):
        if piece_box is None:
            continue
        piece = labels[piece_box] == k
        for sigmas in ladder:
            reach = [int(3.0 * sg + 0.5) + 1 for sg in sigmas]  # the Gaussian's support (truncate 3), and one
            local = np.pad(piece.astype(np.float32), [(r, r) for r in reach])
            if max(sigmas) > 0:
                local = ndi.gaussian_filter(local, sigma=sigmas, mode="constant", truncate=3.0)
            start = [pad + pb.start - r for pb, r in zip(piece_box, reach)]  # frame index of local[0]
            phase = tuple(slice((-st) % f, None, f) for st, f in zip(start, factors))
            if local[phase].max(initial=0.0) > 0.5:
                field_[tuple(slice(st, st + n) for st, n in zip(start, local.shape))] += local
                key = f"{min(sigmas):g}" if sigmas is not sigmas0 else f"{sigma_voxels:g}"
                used[key] = used.get(key, 0) + 1
                break
        else:
            whole = tuple(slice(b.start + pb.start, b.start + pb.stop) for b, pb in zip(box, piece_box))
            surface, sigma = marching_cubes_world(piece, sub_geometry(geometry, whole), sigma_voxels=sigma_voxels,
                                                  margin=margin, near_isotropic=False)
            own.append(surface)
            key = f"{sigma:g} (own grid)"
            used[key] = used.get(key, 0) + 1
    surfaces = list(own)
    if field_.max(initial=0.0) > 0.5:
        if max(factors) > 1:
            field_ = np.ascontiguousarray(field_[::factors[0], ::factors[1], ::factors[2]])
        verts_zyx, faces, _, _ = marching_cubes(field_, level=0.5, allow_degenerate=False)
        surfaces.insert(0, _to_world(verts_zyx, faces, factors, frame_start, geometry))
    return _concatenate(surfaces), used


def _meshset(surface: Surface) -> pymeshlab.MeshSet:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(surface.vertices), face_matrix=surface.faces.astype(np.int32)))
    return ms


def _from_meshset(ms: pymeshlab.MeshSet) -> Surface:
    m = ms.current_mesh()
    return Surface(m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64))


def _edge_keys(faces: np.ndarray) -> np.ndarray:
    """(3m,) int64 key of each face edge, undirected: ``min * n + max``."""
    n = int(faces.max()) + 1 if len(faces) else 1
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    return np.minimum(a, b) * n + np.maximum(a, b)


def euler_characteristic(surface: Surface) -> int:
    """V - E + F of a triangle surface (2 per closed genus-0 component)."""
    f = surface.faces
    n_edges = len(np.unique(_edge_keys(f)))
    n_vertices = len(np.unique(f))
    return int(n_vertices - n_edges + len(f))


def _compact(points: np.ndarray, faces: np.ndarray) -> Surface:
    """The surface of ``faces`` with unreferenced points removed."""
    used = np.unique(faces)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Surface(np.asarray(points, dtype=np.float64)[used], remap[np.asarray(faces, dtype=np.int64)])


def _fast_simplification(surface: Surface, faces: int) -> Surface:
    points, out = fast_simplification.simplify(np.array(surface.vertices), surface.faces.astype(np.int32),
                                               target_count=faces, agg=7)
    return _compact(points, out)


#: pymeshlab's quadric edge collapse with the topology kept (the link condition on every
#: collapse) and every parameter given, so that no call depends on an earlier one.
_MESHLAB_QEC = dict(targetperc=0.0, qualitythr=0.5, preserveboundary=False, boundaryweight=1.0,
                    preservenormal=True, preservetopology=True, optimalplacement=True, planarquadric=True,
                    planarweight=0.001, qualityweight=False, autoclean=True, selected=False)


def _meshlab_collapse(surface: Surface, faces: int) -> Surface:
    ms = _meshset(surface)
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(faces), **_MESHLAB_QEC)
    return _from_meshset(ms)


def _to_vertex_count(simplify, surface: Surface, target_vertices: int, chi: int, tolerance: float,
                     attempts: int) -> Surface:
    """``simplify(surface, faces)`` asked for ``F = 2V - 2 chi`` faces, the request
    corrected until the vertex count lands within ``tolerance`` of the target (or stops
    moving: a topology-preserving collapse may not get there)."""
    target_faces = 2 * target_vertices - 2 * chi
    best, previous = surface, None
    for _ in range(attempts):
        count = min(max(int(target_faces), 4), len(surface.faces))
        best = simplify(surface, count)
        miss = len(best.vertices) - target_vertices
        if abs(miss) <= tolerance * target_vertices / 2 or len(best.vertices) == previous:
            break
        previous = len(best.vertices)
        target_faces -= 2 * miss
    return best


def _vertex_manifold(surface: Surface) -> bool:
    ms = _meshset(surface)
    return ms.get_topological_measures()["non_two_manifold_vertices"] == 0


def _closed_manifold(surface: Surface) -> bool:
    """Every edge in exactly two faces, coherently oriented, and no pinched vertex."""
    f = surface.faces
    if not len(f):
        return False
    _, counts = np.unique(_edge_keys(f), return_counts=True)
    n = int(f.max()) + 1
    directed = f.ravel() * n + f[:, [1, 2, 0]].ravel()
    return bool((counts == 2).all()) and len(np.unique(directed)) == len(directed) and _vertex_manifold(surface)


def _same_topology(before: Surface, after: Surface) -> bool:
    """``after`` is closed and manifold with the components and Euler characteristic
    (so the genus of each) of ``before``."""
    return (_closed_manifold(after) and euler_characteristic(after) == euler_characteristic(before)
            and count_components(after) == count_components(before))


def decimate_topology_kept(surface: Surface, target_vertices: int, *, tolerance: float = 0.02,
                           attempts: int = 4) -> Surface:
    """pymeshlab's quadric edge collapse with the topology kept, to about
    ``target_vertices`` (the face count from the Euler characteristic, corrected as in
    :func:`decimate`)."""
    if len(surface.vertices) <= target_vertices:
        return surface
    return _to_vertex_count(_meshlab_collapse, surface, target_vertices, euler_characteristic(surface),
                            tolerance, attempts)


def decimate_checked(surface: Surface, target_vertices: int, *, tolerance: float = 0.02,
                     attempts: int = 4) -> tuple[Surface, str]:
    """:func:`decimate`, and which decimator's result it is (``"fast-simplification"``,
    ``"pymeshlab"``, or ``"none"`` when the surface has no more vertices than the target)."""
    n = len(surface.vertices)
    if n <= target_vertices:
        return surface, "none"
    chi = euler_characteristic(surface)
    fast = _to_vertex_count(_fast_simplification, surface, target_vertices, chi, tolerance, attempts)
    if _same_topology(surface, fast):
        return fast, "fast-simplification"
    return decimate_topology_kept(surface, target_vertices, tolerance=tolerance, attempts=attempts), "pymeshlab"


def decimate(surface: Surface, target_vertices: int, *, tolerance: float = 0.02,
             attempts: int = 4) -> Surface:
    """Quadric decimation to ``target_vertices`` (within ``tolerance``), keeping topology.

    The decimators target a face count; for a closed surface ``F = 2V - 2 chi`` (chi
    from the input), so that count is asked for and corrected if the vertex count
    misses. fast-simplification first; its result is kept only if it is closed and
    manifold with the input's components and Euler characteristic, otherwise
    pymeshlab's quadric edge collapse with the topology preserved decimates instead
    (slower; it stops short of the target where every further collapse would change
    the topology, for example on a surface of many tiny pieces).
    """
    return decimate_checked(surface, target_vertices, tolerance=tolerance, attempts=attempts)[0]


def taubin_smooth(surface: Surface, *, steps: int = 10, lambda_: float = 0.5, mu: float = -0.53) -> Surface:
    """Taubin lambda/mu smoothing (pymeshlab; ``steps`` lambda-mu pairs): smooths
    without the shrinkage of plain Laplacian smoothing. Moves vertices only."""
    if steps <= 0:
        return surface
    ms = _meshset(surface)
    ms.apply_coord_taubin_smoothing(lambda_=lambda_, mu=mu, stepsmoothnum=steps, selected=False)
    return _from_meshset(ms)


def _components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Component label of each face (connected through shared vertices)."""
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csg

    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(len(rows)), (rows, faces.ravel())), shape=(len(faces), n_vertices))
    _, vertex_label = csg.connected_components(incidence.T @ incidence, directed=False)
    return vertex_label[faces[:, 0]]


def _component_volumes(surface: Surface) -> np.ndarray:
    """Signed enclosed volume (mm^3) per component of a closed surface."""
    faces = surface.faces
    comp = _components(faces, len(surface.vertices))
    t = surface.vertices[faces]
    signed = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0
    return np.bincount(comp, weights=signed)


def orient_outward(surface: Surface) -> Surface:
    """Flip any component whose enclosed signed volume is negative."""
    faces = surface.faces.copy()
    comp = _components(faces, len(surface.vertices))
    t = surface.vertices[faces]
    signed = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))
    per_comp = np.bincount(comp, weights=signed)
    flip = per_comp[comp] < 0
    faces[flip] = faces[flip][:, ::-1]
    return Surface(surface.vertices, faces)


def repair(surface: Surface, *, max_hole_edges: int = 30) -> Surface:
    """Clean and make a surface closed, manifold and coherently oriented outward.

    pymeshlab: merge duplicate vertices, remove duplicate and null faces, remove
    faces on non-manifold edges, split non-manifold vertices, close holes of up to
    ``max_hole_edges`` edges, re-orient coherently; then orient each component out.
    """
    ms = _meshset(surface)
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    for _ in range(3):
        topo = ms.get_topological_measures()
        if topo["non_two_manifold_edges"] == 0 and topo["non_two_manifold_vertices"] == 0 and topo["boundary_edges"] == 0:
            break
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices()
        ms.meshing_close_holes(maxholesize=max_hole_edges, selfintersection=False)
        ms.meshing_remove_unreferenced_vertices()
    ms.meshing_re_orient_faces_coherently()
    ms.meshing_remove_unreferenced_vertices()
    return orient_outward(_from_meshset(ms))


def self_intersecting_faces(surface: Surface) -> int:
    """How many faces of a surface intersect another face (pymeshlab)."""
    ms = _meshset(surface)
    ms.compute_selection_by_self_intersections_per_face()
    return int(ms.current_mesh().selected_face_number())


def is_closed_outward(surface: Surface) -> bool:
    """Closed, manifold, coherently oriented, and no component enclosing a negative
    volume (outward normals; a piece decimated flat, of no volume, is not inward)."""
    if not _closed_manifold(surface):
        return False
    volumes = _component_volumes(surface)
    return bool(volumes.max() > 0 and (volumes >= -1e-9 * volumes.max()).all())


@dataclass
class OrganSurface:
    """What :func:`mesh_mask` made: the final ``surface`` and the ``raw`` marching-cubes
    surface (world mm), the anti-aliasing used (``sigma_voxels``; for pieces, how many
    each sigma served), the volume of crumbs a one-piece contour left out
    (``contour_dropped_mm3``), and the decimator (``decimation``) and smoothing
    (``smoothed``) that the final surface went through."""

    surface: Surface
    raw: Surface
    sigma_voxels: float
    decimation: str
    smoothed: bool
    pieces_by_sigma_voxels: dict | None = None
    contour_dropped_mm3: float = 0.0


def mesh_mask(mask: np.ndarray, geometry: ImageGeometry, *, target_vertices: int, sigma_voxels: float = 0.8,
              taubin_steps: int = 10, pieces: bool = False) -> OrganSurface:
    """A closed, manifold, outward surface of a (z, y, x) bool mask, about
    ``target_vertices`` vertices, in world mm (docs/method.md section 2).

    ``pieces``: the mask is many pieces kept apart (the ribs:
    :func:`marching_cubes_pieces`); otherwise one piece (:func:`marching_cubes_world`
    with ``one_piece``). Then :func:`decimate`, :func:`taubin_smooth` and
    :func:`repair`, checked (:func:`is_closed_outward`); for pieces (a boundary for
    distances only) fast-simplification's result is not held to the input's topology,
    only the repaired result to the check. Should the checked result still
    fail, the steps are tried again with pymeshlab's decimation alone, then without
    decimation (the raw surface smoothed), then the raw surface itself, which marching
    cubes makes closed. A one-piece surface (it will be filled with tetrahedra) must
    also not intersect itself, which fast-simplification followed by smoothing can
    leave where two sides come close; pieces (the ribs: a boundary for distances only)
    may. MeshingError only for an empty mask.
    """
    if pieces:
        raw, used = marching_cubes_pieces(mask, geometry, sigma_voxels=sigma_voxels)
        sigma, crumbs = float(sigma_voxels), 0.0
    else:
        raw, sigma, crumbs = contour_one_piece(mask, geometry, sigma_voxels=sigma_voxels)
        used = None
    if pieces and len(raw.vertices) > target_vertices:
        # a boundary for distances only: a decimation that joins two close pieces is
        # acceptable if the result, repaired, is closed and manifold
        decimated, how = _to_vertex_count(_fast_simplification, raw, target_vertices, euler_characteristic(raw),
                                          0.02, 4), "fast-simplification"
    else:
        decimated, how = decimate_checked(raw, target_vertices)
    candidates = [(decimated, how, True)]
    if how == "fast-simplification":
        candidates.append((None, "pymeshlab", True))
    if how != "none":
        candidates.append((raw, "none", True))
    candidates.append((raw, "none", False))
    for surface, how, smooth in candidates:
        if surface is None:
            surface = decimate_topology_kept(raw, target_vertices)
        final = repair(taubin_smooth(surface, steps=taubin_steps)) if smooth else orient_outward(surface)
        if is_closed_outward(final) and (pieces or how != "fast-simplification" or not self_intersecting_faces(final)):
            return OrganSurface(final, raw, sigma, how, smooth and taubin_steps > 0, used, crumbs)
    raise MeshingError(  # pragma: no cover - marching cubes of a padded field is closed
        "the marching-cubes surface is not closed; check the mask (it should be a binary volume)")


def mesh_quality(surface: Surface) -> dict:
    """Closed / manifold / genus / components, vertex and face counts, area (mm^2) and
    volume (mm^3) of a surface."""
    f = surface.faces
    keys = _edge_keys(f)
    _, counts = np.unique(keys, return_counts=True)
    n = int(f.max()) + 1 if len(f) else 1
    directed = f.ravel() * n + f[:, [1, 2, 0]].ravel()
    closed = bool((counts == 2).all())
    manifold_edges = bool((counts <= 2).all())
    consistent = len(np.unique(directed)) == len(directed)
    n_comp = int(len(np.unique(_components(f, len(surface.vertices))))) if len(f) else 0
    chi = len(np.unique(f)) - len(counts) + len(f)
    genus = (2 * n_comp - chi) / 2 if closed else None
    return {
        "vertices": int(len(surface.vertices)),
        "faces": int(len(f)),
        "components": n_comp,
        "closed": closed,
        "manifold": manifold_edges and _vertex_manifold(surface),
        "consistently_oriented": consistent,
        "euler_characteristic": int(chi),
        "genus": None if genus is None else int(round(genus)),
        "area_mm2": surface.area,
        "volume_mm3": surface.volume,
    }


def distance_to_raw(surface: Surface, raw: Surface, *, samples: int = 10000) -> dict:
    """RMS and Hausdorff distance (mm) between a processed surface and the raw one.

    pymeshlab's Hausdorff filter, both ways (the processed surface's vertices and
    ``samples`` face samples; ``samples`` face samples of the raw one; ``maxdist``
    lifted so no sample is dropped): ``rms_mm`` and ``mean_mm`` are
    processed -> raw; ``hausdorff_mm`` is the larger of the two one-sided maxima.
    """
    ms = pymeshlab.MeshSet()
    for s in (surface, raw):
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(s.vertices), face_matrix=s.faces.astype(np.int32)))
    diag = float(np.linalg.norm(np.ptp(np.vstack([surface.vertices, raw.vertices]), axis=0)))
    big = pymeshlab.PureValue(2 * diag)
    kw = dict(sampleedge=False, sampleface=True, samplenum=samples, maxdist=big)
    fwd = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, **kw)
    # the raw surface has ~50-100x more vertices than samples: face samples only
    back = ms.get_hausdorff_distance(sampledmesh=1, targetmesh=0, samplevert=False, **kw)
    return {"rms_mm": float(fwd["RMS"]), "mean_mm": float(fwd["mean"]),
            "hausdorff_mm": float(max(fwd["max"], back["max"]))}
