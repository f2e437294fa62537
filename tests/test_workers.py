"""respfit._workers: no process outlives the respfit command that started it.

The commands run for real (``python -m respfit ...`` subprocesses with two workers)
and are SIGKILLed mid-work; then /proc is scanned for any process still carrying
the command's unique environment tag: pool workers, the multiprocessing resource
tracker, anything the command started. Linux only (/proc).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from respfit._workers import die_with_parent, init_worker, usable_cores

REPO = Path(__file__).resolve().parents[1]
TAG = "RESPFIT_TEST_PROCESS_TAG"

pytestmark = pytest.mark.skipif(not Path("/proc/self/environ").is_file(), reason="needs Linux /proc")


def _tagged(tag: str) -> dict[int, str]:
    """pid -> command line of every live (not zombie) process whose environment holds ``TAG=tag``."""
    needle = f"{TAG}={tag}".encode()
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:  # gone meanwhile, or not ours
            continue
        if state not in ("Z", "X"):
            found[int(entry.name)] = cmdline
    return found


class _Command:
    """``python -m respfit ARGS`` in ``cwd`` with a unique tag in its environment;
    its stderr is collected line by line."""

    def __init__(self, args: list[str], cwd: Path):
        self.tag = uuid.uuid4().hex
        env = dict(os.environ, **{TAG: self.tag, "PYTHONPATH": os.pathsep.join(
            p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)})
        self.proc = subprocess.Popen([sys.executable, "-m", "respfit", *args], cwd=cwd, env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def children(self) -> dict[int, str]:
        return {pid: cmd for pid, cmd in _tagged(self.tag).items() if pid != self.proc.pid}

    def wait_for(self, condition, what: str, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if self.proc.poll() is not None:
                pytest.fail(f"the command ended (exit {self.proc.returncode}) before {what}:\n" + "\n".join(self.lines[-20:]))
            if time.monotonic() > deadline:
                self.kill()
                pytest.fail(f"no {what} within {timeout:.0f} s:\n" + "\n".join(self.lines[-20:]))
            time.sleep(0.02)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def survivors(self, timeout: float = 15.0) -> dict[int, str]:
        """The tagged processes still alive ``timeout`` s after the command died."""
        deadline = time.monotonic() + timeout
        while (left := _tagged(self.tag)) and time.monotonic() < deadline:
            time.sleep(0.1)
        for pid in left:  # leave the machine clean even when the test fails
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        return left


def _workers_of(command: _Command) -> int:
    """How many of the command's children are multiprocessing pool workers."""
    return sum("multiprocessing" in cmd and "resource_tracker" not in cmd for cmd in command.children().values())


def _say(left: dict[int, str]) -> str:
    return "still running after the command was killed: " + "; ".join(f"{pid}: {cmd}" for pid, cmd in left.items())


@pytest.fixture(scope="module")
def phantom(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("workers")
    subprocess.run([sys.executable, "-m", "respfit", "-q", "phantom", "--case", "A", "--scale", "0.35", "-o", "ph"],
                   cwd=folder, check=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    return folder


@pytest.fixture(scope="module")
def bundle(phantom) -> Path:
    subprocess.run([sys.executable, "-m", "respfit", "-q", "prepare", "ph/inhale.nii.gz", "ph/exhale.nii.gz",
                    "-o", "bundle", "--workers", "1"], cwd=phantom, check=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    return phantom / "bundle"


def test_killed_prepare_leaves_no_process(phantom):
    # killed the moment its two workers exist: they are still starting (importing),
    # before their initializer could arm the parent-death signal
    cmd = _Command(["prepare", "ph/inhale.nii.gz", "ph/exhale.nii.gz", "-o", "killed-bundle", "--workers", "2"],
                   cwd=phantom)
    cmd.wait_for(lambda: _workers_of(cmd) >= 2, "two prepare workers", timeout=120)
    cmd.kill()
    left = cmd.survivors()
    assert not left, _say(left)


@pytest.mark.slow  # a first run compiles the kernels (about a minute)
def test_killed_fit_leaves_no_process(bundle):
    # killed mid-fit, its two workers evaluating a generation
    cmd = _Command(["fit", str(bundle), "--workers", "2", "--budget", "100000", "-o", "killed-fit.json"],
                   cwd=bundle.parent)
    cmd.wait_for(lambda: any(" evals, " in line for line in cmd.lines), "first generation")
    assert _workers_of(cmd) == 2, cmd.children()
    cmd.kill()
    left = cmd.survivors()
    assert not left, _say(left)


@pytest.mark.slow
def test_killed_demo_leaves_no_process(tmp_path):
    cmd = _Command(["demo", "-o", "demo", "--workers", "2"], cwd=tmp_path)
    cmd.wait_for(lambda: any(" evals, " in line for line in cmd.lines), "the demo's first generation")
    cmd.kill()
    left = cmd.survivors()
    assert not left, _say(left)


def _orphan(ready: str, initializer: str) -> None:
    """The target of the spawned child below: run ``initializer``, say so in the file
    ``ready``, wait."""
    {"init_worker": init_worker, "die_with_parent": die_with_parent}[initializer]()
    Path(ready).write_text(str(os.getpid()))
    time.sleep(60)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.mark.parametrize("initializer", ["init_worker", "die_with_parent"])
def test_a_worker_ends_when_its_parent_is_killed(tmp_path, initializer):
    # the mechanism alone: a parent starts a spawned child that runs the initializer,
    # then the parent is SIGKILLed; the child must end within seconds
    script = tmp_path / "parent.py"
    script.write_text(
        "import multiprocessing, sys, time\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from test_workers import _orphan\n"
        "if __name__ == '__main__':\n"
        "    multiprocessing.get_context('spawn').Process(target=_orphan, args=sys.argv[2:]).start()\n"
        "    time.sleep(60)\n")
    ready = tmp_path / "ready"
    parent = subprocess.Popen([sys.executable, str(script), str(Path(__file__).parent), str(ready), initializer],
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    deadline = time.monotonic() + 60
    while not (ready.is_file() and ready.read_text()) and parent.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if not ready.is_file():
        parent.kill()
        pytest.fail(f"the child never said it was ready (parent exit {parent.poll()})")
    child = int(ready.read_text())
    assert _alive(child)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    survived = _alive(child)
    if survived:
        os.kill(child, signal.SIGKILL)
    assert not survived, f"the child {child} outlived its killed parent"


def test_usable_cores_is_the_affinity():
    assert usable_cores() == len(os.sched_getaffinity(0)) >= 1
