"""Replay a real ROS 2 recording through the session loop of ``uwbledger run``.

Inputs: a bag (see :mod:`uwbledger.io.bags`) and a mapping file (TOML,
:mod:`uwbledger.io.mapping`, e.g. ``examples/tiers-shortbag.toml``) saying
which UWB node rides which motion-capture body and which nodes are fixed.

What happens, tick by tick (``loop_hz``, default 5 Hz, tick ``s`` closes the
window ``(t_s - 1/loop_hz, t_s]`` on the recording's clock):

1. **Measurements** (:class:`RecordedSource`). Every chain gets a
   :class:`~uwbledger.radio.measurements.TickMeasurements` built from the
   recording for *its* active set (:func:`uwbledger.io.recorded.tick_measurements`:
   the ToF ranges recorded in the window between two active nodes, passive
   listening emulated from the ranges to the listeners).
2. **Localization and roles**: exactly the session loop of ``run``
   (:func:`uwbledger.session.loop.run_session`), optionally recorded on the
   ledger like ``run``.
3. **Reference.** Mocap nodes: their body's pose interpolated at the tick.
   Fixed nodes without mocap: located *once* from the median of their ranges
   over the whole recording (joint solve of all fixed nodes plus the static
   mocap nodes, then mapped into the mocap frame by the alignment below). The
   reference allocation (the authors' algorithm on these positions) is thus
   defined for every node; its fixed nodes are constant. Overlap is computed
   per node over all ticks, as in ``run``; the summary's robot figures
   (``overlap_*_robot``, RMSEs, hull) use the mocap nodes only.
4. **Errors** are measured in the mocap frame: the UWB frame (node 1 at the
   origin, node 2 on +x) is mapped onto mocap by the best rigid 2-D alignment
   (Kabsch on x, y of all mocap-node estimates vs mocap over the run; z offset
   by the mean). Ranges alone cannot tell a frame from its mirror image, so the
   alignment is fitted with and without a reflection and the better one is
   used; the report states which, with the residual.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from html import escape
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from uwbledger.io.bags import (
    BagError,
    Recording,
    RigidAlignment,
    estimate_lag,
    mapping_residuals,
    mean_ranges,
    mocap_at,
    read_bag,
    rigid_align,
)
from uwbledger.io.mapping import Mapping, MappingError, check_mapping
from uwbledger.io.recorded import relative, tick_measurements
from uwbledger.localization import solve_active_frame
from uwbledger.localization.frames import Frame, FrameError, check_declared_fixed, resolve_frame
from uwbledger.pipeline.loop import EstimatorConfig, reference_allocation
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.report.html import ReportSection
from uwbledger.report.summary import ChainData, RunData
from uwbledger.scenario import Scenario, parse_scenario
from uwbledger.session.loop import Sink, StopRequest, StoppedError, Tick, run_session
from uwbledger.report.trust import trust_outputs
from uwbledger.session.outputs import (check_out_dir, check_trust_ledger, claim_out_dir, open_ledger_link,
                                       read_trust_ledger, write_outputs)
from uwbledger.trust import check_config
from uwbledger.trust.owners import Owners
from uwbledger.session.sinks import ResultCollector


class RecordedSource:
    """The ticks of a recording (clock relative to its start, seconds): ``t_first + (s + 1) * dt``.

    ``t_first`` is when every pair has been heard once; the ticks end with the
    last full window before the first pair falls silent. No ground truth per
    tick: the replay aligns the run to mocap afterwards.
    """

    def __init__(self, rec: Recording, node_ids: Sequence[int], loop_hz: float, max_range_age_s: float,
                 name: str = "recording") -> None:
        self.rec, self.node_ids, self.max_age_s = rec, list(node_ids), float(max_range_age_s)
        self.dt = 1.0 / loop_hz
        t_first = max(float(t[0]) for t, _ in rec.ranges.values())  # every pair has been heard once
        t_last = min(float(t[-1]) for t, _ in rec.ranges.values())
        T = int(math.floor((t_last - t_first) / self.dt))
        if T < 2:
            raise BagError(f"{name}: only {T} full tick(s) of {self.dt:.3f} s in the recording's common range window")
        self.t = t_first + (np.arange(T) + 1) * self.dt  #: (T,) tick time stamps, s

    def ticks(self) -> Iterator[Tick]:
        for s, t in enumerate(self.t):
            yield Tick(s, t - self.dt, float(t))

    def measure(self, tick: Tick, chain: str, active_ids: tuple[int, ...]) -> TickMeasurements:
        return tick_measurements(self.rec, tick.index, tick.t0, tick.t1, active_ids, self.node_ids, self.max_age_s)

    def truth(self, tick: Tick) -> np.ndarray | None:
        return None


def locate_static(mp: Mapping, rec: Recording, static_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Positions (UWB frame, metres) of static nodes from the median of their ranges over the recording."""
    ids = list(static_ids)
    frame = sorted(mp.node_ids)[:2]  # the pipeline's frame nodes: the two smallest ids (always active)
    if not set(frame) <= set(ids):
        raise MappingError(f"the frame nodes {frame} (origin, +x axis) must be static; moving: "
                           f"{sorted(set(frame) - set(ids))}")
    R = mean_ranges(rec.ranges, ids) - mp.range_bias_m
    heights = {n.id: n.height_m for n in mp.nodes}
    sol = solve_active_frame(ids, np.maximum(R, 0.0), None, dim=2, z={i: heights[i] for i in ids},
                             loss="soft_l1", f_scale=0.2, origin_id=frame[0], axis_id=frame[1])
    bad = [i for i, e in sol.items() if not e.ok]
    if bad:
        raise MappingError(f"static nodes {bad} could not be located from their ranges: "
                           + "; ".join(sol[i].reason for i in bad))
    return {i: sol[i].position for i in ids}


def align_with_reflection_check(src: np.ndarray, dst: np.ndarray) -> tuple[RigidAlignment, bool, float]:
    """2-D Kabsch both ways; if the UWB frame is the mirror image of mocap, fit on y-mirrored input.

    Returns the alignment (whose ``apply`` expects *already mirrored* input
    when the flag is True), the flag, and the residual RMS (m) of the other
    handedness (how clearly the data decide it).
    """
    direct = rigid_align(src, dst, dim=2)
    mir = src * np.array([1.0, -1.0, 1.0])
    mirrored = rigid_align(mir, dst, dim=2)
    if mirrored.rms_m < direct.rms_m:
        return mirrored, True, direct.rms_m
    return direct, False, mirrored.rms_m


@dataclass
class ReplayOutcome:
    out_dir: Path
    summary: dict
    run: RunData
    alignment: RigidAlignment
    mirrored: bool
    recording: Recording = field(repr=False, default=None)  # type: ignore[assignment]


@dataclass
class _Prepared:
    """The recording on its relative clock and what the replay learned from it before the loop."""

    mapping: Mapping  #: with the range bias calibrated, if the mapping asks for that
    rec: Recording
    t_origin: float
    lag_info: dict[str, Any]
    bias_res: dict
    moving: set[int]
    static_ids: list[int]
    static_pos: dict[int, np.ndarray]
    frame: Frame  #: the relative frame's nodes; ``moving`` when a frame node is not static
    uwb_calibration: dict[str, Any] | None = None  #: findings of the UWB-only calibration, if it ran
    #: per-node offsets c_i (m) when the UWB-only calibration identified them (the improved and team
    #: chains then subtract c_i + c_j from a range i-j instead of the one constant); else None
    node_offsets: dict[int, float] | None = None


def _uwb_bias(mapping: Mapping, rec: Recording) -> tuple[float, str, dict[str, Any], dict[int, float] | None]:
    """The range bias (m) from the UWB ranges alone (no mocap): per-node offsets, else one common bias,
    else the radio's prior; the mean pair bias of the model used (the replay subtracts one constant)."""
    from uwbledger.localization.selfcal import SelfCalibrationError, calibrate, snapshots_from_ranges
    from uwbledger.radio import RadioParams

    ids = list(mapping.node_ids)
    prior = RadioParams()
    t0 = min(float(t[0]) for t, _ in rec.ranges.values())
    t1 = max(float(t[-1]) for t, _ in rec.ranges.values())
    ticks = np.arange(t0 + 1.0 / mapping.loop_hz, t1, 1.0 / mapping.loop_hz)
    snaps = snapshots_from_ranges(rec.ranges, ids, ticks, mapping.max_range_age_s)
    z = np.array([n_.height_m for n_ in mapping.nodes])
    try:
        cal = calibrate(snaps, ids, z, prior_bias_m=prior.tof_bias_m, node_sigma_m=prior.node_bias_sigma_m)
    except SelfCalibrationError as exc:
        return (prior.tof_bias_m, f"UWB-only calibration impossible ({exc}); the radio's prior used",
                {"error": str(exc)}, None)
    n = len(ids)
    bias = float(np.mean([cal.pair_bias(ids[a], ids[b]) for a in range(n) for b in range(a + 1, n)]))
    offsets = cal.node_offsets() if cal.used == "node" else None
    return bias, f"UWB-only calibration (no mocap): {cal.reason}", cal.as_dict(), offsets


def _prepare(bag: str | Path, mapping: Mapping, recording: Recording | None) -> _Prepared:
    """Read and check the recording; mocap lag, range bias and the static nodes' positions."""
    rec_abs = recording if recording is not None else read_bag(bag, mapping.topics, time_source=mapping.time_source)
    check_mapping(mapping, rec_abs)
    rec, t_origin = relative(rec_abs)
    lag_info: dict[str, Any] = {"mode": "fixed", "lag_s": mapping.mocap_lag_s}
    if mapping.mocap_lag_s is None:
        lag_s, sp_lag, sp0 = estimate_lag(rec, mapping.bodies)
        lag_info = {"mode": "estimated (grid search +-0.5 s, 0.01 s: min spread of UWB - mocap on moving pairs)",
                    "lag_s": lag_s, "spread_at_lag_m": round(sp_lag, 4), "spread_at_zero_m": round(sp0, 4)}
    bias_res = mapping_residuals(rec, mapping.bodies)
    if mapping.range_bias_from_mocap:
        if not bias_res:
            raise MappingError("estimation.range_bias_m = \"mocap\" needs ranges between two mocap nodes")
        mapping = replace(mapping, range_bias_m=float(np.median([m for m, _ in bias_res.values()])),
                          range_bias_note="calibrated on this recording: median over mocap pairs of median(UWB - "
                                          "mocap distance), in-sample")
    uwb_cal = offsets = None
    if mapping.range_bias_from_uwb:
        bias, note, uwb_cal, offsets = _uwb_bias(mapping, rec)
        mapping = replace(mapping, range_bias_m=bias, range_bias_note=note)
    # static nodes: fixed ones plus mocap nodes that do not move (> 5 cm) during the recording
    moving = {nid for nid, b in mapping.bodies.items() if np.ptp(rec.mocap[b][1][:, :2], axis=0).max() > 0.05}
    check_fixed_bodies(mapping, rec)
    static_ids = [nid for nid in mapping.node_ids if nid not in moving]
    frame = replay_frame(mapping, static_ids)
    if not frame.moving:
        static_pos = locate_static(mapping, rec, static_ids)
    else:
        no_body = [n_.id for n_ in mapping.nodes if n_.body is None]
        if no_body:
            raise MappingError(f"nodes {no_body} have no mocap body, but the frame nodes {[frame.origin, frame.axis]} "
                               f"move, so nothing locates them: give them a body or name static frame nodes")
        static_pos = {}
    return _Prepared(mapping, rec, t_origin, lag_info, bias_res, moving, static_ids, static_pos, frame, uwb_cal, offsets)


def check_fixed_bodies(mapping: Mapping, rec: Recording) -> None:
    """A node declared ``fixed = true`` whose mocap body moves in the recording is an error (one line)."""
    for nd in mapping.nodes:
        if nd.fixed and nd.body is not None:
            xy = rec.mocap[nd.body][1][:, None, :2]
            try:
                check_declared_fixed([nd.id], [nd.id], xy)
            except FrameError as exc:
                raise MappingError(f"nodes[id = {nd.id}] (body {nd.body!r}): {exc}") from None


def replay_frame(mapping: Mapping, static_ids: Sequence[int]) -> Frame:
    """The relative frame of the replay: ``roles.frame_nodes`` or the two smallest always-active ids;
    it moves unless both frame nodes are static (fixed, or on a mocap body that stays put)."""
    static = set(static_ids)
    try:
        return resolve_frame(mapping.node_ids, mapping.always_active, {i: i in static for i in mapping.node_ids},
                             mapping.frame_nodes)
    except FrameError as exc:
        raise MappingError(f"roles: {exc}") from None


def _scenario(mapping: Mapping, static_pos: dict[int, np.ndarray]) -> Scenario:
    """The scenario the chains and the ledger see: the mapping's nodes, roles and organisations.

    With a moving frame (``static_pos`` empty) every node is a robot to the chains."""
    roles = {"k": mapping.k, "cost": mapping.cost, "solver": mapping.solver,
             "always_active": list(mapping.always_active), "hysteresis": mapping.hysteresis}
    if mapping.frame_nodes is not None:
        roles["frame_nodes"] = list(mapping.frame_nodes)
    return parse_scenario({
        "name": mapping.name, "description": mapping.description, "seed": 0,
        "rates": {"loop_hz": mapping.loop_hz},
        "roles": roles,
        "orgs": [{"name": o} for o in mapping.orgs],
        "nodes": [({"id": nd.id, "owner": nd.owner, "fixed": True,
                    "position": [float(static_pos[nd.id][0]), float(static_pos[nd.id][1]), nd.height_m]}
                   if nd.fixed and nd.id in static_pos else
                   {"id": nd.id, "owner": nd.owner, "start": [0.0, 0.0, 0.0], "height_m": nd.height_m})
                  for nd in mapping.nodes],
    }, source=mapping.source, check_layout=False)


def default_replay_variants(frame: Frame) -> tuple[str, ...]:
    """The chains of a replay when none are asked for: the laboratory's with static frame nodes, else the
    moving-team localizer first (the laboratory's improved chain beside it)."""
    return ("team", "improved") if frame.moving else ("improved", "paper")


def replay_estimators(mapping: Mapping, variants: Sequence[str], motion_prior_m: float | None,
                      node_offsets: dict[int, float] | None = None,
                      passive_validity: bool = False) -> list[EstimatorConfig]:
    """The chains of ``variants`` (primary first) for a recording described by ``mapping``;
    ``node_offsets`` (m): per-node range offsets the improved and team chains subtract (c_i + c_j)
    instead of the mapping's one constant; ``passive_validity``: the improved chains hold back
    unsupported passive fixes (:attr:`EstimatorConfig.passive_validity`)."""
    from uwbledger.radio import RadioParams

    bias = (f"per-node range offsets {', '.join(f'{k}: {v:.3f}' for k, v in node_offsets.items())} m subtracted"
            if node_offsets else f"range bias {mapping.range_bias_m:.3f} m subtracted")
    improved = EstimatorConfig(
        name="improved", description=(
            f"improved: {bias} "
            f"({mapping.range_bias_note or 'from the mapping'}), median of the tick's ranges per pair, soft-L1 "
            f"robust least squares, allocation {mapping.cost!r} with hysteresis {mapping.hysteresis:g}"),
        aggregate="median", range_bias_m=mapping.range_bias_m, loss="soft_l1", tdoa_loss="soft_l1",
        cost=mapping.cost, solver=mapping.solver, hysteresis=mapping.hysteresis, passive_validity=passive_validity,
        node_offsets_m=dict(node_offsets) if node_offsets else None)
    radio = RadioParams()
    team = replace(improved, name="team", team=True, sigma_tof_m=radio.tof_sigma_m, sigma_tdoa_m=radio.tdoa_sigma_m,
                   description="team: moving-team localizer (named frame, ranges held while young, adaptive "
                               "constant-velocity trackers, passive-fix validity), "
                               + improved.description.split(": ", 1)[1])
    if motion_prior_m is not None:
        from uwbledger.session.simulated import MOTION_PRIOR_RANGE_M as lim

        if not (math.isfinite(motion_prior_m) and lim[0] <= motion_prior_m <= lim[1]):
            raise ValueError(f"motion_prior_m must be {lim[0]:g} to {lim[1]:g} metres (0: none), got {motion_prior_m!r}")
        improved = replace(improved, motion_prior_m=float(motion_prior_m),
                           description=improved.description + f", motion prior {motion_prior_m:g} m per tick (MAP)")
    makers = {
        "improved": lambda: improved,
        "team": lambda: team,
        "paper": lambda: EstimatorConfig(
            name="paper", description="plain (as in the paper): latest range of each pair, no bias "
            "calibration, linear least squares, no hysteresis", cost=mapping.cost, solver=mapping.solver),
        # as 'run': the improved chain with the uncertainty-aware allocation cost
        "improved-crlb": lambda: replace(improved, name="improved-crlb", cost="tdoa-crlb",
                                         description=improved.description.replace(
                                             "improved:", "improved-crlb:").replace(
                                             f"allocation {mapping.cost!r}", "allocation 'tdoa-crlb'")),
    }
    cfgs: list[EstimatorConfig] = []
    for v in variants:
        if v not in makers:
            raise ValueError(f"unknown variant {v!r}; choose from {list(makers)}")
        cfgs.append(makers[v]())
    if not cfgs or len({c.name for c in cfgs}) != len(cfgs):
        raise ValueError(f"variants must be distinct and non-empty, got {list(variants)}")
    return cfgs


@dataclass
class _Aligned:
    """The run in the mocap frame: estimates, reference positions, and how the frames were matched."""

    est: dict[str, np.ndarray]  #: per chain (T, n, 3), metres, mocap frame
    truth: np.ndarray  #: (T, n, 3) reference positions, metres, mocap frame
    alignment: RigidAlignment
    mirrored: bool
    rms_other: float
    flip_static: bool
    static_pos: dict[int, np.ndarray]  #: UWB frame, handedness of the run


def _align(prep: _Prepared, ids: list[int], est: dict[str, np.ndarray], primary: str, t: np.ndarray) -> _Aligned:
    """Map the UWB frame onto mocap from the primary chain's mocap-node estimates (see the module text)."""
    index = {nid: a for a, nid in enumerate(ids)}
    bodies = prep.mapping.bodies
    lag = float(prep.lag_info["lag_s"])
    mocap_t = np.full((len(t), len(ids), 3), np.nan)
    for nid, b in bodies.items():
        mocap_t[:, index[nid]] = mocap_at(*prep.rec.mocap[b], t - lag)
    # the once-located static nodes share the pipeline's origin and axis but may be its mirror image
    # (each solve picks the handedness by its own convention): take the one that matches the run's
    # mean estimates of the same nodes
    located = [i for i in prep.static_ids if i in prep.static_pos]  # none with a moving frame
    flip_static = False
    if located:
        S = np.array([prep.static_pos[i] for i in located])
        E = est[primary][:, [index[i] for i in located]].mean(axis=0)
        flip_static = bool(np.linalg.norm((S * [1.0, -1.0, 1.0] - E)[:, :2], axis=1).mean()
                           < np.linalg.norm((S - E)[:, :2], axis=1).mean())
    static_pos = prep.static_pos
    if flip_static:
        static_pos = {i: p * np.array([1.0, -1.0, 1.0]) for i, p in static_pos.items()}
    mocap_rows = [index[i] for i in bodies]
    src = est[primary][:, mocap_rows].reshape(-1, 3)
    dst = mocap_t[:, mocap_rows].reshape(-1, 3)
    al, mirrored, rms_other = align_with_reflection_check(src, dst)
    flip = np.array([1.0, -1.0, 1.0]) if mirrored else np.ones(3)

    def to_mocap(x: np.ndarray) -> np.ndarray:
        return al.apply(np.asarray(x) * flip)

    # reference positions in the mocap frame: mocap, and fixed nodes located once
    truth = mocap_t.copy()
    for nid in (n_.id for n_ in prep.mapping.nodes if n_.fixed and n_.id in static_pos):
        truth[:, index[nid]] = to_mocap(static_pos[nid])
    if not np.all(np.isfinite(truth)):
        bad = sorted({ids[a] for a in np.argwhere(~np.isfinite(truth).all(axis=2))[:, 1]})
        raise BagError(f"no mocap sample near some tick times for nodes {bad}; the recording has gaps")
    est_m = {name: to_mocap(e) for name, e in est.items()}
    for name, e in est_m.items():
        if not np.all(np.isfinite(e)):
            raise BagError(f"chain {name}: non-finite estimate after alignment (bug)")
    return _Aligned(est_m, truth, al, mirrored, rms_other, flip_static, static_pos)


def _replay_info(bag: str | Path, prep: _Prepared, al: _Aligned) -> dict[str, Any]:
    """The summary's ``replay`` section: the recording, the mapping and how the frames were matched."""
    mp, rec = prep.mapping, prep.rec
    to_mocap = (lambda x: al.alignment.apply(np.asarray(x) * (np.array([1.0, -1.0, 1.0]) if al.mirrored
                                                               else np.ones(3))))
    return {
        "bag": str(bag),
        "mapping": mp.source,
        "time_source": mp.time_source,
        "mocap_lag": prep.lag_info,
        "t_origin_s": round(prep.t_origin, 6),
        "duration_s": round(rec.t_end - rec.t_start, 3),
        "pairs": len(rec.ranges),
        "range_rate_hz_median": round(float(np.median([rec.rate_hz(p) for p in rec.ranges])), 3),
        "duplicates_dropped": rec.duplicates_dropped,
        "rejected_samples": rec.rejected,
        "node_body": {str(k): v for k, v in mp.bodies.items()},
        "fixed_nodes": [n_.id for n_ in mp.nodes if n_.fixed],
        "moving_mocap_nodes": sorted(prep.moving),
        "static_nodes_located_once": prep.static_ids,
        "static_positions_mocap_frame_m": {str(i): [round(float(v), 4) for v in to_mocap(p)]
                                           for i, p in al.static_pos.items()},
        "static_solution_mirrored_to_match_run": al.flip_static,
        "passive_measurements": "TDoA emulated from recorded ToF: d_lj - d_li at each active exchange (i, j)",
        "reference_for_fixed_nodes": "located once from median ranges over the recording, mapped into the mocap frame",
        "alignment": {
            "method": "2-D Kabsch (rotation about z + translation, z offset by mean), primary chain, mocap nodes, all ticks",
            "mirrored_uwb_frame": al.mirrored,
            "R": [[round(float(v), 6) for v in row] for row in al.alignment.R],
            "t_m": [round(float(v), 4) for v in al.alignment.t],
            "rms_m": round(al.alignment.rms_m, 4),
            "rms_other_handedness_m": round(al.rms_other, 4),
            "n_points": al.alignment.n_points,
            "text": ("UWB frame mirrored (y -> -y) before the rotation, since ranges cannot tell chirality; "
                     if al.mirrored else "") + al.alignment.describe().split(" (with reflection")[0]
                    + f"; the other handedness fits with {al.rms_other:.3f} m RMS",
        },
        "uwb_minus_mocap_m": {f"{a}-{b}": {"median": round(m, 4), "std": round(sd, 4)}
                              for (a, b), (m, sd) in prep.bias_res.items()},
        "range_bias_m": round(mp.range_bias_m, 4),
        "range_bias_note": mp.range_bias_note,
        "uwb_calibration": prep.uwb_calibration,
        "node_offsets_m": (None if prep.node_offsets is None else
                           {str(k): round(v, 5) for k, v in prep.node_offsets.items()}),
        "errors_frame": "mocap frame (after the alignment above); planar (x, y) errors",
        "overlap_definition": ("per node, share of ticks whose allocation from UWB equals the allocation from the "
                               "reference positions (mocap nodes: mocap; fixed nodes: located once)"),
    }


def _baseline(prep: _Prepared, ids: list[int], t: np.ndarray, truth: np.ndarray, robots: np.ndarray) -> dict:
    """The same-run MDS baseline on the recorded ranges of every pair (newest at most the mapping's
    ``max_range_age_s`` old at each tick), bias-corrected like the chains, scored on the mocap nodes."""
    from uwbledger.evaluation.baseline import mds_baseline, pair_bias_matrix
    from uwbledger.localization.selfcal import snapshots_from_ranges

    mp = prep.mapping
    snaps = snapshots_from_ranges(prep.rec.ranges, ids, t, mp.max_range_age_s)
    offs = prep.node_offsets
    bias = pair_bias_matrix(ids, (lambda i, j: offs[i] + offs[j]) if offs else (lambda i, j: mp.range_bias_m))
    note = ("the improved chain's per-node offsets (UWB-only calibration)" if offs
            else f"the chains' range bias {mp.range_bias_m:.3f} m per range ({mp.range_bias_note})")
    z = np.array([n_.height_m for n_ in mp.nodes])
    return mds_baseline(snaps, bias, z, truth, ids, robots,
                        ranges=f"the recording's ranges of every pair, newest at most {mp.max_range_age_s:g} s old",
                        bias_note=note)


def _report_section(bag: str | Path, mapping: Mapping, info: dict[str, Any]) -> ReportSection:
    return ReportSection("Replay of a real recording", (
        f"<p>Recording <code>{escape(str(bag))}</code>, mapping <code>{escape(mapping.source)}</code>. "
        f"Positions in this report are in the <b>motion-capture frame</b>: {escape(info['alignment']['text'])}. "
        f"Passive nodes: {escape(info['passive_measurements'])}. Fixed nodes 1..n without mocap "
        f"({', '.join(map(str, info['fixed_nodes']))}): reference {escape(info['reference_for_fixed_nodes'])}. "
        f"Overlap: {escape(info['overlap_definition'])}.</p>"))


def _check_config(mapping: Mapping, primary: EstimatorConfig, scenario: Scenario) -> dict[str, Any]:
    """The consistency check's parameters for a recording: the bias the primary chain subtracts (the
    mapping's, or its per-node offsets) and the default radio's noise (fitted to the TIERS recording)."""
    from uwbledger.radio import RadioParams

    radio = replace(RadioParams(), tof_bias_m=float(mapping.range_bias_m))
    return check_config(radio, primary.node_offsets_m, scenario.always_active)


def replay(bag: str | Path, mapping: Mapping, out_dir: Path, *, ledger: str = "none",
           variants: Sequence[str] | None = None, command: str = "", sinks: Sequence[Sink] = (),
           recording: Recording | None = None, motion_prior_m: float | None = 0.1,
           stop: StopRequest | None = None, trust: bool = False) -> ReplayOutcome:
    """Replay ``bag`` with ``mapping``; write ``summary.json``, CSVs and ``report.html`` into ``out_dir``.

    ``variants``: "improved" (median of the tick's ranges, configured bias,
    soft-L1, hysteresis), "paper" (latest range, no bias, plain LS),
    "improved-crlb" (improved with the ``tdoa-crlb`` allocation cost) and/or "team" (the
    moving-team localizer), primary first; None = :func:`default_replay_variants` of the frame
    (team first when a frame node moves).
    ``ledger``: "none", or "embedded"/"fabric" to record positions/roles as ``run`` does.
    ``sinks``: extra :class:`~uwbledger.session.loop.Sink` s that take every tick (estimates in
    the UWB frame: the alignment to mocap comes after the last tick).
    ``recording``: an already read :class:`~uwbledger.io.bags.Recording` of ``bag`` (absolute
    stamps, as :func:`~uwbledger.io.bags.read_bag` returns it) to skip reading the file again.
    ``motion_prior_m``: the improved chains' constant-position prior per tick (m), as ``run``'s
    default; None turns it off. Unlike ``run``, no per-node offset calibration: the fixed nodes
    have no surveyed positions, so the improved chains subtract one constant bias.
    ``stop``: when requested, the replay ends at the next tick boundary and every output covers
    the ticks done (summary ``stopped_early``, ``stopped_reason``, ``ticks_planned``).
    ``trust``: each organisation records the ranges (and its listeners' TDoA) its nodes measured in
    the recording with its positions, and the ledger's consistency check runs (docs/trust.md);
    summary.json ``trust`` then says which nodes the check flagged or made suspect.
    """
    check_trust_ledger(trust, ledger, "leave out --trust")
    out_dir = Path(out_dir)
    check_out_dir(out_dir)
    wall0 = time.perf_counter()
    prep = _prepare(bag, mapping, recording)
    mapping = prep.mapping
    ids = list(mapping.node_ids)
    scenario = _scenario(mapping, prep.static_pos)
    cfgs = replay_estimators(mapping, default_replay_variants(prep.frame) if variants is None else variants,
                             motion_prior_m, prep.node_offsets, passive_validity=prep.frame.moving)
    source = RecordedSource(prep.rec, ids, mapping.loop_hz, mapping.max_range_age_s, name=str(bag))
    lock = claim_out_dir(out_dir)
    try:
        return _replay_into(out_dir, bag, prep, mapping, ids, scenario, cfgs, source, ledger, sinks, command,
                            wall0, stop, trust)
    finally:
        lock.release()


def _replay_into(out_dir: Path, bag: str | Path, prep: _Prepared, mapping: Mapping, ids: list[int], scenario: Any,
                 cfgs: Sequence[EstimatorConfig], source: RecordedSource, ledger: str, sinks: Sequence[Any],
                 command: str, wall0: float, stop: StopRequest | None = None,
                 trust: bool = False) -> ReplayOutcome:
    """The loop over the recording and the outputs, in the claimed ``out_dir``."""
    latency: dict[str, list[float]] = {}
    client, link = open_ledger_link(ledger, out_dir, scenario, cfgs[0], latency,
                                    trust=_check_config(mapping, cfgs[0], scenario) if trust else None)
    collector = ResultCollector(ids)
    owners = Owners(ids, None, True) if trust else None  # a recording's owners: honest as far as we know
    trust_ledger = None
    try:
        session = run_session(source, [collector, *sinks], link, scenario=scenario, estimators=cfgs, stop=stop,
                              owners=owners)
        if trust and client is not None:
            trust_ledger = read_trust_ledger(client, ids, session.stats.ticks)
    finally:
        if client is not None:
            client.close()
    done = session.stats.ticks
    if done < 2:
        raise StoppedError(f"stopped ({stop.reason if stop else 'source ended'}) after {done} tick(s), "
                           "before there was a replay to write")
    t = source.t[:done]
    chains = {c.name: collector.chain(c.name) for c in cfgs}
    al = _align(prep, ids, {name: ch.est for name, ch in chains.items()}, cfgs[0].name, t)
    index = {nid: a for a, nid in enumerate(ids)}
    ref = np.zeros((len(t), len(ids)), bool)
    for s in range(len(t)):
        for i in reference_allocation(scenario, al.truth[s]):
            ref[s, index[i]] = True
    wall = time.perf_counter() - wall0
    info = _replay_info(bag, prep, al)
    robots = np.array([nid in mapping.bodies for nid in ids])
    extra = {"frame": {"origin": prep.frame.origin, "axis": prep.frame.axis, "rule": prep.frame.rule,
                       "moving": prep.frame.moving, "statement": prep.frame.statement()},
             "baseline_mds": _baseline(prep, ids, t, al.truth, robots)}
    run = RunData(
        scenario=mapping.name, seed=0, ledger=ledger, k=mapping.k, rate_hz=mapping.loop_hz,
        node_ids=tuple(ids), robot_mask=robots, t=t,
        truth=al.truth, reference_alloc=ref,
        chains=[ChainData(c.name, c.description, al.est[c.name], chains[c.name].ok, chains[c.name].used,
                          chains[c.name].alloc, chains[c.name].alloc_lat) for c in cfgs],
        latency_s=latency, localization_rate_hz={}, wall_s=wall,
        extra={"replay": info, "stopped_early": done < len(source.t), "stopped_reason": stop.reason if stop else None,
               "ticks_planned": len(source.t), **extra},
    )
    sections = [_report_section(bag, mapping, info)]
    if trust:
        run.extra["trust"], section = trust_outputs(scenario, True, trust_ledger, al.est[cfgs[0].name], al.truth,
                                                    chains[cfgs[0].name].used, ref, len(t) / mapping.loop_hz)
        sections.append(section)
    summary = write_outputs(out_dir, run, command=command, sections=sections,
                            duration_label="of recording replayed")
    return ReplayOutcome(out_dir, summary, run, al.alignment, al.mirrored, prep.rec)
