"""The mapping file of a replay (TOML): which UWB node rides which motion-capture body, which are fixed.

See ``examples/tiers-shortbag.toml``. :func:`load_mapping` validates it and
raises :class:`MappingError` naming the field; :func:`check_mapping` holds it
against a :class:`~uwbledger.io.bags.Recording`. The replay itself is
:func:`uwbledger.session.replay.replay`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uwbledger.errors import UwbledgerError
from uwbledger.io.bags import BagError, Recording, TopicPatterns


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
    #: (origin, +x axis) node ids of the relative frame, both always active; None = the two smallest
    #: always-active ids. They may move (a team without infrastructure): the replay then runs the
    #: moving-team localizer and only frame-free figures measure the localization
    frame_nodes: tuple[int, int] | None = None
    cost: str = "tiers-triangles"
    solver: str = "exhaustive"
    hysteresis: float = 0.05
    range_bias_m: float = 0.0
    range_bias_note: str = ""
    #: True: range_bias_m is calibrated at replay time as the median over mocap pairs of the
    #: median (UWB range - mocap distance) -- in-sample, stated in the summary
    range_bias_from_mocap: bool = False
    #: True (the default): range_bias_m is calibrated at replay time from the UWB ranges alone
    #: (uwbledger.localization.selfcal; no mocap), the prior when the data do not identify it
    range_bias_from_uwb: bool = False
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


def _orgs(data: dict[str, Any]) -> tuple[str, ...]:
    """The organisation names of ``[[orgs]]``; ``("Org1",)`` when none are given."""
    org_list = data.get("orgs", [])
    if not isinstance(org_list, list) or not all(isinstance(o, dict) for o in org_list):
        raise MappingError("[[orgs]] must be a list of tables with a 'name'")
    return tuple(_str(o.get("name"), f"orgs[{i}].name") for i, o in enumerate(org_list)) or ("Org1",)


def _node(nd: dict[str, Any], where: str, orgs: tuple[str, ...], seen: set[int], bodies: set[str]) -> NodeMap:
    """One ``[[nodes]]`` table; ``seen`` and ``bodies`` collect the ids and bodies taken so far."""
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
    return NodeMap(nid, owner, body, fixed, h)


def _nodes(data: dict[str, Any], orgs: tuple[str, ...]) -> list[NodeMap]:
    """The ``[[nodes]]`` list, sorted by id: at least 3 nodes, at least one on a mocap body."""
    node_list = data.get("nodes", [])
    if not isinstance(node_list, list) or not all(isinstance(nd, dict) for nd in node_list):
        raise MappingError("[[nodes]] must be a list of tables")
    seen: set[int] = set()
    bodies: set[str] = set()
    nodes = [_node(nd, f"nodes[{k}]", orgs, seen, bodies) for k, nd in enumerate(node_list)]
    if len(nodes) < 3:
        raise MappingError("nodes: need at least 3 nodes")
    nodes.sort(key=lambda n: n.id)
    if not any(n.body for n in nodes):
        raise MappingError("nodes: no node carries a mocap body; errors could not be measured")
    return nodes


def _roles(roles: dict[str, Any], nodes: list[NodeMap]) -> dict[str, Any]:
    """The ``[roles]`` table as :class:`Mapping` fields (always_active, k, cost, solver, hysteresis)."""
    ids = [n.id for n in nodes]
    frame = _frame_nodes(roles, ids)
    always_raw = roles.get("always_active", list(frame) if frame else ids[:2])
    if not isinstance(always_raw, list):
        raise MappingError(f"roles.always_active must be a list of node ids, got {always_raw!r}")
    always = tuple(_int(a, "roles.always_active[]") for a in always_raw)
    for a in always:
        if a not in ids:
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
    if frame is not None and not set(frame) <= set(always):
        raise MappingError(f"roles.frame_nodes {list(frame)}: node(s) {sorted(set(frame) - set(always))} must also "
                           f"be in roles.always_active (the frame nodes range at every tick)")
    return {"always_active": always, "k": k, "cost": cost, "solver": solver, "hysteresis": hyst,
            "frame_nodes": frame}


def _frame_nodes(roles: dict[str, Any], ids: list[int]) -> tuple[int, int] | None:
    """``roles.frame_nodes = [origin, axis]``: two different nodes of the mapping, or None when absent."""
    raw = roles.get("frame_nodes")
    if raw is None:
        return None
    if not isinstance(raw, list) or len(raw) != 2:
        raise MappingError(f"roles.frame_nodes must be a list of two node ids [origin, +x axis], got {raw!r}")
    fr = (_int(raw[0], "roles.frame_nodes[]"), _int(raw[1], "roles.frame_nodes[]"))
    if fr[0] == fr[1]:
        raise MappingError(f"roles.frame_nodes must be two different nodes, got {list(fr)}")
    unknown = [f for f in fr if f not in ids]
    if unknown:
        raise MappingError(f"roles.frame_nodes: node(s) {unknown} are not in nodes {ids}")
    return fr


def _timing(rec: dict[str, Any], rates: dict[str, Any]) -> dict[str, Any]:
    """Loop rate (Hz), range age limit (s) and mocap lag (s, None = estimate it) as :class:`Mapping` fields."""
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
    return {"loop_hz": loop_hz, "max_range_age_s": age, "mocap_lag_s": lag}


def _range_bias(est: dict[str, Any]) -> dict[str, Any]:
    """``estimation.range_bias_m`` (metres, or "uwb" / "mocap": calibrated at replay time) as Mapping fields."""
    bias_raw = est.get("range_bias_m", "uwb")
    bias_auto = bias_raw == "mocap"
    bias_uwb = bias_raw == "uwb"
    if not (bias_auto or bias_uwb) and (isinstance(bias_raw, bool) or not isinstance(bias_raw, (int, float))
                                        or not math.isfinite(bias_raw)):
        raise MappingError(f"estimation.range_bias_m must be a finite number (metres), \"uwb\" or \"mocap\", "
                           f"got {bias_raw!r}")
    bias = 0.0 if (bias_auto or bias_uwb) else float(bias_raw)
    return {"range_bias_m": bias, "range_bias_note": str(est.get("range_bias_note", "")),
            "range_bias_from_mocap": bias_auto, "range_bias_from_uwb": bias_uwb}


def _topics(rec: dict[str, Any]) -> dict[str, Any]:
    """The recording's time source and topic patterns as :class:`Mapping` fields."""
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
    return {"time_source": time_source, "topics": topics}


def parse_mapping(data: dict[str, Any], source: str = "") -> Mapping:
    """Validate a mapping dictionary (as read from TOML); raises :class:`MappingError` naming the field."""
    if not isinstance(data, dict):
        raise MappingError("a mapping must be a TOML table")
    from uwbledger.io.mapping_schema import check_mapping as check_mapping_schema
    from uwbledger.schema import SchemaError

    try:
        check_mapping_schema(data)
    except SchemaError as exc:
        raise MappingError(str(exc)) from None
    rec = _table(data, "recording")
    roles = _table(data, "roles")
    est = _table(data, "estimation")
    rates = _table(data, "rates")
    orgs = _orgs(data)
    nodes = _nodes(data, orgs)
    fields = {**_roles(roles, nodes), **_timing(rec, rates), **_range_bias(est), **_topics(rec)}
    return Mapping(
        name=str(data.get("name", Path(source).stem if source else "replay")),
        description=str(data.get("description", "")), nodes=tuple(nodes), orgs=orgs, source=source, **fields,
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
