"""The plugin guide's example package (docs/plugins.md, "A complete minimal plugin"),
written out from the guide's own code blocks and installed with pip into a temporary
virtual environment as a third party would, appears in `respfit optimizers`, runs,
and passes respfit's conformance suite; respfit's own environment does not see it.

The temporary environment reuses this one's packages (a .pth file that adds its
site-packages) and builds the plugin without network access
(``pip install --no-deps --no-build-isolation --no-index``), which is what the
guide's ``requires = ["setuptools>=70.1"]`` must allow (older setuptools cannot
build a wheel without the separate 'wheel' package).
"""

from __future__ import annotations

import re
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from respfit.optimizers import available_optimizers

pytestmark = pytest.mark.slow  # builds a package and a venv: about half a minute

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def guide_files() -> dict[str, str]:
    """The example package's files, exactly as the guide prints them."""
    text = GUIDE.read_text()
    files = {}
    for path in ("pyproject.toml", "src/respfit_onefifth/__init__.py", "tests/test_conformance.py"):
        m = re.search(rf"`{re.escape(path)}`:\s*```\w*\n(.*?)```", text, re.S)
        assert m, f"docs/plugins.md has no code block for {path}"
        files[path] = m.group(1)
    return files


def _setuptools_builds_wheels() -> str | None:
    import importlib.util

    import setuptools

    major_minor = tuple(int(p) for p in setuptools.__version__.split(".")[:2])
    if major_minor >= (70, 1) or importlib.util.find_spec("wheel") is not None:
        return None
    return (f"building a wheel offline needs setuptools >= 70.1 (what the guide requires); this environment "
            f"has setuptools {setuptools.__version__}")


def test_the_guide_requires_a_setuptools_that_builds_wheels_itself():
    assert 'requires = ["setuptools>=70.1"]' in guide_files()["pyproject.toml"]


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    reason = _setuptools_builds_wheels()
    if reason:
        pytest.skip(reason)
    root = tmp_path_factory.mktemp("plugin-env")
    source = root / "respfit-onefifth"
    for path, text in guide_files().items():
        (source / path).parent.mkdir(parents=True, exist_ok=True)
        (source / path).write_text(text)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    parents = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    (Path(purelib) / "_respfit_parent_env.pth").write_text(
        "import site; " + "; ".join(f"site.addsitedir({p!r})" for p in parents) + "\n")
    proc = subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                           "--disable-pip-version-check", "-q", str(source)], capture_output=True, text=True)
    assert proc.returncode == 0, f"pip install of the guide's example failed:\n{proc.stdout}\n{proc.stderr}"
    return python, source


def test_installed_example_is_listed_by_respfit_optimizers(plugin_env):
    python, _ = plugin_env
    out = subprocess.run([str(python), "-m", "respfit", "optimizers"], check=True, capture_output=True,
                         text=True).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("one-fifth"))
    assert "respfit-onefifth 0.1.0" in line and "status" not in out  # every optimiser loaded: no status column
    wide = subprocess.run([str(python), "-m", "respfit", "-v", "optimizers"], check=True, capture_output=True,
                          text=True).stdout
    assert any(ln.startswith("one-fifth") and " ok " in ln for ln in wide.splitlines())
    assert any(ln.startswith("adaptive-ea") and " ok " in ln for ln in wide.splitlines())
    detail = subprocess.run([str(python), "-m", "respfit", "optimizers", "one-fifth"], check=True,
                            capture_output=True, text=True).stdout
    assert "fitness by default: the plain weighted sum" in detail and "min_step" in detail


def test_installed_example_runs_and_passes_the_conformance_suite(plugin_env):
    python, source = plugin_env
    code = ("import json\n"
            "from respfit.optimizers import optimize\n"
            "r = optimize(lambda X: ((X - 1.0) ** 2).sum(axis=1), [(-5, 5)] * 5, 'one-fifth', budget=3000,"
            " seed=0, vectorized=True)\n"
            "json.dumps(r.to_dict())\n"
            "print(r.fitness, r.evaluations, r.history[-1].info['sigma'])\n")
    out = subprocess.run([str(python), "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert float(out[0]) < 1e-3 and int(out[1]) == 3000 and float(out[2]) > 0
    proc = subprocess.run([str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider", str(source / "tests")],
                          capture_output=True, text=True, cwd=source)
    assert proc.returncode == 0, proc.stdout[-3000:]
    from respfit.testing import CHECKS

    assert f"{len(CHECKS)} passed" in proc.stdout


def test_respfit_itself_does_not_install_the_example():
    assert "one-fifth" not in {i.name for i in available_optimizers(refresh=True)}
