"""What the organisations record each tick, honest or lying, and what the defence does with suspects.

A session's primary chain (the one on the ledger) asks :class:`Owners` three
things per tick:

- ``anchors_of(t)``: the listeners' TDoA anchors are the active nodes'
  positions *as their owners record them*; with the defence on, a suspect's
  record is not used (the chain's own estimate of it instead);
- ``recorded(t, est)``: the positions (n, 3) m each owner records (a liar's
  lie applied, :class:`uwbledger.sim.adversary.Adversary`);
- ``evidence(t, meas)``: the ranges its nodes measured (``trust:RecordTick``),
  None when the defence is off (plain ``pathtracking:RecordPositions``).

After the tick, ``end_tick(est, suspects)`` keeps the estimates (for a replay
lie) and the ledger's suspects (for the next tick's anchors).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from uwbledger.radio.measurements import TickMeasurements
from uwbledger.sim.adversary import Adversary
from uwbledger.trust import tick_ranges, tick_tdoa


class Owners:
    """The owners' records of one chain: ``adversary`` (None: all honest), ``defence`` (evidence recorded,
    suspects' records not used as anchors)."""

    def __init__(self, node_ids: Sequence[int], adversary: Adversary | None, defence: bool) -> None:
        self.node_ids = tuple(int(n) for n in node_ids)
        self.adversary = adversary
        self.defence = bool(defence)
        self.suspects: tuple[int, ...] = ()  #: the ledger's suspects after the last tick (ids)

    def recorded(self, t: float, est: np.ndarray) -> np.ndarray:
        """The positions (n, 3) m the owners record at ``t`` s for the estimates ``est``."""
        return est if self.adversary is None else self.adversary.apply(t, est)

    def anchors_of(self, t: float) -> Callable[[np.ndarray], np.ndarray] | None:
        """``localize_tick``'s ``anchors_of`` for time ``t`` s; None when the records are the estimates."""
        if self.adversary is None and not (self.defence and self.suspects):
            return None
        rows = [self.node_ids.index(s) for s in self.suspects] if self.defence else []

        def anchors(est: np.ndarray) -> np.ndarray:
            rec = self.recorded(t, est)
            if rows:  # a suspect's record is not an anchor: the chain's own estimate instead
                rec = np.array(rec, dtype=np.float64, copy=True)
                rec[rows] = est[rows]
            return rec

        return anchors

    def evidence(self, t: float, meas: TickMeasurements) -> list[tuple[int, int, float]] | None:
        """The ranges ``(from, to, m)`` the owners record at ``t`` s; None with the defence off."""
        if not self.defence:
            return None
        ranges = tick_ranges(meas)
        return ranges if self.adversary is None else self.adversary.evidence(t, ranges)

    def tdoa(self, t: float, meas: TickMeasurements) -> list[tuple[int, int, int, float]] | None:
        """The passive listeners' TDoA ``(listener, i, j, m)`` the owners record at ``t`` s (tick
        medians, as heard); None with the defence off."""
        return tick_tdoa(meas) if self.defence else None

    def end_tick(self, est: np.ndarray, suspects: Sequence[int]) -> None:
        """After the tick: keep ``est`` (n, 3) m for a replay lie and the ledger's ``suspects``."""
        if self.adversary is not None:
            self.adversary.remember(est)
        self.suspects = tuple(sorted(int(s) for s in suspects))
