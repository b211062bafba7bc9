"""The tick's UWB measurements: the radio model on the air-time schedule.

During one loop period (``1 / loop_hz`` s) the active nodes range pairwise,
round after round, at ``f_uwb_max_hz`` exchanges per second
(:class:`uwbledger.radio.Schedule`). Every exchange yields one SS-TWR range
(ToF) between its two active nodes and, at every passive listener, one TDoA
range difference ``|p_l - p_j| - |p_l - p_i|`` (metres). True positions are
taken at the exchange's start time from the simulated trajectory (world frame
= relative UWB frame, metres).

Per-node antenna-delay biases are drawn once per run (:func:`draw_node_biases`)
and stay constant, like a real deployment's miscalibration.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from uwbledger.radio import RadioParams, Schedule, draw_node_biases, round_pairs, simulate_tdoa, simulate_tof
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.sim.robots import Trajectory


class MeasurementSimulator:
    """Generates :class:`TickMeasurements` from a trajectory and a radio model.

    Deterministic given ``rng``; one simulator per UWB chain (each chain has its
    own active set and so its own measurements).
    """

    def __init__(self, traj: Trajectory, params: RadioParams, rng: np.random.Generator,
                 f_uwb_max_hz: float, node_biases: dict[int, float] | None = None):
        self.traj = traj
        self.params = params
        self.rng = rng
        self.f_uwb_max_hz = float(f_uwb_max_hz)
        self.node_ids = tuple(traj.node_ids)
        self._index = {nid: i for i, nid in enumerate(self.node_ids)}
        self.node_biases = dict(node_biases) if node_biases is not None else draw_node_biases(self.node_ids, rng, params)
        self._bias = np.array([self.node_biases.get(nid, 0.0) for nid in self.node_ids])
        self._ids = np.array(self.node_ids)
        #: where the round schedule stands (active set, end of the last window, next pair) when a
        #: window is too short for one round of pairs: the next window continues the round
        self._phase: tuple[tuple[int, ...], float, int] | None = None
        #: per active set (validated once): pair index arrays, slot length, passive ids and indices
        self._rounds: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, float, tuple[int, ...], np.ndarray]] = {}

    def _round(self, active: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, float, tuple[int, ...], np.ndarray]:
        got = self._rounds.get(active)
        if got is None:
            unknown = [a for a in active if a not in self._index]
            if unknown:
                raise ValueError(f"active node(s) {unknown} are not nodes of the trajectory {self.node_ids}")
            pairs = round_pairs(active)
            slot = Schedule(active, self.f_uwb_max_hz).slot_s  # validates the active set
            passive = tuple(nid for nid in self.node_ids if nid not in active)
            got = (np.array([self._index[i] for i, _ in pairs]), np.array([self._index[j] for _, j in pairs]),
                   slot, passive, np.array([self._index[p] for p in passive], dtype=np.int64))
            self._rounds[active] = got
        return got

    def measure(self, tick: int, t0: float, t1: float, active_ids: Sequence[int]) -> TickMeasurements:
        """Measurements of the exchanges starting in ``[t0, t1)`` (s) among ``active_ids``.

        Each window starts a round at its first pair, except when the window
        holds fewer exchanges than a round has pairs: then it continues the
        round of the previous, adjacent window of the same active set.
        """
        active = tuple(sorted(int(a) for a in active_ids))
        # the exchanges of Schedule(active).exchanges(t0, t1), vectorised: rounds back to back from t0,
        # exchange n at t0 + n * slot on pair n mod (pairs per round)
        pair_i, pair_j, slot, passive, li = self._round(active)
        # n_ex = the first n with t0 + n * slot >= t1 (the schedule's own test, exactly): start from
        # the quotient and correct it by that test
        q = (t1 - t0) / slot if t1 > t0 else 0.0
        if q > 10_000_001:
            raise ValueError("measurement window too long")
        n_ex = int(math.ceil(q))
        while n_ex > 0 and not t0 + (n_ex - 1) * slot < t1:
            n_ex -= 1
        while t0 + n_ex * slot < t1:
            n_ex += 1
        if n_ex > 10_000_000:
            raise ValueError("measurement window too long")
        if n_ex == 0:
            raise ValueError(f"window [{t0}, {t1}) s is shorter than one exchange slot")
        nn = np.arange(n_ex)
        te = t0 + nn * slot
        # a window shorter than one round of pairs (ranges slower than the loop) continues the round
        # where the previous window of the same active set left it, so every pair gets its turn
        off = 0
        if n_ex < len(pair_i):
            ph = self._phase
            if ph is not None and ph[0] == active and abs(ph[1] - t0) < 1e-9:
                off = ph[2]
            self._phase = (active, float(t1), (off + n_ex) % len(pair_i))
        ii = pair_i[(nn + off) % len(pair_i)]
        jj = pair_j[(nn + off) % len(pair_j)]
        ex = te
        if passive:
            pos = self.traj.at(te)  # (E, n, 3): the listeners hear every exchange
            e_idx = np.arange(len(ex))
            pi, pj = pos[e_idx, ii], pos[e_idx, jj]
        else:  # e.g. an all-pairs session: only the two ends of each exchange (E x n would not fit at large n)
            pi, pj = self.traj.at_nodes(te, ii), self.traj.at_nodes(te, jj)
        rng = self.rng
        ranges = simulate_tof(pi, pj, rng, self.params, extra_bias_m=self._bias[ii] + self._bias[jj])
        ids = self._ids
        if passive:
            pl = pos[:, li]  # (E, L, 3)
            diffs = simulate_tdoa(pl, pi[:, None, :], pj[:, None, :], rng, self.params)  # (E, L)
            L = len(passive)
            tdoa_t = np.repeat(te, L)
            tdoa_l = np.tile(ids[li], len(ex))
            tdoa_i = np.repeat(ids[ii], L)
            tdoa_j = np.repeat(ids[jj], L)
            tdoa_d = diffs.reshape(-1)
        else:
            tdoa_t = np.zeros(0)
            tdoa_l = tdoa_i = tdoa_j = np.zeros(0, dtype=np.int64)
            tdoa_d = np.zeros(0)
        return TickMeasurements(tick=tick, t=float(t1), active_ids=active, passive_ids=passive,
                                tof_t=te, tof_i=ids[ii], tof_j=ids[jj], tof_range=np.asarray(ranges),
                                tdoa_t=tdoa_t, tdoa_l=tdoa_l, tdoa_i=tdoa_i, tdoa_j=tdoa_j, tdoa_diff=tdoa_d)
