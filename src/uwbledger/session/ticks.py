"""Tick time of the session loop: every tick measured and summarised.

A tick's time runs from the start of its measurement to the end of its ledger round trip (the
sinks excluded), by wall clock and by the CPU time of the calling thread; ``period_s`` (1 /
loop_hz, 0.2 s at 5 Hz) is its budget. :meth:`TickClock.summary` gives the median, the 99th
percentile, the maximum and how many ticks took longer than the period -- the ticks a live
team could not have kept up with. Pacing to real time is a sink
(:class:`uwbledger.session.sinks.RealtimePacer`).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


class TickClock:
    """Per-tick wall and CPU time of a loop whose ticks are ``period_s`` (s) apart."""

    def __init__(self, period_s: float, *, clock: Callable[[], float] = time.perf_counter,
                 cpu: Callable[[], float] = time.thread_time) -> None:
        if not (np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"tick period must be a positive number of seconds, got {period_s!r}")
        self.period_s = float(period_s)
        self._clock, self._cpu = clock, cpu
        self.wall_s: list[float] = []
        self.cpu_s: list[float] = []
        self._w = self._c = 0.0

    def start(self) -> None:
        """Call at the start of every tick."""
        self._w, self._c = self._clock(), self._cpu()

    def stop(self) -> None:
        """Call at the end of every tick."""
        self.wall_s.append(self._clock() - self._w)
        self.cpu_s.append(self._cpu() - self._c)

    def summary(self) -> dict:
        """Tick-time figures (ms) for summary.json: p50, p99, max, ticks over the period, totals (s)."""
        w = np.asarray(self.wall_s) * 1e3
        c = np.asarray(self.cpu_s) * 1e3

        def q(x: np.ndarray, p: float) -> float:
            return round(float(np.percentile(x, p)), 3) if len(x) else 0.0

        return {"what": "each tick from its measurement to the end of its ledger round trip (sinks excluded), "
                        "main thread; wall clock and the thread's CPU time, ms",
                "period_ms": round(self.period_s * 1e3, 3), "ticks": len(w),
                "wall_p50_ms": q(w, 50), "wall_p99_ms": q(w, 99),
                "wall_max_ms": round(float(w.max()), 3) if len(w) else 0.0,
                "cpu_p50_ms": q(c, 50), "cpu_p99_ms": q(c, 99),
                "over_period": int((w > self.period_s * 1e3).sum()),
                "wall_total_s": round(float(w.sum()) / 1e3, 4), "cpu_total_s": round(float(c.sum()) / 1e3, 4)}
