"""Operating-system faults on a user's output paths, command by command: a read-only
file system and a full disk are one line naming the path and what to do, exit code 2,
and nothing half-written.

The faults are real: each command runs in a private mount namespace (``unshare -rm``)
where its output folder is a fresh tmpfs, mounted read-only or a few kilobytes large,
so the kernel itself refuses the writes (EROFS, ENOSPC), for root as for anyone. Where
the machine cannot make such a namespace the tests skip, saying so."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_SCRIPT = ('opts=$1; dir=$2; shift 2; mount -t tmpfs -o "$opts" tmpfs "$dir" || exit 97; "$@"; rc=$?; '
           'echo "LEFT:$(find "$dir" -mindepth 1 | head -5 | tr "\\n" " ")"; exit $rc')


def _namespaces_work() -> str | None:
    if shutil.which("unshare") is None:
        return "no unshare(1) on this machine"
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o ro tmpfs /mnt"], capture_output=True)
    if probe.returncode != 0:
        return ("this machine cannot make a private mount namespace (unshare -rm: "
                f"{probe.stderr.decode(errors='replace').strip()})")
    return None


pytestmark = pytest.mark.skipif(_namespaces_work() is not None, reason=str(_namespaces_work()))


def respfit_on(folder: Path, mount: str, *args: str, timeout: float = 600):
    """Run ``respfit ARGS`` with ``folder`` a tmpfs mounted with ``mount`` options;
    return (exit code, stderr lines, what is left in the folder afterwards)."""
    folder.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["unshare", "-rm", "sh", "-c", _SCRIPT, "sh", mount, str(folder), sys.executable, "-m",
                           "respfit", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert done.returncode != 97, done.stderr
    left = done.stdout.rsplit("LEFT:", 1)[-1].split()
    return done.returncode, [line for line in done.stderr.splitlines() if line.strip()], left


def _one_line_error(code, err, *words):
    assert code == 2, err
    errors = [line for line in err if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err), err
    for w in words:
        assert w in errors[0], (w, errors[0])
    return errors[0]


@pytest.fixture(scope="module")
def fitted(toy_bundle, tmp_path_factory):
    """A short fit of the toy bundle (its result file) for show and export."""
    from respfit.cli import main

    out = tmp_path_factory.mktemp("faults") / "fit.json"
    assert main(["-q", "fit", str(toy_bundle.path), "--budget", "40", "--workers", "1", "-o", str(out),
                 "--set", "population_size=8"]) == 0
    return out


def commands(toy_pair, toy_bundle, fitted, study_file, out: Path) -> dict:
    """Each command's arguments, writing under ``out``."""
    return {
        "phantom": ["phantom", "--scale", "0.25", "-o", str(out / "ph")],
        "prepare": ["prepare", str(toy_pair / "inhale.nii.gz"), str(toy_pair / "exhale.nii.gz"), "-o",
                    str(out / "bundle"), "--workers", "1"],
        "fit": ["fit", str(toy_bundle.path), "--budget", "40", "--workers", "1", "--set", "population_size=8",
                "-o", str(out / "fit.json")],
        "show": ["show", str(fitted), "-o", str(out / "report")],
        "export": ["export", str(fitted), "-o", str(out / "export"), "--spacing", "6"],
        "evaluate": ["evaluate", str(toy_bundle.path), "-o", str(out / "errors")],
        "simulate": ["simulate", str(toy_bundle.path), "--params", str(fitted), "-o", str(out / "sim")],
        "study": ["study", str(study_file), "-o", str(out / "study"), "--workers", "1"],
        "demo": ["demo", "-o", str(out / "demo"), "--budget", "40", "--workers", "1"],
    }


@pytest.fixture(scope="module")
def study_file(toy_bundle, tmp_path_factory):
    path = tmp_path_factory.mktemp("faults-study") / "tiny.toml"
    path.write_text(f'budget = 20\nseeds = 1\n[[patients]]\nname = "toy"\nbundle = "{toy_bundle.path}"\n'
                    '[[optimizers]]\nname = "random-search"\nsettings = { batch_size = 10 }\n'
                    '[fairness]\nenabled = false\n', encoding="utf-8")
    return path


@pytest.mark.parametrize("command", ["phantom", "prepare", "fit", "show", "export", "evaluate", "simulate", "study",
                                     "demo"])
def test_a_read_only_output_folder_is_refused_before_any_work(command, toy_pair, toy_bundle, fitted, study_file,
                                                              tmp_path):
    out = tmp_path / "ro"
    args = commands(toy_pair, toy_bundle, fitted, study_file, out)[command]
    code, err, left = respfit_on(out, "ro", *args)
    _one_line_error(code, err, str(out), "read-only", "write somewhere else")
    assert left == []


@pytest.mark.parametrize("command", ["phantom", "prepare", "fit", "show", "export"])
def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(command, toy_pair, toy_bundle, fitted, study_file,
                                                                 tmp_path):
    out = tmp_path / "full"
    args = commands(toy_pair, toy_bundle, fitted, study_file, out)[command]
    code, err, left = respfit_on(out, "size=8k", *args)
    _one_line_error(code, err, "No space left on device", "the disk is full")
    assert not [f for f in left if f.endswith((".tmp", ".partial")) or ".partial/" in f], left
    if command == "fit":  # the interrupted fit's checkpoints (complete files) may stay: it resumes
        assert all("fit.json.checkpoints" in f for f in left), left
    else:
        assert left == [], left
