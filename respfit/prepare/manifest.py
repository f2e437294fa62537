"""The manifest of a bundle (``patient.json``): inputs, geometry, label map, settings,
per-mesh quality, the field of view, versions and the sha256 of every file."""

from __future__ import annotations

import platform
from dataclasses import asdict
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

from .. import patient as bundle
from .._version import __version__
from .settings import REFERENCE_ONLY_ORGANS
from .staging import OWNER_FILE

_LIBRARIES = ("numpy", "scipy", "scikit-image", "SimpleITK", "pymeshlab", "fast-simplification", "gmsh",
              "trimesh", "pytetwild", "meshio")


def _library_versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:  # pragma: no cover
            versions[name] = None
    return versions


def build_manifest(sources, label_map, choice, organs, reference, settings, state_reports, tet_reports,
              staging: Path, elapsed: float) -> dict:
    files = {}
    for path in sorted(staging.rglob("*")):
        rel = path.relative_to(staging).as_posix()
        if path.is_file() and not rel.startswith(".scratch/") and rel not in (bundle.MANIFEST, OWNER_FILE):
            files[rel] = bundle.file_sha256(path)
    states = [s.name for s in sources]
    warnings = []
    if len(states) == 1:
        warnings.append(f"one breathing state only ({states[0]}): 'respfit fit' needs a second state to match; "
                        "prepare again with one label volume per state (or a 4D file)")
    warnings += [w for s in states for r in state_reports[s]["organs"].values() for w in r["warnings"]]
    warnings += [r["warning"] for r in tet_reports.values() if r.get("warning")]
    unique_inputs = {}
    for s in sources:
        unique_inputs.setdefault(str(s.path.resolve()), s.sha256)
    return {
        "format": bundle.FORMAT,
        "format_version": bundle.FORMAT_VERSION,
        "respfit_version": __version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "libraries": _library_versions(),
        "inputs": [{"path": p, "sha256": h} for p, h in unique_inputs.items()],
        "image": sources[0].geometry.to_json(),
        "pixel_type": sources[0].pixel_type,
        "label_map": {**label_map.to_json(), "requested": choice["requested"], "reason": choice["reason"]},
        "states": states,
        "state_sources": {s.name: {"input": str(s.path.resolve()), "phase": s.phase} for s in sources},
        "reference": reference,
        "organs": list(organs),
        "settings": asdict(settings),
        "meshes": {s: state_reports[s]["organs"] for s in states},
        "field_of_view": {s.name: {"extent": s.geometry.extent_json(),
                                   "border_faces": {o: r["border_faces"] for o, r in state_reports[s.name]["organs"].items()},
                                   **({"scanned_box": state_reports[s.name]["scanned_box"]}
                                      if state_reports[s.name].get("scanned_box") else {})}
                          for s in sources},
        "reference_only_organs": [o for o in REFERENCE_ONLY_ORGANS if o in organs],
        "tetrahedra": tet_reports,
        "files": files,
        "warnings": warnings,
        "timings_s": {"total": round(elapsed, 3),
                      "states": {s: state_reports[s]["time_s"] for s in states},
                      "tetrahedra": {o: r["time_s"] for o, r in tet_reports.items()}},
    }
