"""Replay a real ROS 2 recording through the same 5 Hz loop as ``uwbledger run``.

Inputs: a bag (see :mod:`uwbledger.io.bags`) and a mapping file (TOML, see
``examples/tiers-shortbag.toml``) saying which UWB node rides which
motion-capture body and which nodes are fixed.

What happens, tick by tick (``loop_hz``, default 5 Hz, tick ``s`` closes the
window ``(t_s - 1/loop_hz, t_s]`` on the recording's clock):

1. **Measurements.** Every chain of :class:`uwbledger.pipeline.loop.Pipeline`
   gets a :class:`~uwbledger.sim.measurements.TickMeasurements` built from the
   recording for *its* active set: the ToF ranges recorded in the window
   between two active nodes. The recording was made with every node ranging
   (ToF on all 28 pairs), so passive listening is **emulated**: for each
   recorded exchange (i, j) between active nodes and each passive node l, the
   TDoA is ``d_lj - d_li`` from the newest recorded ranges l-j and l-i (at most
   ``max_range_age_s`` old at the exchange's stamp). Ranges among passive nodes
   are not used.
2. **Localization and roles**: exactly the pipeline's code (joint active-frame
   least squares, TDoA least squares for listeners, ``uwbledger.roles.allocate``),
   optionally recorded on the ledger like ``run``.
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

import json
import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.io.bags import (
    BagError,
    Recording,
    RigidAlignment,
    estimate_lag,
    TopicPatterns,
    mapping_residuals,
    mocap_at,
    mean_ranges,
    ranges_at,
    read_bag,
    rigid_align,
)


class MappingError(UwbledgerError, ValueError):
    """The mapping file is malformed or does not fit the recording (message names the field)."""


@dataclass(frozen=True)
class NodeMap:
    id: int
    owner: str
    body: str | None  #: mocap body carrying this node, or None
    fixed: bool
    height_m: float = 0.0  #: antenna height used by the planar solves, metres


@dataclass(frozen=True)
class Mapping:
    name: str
    description: str
    nodes: tuple[NodeMap, ...]
    orgs: tuple[str, ...]
    topics: TopicPatterns
    time_source: str = "header"
    max_range_age_s: float = 0.3
    loop_hz: float = 5.0
    k: int = 4
    always_active: tuple[int, ...] = (1, 2)
    cost: str = "tiers-triangles"
    solver: str = "exhaustive"
    hysteresis: float = 0.05
    range_bias_m: float = 0.0
    range_bias_note: str = ""
    #: True: range_bias_m is calibrated at replay time as the median over mocap pairs of the
    #: median (UWB range - mocap distance) -- in-sample, stated in the summary
    range_bias_from_mocap: bool = False
    #: seconds the ranges lag the mocap (range stamped t <-> mocap at t - lag); None = estimate it
    mocap_lag_s: float | None = 0.0
    source: str = ""

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(n.id for n in self.nodes)

    @property
    def bodies(self) -> dict[int, str]:
        return {n.id: n.body for n in self.nodes if n.body is not None}


def _table(data: dict[str, Any], key: str) -> dict[str, Any]:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise MappingError(f"[{key}] must be a table, got {type(v).__name__}")
    return v


def _int(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise MappingError(f"{where} must be an integer, got {v!r}")
    return v


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MappingError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _bool(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise MappingError(f"{where} must be true or false, got {v!r}")
    return v


def _str(v: Any, where: str) -> str:
    if not isinstance(v, str) or not v:
        raise MappingError(f"{where} must be a non-empty string, got {v!r}")
    return v


def parse_mapping(data: dict[str, Any], source: str = "") -> Mapping:
    """Validate a mapping dictionary (as read from TOML); raises :class:`MappingError` naming the field."""
    if not isinstance(data, dict):
        raise MappingError("a mapping must be a TOML table")
    from uwbledger.io.mapping_schema import check_mapping
    from uwbledger.schema import SchemaError

    try:
        check_mapping(data)
    except SchemaError as exc:
        raise MappingError(str(exc)) from None
    rec = _table(data, "recording")
    roles = _table(data, "roles")
    est = _table(data, "estimation")
    rates = _table(data, "rates")
    org_list = data.get("orgs", [])
    if not isinstance(org_list, list) or not all(isinstance(o, dict) for o in org_list):
        raise MappingError("[[orgs]] must be a list of tables with a 'name'")
    orgs = tuple(_str(o.get("name"), f"orgs[{i}].name") for i, o in enumerate(org_list)) or ("Org1",)
    node_list = data.get("nodes", [])
    if not isinstance(node_list, list) or not all(isinstance(nd, dict) for nd in node_list):
        raise MappingError("[[nodes]] must be a list of tables")
    nodes = []
    seen: set[int] = set()
    bodies: set[str] = set()
    for k, nd in enumerate(node_list):
        where = f"nodes[{k}]"
        if "id" not in nd:
            raise MappingError(f"{where}: missing 'id'")
        nid = _int(nd["id"], f"{where}.id")
        if nid < 1 or nid in seen:
            raise MappingError(f"{where}: node id {nid} is duplicated or not positive")
        seen.add(nid)
        body = None if nd.get("body") is None else _str(nd["body"], f"{where}.body")
        fixed = _bool(nd.get("fixed", body is None), f"{where}.fixed")
        if body is not None:
            if body in bodies:
                raise MappingError(f"{where}: body {body!r} is mapped to two nodes")
            bodies.add(body)
        if body is None and not fixed:
            raise MappingError(f"{where}: node {nid} has no mocap body, so it must be fixed (located from ranges)")
        owner = _str(nd.get("owner", orgs[0]), f"{where}.owner")
        if owner not in orgs:
            raise MappingError(f"{where}: owner {owner!r} is not one of the orgs {list(orgs)}")
        h = _num(nd.get("height_m", 0.0), f"{where}.height_m")
        nodes.append(NodeMap(nid, owner, body, fixed, h))
    if len(nodes) < 3:
        raise MappingError("nodes: need at least 3 nodes")
    nodes.sort(key=lambda n: n.id)
    if not any(n.body for n in nodes):
        raise MappingError("nodes: no node carries a mocap body; errors could not be measured")
    ids = [n.id for n in nodes]
    always_raw = roles.get("always_active", ids[:2])
    if not isinstance(always_raw, list):
        raise MappingError(f"roles.always_active must be a list of node ids, got {always_raw!r}")
    always = tuple(_int(a, "roles.always_active[]") for a in always_raw)
    for a in always:
        if a not in seen:
            raise MappingError(f"roles.always_active: node {a} is not in nodes")
    if len(set(always)) != len(always):
        raise MappingError(f"roles.always_active has duplicates: {list(always)}")
    k = _int(roles.get("k", 4), "roles.k")
    if not (max(len(always), 3) <= k <= len(nodes)):
        raise MappingError(f"roles.k = {k} must be between max(3, len(always_active)) and the number of nodes {len(nodes)}")
    from uwbledger.roles import COSTS, SOLVERS

    cost = _str(roles.get("cost", "tiers-triangles"), "roles.cost")
    if cost not in COSTS:
        raise MappingError(f"roles.cost {cost!r} is not one of {sorted(COSTS)}")
    solver = _str(roles.get("solver", "exhaustive"), "roles.solver")
    if solver not in SOLVERS:
        raise MappingError(f"roles.solver {solver!r} is not one of {list(SOLVERS)}")
    hyst = _num(roles.get("hysteresis", 0.05), "roles.hysteresis")
    if not 0 <= hyst < 1:
        raise MappingError(f"roles.hysteresis must be in [0, 1), got {hyst}")
    loop_hz = _num(rates.get("loop_hz", 5.0), "rates.loop_hz")
    age = _num(rec.get("max_range_age_s", 0.3), "recording.max_range_age_s")
    for name, v in (("rates.loop_hz", loop_hz), ("recording.max_range_age_s", age)):
        if v <= 0:
            raise MappingError(f"{name} must be positive, got {v!r}")
    lag_raw = rec.get("mocap_lag_s", 0.0)
    if lag_raw == "estimate":
        lag = None
    else:
        if isinstance(lag_raw, bool) or not isinstance(lag_raw, (int, float)):
            raise MappingError(f"recording.mocap_lag_s must be a number (seconds) or \"estimate\", got {lag_raw!r}")
        lag = float(lag_raw)
        if not (math.isfinite(lag) and abs(lag) <= 2.0):
            raise MappingError(f"recording.mocap_lag_s must be finite and within +-2 s, got {lag_raw!r}")
    bias_raw = est.get("range_bias_m", 0.0)
    bias_auto = bias_raw == "mocap"
    if not bias_auto and (isinstance(bias_raw, bool) or not isinstance(bias_raw, (int, float))
                          or not math.isfinite(bias_raw)):
        raise MappingError(f"estimation.range_bias_m must be a finite number (metres) or \"mocap\", got {bias_raw!r}")
    bias = 0.0 if bias_auto else float(bias_raw)
    time_source = rec.get("time_source", "header")
    if time_source not in ("header", "receive"):
        raise MappingError(f"recording.time_source must be 'header' or 'receive', got {time_source!r}")
    pats = {}
    for k1, k2 in (("range_topic", "ranges"), ("mocap_topic", "mocap")):
        if k1 in rec:
            pats[k2] = _str(rec[k1], f"recording.{k1}")
    try:
        topics = TopicPatterns(**pats)
    except BagError as exc:
        raise MappingError(f"recording: {exc}") from exc
    return Mapping(
        name=str(data.get("name", Path(source).stem if source else "replay")),
        description=str(data.get("description", "")), nodes=tuple(nodes), orgs=orgs, topics=topics,
        time_source=time_source, max_range_age_s=age, loop_hz=loop_hz, k=k,
        always_active=always, cost=cost, solver=solver, hysteresis=hyst,
        range_bias_m=bias, range_bias_note=str(est.get("range_bias_note", "")), range_bias_from_mocap=bias_auto,
        mocap_lag_s=lag, source=source,
    )


def load_mapping(path: str | Path) -> Mapping:
    p = Path(path)
    if not p.is_file():
        raise MappingError(f"{p}: no such mapping file")
    try:
        data = tomllib.loads(p.read_bytes()[:16 * 2**20].decode("utf-8"))
    except OSError as exc:
        raise MappingError(f"{p}: cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise MappingError(f"{p}: not a text (UTF-8) file; a mapping is TOML") from None
    except tomllib.TOMLDecodeError as exc:
        raise MappingError(f"{p}: not valid TOML: {exc}") from exc
    return parse_mapping(data, str(p))


def check_mapping(mp: Mapping, rec: Recording) -> None:
    """Every mapped node must have ranges and every body must be in the recording."""
    missing_bodies = [b for b in mp.bodies.values() if b not in rec.mocap]
    if missing_bodies:
        raise MappingError(f"mocap bodies {missing_bodies} are not in the recording (it has {sorted(rec.mocap)})")
    missing = [n for n in mp.node_ids if n not in rec.node_ids]
    if missing:
        raise MappingError(f"nodes {missing} have no range topics in the recording (it has {list(rec.node_ids)})")


# --- measurements from the recording ---------------------------------------------


def tick_measurements(rec: Recording, tick: int, t0: float, t1: float, active: Sequence[int],
                      node_ids: Sequence[int], max_age_s: float):
    """The recording's measurements of window ``(t0, t1]`` for one active set (ToF + emulated TDoA).

    Times are seconds relative to the recording's start; ranges metres.
    """
    from uwbledger.sim.measurements import TickMeasurements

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


def _relative(rec: Recording) -> tuple[Recording, float]:
    t0 = rec.t_start
    return Recording(rec.source, {p: (t - t0, r) for p, (t, r) in rec.ranges.items()},
                     {b: (t - t0, x) for b, (t, x) in rec.mocap.items()}, rec.duplicates_dropped,
                     dict(rec.rejected)), t0


def locate_static(mp: Mapping, rec: Recording, static_ids: Sequence[int]) -> dict[int, np.ndarray]:
    """Positions (UWB frame, metres) of static nodes from the median of their ranges over the recording."""
    from uwbledger.localization import solve_active_frame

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
    run: Any
    alignment: RigidAlignment
    mirrored: bool
    recording: Recording = field(repr=False, default=None)  # type: ignore[assignment]


def replay(bag: str | Path, mapping: Mapping, out_dir: Path, *, ledger: str = "none",
           variants: Sequence[str] = ("improved", "paper"), command: str = "",
           on_tick: Callable[[Any], None] | None = None, recording: Recording | None = None,
           motion_prior_m: float | None = 0.1) -> ReplayOutcome:
    """Replay ``bag`` with ``mapping``; write ``summary.json``, CSVs and ``report.html`` into ``out_dir``.

    ``variants``: "improved" (median of the tick's ranges, configured bias,
    soft-L1, hysteresis), "paper" (latest range, no bias, plain LS) and/or
    "improved-crlb" (improved with the ``tdoa-crlb`` allocation cost), primary first.
    ``ledger``: "none", or "embedded"/"fabric" to record positions/roles as ``run`` does.
    ``recording``: an already read :class:`~uwbledger.io.bags.Recording` of ``bag`` (absolute
    stamps, as :func:`~uwbledger.io.bags.read_bag` returns it) to skip reading the file again.
    ``motion_prior_m``: the improved chains' constant-position prior per tick (m), as ``run``'s
    default; None turns it off. Unlike ``run``, no per-node offset calibration: the fixed nodes
    have no surveyed positions, so the improved chains subtract one constant bias.
    """
    from uwbledger.pipeline.loop import EstimatorConfig, Pipeline, UwbChain, reference_allocation
    from uwbledger.report.summary import ChainData, RunData, build_summary, write_positions_csv, write_roles_csv
    from uwbledger.scenario import parse_scenario

    out_dir = Path(out_dir)
    for name in ("summary.json", "positions.csv", "roles.csv", "report.html", "ledger"):
        if (out_dir / name).exists():
            raise FileExistsError(f"{out_dir / name} already exists; choose a new --out folder (nothing was changed)")
    wall0 = time.perf_counter()
    rec_abs = recording if recording is not None else read_bag(bag, mapping.topics, time_source=mapping.time_source)
    check_mapping(mapping, rec_abs)
    rec, t_origin = _relative(rec_abs)
    lag_info: dict[str, Any] = {"mode": "fixed", "lag_s": mapping.mocap_lag_s}
    if mapping.mocap_lag_s is None:
        lag_s, sp_lag, sp0 = estimate_lag(rec, mapping.bodies)
        lag_info = {"mode": "estimated (grid search +-0.5 s, 0.01 s: min spread of UWB - mocap on moving pairs)",
                    "lag_s": lag_s, "spread_at_lag_m": round(sp_lag, 4), "spread_at_zero_m": round(sp0, 4)}
    lag = float(lag_info["lag_s"])
    bias_res = mapping_residuals(rec, mapping.bodies)
    if mapping.range_bias_from_mocap:
        if not bias_res:
            raise MappingError("estimation.range_bias_m = \"mocap\" needs ranges between two mocap nodes")
        from dataclasses import replace as _replace

        mapping = _replace(mapping, range_bias_m=float(np.median([m for m, _ in bias_res.values()])),
                           range_bias_note="calibrated on this recording: median over mocap pairs of median(UWB - "
                                           "mocap distance), in-sample")
    ids = list(mapping.node_ids)
    index = {nid: a for a, nid in enumerate(ids)}
    n = len(ids)
    bodies = mapping.bodies

    # static nodes: fixed ones plus mocap nodes that do not move (> 5 cm) during the recording
    moving = {nid for nid, b in bodies.items() if np.ptp(rec.mocap[b][1][:, :2], axis=0).max() > 0.05}
    static_ids = [nid for nid in ids if nid not in moving]
    fixed_ids = [n_.id for n_ in mapping.nodes if n_.fixed]
    static_pos = locate_static(mapping, rec, static_ids)

    scen_dict = {
        "name": mapping.name, "description": mapping.description, "seed": 0,
        "rates": {"loop_hz": mapping.loop_hz},
        "roles": {"k": mapping.k, "cost": mapping.cost, "solver": mapping.solver,
                  "always_active": list(mapping.always_active), "hysteresis": mapping.hysteresis},
        "orgs": [{"name": o} for o in mapping.orgs],
        "nodes": [({"id": nd.id, "owner": nd.owner, "fixed": True,
                    "position": [float(static_pos[nd.id][0]), float(static_pos[nd.id][1]), nd.height_m]}
                   if nd.fixed else
                   {"id": nd.id, "owner": nd.owner, "start": [0.0, 0.0, 0.0], "height_m": nd.height_m})
                  for nd in mapping.nodes],
    }
    scenario = parse_scenario(scen_dict, source=mapping.source, check_layout=False)
    from dataclasses import replace as _dc_replace

    improved = EstimatorConfig(
        name="improved", description=(
            f"improved: range bias {mapping.range_bias_m:.3f} m subtracted "
            f"({mapping.range_bias_note or 'from the mapping'}), median of the tick's ranges per pair, soft-L1 "
            f"robust least squares, allocation {mapping.cost!r} with hysteresis {mapping.hysteresis:g}"),
        aggregate="median", range_bias_m=mapping.range_bias_m, loss="soft_l1", tdoa_loss="soft_l1",
        cost=mapping.cost, solver=mapping.solver, hysteresis=mapping.hysteresis)
    if motion_prior_m is not None:
        if not (math.isfinite(motion_prior_m) and motion_prior_m > 0):
            raise ValueError(f"motion_prior_m must be a positive number of metres, got {motion_prior_m!r}")
        improved = _dc_replace(improved, motion_prior_m=float(motion_prior_m),
                               description=improved.description + f", motion prior {motion_prior_m:g} m per tick (MAP)")
    makers = {
        "improved": lambda: improved,
        "paper": lambda: EstimatorConfig(
            name="paper", description="plain (as in the paper): latest range of each pair, no bias "
            "calibration, linear least squares, no hysteresis", cost=mapping.cost, solver=mapping.solver),
        # as 'run': the improved chain with the uncertainty-aware allocation cost
        "improved-crlb": lambda: _dc_replace(improved, name="improved-crlb", cost="tdoa-crlb",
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

    dt = 1.0 / mapping.loop_hz
    t_first = max(float(t[0]) for t, _ in rec.ranges.values())  # every pair has been heard once
    t_last = min(float(t[-1]) for t, _ in rec.ranges.values())
    T = int(math.floor((t_last - t_first) / dt))
    if T < 2:
        raise BagError(f"{bag}: only {T} full tick(s) of {dt:.3f} s in the recording's common range window")
    t = t_first + (np.arange(T) + 1) * dt

    out_dir.mkdir(parents=True, exist_ok=True)
    session = link = None
    latency: dict[str, list[float]] = {}
    if ledger != "none":
        try:
            from uwbledger.pipeline.ledger_link import LedgerLink, open_session
        except ImportError as exc:
            raise RuntimeError(f"ledger {ledger!r} requested but the pipeline's ledger link is unavailable: {exc}") from exc
        session = open_session(ledger, out_dir / "ledger", scenario)
        link = LedgerLink(session, scenario, cfgs[0], latency)
    chains = [UwbChain(scenario, c, link if i == 0 else None) for i, c in enumerate(cfgs)]
    pipe = Pipeline(scenario, chains)

    mocap_t = np.full((T, n, 3), np.nan)
    for nid, b in bodies.items():
        mocap_t[:, index[nid]] = mocap_at(*rec.mocap[b], t - lag)
    est = {c.name: np.empty((T, n, 3)) for c in cfgs}
    ok = {c.name: np.zeros((T, n), bool) for c in cfgs}
    used = {c.name: np.zeros((T, n), bool) for c in cfgs}
    alloc = {c.name: np.zeros((T, n), bool) for c in cfgs}
    alloc_lat: dict[str, list[float]] = {c.name: [] for c in cfgs}
    try:
        for s in range(T):
            meas = {c.cfg.name: tick_measurements(rec, s, t[s] - dt, t[s], c.next_active, ids, mapping.max_range_age_s)
                    for c in chains}
            res = pipe.step(s, float(t[s]), meas, None)
            for name, ct in res.chains.items():
                est[name][s] = ct.est
                ok[name][s] = ct.ok
                used[name][s, [index[i] for i in ct.used_active]] = True
                alloc[name][s, [index[i] for i in ct.next_active]] = True
                alloc_lat[name].append(ct.alloc_latency_s)
            if on_tick is not None:
                on_tick(res)
        if link is not None:
            link.finish()
    finally:
        if session is not None:
            session.close()

    # alignment UWB frame -> mocap frame, from the primary chain's mocap-node estimates
    prim = cfgs[0].name
    # the once-located static nodes share the pipeline's origin and axis but may be its mirror image
    # (each solve picks the handedness by its own convention): take the one that matches the run's
    # mean estimates of the same nodes
    s_ids = [index[i] for i in static_ids]
    S = np.array([static_pos[i] for i in static_ids])
    E = est[prim][:, s_ids].mean(axis=0)
    flip_static = bool(np.linalg.norm((S * [1.0, -1.0, 1.0] - E)[:, :2], axis=1).mean()
                       < np.linalg.norm((S - E)[:, :2], axis=1).mean())
    if flip_static:
        static_pos = {i: p * np.array([1.0, -1.0, 1.0]) for i, p in static_pos.items()}
    mocap_idx = [index[i] for i in bodies]
    src = est[prim][:, mocap_idx].reshape(-1, 3)
    dst = mocap_t[:, mocap_idx].reshape(-1, 3)
    al, mirrored, rms_other = align_with_reflection_check(src, dst)
    flip = np.array([1.0, -1.0, 1.0]) if mirrored else np.ones(3)

    def to_mocap(x: np.ndarray) -> np.ndarray:
        return al.apply(np.asarray(x) * flip)

    # reference positions in the mocap frame: mocap, and fixed nodes located once
    truth = mocap_t.copy()
    for nid in fixed_ids:
        truth[:, index[nid]] = to_mocap(static_pos[nid])
    if not np.all(np.isfinite(truth)):
        bad = sorted({ids[a] for a in np.argwhere(~np.isfinite(truth).all(axis=2))[:, 1]})
        raise BagError(f"no mocap sample near some tick times for nodes {bad}; the recording has gaps")
    ref = np.zeros((T, n), bool)
    for s in range(T):
        for i in reference_allocation(scenario, truth[s]):
            ref[s, index[i]] = True
    est_m = {name: to_mocap(e) for name, e in est.items()}
    for name, e in est_m.items():
        if not np.all(np.isfinite(e)):
            raise BagError(f"chain {name}: non-finite estimate after alignment (bug)")
    wall = time.perf_counter() - wall0

    static_abs = {str(i): [round(float(v), 4) for v in to_mocap(p)] for i, p in static_pos.items()}
    replay_info = {
        "bag": str(bag),
        "mapping": mapping.source,
        "time_source": mapping.time_source,
        "mocap_lag": lag_info,
        "t_origin_s": round(t_origin, 6),
        "duration_s": round(rec.t_end - rec.t_start, 3),
        "pairs": len(rec.ranges),
        "range_rate_hz_median": round(float(np.median([rec.rate_hz(p) for p in rec.ranges])), 3),
        "duplicates_dropped": rec.duplicates_dropped,
        "rejected_samples": rec.rejected,
        "node_body": {str(k): v for k, v in bodies.items()},
        "fixed_nodes": fixed_ids,
        "moving_mocap_nodes": sorted(moving),
        "static_nodes_located_once": static_ids,
        "static_positions_mocap_frame_m": static_abs,
        "static_solution_mirrored_to_match_run": flip_static,
        "passive_measurements": "TDoA emulated from recorded ToF: d_lj - d_li at each active exchange (i, j)",
        "reference_for_fixed_nodes": "located once from median ranges over the recording, mapped into the mocap frame",
        "alignment": {
            "method": "2-D Kabsch (rotation about z + translation, z offset by mean), primary chain, mocap nodes, all ticks",
            "mirrored_uwb_frame": mirrored,
            "R": [[round(float(v), 6) for v in row] for row in al.R],
            "t_m": [round(float(v), 4) for v in al.t],
            "rms_m": round(al.rms_m, 4),
            "rms_other_handedness_m": round(rms_other, 4),
            "n_points": al.n_points,
            "text": ("UWB frame mirrored (y -> -y) before the rotation, since ranges cannot tell chirality; "
                     if mirrored else "") + al.describe().split(" (with reflection")[0]
                    + f"; the other handedness fits with {rms_other:.3f} m RMS",
        },
        "uwb_minus_mocap_m": {f"{a}-{b}": {"median": round(m, 4), "std": round(sd, 4)}
                              for (a, b), (m, sd) in bias_res.items()},
        "range_bias_m": round(mapping.range_bias_m, 4),
        "range_bias_note": mapping.range_bias_note,
        "errors_frame": "mocap frame (after the alignment above); planar (x, y) errors",
        "overlap_definition": ("per node, share of ticks whose allocation from UWB equals the allocation from the "
                               "reference positions (mocap nodes: mocap; fixed nodes: located once)"),
    }
    run = RunData(
        scenario=mapping.name, seed=0, ledger=ledger, k=mapping.k, rate_hz=mapping.loop_hz,
        node_ids=tuple(ids), robot_mask=np.array([nid in bodies for nid in ids]), t=t, truth=truth,
        reference_alloc=ref,
        chains=[ChainData(c.name, c.description, est_m[c.name], ok[c.name], used[c.name], alloc[c.name],
                          alloc_lat[c.name]) for c in cfgs],
        latency_s=latency, localization_rate_hz={}, wall_s=wall, extra={"replay": replay_info},
    )
    summary = build_summary(run)
    write_positions_csv(out_dir / "positions.csv", run)
    write_roles_csv(out_dir / "roles.csv", run)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    from html import escape

    from uwbledger.report.html import render_report

    html = render_report(run, summary, command=command)
    note = ("<h2>Replay of a real recording</h2>"
            f"<p>Recording <code>{escape(str(bag))}</code>, mapping <code>{escape(mapping.source)}</code>. "
            f"Positions in this report are in the <b>motion-capture frame</b>: {escape(replay_info['alignment']['text'])}. "
            f"Passive nodes: {escape(replay_info['passive_measurements'])}. Fixed nodes 1..n without mocap "
            f"({', '.join(map(str, fixed_ids))}): reference {escape(replay_info['reference_for_fixed_nodes'])}. "
            f"Overlap: {escape(replay_info['overlap_definition'])}.</p>")
    marker = "<h2>Role agreement"
    html = html.replace(marker, note + marker, 1) if marker in html else html.replace("<body>", "<body>" + note, 1)
    html = html.replace(" s simulated)", " s of recording replayed)", 1)
    (out_dir / "report.html").write_text(html)
    return ReplayOutcome(out_dir, summary, run, al, mirrored, rec)
