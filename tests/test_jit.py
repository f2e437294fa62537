"""respfit._jit: where the compiled kernels are cached.

Where the cache goes is decided when the kernel modules are imported, so each case
runs in a fresh interpreter with its own environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]

_PROBE = (
    "import json, respfit._distance, respfit.model.respiration, respfit._jit as n\n"
    "paths = sorted({str(getattr(k._cache, '_cache_path', None)) for k in n.KERNELS})\n"
    "print(json.dumps({'cache_dir': str(n.cache_dir()) if n.cache_dir() else None, 'paths': paths}))\n"
)


def _probe(**env) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    full.update(env, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _PROBE], env=full, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def test_kernels_are_cached_under_xdg_cache_home(tmp_path):
    got = _probe(XDG_CACHE_HOME=str(tmp_path))
    root = tmp_path / "respfit" / "numba"
    assert got["cache_dir"] == str(root)
    assert got["paths"] and all(Path(p).parent == root for p in got["paths"]), got


def test_a_set_numba_cache_dir_is_respected(tmp_path):
    got = _probe(NUMBA_CACHE_DIR=str(tmp_path / "mine"), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    assert got["cache_dir"] == str(tmp_path / "mine")
    assert all(Path(p).parent == tmp_path / "mine" for p in got["paths"]), got


def test_a_relative_xdg_cache_home_is_ignored(tmp_path):
    got = _probe(XDG_CACHE_HOME="relative/cache", HOME=str(tmp_path))
    assert got["cache_dir"] == str(tmp_path / ".cache" / "respfit" / "numba")


def test_an_unwritable_cache_folder_falls_back_to_numbas_places(tmp_path):
    # a file where the folder should be: it cannot be created (even by root)
    (tmp_path / "file").write_text("")
    got = _probe(XDG_CACHE_HOME=str(tmp_path / "file"))
    assert got["cache_dir"] is None
    assert got["paths"] and not any(p.startswith(str(tmp_path)) for p in got["paths"]), got


def test_every_kernel_is_declared_with_the_cache(tmp_path):
    # no bare numba.njit left in the package: each kernel is cached
    for path in (REPO / "respfit").rglob("*.py"):
        if path.name == "_jit.py":
            continue
        text = path.read_text()
        assert "njit(" not in text and "@jit" not in text, f"{path}: declare kernels with respfit._jit.kernel"
