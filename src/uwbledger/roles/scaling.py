"""Scalability data for the report: localization rate vs n, with role allocation vs all nodes active.

Pure functions (no plotting, no I/O): the report room plots the rows. The rate
model is the radio room's air-time schedule (:func:`uwbledger.radio.schedule.
localization_rates`): k active nodes range pairwise, k (k - 1) / 2 exchanges per
round at ``f_uwb_max_hz`` exchanges per second; passive listeners overhear
every exchange and localize once per round; with all n nodes active the round
has n (n - 1) / 2 exchanges.
"""

from __future__ import annotations

import math
from typing import Iterable, TypedDict

from uwbledger.radio.schedule import localization_rates


class ScalingRow(TypedDict):
    n: int
    k: int
    f_uwb_max_hz: float
    f_loc_min_hz: float
    active_hz: float  #: each active node, with role allocation (Hz)
    passive_hz: float  #: each passive listener, with role allocation (Hz)
    min_rate_allocated_hz: float  #: the slowest node with role allocation (Hz)
    all_active_hz: float  #: each node when all n range actively (Hz)
    rate_gain: float  #: min_rate_allocated_hz / all_active_hz


def scaling_rows(ns: Iterable[int], f_uwb_max_hz: float, f_loc_min_hz: float) -> list[ScalingRow]:
    """Localization rate of every node vs n, with k = min(n, floor(f_uwb_max / f_loc_min)) active."""
    k_rule = int(math.floor(f_uwb_max_hz / f_loc_min_hz))
    rows: list[ScalingRow] = []
    for n in ns:
        k = min(n, k_rule)
        r = localization_rates(int(n), int(k), float(f_uwb_max_hz))
        slowest = min(r.active_hz, r.passive_hz) if k < n else r.active_hz
        rows.append(ScalingRow(n=int(n), k=int(k), f_uwb_max_hz=float(f_uwb_max_hz), f_loc_min_hz=float(f_loc_min_hz),
                               active_hz=r.active_hz, passive_hz=r.passive_hz, min_rate_allocated_hz=slowest,
                               all_active_hz=r.all_active_hz, rate_gain=slowest / r.all_active_hz))
    return rows
