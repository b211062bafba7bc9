"""Per-node range-offset calibration from a static ranging session at a known layout.

Before the experiment the robots stand at their surveyed start positions (the
scenario's ``start``/``position``) and every node ranges with every other for
a couple of seconds -- what a lab does to calibrate DWM1001 antenna delays.
For the two-way range between i and j the error model is
``r_ij - |p_i - p_j| = c_i + c_j + noise``, where ``c_i`` lumps the node's
antenna-delay bias and half of the common SS-TWR bias (metres). With every
pair measured (a complete graph, not bipartite) the offsets are identifiable;
they are the least-squares solution over the per-pair medians (robust to the
radio's gross outliers). The improved estimator then subtracts ``c_i + c_j``
from every range instead of one constant.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.radio.measurements import TickMeasurements


class CalibrationError(UwbledgerError, ValueError):
    """The calibration session cannot determine the offsets (missing pairs, bad layout)."""


#: up to this many nodes the offsets are solved as they always were (dense least squares over
#: the per-pair medians, so earlier runs reproduce bit for bit); beyond, by the closed form of
#: the same least-squares problem (:func:`_offsets_closed_form`): the dense design matrix has
#: n (n - 1) / 2 rows of n columns (10^8 entries at n = 500)
DENSE_CALIBRATION_MAX_NODES = 64


def calibrate_node_offsets(meas: TickMeasurements, layout: Mapping[int, tuple[float, float, float]]
                           ) -> dict[int, float]:
    """Offsets ``c_i`` (metres) from all-pairs ranges taken while every node stood at ``layout`` (metres)."""
    ids = sorted(layout)
    n = len(ids)
    P = np.array([layout[nid] for nid in ids], dtype=float).reshape(n, 3)
    if not np.all(np.isfinite(P)):
        raise CalibrationError("calibration layout must be finite")
    if n < 3:
        raise CalibrationError(f"need at least 3 nodes to separate per-node offsets, got {n}")
    if n > DENSE_CALIBRATION_MAX_NODES:
        return _offsets_closed_form(meas, ids, P)
    index = {nid: a for a, nid in enumerate(ids)}
    pairs: dict[tuple[int, int], list[float]] = {}
    for i, j, r in zip(meas.tof_i, meas.tof_j, meas.tof_range):
        if int(i) in index and int(j) in index and np.isfinite(r):
            a, b = sorted((index[int(i)], index[int(j)]))
            pairs.setdefault((a, b), []).append(float(r))
    missing = [(ids[a], ids[b]) for a in range(n) for b in range(a + 1, n) if (a, b) not in pairs]
    if missing:
        raise CalibrationError(f"calibration session lacks ranges for pair(s) {missing[:5]}")
    keys = sorted(pairs)
    A = np.zeros((len(keys), n))
    y = np.zeros(len(keys))
    for row, (a, b) in enumerate(keys):
        A[row, a] = A[row, b] = 1.0
        y[row] = float(np.median(pairs[(a, b)])) - float(np.linalg.norm(P[a] - P[b]))
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    return {nid: float(c[index[nid]]) for nid in ids}


def _offsets_closed_form(meas: TickMeasurements, ids: Sequence[int], P: np.ndarray) -> dict[int, float]:
    """The least-squares offsets of :func:`calibrate_node_offsets`, vectorised, for a complete graph.

    Per-pair medians by one sort; then the normal equations of ``y_ab = c_a + c_b`` over all
    pairs, ``(n - 2) c + (sum c) 1 = b`` with ``b_a = sum_{b != a} y_ab``, have the closed form
    ``sum c = sum(b) / (2 (n - 1))``, ``c = (b - sum c) / (n - 2)`` (n >= 3: the matrix
    ``(n - 2) I + 1 1^T`` is positive definite, so this is the unique minimiser).
    """
    n = len(ids)
    top = max(int(max(ids)), int(np.max(meas.tof_i, initial=0)), int(np.max(meas.tof_j, initial=0))) + 2
    lut = np.full(top, -1, dtype=np.int64)
    lut[np.asarray(ids, dtype=np.int64)] = np.arange(n)
    ii = lut[np.clip(np.asarray(meas.tof_i, dtype=np.int64), -1, top - 1)]
    jj = lut[np.clip(np.asarray(meas.tof_j, dtype=np.int64), -1, top - 1)]
    r = np.asarray(meas.tof_range, dtype=float)
    keep = (ii >= 0) & (jj >= 0) & (ii != jj) & np.isfinite(r)
    a, b, r = np.minimum(ii, jj)[keep], np.maximum(ii, jj)[keep], r[keep]
    key = a * n + b
    order = np.lexsort((r, key))
    key, r = key[order], r[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    if len(starts) < n * (n - 1) // 2:
        have = set(key[starts].tolist())
        missing = [(ids[x], ids[y]) for x in range(n) for y in range(x + 1, n) if x * n + y not in have][:5]
        raise CalibrationError(f"calibration session lacks ranges for pair(s) {missing}")
    med = 0.5 * (r[starts + (counts - 1) // 2] + r[starts + counts // 2])
    pa, pb = np.divmod(key[starts], n)
    y = med - np.linalg.norm(P[pa] - P[pb], axis=1)
    rhs = np.bincount(pa, weights=y, minlength=n) + np.bincount(pb, weights=y, minlength=n)
    total = rhs.sum() / (2.0 * (n - 1))
    c = (rhs - total) / (n - 2)
    return {nid: float(c[x]) for x, nid in enumerate(ids)}


#: rounds of all pairs in the default session: the per-pair median of 3 rejects one gross outlier
DEFAULT_CALIBRATION_ROUNDS = 3
#: the default session is never shorter than this (s): at small n it gives > 3 rounds
DEFAULT_CALIBRATION_MIN_S = 2.0


def all_pairs_round_s(n: int, f_uwb_max_hz: float) -> float:
    """Air time (s) of one round of all ``n (n - 1) / 2`` two-way ranges at ``f_uwb_max_hz`` exchanges per second."""
    if n < 2 or not (np.isfinite(f_uwb_max_hz) and f_uwb_max_hz > 0):
        raise CalibrationError(f"need n >= 2 and a positive exchange rate, got n={n}, f={f_uwb_max_hz!r}")
    return n * (n - 1) / 2 / float(f_uwb_max_hz)


def default_calibration_s(n: int, f_uwb_max_hz: float, rounds: int = DEFAULT_CALIBRATION_ROUNDS,
                          min_s: float = DEFAULT_CALIBRATION_MIN_S) -> float:
    """Default session length (s): ``rounds`` full rounds of all pairs, at least ``min_s``.

    The all-pairs session scales as n^2: 2 s at n = 8 (14 rounds), 18.4 s at
    n = 50, 298.5 s at n = 200 (f = 200 Hz) -- what a lab would spend with the
    robots standing at their surveyed start positions.
    """
    return max(float(min_s), rounds * all_pairs_round_s(n, f_uwb_max_hz))


#: longest static calibration session accepted, seconds (the default is 2 s at n = 8, 18.4 s at n = 50)
CALIBRATION_MAX_S = 3600.0


def check_calibration_s(session_s: float, n: int, f_uwb_max_hz: float) -> None:
    """Raise :class:`CalibrationError` if ``session_s`` (s) is not a finite number in
    [0, :data:`CALIBRATION_MAX_S`] or a session that long cannot range every pair once."""
    if isinstance(session_s, bool) or not isinstance(session_s, (int, float)) or not math.isfinite(session_s) \
            or not 0 <= session_s <= CALIBRATION_MAX_S:
        raise CalibrationError(f"the calibration session must be a number of seconds in [0, {CALIBRATION_MAX_S:g}], "
                               f"got {session_s!r}")
    need = all_pairs_round_s(n, f_uwb_max_hz)
    if 0 < session_s < need:
        raise CalibrationError(
            f"a {session_s:g} s calibration session cannot range all {n * (n - 1) // 2} pairs of {n} nodes at "
            f"{f_uwb_max_hz:g} Hz (one round takes {need:.2f} s); give --calibration-s >= {need:.2f}, "
            f"omit it for the default ({default_calibration_s(n, f_uwb_max_hz):.2f} s), or 0 for none")


def measure_session(measure: Callable[[int, float, float, Sequence[int]], TickMeasurements],
                    node_ids: Sequence[int], session_s: float, f_uwb_max_hz: float,
                    max_exchanges_per_call: int = 4000) -> TickMeasurements:
    """All-pairs ranging session over ``[-session_s, 0)`` s, measured in chunks of whole rounds.

    ``measure(tick, t0, t1, active_ids)`` is a simulator's (or radio's) tick
    measurement; each call restarts the round at its first pair, so chunks are
    whole rounds (and short sessions a single call). Chunking bounds the memory
    of the simulator's per-exchange position arrays at large n.
    """
    ids = tuple(node_ids)
    n_pairs = len(ids) * (len(ids) - 1) // 2
    rounds_per_call = max(1, max_exchanges_per_call // max(n_pairs, 1))
    chunk_s = rounds_per_call * n_pairs / float(f_uwb_max_hz)
    parts: list[TickMeasurements] = []
    t0 = -float(session_s)
    while t0 < 0.0 - 1e-12:
        t1 = min(0.0, t0 + chunk_s)
        parts.append(measure(-1, t0, t1, ids))
        t0 = t1
    if not parts:
        raise CalibrationError(f"calibration session must be longer than 0 s, got {session_s!r}")
    if len(parts) == 1:
        return parts[0]
    cat = {f: np.concatenate([getattr(p, f) for p in parts])
           for f in ("tof_t", "tof_i", "tof_j", "tof_range", "tdoa_t", "tdoa_l", "tdoa_i", "tdoa_j", "tdoa_diff")}
    return TickMeasurements(tick=-1, t=0.0, active_ids=parts[0].active_ids, passive_ids=parts[0].passive_ids, **cat)
