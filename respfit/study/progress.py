"""Progress of a study: runs done / running / left, elapsed and remaining time, as
log lines (logger ``respfit.study``) every few seconds."""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("respfit.study")


class StudyProgress:
    """Counts a study's runs and, from a thread, logs a line every ``every_s`` seconds
    when the counts have changed, and at least every ``quiet_s`` seconds otherwise
    (a long study's runs take minutes each: its log stays readable).

    ``running`` is asked of the scheduler (``running()``: how many of the study's
    tasks are executing now). The remaining time is the runs left at the rate of the
    runs finished in this call, spread over the running slots."""

    def __init__(self, total: int, *, running=None, every_s: float = 5.0, quiet_s: float = 60.0, report=None):
        self.total, self.done, self.skipped = total, 0, 0
        self.pending_patients = 0
        self._running = running or (lambda: 0)
        self.every, self.quiet = every_s, quiet_s
        self.report = report or log.info
        self.start = time.perf_counter()
        self._stop = threading.Event()
        self._thread = None
        self._lock = threading.Lock()

    def add(self, n: int) -> None:
        with self._lock:
            self.total += n

    def finished(self, n: int = 1) -> None:
        with self._lock:
            self.done += n

    def _counts(self) -> tuple:
        with self._lock:
            done, total, skipped, pending = self.done, self.total, self.skipped, self.pending_patients
        try:
            running = int(self._running())
        except Exception:  # noqa: BLE001 - the scheduler is busy or gone: say nothing about it
            running = 0
        return done, total, skipped, pending, running

    def line(self, counts: tuple | None = None) -> str:
        elapsed = time.perf_counter() - self.start
        done, total, skipped, pending, running = counts or self._counts()
        left = total - skipped - done
        ran = done
        if ran > 0 and left > 0:
            remaining = f"~{_duration(elapsed / ran * left)} left"
        elif left == 0 and not pending:
            remaining = "0 s left"
        else:
            remaining = "remaining time after the first run"
        more = f" (+ the runs of {pending} patient(s) being prepared)" if pending else ""
        return (f"study: {done + skipped}/{total} runs done ({skipped} before), {running} running, "
                f"{left} left{more}; {_duration(elapsed)} elapsed, {remaining}")

    def _loop(self) -> None:
        last, last_time = None, time.perf_counter()
        while not self._stop.wait(self.every):
            counts = self._counts()
            now = time.perf_counter()
            if counts != last or now - last_time >= self.quiet:
                self.report(self.line(counts))
                last, last_time = counts, now

    def __enter__(self):
        self.start = time.perf_counter()
        self._thread = threading.Thread(target=self._loop, name="respfit-study-progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)


def _duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"
