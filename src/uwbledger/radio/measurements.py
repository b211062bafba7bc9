"""What the radio delivers during one tick, whatever produced it (simulator, recording, live ranges).

Every source of the session loop -- the simulator (:mod:`uwbledger.sim.measurements`),
a recording and live ROS 2 ranges (:mod:`uwbledger.session`) -- yields this
type; localization (:func:`uwbledger.localization.localize_tick`) consumes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TickMeasurements:
    """Everything the radio delivered during one tick (node ids 1-based, metres, seconds).

    ``tof_*`` have one entry per two-way exchange; ``tdoa_*`` one entry per
    (exchange, listener).
    """

    tick: int
    t: float  #: end of the measurement window, seconds (the tick's time stamp)
    active_ids: tuple[int, ...]  #: nodes ranging actively during this tick
    passive_ids: tuple[int, ...]  #: listeners during this tick
    tof_t: np.ndarray  #: (E,) exchange start times, s
    tof_i: np.ndarray  #: (E,) initiator ids
    tof_j: np.ndarray  #: (E,) responder ids
    tof_range: np.ndarray  #: (E,) measured range, m
    tdoa_t: np.ndarray  #: (M,) exchange start times, s
    tdoa_l: np.ndarray  #: (M,) listener ids
    tdoa_i: np.ndarray  #: (M,) initiator ids
    tdoa_j: np.ndarray  #: (M,) responder ids
    tdoa_diff: np.ndarray  #: (M,) |p_l - p_j| - |p_l - p_i| measured, m
