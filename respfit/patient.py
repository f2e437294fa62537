"""The patient bundle: the fixed artefact that every step after ``prepare`` reads.

A bundle is a folder::

    patient.json                      manifest: inputs (sha256), image geometry, label
                                      map (and how it was chosen), states, per-mesh
                                      quality, each state's field of view, file
                                      hashes, versions, timings
    surfaces/<state>/<organ>.ply      closed, outward surfaces (binary PLY, float64,
                                      world mm), one per state and organ
    tetra/<organ>.vtu                 tetrahedra of the reference state (liver,
                                      diaphragm), VTK XML unstructured grid
    tetra/<organ>.embedding.npz       per reference-surface vertex: the tetrahedron
                                      holding it (``tet``) and barycentric coordinates
                                      (``bary``)

:func:`load_patient` reads a bundle and validates it (format, every file present
and matching its recorded sha256, counts matching the manifest, the embedding
consistent with the surface). All geometry is in world millimetres (LPS).

The manifest's ``field_of_view`` records, per state, ``extent`` (the image's box of
voxel centres: ``voxel_centres_box_mm`` min/max on the world axes, its 8
``corners_mm`` and the grid ``size``/``spacing``/``origin``/``direction`` that define
it exactly, :meth:`respfit.imaging.ImageGeometry.extent_json`) and ``border_faces``:
per organ, the image faces its mask touches (``x_min`` ... ``z_max`` on the index
axes i, j, k; :data:`respfit.meshing.surface.FACES`), empty when it touches none.
Organs in ``reference_only_organs`` (the ribs) may be absent in other states
(``file`` null, with the reason in ``absent``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from functools import cached_property
from pathlib import Path, PurePosixPath

import numpy as np

from ._validation import is_whole_number
from .errors import BundleError, InputError
from .geometry import Embedding, Surface, TetMesh
from .imaging import ImageGeometry

FORMAT = "respfit-bundle"
FORMAT_VERSION = 1
MANIFEST = "patient.json"
#: Where ``respfit prepare`` writes when no ``-o`` is given, relative to the current folder.
DEFAULT_BUNDLE = "respfit-bundle"


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def surface_path(state: str, organ: str) -> str:
    return f"surfaces/{state}/{organ}.ply"


def tetmesh_path(organ: str) -> str:
    return f"tetra/{organ}.vtu"


def embedding_path(organ: str) -> str:
    return f"tetra/{organ}.embedding.npz"


# --- writing (used by respfit.prepare into a staging folder) -----------------------

def write_surface(path: str | os.PathLike, surface: Surface, *, point_data: dict | None = None) -> None:
    """Binary little-endian PLY with float64 coordinates (and optional per-vertex data)."""
    import meshio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    meshio.write_points_cells(str(path), surface.vertices, [("triangle", surface.faces.astype(np.int32))],
                              point_data=point_data or {}, binary=True, file_format="ply")
    _drop_ply_timestamp(Path(path))


def _drop_ply_timestamp(path: Path) -> None:
    """meshio writes the time into the PLY header's comment; drop it, so that the same
    surface gives the same file (and the same sha256 in the manifest)."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    header = re.sub(rb"(comment Created by meshio v[^,\n]*), [^\n]*\n", rb"\1\n", data[:end], count=1)
    if len(header) != end:
        path.write_bytes(header + data[end:])


@contextlib.contextmanager
def _readable(path):
    """Turns any failure to read a bundle file into a BundleError naming it: meshio
    calls sys.exit on some damaged files, numpy and zipfile raise their own errors."""
    try:
        yield
    except (BundleError, KeyboardInterrupt):
        raise
    except BaseException as exc:  # noqa: BLE001 - SystemExit from meshio included
        detail = f"exit status {exc.code}" if isinstance(exc, SystemExit) else f"{type(exc).__name__}: {exc}"
        raise BundleError(f"{path}: cannot be read ({detail}); the bundle is damaged, "
                          "prepare it again with 'respfit prepare'") from None


def read_surface(path: str | os.PathLike) -> Surface:
    import meshio

    with _readable(path):
        mesh = meshio.read(str(path), file_format="ply")
        return Surface(mesh.points, mesh.cells_dict["triangle"])


def write_tetmesh(path: str | os.PathLike, mesh: TetMesh) -> None:
    import meshio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    meshio.write_points_cells(str(path), mesh.nodes, [("tetra", mesh.tets)], file_format="vtu",
                              binary=True, compression="zlib")


def read_tetmesh(path: str | os.PathLike) -> TetMesh:
    import meshio

    with _readable(path):
        mesh = meshio.read(str(path), file_format="vtu")
        return TetMesh(mesh.points, mesh.cells_dict["tetra"])


def write_embedding(path: str | os.PathLike, embedding: Embedding) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        np.savez(handle, tet=embedding.tet, bary=embedding.bary)


def read_embedding(path: str | os.PathLike) -> Embedding:
    with _readable(path), np.load(path) as data:
        return Embedding(data["tet"], data["bary"])


# --- reading ------------------------------------------------------------------------

class Patient:
    """A loaded, validated patient bundle. Meshes are read on first use and cached.

    Attributes: ``path`` (the folder), ``manifest`` (the parsed patient.json),
    ``manifest_sha256``, ``states`` (names, reference first as prepared),
    ``reference``, ``organs`` (meshed organs), ``tet_organs`` (organs with
    tetrahedra), ``geometry`` (:class:`ImageGeometry` of the inputs).
    """

    def __init__(self, path: Path, manifest: dict, manifest_sha256: str):
        self.path = path
        self.manifest = manifest
        self.manifest_sha256 = manifest_sha256
        self.states: tuple[str, ...] = tuple(manifest["states"])
        self.reference: str = manifest["reference"]
        self.organs: tuple[str, ...] = tuple(manifest["organs"])
        self.tet_organs: tuple[str, ...] = tuple(o for o in self.organs if o in manifest["tetrahedra"])
        self.geometry = ImageGeometry.from_json(manifest["image"])
        self._cache: dict = {}

    def __repr__(self) -> str:
        return f"Patient({str(self.path)!r}, states={list(self.states)}, organs={list(self.organs)})"

    def check_state(self, state: str) -> str:
        """``state`` if the bundle has it, else a :class:`BundleError` listing the states."""
        if state not in self.states:
            raise BundleError(f"bundle {self.path} has no state {state!r}; its states are {', '.join(self.states)}")
        return state

    def check_target_state(self, state: str) -> str:
        """``state`` if the bundle has it and it is not the reference, else a
        :class:`BundleError` (unknown state) or :class:`InputError` (the reference)."""
        self.check_state(state)
        if state == self.reference:
            others = ", ".join(self.target_states) or "none"
            raise InputError(f"state {state!r} is the reference (inhale) state itself; fit another state: {others}")
        return state

    def check_organ(self, organ: str, *, tetrahedra: bool = False) -> str:
        pool = self.tet_organs if tetrahedra else self.organs
        if organ not in pool:
            kind = "tetrahedra" if tetrahedra else "surface"
            raise BundleError(f"bundle {self.path} has no {kind} for organ {organ!r}; it has {', '.join(pool) or 'none'}")
        return organ

    @property
    def target_states(self) -> tuple[str, ...]:
        """Every state but the reference: the ones a fit matches."""
        return tuple(s for s in self.states if s != self.reference)

    def surface(self, state: str, organ: str) -> Surface:
        """The prepared surface of ``organ`` in ``state`` (world mm)."""
        key = ("surface", self.check_state(state), self.check_organ(organ))
        if key not in self._cache:
            if not self.has_surface(state, organ):
                reason = self.mesh_info(state, organ).get("absent", "not meshed")
                raise BundleError(f"bundle {self.path} has no {organ} surface in state {state!r} (only the "
                                  f"reference state's {organ} are required): {reason}")
            file = self.path / surface_path(state, organ)
            surface = read_surface(file)
            n = self.manifest["meshes"][state][organ]["vertices"]
            if len(surface.vertices) != n:
                raise BundleError(f"{file}: has {len(surface.vertices)} vertices, but {MANIFEST} records {n} for "
                                  f"{organ} in {state!r}; the bundle is damaged, prepare it again")
            self._cache[key] = surface
        return self._cache[key]

    def tetmesh(self, organ: str) -> TetMesh:
        """Tetrahedra of ``organ`` in the reference state (world mm)."""
        key = ("tetmesh", self.check_organ(organ, tetrahedra=True))
        if key not in self._cache:
            self._cache[key] = read_tetmesh(self.path / tetmesh_path(organ))
        return self._cache[key]

    def embedding(self, organ: str) -> Embedding:
        """The reference surface of ``organ`` embedded in :meth:`tetmesh`."""
        key = ("embedding", self.check_organ(organ, tetrahedra=True))
        if key not in self._cache:
            self._cache[key] = read_embedding(self.path / embedding_path(organ))
        return self._cache[key]

    def mesh_info(self, state: str, organ: str) -> dict:
        """The manifest's record for one surface (counts, quality, timings)."""
        return self.manifest["meshes"][self.check_state(state)][self.check_organ(organ)]

    def has_surface(self, state: str, organ: str) -> bool:
        """Whether ``organ`` was meshed in ``state`` (another state's ribs may not be)."""
        return self.mesh_info(state, organ).get("file") is not None

    def border_faces(self, state: str, organ: str) -> tuple[str, ...]:
        """The image faces (``x_min`` ... ``z_max``, index axes) that ``organ``'s mask
        touches in ``state``; empty if none (or for a bundle that predates the record)."""
        self.check_state(state), self.check_organ(organ)
        fov = self.manifest.get("field_of_view") or {}
        return tuple((fov.get(state) or {}).get("border_faces", {}).get(organ, ()))

    def scanned_box(self, state: str):
        """The scanned region of ``state``'s image (:class:`respfit.field_of_view.ScannedBox`),
        or None when prepare had no CT or box for it (the whole grid)."""
        from .field_of_view import ScannedBox

        self.check_state(state)
        entry = ((self.manifest.get("field_of_view") or {}).get(state) or {}).get("scanned_box")
        return ScannedBox.from_json(entry) if entry else None

    def image_geometry(self, state: str) -> ImageGeometry:
        """The image grid of ``state`` (its field of view; every state shares one grid)."""
        self.check_state(state)
        extent = ((self.manifest.get("field_of_view") or {}).get(state) or {}).get("extent")
        return ImageGeometry.from_json(extent) if extent else self.geometry

    @property
    def label_map_name(self) -> str:
        """The label map the bundle was prepared with (``respfit``, ``totalsegmentator``, a file)."""
        return str(self.manifest.get("label_map", {}).get("name", "respfit"))

    @cached_property
    def warnings(self) -> list[str]:
        return list(self.manifest.get("warnings", []))


def find_bundle(folder: str | os.PathLike = ".") -> Path:
    """The bundle a command uses when none is named: ``./respfit-bundle`` if it is
    one, else the only bundle directly inside ``folder``."""
    folder = Path(folder)
    default = folder / DEFAULT_BUNDLE
    if (default / MANIFEST).is_file():
        return default
    found = sorted(p for p in folder.iterdir() if p.is_dir() and (p / MANIFEST).is_file()) if folder.is_dir() else []
    if len(found) == 1:
        return found[0]
    if not found:
        raise BundleError(
            f"no patient bundle in {folder.resolve()}: run 'respfit prepare LABELS...' here first "
            f"(it writes ./{DEFAULT_BUNDLE}), or name the bundle folder"
        )
    raise BundleError(
        f"several patient bundles in {folder.resolve()} ({', '.join(p.name for p in found)}); name the one to use"
    )


def load_patient(path: str | os.PathLike | None = None, *, verify_hashes: bool = True) -> Patient:
    """Read and validate the bundle at ``path`` (default: :func:`find_bundle`).

    Raises :class:`BundleError` naming the file and what is wrong.
    """
    path = find_bundle() if path is None else Path(path)
    manifest_file = path / MANIFEST
    if not path.is_dir():
        raise BundleError(f"{path}: is not a folder; give the bundle folder written by 'respfit prepare'")
    if not manifest_file.is_file():
        raise BundleError(f"{path}: has no {MANIFEST}, so it is not a respfit bundle (write one with 'respfit prepare')")
    raw = manifest_file.read_bytes()
    try:
        manifest = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest_file}: is not valid JSON ({exc}); the bundle is damaged, prepare it again") from None
    patient = _validate(path, manifest, hashlib.sha256(raw).hexdigest(), verify_hashes=verify_hashes)
    return patient


def _check_structure(where: Path, m: dict) -> None:
    """The manifest's entries have the types the loader relies on, and every listed
    file lies inside the bundle (a BundleError naming the entry otherwise)."""
    def bad(entry: str, expected: str):
        raise BundleError(f"{where}: entry {entry} is not {expected}; the bundle is damaged, prepare it again")

    def names(key):
        v = m[key]
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v) or len(set(v)) != len(v):
            bad(repr(key), "a list of distinct names")
        return v

    states, organs = names("states"), names("organs")
    if not states:
        bad("'states'", "a non-empty list")
    if not isinstance(m["reference"], str):
        bad("'reference'", "a state name")
    if not isinstance(m["tetrahedra"], dict):
        bad("'tetrahedra'", "a table by organ")
    for organ, t in m["tetrahedra"].items():
        if not isinstance(t, dict) or not _is_count(t.get("tets")):
            bad(f"'tetrahedra'/{organ!r}", "a table with a whole-number 'tets'")
    if not isinstance(m["meshes"], dict):
        bad("'meshes'", "a table by state")
    for state in states:
        per_state = m["meshes"].get(state)
        if not isinstance(per_state, dict):
            bad(f"'meshes'/{state!r}", "a table by organ")
        for organ in organs:
            if not isinstance(per_state.get(organ), dict) or not _is_count(per_state[organ].get("vertices")):
                bad(f"'meshes'/{state!r}/{organ!r}", "a table with a whole-number 'vertices'")
    optional = m.get("reference_only_organs", [])
    if not isinstance(optional, list) or not all(isinstance(x, str) for x in optional):
        bad("'reference_only_organs'", "a list of organ names")
    files = m["files"]
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        bad("'files'", "a table of relative paths and sha256 digests")
    for rel in files:
        parts = PurePosixPath(rel).parts
        if not parts or PurePosixPath(rel).is_absolute() or ".." in parts or "\\" in rel:
            bad(f"'files'/{rel!r}", "a path inside the bundle")
    if not isinstance(m["image"], dict):
        bad("'image'", "a table of the image geometry")
    try:
        ImageGeometry.from_json(m["image"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{where}: entry 'image' is not a valid image geometry ({type(exc).__name__}: {exc}); "
                          "the bundle is damaged, prepare it again") from None


def _is_count(v) -> bool:
    return is_whole_number(v) and v >= 0


def _validate(path: Path, manifest: dict, digest: str, *, verify_hashes: bool) -> Patient:
    where = path / MANIFEST
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(f"{where}: is not a respfit bundle manifest (format {manifest.get('format') if isinstance(manifest, dict) else None!r})")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        made = "records no format version (an early respfit's)" if version is None else f"is format version {version!r}"
        raise BundleError(f"{where}: the bundle {made}, and this respfit reads version {FORMAT_VERSION}; "
                          "prepare the bundle again with this respfit")
    for key in ("states", "reference", "organs", "tetrahedra", "meshes", "files", "image"):
        if key not in manifest:
            raise BundleError(f"{where}: lacks the {key!r} entry; the bundle is incomplete, prepare it again")
    _check_structure(where, manifest)
    if manifest["reference"] not in manifest["states"]:
        raise BundleError(f"{where}: reference state {manifest['reference']!r} is not among the states {manifest['states']}")
    files: dict = manifest["files"]
    optional = manifest.get("reference_only_organs", [])
    expected = []
    for s in manifest["states"]:
        for o in manifest["organs"]:
            if manifest["meshes"][s][o].get("file") is None:
                if s == manifest["reference"] or o not in optional:
                    raise BundleError(f"{where}: records no {o} surface in state {s!r}; the bundle is incomplete, "
                                      "prepare it again")
                continue
            expected.append(surface_path(s, o))
    for organ in manifest["tetrahedra"]:
        expected += [tetmesh_path(organ), embedding_path(organ)]
    for rel in expected:
        if rel not in files:
            raise BundleError(f"{where}: does not list {rel}; the bundle is incomplete, prepare it again")
    for rel, sha in files.items():
        file = path / rel
        if not file.is_file():
            raise BundleError(f"{file}: is missing from the bundle; prepare it again")
        if verify_hashes and file_sha256(file) != sha:
            raise BundleError(f"{file}: does not match the sha256 recorded in {MANIFEST} (changed or damaged); prepare the bundle again")
    patient = Patient(path, manifest, digest)
    for organ in patient.tet_organs:
        emb = patient.embedding(organ)
        n_ref = manifest["meshes"][patient.reference][organ]["vertices"]
        if len(emb.tet) != n_ref:
            raise BundleError(f"{path / embedding_path(organ)}: embeds {len(emb.tet)} vertices, but the reference {organ} surface has {n_ref}")
        if emb.tet.max(initial=-1) >= manifest["tetrahedra"][organ]["tets"]:
            raise BundleError(f"{path / embedding_path(organ)}: refers to tetrahedra that {tetmesh_path(organ)} does not have")
    return patient
