"""Sinks every kind of session can use: the result collector (→ report), progress, pacing, range capture.

Each implements :class:`uwbledger.session.loop.Sink` (``on_tick(tick)``,
``finish()``). Sinks of other rooms: :class:`uwbledger.ros2.foxglove_live.LiveViewSink`
(Foxglove WebSocket) and :class:`uwbledger.ros2.bridge.BridgeSink` (ROS 2 over DDS).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from uwbledger.io.bags import Recording
from uwbledger.session.loop import SessionTick


@dataclass
class ChainArrays:
    """One chain's per-tick results over a session (T ticks, n nodes)."""

    est: np.ndarray  #: (T, n, 3) published positions, metres
    ok: np.ndarray  #: (T, n) bool, fresh estimate
    used: np.ndarray  #: (T, n) bool, active while measuring
    alloc: np.ndarray  #: (T, n) bool, active in the allocation computed at the tick
    alloc_lat: list[float]  #: in-process allocation durations, seconds

    def as_dict(self) -> dict:
        return {"est": self.est, "ok": self.ok, "used": self.used, "alloc": self.alloc, "alloc_lat": self.alloc_lat}


class ResultCollector:
    """Keeps every tick's estimates, roles, truth and reference allocation as arrays, for the summary and report."""

    def __init__(self, node_ids: Sequence[int]) -> None:
        self.node_ids = tuple(node_ids)
        self._index = {nid: a for a, nid in enumerate(self.node_ids)}
        self._rows: dict[str, dict[str, list]] = {}
        self._t: list[float] = []
        self._truth: list[np.ndarray | None] = []
        self._ref: list[tuple[int, ...] | None] = []

    def _mask(self, ids: Sequence[int]) -> np.ndarray:
        m = np.zeros(len(self.node_ids), bool)
        m[[self._index[i] for i in ids]] = True
        return m

    def on_tick(self, tick: SessionTick) -> None:
        self._t.append(tick.t)
        self._truth.append(None if tick.truth is None else np.array(tick.truth, dtype=float, copy=True))
        self._ref.append(tick.reference_active)
        for name, ct in tick.chains.items():
            rows = self._rows.setdefault(name, {"est": [], "ok": [], "used": [], "alloc": [], "alloc_lat": []})
            rows["est"].append(ct.est)
            rows["ok"].append(ct.ok)
            rows["used"].append(self._mask(ct.used_active))
            rows["alloc"].append(self._mask(ct.next_active))
            rows["alloc_lat"].append(ct.alloc_latency_s)

    def finish(self) -> None:
        pass

    @property
    def ticks(self) -> int:
        return len(self._t)

    @property
    def t(self) -> np.ndarray:
        """(T,) tick time stamps, seconds."""
        return np.array(self._t, dtype=float)

    def chain(self, name: str) -> ChainArrays:
        """The arrays of chain ``name``."""
        n = len(self.node_ids)
        rows = self._rows.get(name)
        if rows is None:
            z = np.zeros((0, n), bool)
            return ChainArrays(np.empty((0, n, 3)), z, z.copy(), z.copy(), [])
        return ChainArrays(np.array(rows["est"], dtype=float), np.array(rows["ok"], dtype=bool),
                           np.array(rows["used"], dtype=bool), np.array(rows["alloc"], dtype=bool),
                           list(rows["alloc_lat"]))

    def truth(self) -> np.ndarray:
        """(T, n, 3) ground truth per tick, metres (requires the source to have given it at every tick)."""
        if any(x is None for x in self._truth):
            raise ValueError("the session's source gave no ground truth for some ticks")
        return np.array(self._truth, dtype=float).reshape(len(self._truth), len(self.node_ids), 3)

    def reference_alloc(self) -> np.ndarray:
        """(T, n) bool: the reference allocation computed at each tick."""
        if any(x is None for x in self._ref):
            raise ValueError("the session computed no reference allocation for some ticks")
        return np.array([self._mask(r) for r in self._ref], dtype=bool).reshape(len(self._ref), len(self.node_ids))


class CallbackSink:
    """Calls ``fn(tick)`` after every tick (e.g. a progress bar's update or a test's probe)."""

    def __init__(self, fn: Callable[[SessionTick], None]) -> None:
        self.fn = fn

    def on_tick(self, tick: SessionTick) -> None:
        self.fn(tick)

    def finish(self) -> None:
        pass


class RealtimePacer:
    """Sleeps so the session's clock (``tick.t``, seconds) advances at ``speed`` x wall time.

    A simulated run or a replay computes far faster than real time; a live
    viewer wants the ticks at the loop rate (5 Hz at ``speed=1``). A tick handed
    over after its slot is late (``late_ticks``, ``max_lag_s``); the first time the
    loop falls more than one tick period behind, ``warn`` gets one line saying it
    cannot keep up. The pacer never skips ticks, so the results do not depend on it.
    """

    def __init__(self, speed: float = 1.0, warn: Callable[[str], None] | None = None) -> None:
        if not (speed > 0):
            raise ValueError(f"speed must be positive, got {speed!r}")
        self.speed = float(speed)
        self._warn = warn
        self._wall0: float | None = None
        self._t0 = 0.0
        self._t_prev = 0.0
        self.ticks = 0
        self.late_ticks = 0
        self.max_lag_s = 0.0
        self.warned = False

    def on_tick(self, tick: SessionTick) -> None:
        now = time.monotonic()
        t = float(tick.t)
        self.ticks += 1
        if self._wall0 is None:
            self._wall0, self._t0, self._t_prev = now, t, t
            return
        period = (t - self._t_prev) / self.speed
        self._t_prev = t
        delay = (t - self._t0) / self.speed - (now - self._wall0)
        if delay > 0:
            time.sleep(delay)
            return
        self.late_ticks += 1
        self.max_lag_s = max(self.max_lag_s, -delay)
        if -delay > period and not self.warned and self._warn is not None:
            self.warned = True
            self._warn(f"cannot keep up with {self.speed:g}x real time: tick {tick.tick} is {-delay:.2f} s "
                       f"behind schedule (the run goes on, as fast as it can, until it catches up)")

    def summary(self) -> dict:
        """How the pacing went: ticks late, the largest lag (ms), whether it kept up."""
        return {"speed": self.speed, "late_ticks": self.late_ticks, "max_lag_ms": round(self.max_lag_s * 1e3, 3),
                "kept_up": self.late_ticks == 0}

    def finish(self) -> None:
        pass


class RangeCapture:
    """Keeps the primary chain's ToF ranges of every tick, for the MCAP / bag export of a simulated run.

    :meth:`recording` returns them as a :class:`uwbledger.io.bags.Recording`
    (seconds since the session's start, metres; pairs ``i < j``).
    """

    def __init__(self) -> None:
        self._t: list[np.ndarray] = []
        self._i: list[np.ndarray] = []
        self._j: list[np.ndarray] = []
        self._r: list[np.ndarray] = []

    def on_tick(self, tick: SessionTick) -> None:
        m = tick.primary_measurements
        self._t.append(m.tof_t)
        self._i.append(m.tof_i)
        self._j.append(m.tof_j)
        self._r.append(m.tof_range)

    def finish(self) -> None:
        pass

    def recording(self) -> Recording:
        if not self._t:
            return Recording("run", {}, {})
        t, i, j, r = (np.concatenate(x) for x in (self._t, self._i, self._j, self._r))
        ok = np.isfinite(r)
        lo, hi = np.minimum(i, j)[ok], np.maximum(i, j)[ok]
        t, r = t[ok], r[ok]
        out = {}
        for a, b in sorted(set(zip(lo.tolist(), hi.tolist()))):
            sel = (lo == a) & (hi == b)
            order = np.argsort(t[sel], kind="stable")
            out[(int(a), int(b))] = (t[sel][order], r[sel][order])
        return Recording("run", out, {})
