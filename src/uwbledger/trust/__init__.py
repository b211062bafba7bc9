"""Evidence for the ledger's consistency check (:mod:`uwbledger.ledger.contracts.trust`) from a tick's measurements."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from uwbledger.radio import RadioParams
from uwbledger.radio.measurements import TickMeasurements

#: smallest position tolerance, mm: the pair biases (antenna delays) and the solve's own
#: residuals stay below ~60 mm in a 5-tick window mean with the default radio (docs/trust.md)
MIN_POS_TOL_MM = 150


def check_config(radio: RadioParams, offsets_m: Mapping[int, float] | None = None,
                 frame_nodes: Sequence[int] = ()) -> dict[str, Any]:
    """The ``trust:SetConfig`` argument for a radio model: its bias, and a position tolerance of
    ``max(150 mm, 2 tof_sigma)`` (the worst honest 5-tick window mean seen was ~1.0 sigma with
    the default radio and ~1.4 sigma with the conservative one; docs/trust.md).

    ``offsets_m``: the calibration session's per-node range offsets ``c_i`` (m; a range i-j
    carries ``c_i + c_j``, :func:`uwbledger.pipeline.calibration.calibrate_node_offsets`), so the
    check subtracts the same biases the localization does: with one constant bias an honest
    node whose antenna delay is 2-3 sigma off contradicts every peer (``node_bias_sigma_m``
    54 mm: the pair bias alone has a 76 mm spread against a 150 mm tolerance).
    ``frame_nodes``: the always-active nodes (``frame_nodes``: a suspect among them keeps its
    organisation a witness)."""
    cfg: dict[str, Any] = {"bias_mm": int(round(radio.tof_bias_m * 1000)),
                           "pos_tol_mm": max(MIN_POS_TOL_MM, int(round(2000 * radio.tof_sigma_m)))}
    # the listeners' test: half the position tolerance (the lie vector it predicts is estimated from ranges)
    cfg["tdoa_tol_mm"] = cfg["pos_tol_mm"] // 2
    if offsets_m:
        cfg["offsets_mm"] = {str(int(k)): int(round(1000 * float(v))) for k, v in sorted(offsets_m.items())}
    if frame_nodes:
        cfg["frame_nodes"] = sorted(int(n) for n in frame_nodes)
    return cfg


def _medians_by_key(keys: np.ndarray, values: np.ndarray) -> list[tuple[tuple[int, ...], float]]:
    """Per distinct row of ``keys`` (m, c) integers, in sorted order, the median of its finite ``values``."""
    ok = np.isfinite(values)
    keys, values = keys[ok], values[ok]
    if not len(keys):
        return []
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    segs = np.split(values[order], np.flatnonzero(np.diff(inv[order])) + 1)
    return [(tuple(int(x) for x in k), float(np.median(seg))) for k, seg in zip(uniq.tolist(), segs)]


def tick_ranges(meas: TickMeasurements) -> list[tuple[int, int, float]]:
    """``[(from, to, range m), ...]``: per measured pair the median raw range of the tick, both directions.

    Both ends of a two-way exchange hold its range (the responder learns it from
    the exchange's final report), so each end's organisation records it for its
    own node; an honest pair's two records agree.
    """
    if not len(meas.tof_t):
        return []
    pairs = np.stack([np.minimum(meas.tof_i, meas.tof_j), np.maximum(meas.tof_i, meas.tof_j)], 1).astype(np.int64)
    out = []
    for (a, b), med in _medians_by_key(pairs, np.asarray(meas.tof_range, dtype=np.float64)):
        out += [(a, b, med), (b, a, med)]
    return out


def tick_tdoa(meas: TickMeasurements) -> list[tuple[int, int, int, float]]:
    """``[(listener, i, j, diff m), ...]``: per listener and heard exchange pair (initiator ``i``,
    responder ``j``) the median of the tick's TDoA ``|p_l - p_j| - |p_l - p_i|``, sorted."""
    if not len(meas.tdoa_t):
        return []
    trip = np.stack([meas.tdoa_l, meas.tdoa_i, meas.tdoa_j], axis=1).astype(np.int64)
    return [(l, i, j, med) for (l, i, j), med in _medians_by_key(trip, np.asarray(meas.tdoa_diff, dtype=np.float64))]
