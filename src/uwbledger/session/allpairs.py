"""What a run learns from every pair's ranges: the same-run MDS baseline and the UWB-only calibration.

A simulated run's chains range only among their active nodes. The baseline a user tries first
(:mod:`uwbledger.evaluation.baseline`) and the UWB-only range-bias calibration
(:mod:`uwbledger.localization.selfcal`) need the ranges among *all* nodes: the simulator draws
that stream separately -- every node ranging, same radio, same per-node biases, same exchange
rate, its own random stream -- so it changes nothing the chains see. A replay has the recorded
ranges of every pair instead (:func:`replay_figures`).

Metres, seconds (run clock).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from uwbledger.evaluation.baseline import mds_baseline, pair_bias_matrix
from uwbledger.localization.selfcal import SelfCalibrationError, calibrate, snapshots_from_ranges
from uwbledger.pipeline.loop import EstimatorConfig
from uwbledger.radio import RadioParams

#: teams larger than this get no baseline (a round of all n (n - 1) / 2 pairs lasts seconds there)
MAX_NODES = 32
#: the calibration fits at most this many snapshots (evenly spaced over the run)
MAX_CAL_SNAPSHOTS = 300
#: a held range is used while at most this old (s), or 1.5 all-pairs rounds if that is longer
MIN_HOLD_S = 0.6


def hold_age_s(n: int, f_uwb_max_hz: float) -> float:
    """How long a pair's newest range stands for it (s): 1.5 rounds of all pairs, at least :data:`MIN_HOLD_S`."""
    return max(MIN_HOLD_S, 1.5 * (n * (n - 1) / 2) / float(f_uwb_max_hz))


def chain_bias(cfg: EstimatorConfig) -> Any:
    """The range bias (m) the chain ``cfg`` subtracts from a range between ids i and j, as ``f(i, j)``."""
    offs = cfg.node_offsets_m
    if offs:
        return lambda i, j: offs.get(i, 0.0) + offs.get(j, 0.0)
    return lambda i, j: cfg.range_bias_m


def _bias_note(cfg: EstimatorConfig) -> str:
    if cfg.node_offsets_m:
        return f"the primary chain's ({cfg.name}) per-node offsets from the static calibration session"
    return f"the primary chain's ({cfg.name}) constant bias {cfg.range_bias_m:.3f} m per range"


def uwb_calibration(snapshots: np.ndarray, ids: Sequence[int], z: np.ndarray, prior: RadioParams,
                    *, used: str, truth_offsets: Mapping[int, float] | None = None) -> dict[str, Any]:
    """The UWB-only calibration's findings on ``snapshots`` (T, n, n) raw ranges (m), for ``summary.json``:
    model, offsets with standard errors, identified or not, and what the chains used instead (``used``)."""
    step = max(1, int(np.ceil(len(snapshots) / MAX_CAL_SNAPSHOTS)))
    try:
        cal = calibrate(snapshots[::step], list(ids), z, prior_bias_m=prior.tof_bias_m,
                        node_sigma_m=prior.node_bias_sigma_m)
    except SelfCalibrationError as exc:
        return {"error": str(exc), "used_by_chains": used}
    out = {**cal.as_dict(), "snapshot_step": step, "used_by_chains": used}
    if truth_offsets is not None:
        out["true_node_offsets_m"] = {str(k): round(float(v), 5) for k, v in truth_offsets.items()}
    return out


def simulated_figures(sim: Any, ids: Sequence[int], z: np.ndarray, t: np.ndarray, dt: float, truth: np.ndarray,
                      scored: np.ndarray, primary: EstimatorConfig, radio: RadioParams, f_uwb_max_hz: float,
                      *, used: str, truth_offsets: Mapping[int, float]) -> dict[str, Any]:
    """``{"baseline_mds": ..., "uwb_calibration": ...}`` of a simulated run from an all-pairs stream.

    ``sim``: a :class:`uwbledger.sim.measurements.MeasurementSimulator` of its own (every node ranges);
    ``t`` (T,) tick stamps (s), window ``(t - dt, t]``; ``truth`` (T, n, 3) m; ``scored`` (n,) bool.
    """
    n = len(ids)
    if n > MAX_NODES:
        why = f"not computed: {n} nodes > {MAX_NODES} (a round of all pairs lasts too long for per-tick MDS)"
        return {"baseline_mds": {"measures": why}, "uwb_calibration": {"error": why, "used_by_chains": used}}
    rows: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    for s, t1 in enumerate(t):
        m = sim.measure(s, float(t1) - dt, float(t1), tuple(ids))
        lo, hi = np.minimum(m.tof_i, m.tof_j), np.maximum(m.tof_i, m.tof_j)
        for a, b in set(zip(lo.tolist(), hi.tolist())):
            sel = (lo == a) & (hi == b) & np.isfinite(m.tof_range)
            rows.setdefault((a, b), []).append((m.tof_t[sel], m.tof_range[sel]))
    ranges = {p: (np.concatenate([x[0] for x in v]), np.concatenate([x[1] for x in v])) for p, v in rows.items()}
    ranges = {p: (tt[np.argsort(tt, kind="stable")], rr[np.argsort(tt, kind="stable")]) for p, (tt, rr) in ranges.items()}
    age = hold_age_s(n, f_uwb_max_hz)
    snaps = snapshots_from_ranges(ranges, ids, t, age)
    what = (f"a separate simulated stream with every node ranging (same radio, biases and {f_uwb_max_hz:g} "
            f"exchanges/s), newest range of each pair at most {age:.2f} s old")
    base = mds_baseline(snaps, pair_bias_matrix(ids, chain_bias(primary)), z, truth, ids, scored,
                        ranges=what, bias_note=_bias_note(primary))
    cal = uwb_calibration(snaps, ids, z, radio, used=used, truth_offsets=truth_offsets)
    cal["ranges"] = what
    return {"baseline_mds": base, "uwb_calibration": cal}
