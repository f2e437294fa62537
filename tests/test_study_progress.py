"""The study's progress lines: what they say, and when they are written."""

from __future__ import annotations

import time

from respfit.study.progress import StudyProgress


def _wait_for(lines, n, timeout=10.0):
    end = time.monotonic() + timeout
    while len(lines) < n and time.monotonic() < end:
        time.sleep(0.01)
    return len(lines)


def test_a_line_is_written_when_the_counts_change_not_on_every_tick():
    lines = []
    with StudyProgress(4, every_s=0.01, quiet_s=1e6, report=lines.append) as progress:
        assert _wait_for(lines, 1) == 1
        time.sleep(0.3)  # about 30 ticks with nothing new: no new line
        assert len(lines) == 1 and lines[0].startswith("study: 0/4 runs done")
        progress.finished()
        assert _wait_for(lines, 2) == 2 and lines[1].startswith("study: 1/4 runs done")


def test_an_unchanged_study_still_says_so_every_quiet_interval():
    lines = []
    with StudyProgress(4, every_s=0.01, quiet_s=0.05, report=lines.append):
        assert _wait_for(lines, 3) == 3
    assert len(set(line.split(";")[0] for line in lines)) == 1  # the same counts, repeated


def test_no_remaining_time_is_claimed_while_patients_are_being_prepared():
    progress = StudyProgress(0)
    progress.pending_patients = 2
    assert progress.line().endswith("remaining time after the first run")
    assert "(+ the runs of 2 patient(s) being prepared)" in progress.line()
    progress.pending_patients = 0
    assert progress.line().endswith("0 s left")
