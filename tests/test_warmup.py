"""respfit.warmup: every kernel a fit uses compiled once, up front, and said once.

Each case runs in a fresh interpreter with its own cache folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    from respfit.phantom import make_phantom
    from respfit.prepare import prepare

    folder = tmp_path_factory.mktemp("numba")
    make_phantom(folder / "ph", case="A", scale=0.35)
    return prepare([folder / "ph" / "inhale.nii.gz", folder / "ph" / "exhale.nii.gz"], folder / "bundle", workers=1).path


_AFTER_WARM_UP = (
    "import json, sys, time\n"
    "from numba.core import event\n"
    "from respfit.warmup import warm_up, kernels_cached\n"
    "said = []\n"
    "spent = warm_up(sys.argv[1], 'exhale', workers=int(sys.argv[2]), report=said.append)\n"
    "compiled = []\n"
    "class L(event.Listener):\n"
    "    def on_start(self, ev): compiled.append(ev.data['dispatcher'].py_func.__qualname__)\n"
    "    def on_end(self, ev): pass\n"
    "event.register('numba:compile', L())\n"
    "import numpy as np\n"
    "from respfit.patient import load_patient\n"
    "from respfit.problem import RespirationProblem\n"
    "p = RespirationProblem(load_patient(sys.argv[1]), 'exhale')\n"
    "p.identity_report()\n"
    "x = np.asarray(p.bounds).mean(axis=1)\n"
    "p.errors(x); p.report(x)\n"
    "print(json.dumps({'said': said, 'compiled': compiled, 'cached': kernels_cached()}))\n"
)


def _warm_up_then_fit_step(bundle: Path, cache: Path, workers: int) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _AFTER_WARM_UP, str(bundle), str(workers)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.slow  # compiles every kernel into an empty cache (about a minute)
@pytest.mark.parametrize("workers", [2])
def test_warm_up_compiles_everything_a_fit_uses_and_says_so_once(bundle, tmp_path, workers):
    first = _warm_up_then_fit_step(bundle, tmp_path / "cache", workers)
    assert len(first["said"]) == 1 and "compiling the model's kernels (first run only" in first["said"][0]
    # the fit's own steps then load everything: nothing is compiled after the warm-up
    assert first["compiled"] == [] and first["cached"], first
    second = _warm_up_then_fit_step(bundle, tmp_path / "cache", workers)
    assert second["said"] == [] and second["compiled"] == [], second
