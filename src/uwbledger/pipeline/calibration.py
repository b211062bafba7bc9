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

from typing import Mapping

import numpy as np

from uwbledger.sim.measurements import TickMeasurements


class CalibrationError(ValueError):
    """The calibration session cannot determine the offsets (missing pairs, bad layout)."""


def calibrate_node_offsets(meas: TickMeasurements, layout: Mapping[int, tuple[float, float, float]]
                           ) -> dict[int, float]:
    """Offsets ``c_i`` (metres) from all-pairs ranges taken while every node stood at ``layout`` (metres)."""
    ids = sorted(layout)
    index = {nid: a for a, nid in enumerate(ids)}
    P = np.array([layout[nid] for nid in ids], dtype=float)
    if not np.all(np.isfinite(P)):
        raise CalibrationError("calibration layout must be finite")
    pairs: dict[tuple[int, int], list[float]] = {}
    for i, j, r in zip(meas.tof_i, meas.tof_j, meas.tof_range):
        if int(i) in index and int(j) in index and np.isfinite(r):
            a, b = sorted((index[int(i)], index[int(j)]))
            pairs.setdefault((a, b), []).append(float(r))
    n = len(ids)
    if n < 3:
        raise CalibrationError(f"need at least 3 nodes to separate per-node offsets, got {n}")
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
