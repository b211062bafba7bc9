"""Byzantine robots in the simulator: an organisation that lies about its node's positions or ranges.

The simulation knows the truth, so the defence can be scored. Kinds (from a
scenario's ``[adversary]`` table, :class:`uwbledger.scenario.AdversarySpec`):

- ``offset``: the liars' organisations record their nodes' positions moved by
  ``magnitude * direction`` (m, relative UWB frame); the radio is honest.
  Two or more liars with the same offset is a *collusion*: a common translation
  keeps their mutual distances, so their ranges to each other stay consistent.
- ``ranges``: the liars' organisations serve every range their nodes take part
  in ``magnitude`` m long: the localization takes those reports (every chain
  ranges with the inflated value) and the liars' records on the ledger carry
  them, while the honest end of each exchange records what its node measured
  (:meth:`Adversary.evidence`); the radio itself, and so the TDoA the listeners
  hear, is honest. Positions are recorded as estimated.
- ``delay``: the liars delay their two-way-ranging transmissions against what
  they report (distance enlargement on the air): every range they take part in
  reads ``magnitude`` m long at *both* ends (the records agree), and a
  listener overhearing the exchange times the same late transmission: its
  range difference ``|p_l - p_j| - |p_l - p_i|`` reads ``magnitude`` m more
  when the liar is the responder ``j``, less when it is the initiator ``i``.
- ``recorded-ranges``: the radio and the reports are honest, but the liars'
  organisations record every range their nodes measured ``magnitude`` m long
  on the ledger only; the other end's record of the same exchange contradicts it.
- ``replay``: the liars record the position their node had ``magnitude`` s
  earlier (their own estimate then) instead of the current one.

Before the schedule's first time nobody lies; the magnitude of a step holds
until the next step.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
from typing import Sequence

import numpy as np

from uwbledger.scenario import AdversarySpec
from uwbledger.radio.measurements import TickMeasurements


class Adversary:
    """Applies one :class:`AdversarySpec` tick by tick (state: the liars' past estimates, for replay).

    Per tick: :meth:`measurements` on the radio's output, :meth:`apply` to the
    estimates (what gets recorded), then :meth:`remember` the estimates."""

    def __init__(self, spec: AdversarySpec, node_ids: Sequence[int], loop_hz: float):
        self.spec = spec
        self.node_ids = tuple(node_ids)
        self.rows = np.array([self.node_ids.index(n) for n in spec.nodes], dtype=np.int64)
        self.loop_hz = float(loop_hz)
        lags = [m for _, m in spec.schedule] if spec.kind == "replay" else [0.0]
        self._past: deque[np.ndarray] = deque(maxlen=max(int(round(max(lags) * self.loop_hz)), 1))

    def magnitude(self, t: float) -> float:
        """The lie's magnitude at time ``t`` s (0 before it starts): m, or the replay lag in s."""
        mag = 0.0
        for t0, m in self.spec.schedule:
            if t >= t0:
                mag = m
        return mag

    def lying(self, t: float) -> bool:
        return t >= self.spec.start_s and self.magnitude(t) > 0

    def measurements(self, meas: TickMeasurements) -> TickMeasurements:
        """``meas`` as the localization receives it: the liars' ranges served long (kind ``ranges``),
        or their transmissions delayed on the air (kind ``delay``: ranges long, TDoA shifted)."""
        if self.spec.kind not in ("ranges", "delay") or not len(meas.tof_t):
            return meas
        liars = np.asarray(self.spec.nodes, dtype=np.int64)
        liar = np.isin(meas.tof_i, liars) | np.isin(meas.tof_j, liars)
        extra = np.array([self.magnitude(float(t)) for t in meas.tof_t]) * liar
        out = replace(meas, tof_range=meas.tof_range + extra)
        if self.spec.kind == "delay" and len(meas.tdoa_t):
            sign = np.isin(meas.tdoa_j, liars).astype(np.float64) - np.isin(meas.tdoa_i, liars)
            mag = np.array([self.magnitude(float(t)) for t in meas.tdoa_t])
            out = replace(out, tdoa_diff=meas.tdoa_diff + sign * mag)
        return out

    def evidence(self, t: float, ranges: Sequence[tuple[int, int, float]]) -> list[tuple[int, int, float]]:
        """The ranges ``(from, to, m)`` as the organisations record them at time ``t`` s, given the
        tick's ranges as the localization received them (:meth:`measurements` applied)."""
        mag = self.magnitude(t)
        liars = set(self.spec.nodes)
        if self.spec.kind == "recorded-ranges" and mag > 0:
            return [(a, b, r + mag if a in liars else r) for a, b, r in ranges]
        if self.spec.kind == "ranges" and mag > 0:  # the honest end records what its node measured
            return [(a, b, r - mag if b in liars and a not in liars else r) for a, b, r in ranges]
        return list(ranges)

    def remember(self, est: np.ndarray) -> None:
        """Keep this tick's estimates (n, 3) m: what a replay re-records later. Once per tick, in order."""
        self._past.append(np.asarray(est, dtype=np.float64)[self.rows].copy())

    def apply(self, t: float, est: np.ndarray) -> np.ndarray:
        """The positions (n, 3) m the organisations record at time ``t`` s, given the estimates ``est``."""
        est = np.asarray(est, dtype=np.float64)
        mag = self.magnitude(t)
        if mag <= 0 or self.spec.kind in ("ranges", "delay", "recorded-ranges"):
            return est
        out = est.copy()
        if self.spec.kind == "offset":
            out[self.rows, 0] += mag * self.spec.direction[0]
            out[self.rows, 1] += mag * self.spec.direction[1]
        elif self._past:  # replay: the estimate of round(lag * loop_hz) ticks ago (the oldest kept, early on)
            lag = min(max(int(round(mag * self.loop_hz)), 1), len(self._past))
            out[self.rows] = self._past[-lag]
        return out
