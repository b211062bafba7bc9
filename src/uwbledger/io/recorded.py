"""A recording's ranges as the measurements of one tick, for a given active set.

The TIERS recordings were made with every node ranging (ToF on all pairs), so
passive listening is **emulated**: for each recorded exchange (i, j) between
active nodes and each passive node l, the TDoA is ``d_lj - d_li`` from the
newest recorded ranges l-j and l-i (at most ``max_age_s`` old at the
exchange's stamp). Ranges among passive nodes are not used. Used by the replay
and by the live loop on ranges received over ROS 2.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from uwbledger.io.bags import Recording, ranges_at
from uwbledger.radio.measurements import TickMeasurements


def tick_measurements(rec: Recording, tick: int, t0: float, t1: float, active: Sequence[int],
                      node_ids: Sequence[int], max_age_s: float) -> TickMeasurements:
    """The recording's measurements of window ``(t0, t1]`` for one active set (ToF + emulated TDoA).

    Times are seconds relative to the recording's start; ranges metres.
    """
    act = tuple(sorted(int(a) for a in active))
    pas = tuple(n for n in node_ids if n not in act)
    tt, ti, tj, tr = [], [], [], []
    for a_i, i in enumerate(act):
        for j in act[a_i + 1:]:
            t, r = rec.ranges.get((i, j), (np.zeros(0), np.zeros(0)))
            sel = (t > t0) & (t <= t1)
            tt.append(t[sel]); ti.append(np.full(sel.sum(), i)); tj.append(np.full(sel.sum(), j)); tr.append(r[sel])
    tof_t = np.concatenate(tt) if tt else np.zeros(0)
    tof_i = np.concatenate(ti).astype(np.int64) if ti else np.zeros(0, np.int64)
    tof_j = np.concatenate(tj).astype(np.int64) if tj else np.zeros(0, np.int64)
    tof_r = np.concatenate(tr) if tr else np.zeros(0)
    dt, dl, di, dj, dd = [], [], [], [], []
    if pas and len(tof_t):
        for l in pas:
            # ranges l-i and l-j at each exchange time (newest within max_age_s)
            R = ranges_at({p: v for p, v in rec.ranges.items() if l in p}, list(node_ids), tof_t, max_age_s)
            li = list(node_ids).index(l)
            ii = np.array([list(node_ids).index(int(x)) for x in tof_i])
            jj = np.array([list(node_ids).index(int(x)) for x in tof_j])
            e = np.arange(len(tof_t))
            diff = R[e, li, jj] - R[e, li, ii]
            ok = np.isfinite(diff)
            dt.append(tof_t[ok]); dl.append(np.full(ok.sum(), l)); di.append(tof_i[ok]); dj.append(tof_j[ok])
            dd.append(diff[ok])
    cat = (lambda xs, dtype=np.float64: np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype))
    return TickMeasurements(tick=tick, t=float(t1), active_ids=act, passive_ids=pas, tof_t=tof_t, tof_i=tof_i,
                            tof_j=tof_j, tof_range=tof_r, tdoa_t=cat(dt), tdoa_l=cat(dl, np.int64),
                            tdoa_i=cat(di, np.int64), tdoa_j=cat(dj, np.int64), tdoa_diff=cat(dd))


def relative(rec: Recording) -> tuple[Recording, float]:
    """``rec`` with its clock starting at 0 (seconds since its first sample), and that start (s)."""
    t0 = rec.t_start
    return Recording(rec.source, {p: (t - t0, r) for p, (t, r) in rec.ranges.items()},
                     {b: (t - t0, x) for b, (t, x) in rec.mocap.items()}, rec.duplicates_dropped,
                     dict(rec.rejected)), t0
