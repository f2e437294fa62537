"""respfit._lock: one writer per output, seen by a second process; a lock whose process
was killed (SIGKILL) does not block."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from respfit._lock import OutputLock, lock_path
from respfit.errors import InputError

REPO = Path(__file__).resolve().parents[1]

_HOLD = ("import sys, time\nfrom respfit._lock import OutputLock\n"
         "lock = OutputLock(sys.argv[1], what='the test output').acquire()\n"
         "print('held', flush=True)\ntime.sleep(600)\n")


def _holder(target: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(target)], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.stdout.readline().strip() == "held"
    return proc


def _wait_gone(proc: subprocess.Popen) -> None:
    proc.wait(timeout=30)


def test_a_second_process_is_refused_naming_the_holder(tmp_path):
    target = tmp_path / "fit.json"
    proc = _holder(target)
    try:
        with pytest.raises(InputError, match=rf"the test output is being written by another respfit process "
                                             rf"\(pid {proc.pid} on .*\); wait for it to finish"):
            OutputLock(target, what="the test output").acquire()
    finally:
        proc.terminate()
        _wait_gone(proc)


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    target = tmp_path / "study"
    proc = _holder(target)
    os.kill(proc.pid, signal.SIGKILL)
    _wait_gone(proc)
    assert lock_path(target).is_file()  # left behind, but no one holds it
    with OutputLock(target) as lock:
        assert str(os.getpid()) in lock.path.read_text()
    assert not lock_path(target).exists()  # released: removed


def test_two_fits_into_one_result_the_second_refused_then_free_after_a_kill(toy_bundle, tmp_path):
    """A real fit holds its result; a second fit (plain, --force or --resume) is refused
    with the running one's pid; once the first is killed, --resume takes over."""
    out = tmp_path / "same.json"
    first = subprocess.Popen([sys.executable, "-m", "respfit", "fit", str(toy_bundle.path), "-o", str(out),
                              "--budget", "100000", "--workers", "1", "--set", "population_size=8"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        deadline = time.monotonic() + 300
        while not (out.with_name(out.name + ".checkpoints") / "exhale-run00.pkl").exists():
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.2)
        for extra in ([], ["--force"], ["--resume"]):
            second = subprocess.run([sys.executable, "-m", "respfit", "fit", str(toy_bundle.path), "-o", str(out),
                                     "--budget", "100000", "--workers", "1", "--set", "population_size=8", *extra],
                                    capture_output=True, text=True, cwd=REPO, timeout=300)
            assert second.returncode == 2, (extra, second.stderr)
            assert f"being written by another respfit process (pid {first.pid}" in second.stderr, second.stderr
    finally:
        first.kill()
        first.wait(timeout=30)
    again = subprocess.run([sys.executable, "-m", "respfit", "-q", "fit", str(toy_bundle.path), "-o", str(out),
                            "--force", "--budget", "40", "--workers", "1", "--set", "population_size=8"],
                           capture_output=True, text=True, cwd=REPO, timeout=600)
    assert again.returncode == 0, again.stderr  # the killed fit's lock does not block
    assert out.is_file() and not (tmp_path / ".same.json.lock").exists()
