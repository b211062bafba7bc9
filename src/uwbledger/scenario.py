"""Scenario files (TOML): nodes, owners, fixed frame nodes, waypoints, rates, roles.

A scenario is plain configuration shared by the simulator, the ledger set-up
(organisations and node ownership) and the pipeline. Node ids are 1-based as in
the paper; node 1 is the frame origin and node 2 lies on the +x axis.
Positions are metres in the world frame of the scenario (which the simulator
chooses to coincide with the relative UWB frame: node 1 at the origin, node 2
on +x).

Schema (see ``scenarios/paper.toml``)::

    name, description, seed, duration_s, start_time
    [rates]  loop_hz, f_uwb_max_hz, f_loc_min_hz, mocap_hz
    [roles]  k (optional, else floor(f_uwb_max_hz / f_loc_min_hz)), cost, solver,
             always_active (node ids), hysteresis,
             frame_nodes = [origin, axis] (optional, both always active; default: the
             two smallest always_active ids; see uwbledger.localization.frames)
    [random_waypoints]  rounds, area_m = [x0, y0, x1, y1], min_separation_m (optional:
             robots listed without waypoints get random lock-step waypoints drawn
             from the run's seed; uwbledger.sim.waypoints)
    [radio]  overrides of uwbledger.radio defaults
    [robot]  max_speed_mps, max_turn_rate_rps, waypoint_tolerance_m
    [[orgs]] name, msp_id
    [[nodes]] id, owner, fixed, position = [x, y, z]  (fixed nodes)
              start = [x, y, heading_rad], waypoints = [[x, y], ...]  (robots)
    [adversary] nodes (ids; several of different organisations: collusion), kind ("offset" |
             "ranges" | "delay" | "recorded-ranges" | "replay"), schedule = [[t_s, magnitude], ...] (offset or range inflation
             in m from t_s on; replay: the lag in s), direction = [dx, dy] (offset only)

``start_time`` is the wall-clock instant of the run's first tick, a TOML
offset date-time or an ISO 8601 string with a UTC offset (``2026-01-01T00:00:00Z``);
exported stamps (MCAP, ROS 2 bag, TUM) are this plus the run time. Default:
:data:`DEFAULT_START_TIME`, fixed so that a run's outputs stay byte-identical.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from importlib import resources
from typing import Any

from uwbledger import schema as S
from uwbledger.errors import describe_os_error, is_safe_name


class ScenarioError(S.SchemaError):
    """A scenario file is malformed; the message names the offending field."""


@dataclass(frozen=True)
class OrgSpec:
    name: str  #: e.g. ``"Org1"``
    msp_id: str  #: e.g. ``"Org1MSP"``


@dataclass(frozen=True)
class NodeSpec:
    id: int  #: 1-based node id, as in the paper
    owner: str  #: organisation name that owns this node's robot
    fixed: bool
    position: tuple[float, float, float] | None = None  #: fixed nodes, metres
    start: tuple[float, float, float] | None = None  #: robots: x, y (m), heading (rad)
    waypoints: tuple[tuple[float, float], ...] = ()  #: robots, metres
    height_m: float = 0.0  #: antenna height above the floor, metres


ADVERSARY_KINDS = ("offset", "ranges", "delay", "recorded-ranges", "replay")


@dataclass(frozen=True)
class AdversarySpec:
    """Who lies, how and from when (the simulation knows the truth; see :mod:`uwbledger.sim.adversary`)."""

    nodes: tuple[int, ...]  #: the lying nodes (two or more of different organisations: collusion)
    #: "offset" (recorded positions moved), "ranges" (the liars serve and record their ranges inflated),
    #: "delay" (their transmissions delayed on the air: ranges long at both ends, TDoA shifted),
    #: "recorded-ranges" (only the liars' records of their ranges inflated), "replay" (old positions)
    kind: str
    schedule: tuple[tuple[float, float], ...]  #: (from t s, magnitude: m, or the replay lag s), ascending t
    direction: tuple[float, float] = (0.0, 1.0)  #: unit vector of the offset, relative UWB frame

    @property
    def start_s(self) -> float:
        """When the lie starts, s."""
        return self.schedule[0][0]


def _adversary(table: dict[str, Any] | None, node_ids: set[int]) -> AdversarySpec | None:
    """Cross-field rules of the ``[adversary]`` table (its types are the schema's)."""
    if table is None:
        return None
    nodes = tuple(sorted(set(table["nodes"])))
    unknown = [n for n in nodes if n not in node_ids]
    if unknown:
        raise ScenarioError(f"adversary.nodes: node {unknown[0]} is not a node of the scenario")
    steps = tuple((a, b) for a, b in table["schedule"])
    if any(b[0] <= a[0] for a, b in zip(steps, steps[1:])):
        raise ScenarioError("adversary.schedule: times must be ascending")
    dx, dy = table.get("direction", (0.0, 1.0))
    norm = math.hypot(dx, dy)
    if norm == 0:
        raise ScenarioError("adversary.direction: must not be zero")
    return AdversarySpec(nodes, table["kind"], steps, (dx / norm, dy / norm))


#: start of every run whose scenario sets no ``start_time`` (UTC)
DEFAULT_START_TIME = "2026-01-01T00:00:00Z"


def parse_start_time(value: Any, where: str = "start_time") -> float:
    """A scenario's ``start_time`` (TOML date-time or ISO 8601 string with offset) as Unix seconds (UTC)."""
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value.strip().replace("Z", "+00:00").replace("z", "+00:00"))
        except ValueError:
            raise ScenarioError(f"{where}: {value!r} is not an ISO 8601 date-time "
                                "(e.g. 2026-01-01T00:00:00Z)") from None
    if not isinstance(value, datetime):
        raise ScenarioError(f"{where}: expected a date-time such as 2026-01-01T00:00:00Z, got {value!r}")
    if value.tzinfo is None or value.utcoffset() is None:
        raise ScenarioError(f"{where}: {value.isoformat()} has no UTC offset (add Z or +hh:mm)")
    ts = value.timestamp()
    if not (0.0 <= ts < 2 ** 32):
        raise ScenarioError(f"{where}: {value.isoformat()} is outside 1970..2106 (ROS 2 stamps hold 32-bit seconds)")
    return ts


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    seed: int
    duration_s: float
    loop_hz: float
    f_uwb_max_hz: float
    f_loc_min_hz: float
    mocap_hz: float
    k: int
    cost: str
    solver: str
    always_active: tuple[int, ...]
    hysteresis: float
    orgs: tuple[OrgSpec, ...]
    nodes: tuple[NodeSpec, ...]
    radio: dict[str, Any] = field(default_factory=dict)
    robot: dict[str, Any] = field(default_factory=dict)
    frame_nodes: tuple[int, int] | None = None  #: (origin, +x axis) node ids, None = by rule
    random_waypoints: dict[str, Any] = field(default_factory=dict)  #: the [random_waypoints] table
    source: str = ""  #: path or resource name the scenario was read from
    start_time_unix_s: float = parse_start_time(DEFAULT_START_TIME)  #: first tick's wall-clock time, UTC seconds
    adversary: AdversarySpec | None = None  #: the ``[adversary]`` table, if any

    @property
    def n(self) -> int:
        return len(self.nodes)

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(nd.id for nd in self.nodes)

    def owner_of(self, node_id: int) -> OrgSpec:
        for nd in self.nodes:
            if nd.id == node_id:
                return next(o for o in self.orgs if o.name == nd.owner)
        raise KeyError(node_id)


def k_from_rates(f_uwb_max_hz: float, f_loc_min_hz: float) -> int:
    """The paper's number of active nodes, k = floor(f_UWB,max / f_LOC,min)."""
    if f_uwb_max_hz <= 0 or f_loc_min_hz <= 0:
        raise ScenarioError("rates: f_uwb_max_hz and f_loc_min_hz must be positive")
    return int(math.floor(f_uwb_max_hz / f_loc_min_hz))


#: Bounds (documented in docs/architecture.md, "Scenario files"): seeds are 32-bit, a run is
#: at most a day of simulated time, coordinates within 100 km (the ledger's limit), node ids
#: and team sizes as the pathtracking contract accepts them.
SEED_MAX = 2**32 - 1
DURATION_MAX_S = 86_400.0
COORD_MAX_M = 100_000.0
NODE_ID_MAX = 10**6
NODES_MAX = 4096
#: two nodes closer than this at the start stand on each other (ranges of zero length)
MIN_SEPARATION_M = 0.01


def _schema() -> S.Check:
    from dataclasses import fields as _fields

    from uwbledger.radio.models import RadioParams

    coord = S.number(-COORD_MAX_M, COORD_MAX_M)
    rate = S.number(0.0, 1e6, lo_open=True)
    node = S.table({"id": S.integer(1, NODE_ID_MAX), "owner": S.name(), "fixed": S.boolean(),
                    "position": S.array(coord, 3, 3), "start": S.array(coord, 3, 3),
                    "waypoints": S.array(S.array(coord, 2, 2), 0, 100_000), "height_m": S.number(-100.0, 100.0)},
                   required=("id", "owner"))
    robot_fields = ("max_speed_mps", "max_turn_rate_rps", "waypoint_tolerance_m", "heading_gain", "distance_gain")
    return S.table({
        "name": S.name(), "description": S.text(4000), "seed": S.integer(0, SEED_MAX),
        "duration_s": S.number(0.0, DURATION_MAX_S, lo_open=True),
        "start_time": parse_start_time,
        "rates": S.table({"loop_hz": S.number(0.0, 1000.0, lo_open=True), "f_uwb_max_hz": rate,
                          "f_loc_min_hz": rate, "mocap_hz": S.number(0.0, 10_000.0, lo_open=True)}),
        "roles": S.table({"k": S.integer(0, NODES_MAX), "cost": S.text(64), "solver": S.text(64),
                          "always_active": S.array(S.integer(1, NODE_ID_MAX), 0, NODES_MAX),
                          "hysteresis": S.number(0.0, 1.0),
                          "frame_nodes": S.array(S.integer(1, NODE_ID_MAX), 2, 2)}),
        "random_waypoints": S.table({"rounds": S.integer(1, 100_000), "area_m": S.array(coord, 4, 4),
                                     "min_separation_m": S.number(0.0, 100.0)}, required=("area_m",)),
        "radio": S.table({f.name: S.number(-1e6, 1e6) for f in _fields(RadioParams)}),
        "robot": S.table({f: S.number(0.0, 1000.0, lo_open=True) for f in robot_fields}),
        "orgs": S.array(S.table({"name": S.name(), "msp_id": S.name()}, required=("name",)), 1, 64),
        "nodes": S.array(node, 1, NODES_MAX),
        "adversary": S.table({"nodes": S.array(S.integer(1, NODE_ID_MAX), 1, 64),
                              "kind": S.literal(*ADVERSARY_KINDS),
                              "schedule": S.array(S.array(S.number(0.0, DURATION_MAX_S), 2, 2), 1, 1000),
                              "direction": S.array(S.number(-1e6, 1e6), 2, 2)},
                             required=("nodes", "kind", "schedule")),
    }, required=("orgs", "nodes"))


def parse_scenario(data: dict[str, Any], source: str = "", *, check_layout: bool = True) -> Scenario:
    """Validate a scenario dictionary (as read from TOML) into a :class:`Scenario`.

    Every key is checked against the schema (types, ranges, unknown keys with the nearest
    known one suggested), then the cross-field rules: distinct org names and MSP ids, node
    owners among the orgs, fixed nodes with a position and robots with a start, no two nodes
    on one spot, and the role configuration by :func:`uwbledger.roles.config.role_config_problem`
    (the rule the ``roleallocation`` contract applies too). Raises :class:`ScenarioError`.
    ``check_layout=False``: the positions are placeholders (a replay or live team built from
    a mapping), so the no-two-nodes-on-one-spot rule does not apply.
    """
    try:
        return _parse(data, source, check_layout)
    except S.SchemaError as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(str(exc)) from None


def _parse(data: Any, source: str, check_layout: bool) -> Scenario:
    top = _schema()(data, "")
    rates, roles = top.get("rates", {}), top.get("roles", {})
    orgs = tuple(OrgSpec(o["name"], o.get("msp_id", f"{o['name']}MSP")) for o in top["orgs"])
    for what, values in (("name", [o.name for o in orgs]), ("msp_id", [o.msp_id for o in orgs])):
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise ScenarioError(f"orgs: {what} {dup[0]!r} is used by two organisations")
    nodes = _nodes(top["nodes"], {o.name for o in orgs})
    if check_layout:
        _check_separation(nodes)
    f_uwb = rates.get("f_uwb_max_hz", 200.0)
    f_loc = rates.get("f_loc_min_hz", 50.0)
    k = roles["k"] if "k" in roles else k_from_rates(f_uwb, f_loc)
    always = roles.get("always_active", ())
    cost = roles.get("cost", "tiers-triangles")
    solver = roles.get("solver", "exhaustive")
    hysteresis = roles.get("hysteresis", 0.0)
    from uwbledger.roles.config import role_config_problem

    problem = role_config_problem(k, list(always), cost, solver, hysteresis, [nd.id for nd in nodes])
    if problem:
        raise ScenarioError(f"roles.{problem}")
    if k < len(nodes) and k < 3:
        raise ScenarioError(f"roles.k: {k} active nodes cannot localize the passive ones (TDoA needs at least 3); "
                            f"use k >= 3 or make every node active")
    frame = roles.get("frame_nodes")
    if frame is not None and (frame[0] == frame[1] or any(f not in always for f in frame)):
        raise ScenarioError(f"roles.frame_nodes: {list(frame)} must be two different nodes of roles.always_active "
                            f"{list(always)} (origin, +x axis)")
    radio = dict(top.get("radio", {}))
    from uwbledger.radio.models import RadioParams, RadioParamsError

    try:
        RadioParams.from_mapping(radio)
    except RadioParamsError as exc:
        raise ScenarioError(f"radio: {exc}") from None
    stem = Path(source).stem if source else ""
    return Scenario(
        name=top.get("name", stem if is_safe_name(stem) else "scenario"),
        description=top.get("description", ""), seed=top.get("seed", 0),
        duration_s=top.get("duration_s", 600.0), loop_hz=rates.get("loop_hz", 5.0),
        f_uwb_max_hz=f_uwb, f_loc_min_hz=f_loc, mocap_hz=rates.get("mocap_hz", 120.0),
        k=k, cost=cost, solver=solver, always_active=tuple(always), hysteresis=hysteresis,
        orgs=orgs, nodes=tuple(nodes), radio=radio, robot=dict(top.get("robot", {})),
        frame_nodes=(frame[0], frame[1]) if frame is not None else None,
        random_waypoints=dict(top.get("random_waypoints", {})), source=source,
        adversary=_adversary(top.get("adversary"), {nd.id for nd in nodes}),
        start_time_unix_s=top.get("start_time", parse_start_time(DEFAULT_START_TIME)))


def _nodes(raw: tuple[dict[str, Any], ...], org_names: set[str]) -> list[NodeSpec]:
    nodes: list[NodeSpec] = []
    seen: set[int] = set()
    for i, nd in enumerate(raw):
        where = f"nodes[{i}]"
        nid = nd["id"]
        if nid in seen:
            raise ScenarioError(f"{where}.id: node id {nid} is used twice")
        seen.add(nid)
        if nd["owner"] not in org_names:
            raise ScenarioError(f"{where}.owner: {nd['owner']!r} is not one of the orgs {sorted(org_names)}")
        fixed = nd.get("fixed", False)
        wrong = [key for key in (("start", "waypoints", "height_m") if fixed else ("position",)) if key in nd]
        if wrong:
            kind = "a fixed node takes 'position'" if fixed else "a robot takes 'start', 'waypoints', 'height_m'"
            raise ScenarioError(f"{where}.{wrong[0]}: not a field of this node ({kind})")
        need = "position" if fixed else "start"
        if need not in nd:
            raise ScenarioError(f"{where}.{need}: missing (required for a {'fixed node' if fixed else 'robot'})")
        if fixed:
            pos = nd["position"]
            nodes.append(NodeSpec(nid, nd["owner"], True, position=pos, height_m=pos[2]))
        else:
            nodes.append(NodeSpec(nid, nd["owner"], False, start=nd["start"], waypoints=nd.get("waypoints", ()),
                                  height_m=nd.get("height_m", 0.0)))
    nodes.sort(key=lambda s: s.id)
    return nodes


def _check_separation(nodes: list[NodeSpec]) -> None:
    """No two nodes start on one spot (their range would be zero, their geometry degenerate)."""
    import numpy as np

    pts = np.array([nd.position if nd.fixed else (nd.start[0], nd.start[1], nd.height_m)  # type: ignore[index]
                    for nd in nodes], dtype=float)
    if len(pts) < 2:
        return
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    if len(pts) <= 512:  # all pairs
        d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, j] < MIN_SEPARATION_M:
            a, b = sorted((nodes[i].id, nodes[j].id))
            raise ScenarioError(f"nodes: node {b} starts {d[i, j]:.3f} m from node {a} (closer than "
                                f"{MIN_SEPARATION_M} m: one is placed on the other)")
        return
    for a, b in zip(order[:-1], order[1:]):  # large teams: neighbours in sorted order (exact ties)
        if np.linalg.norm(pts[a] - pts[b]) < MIN_SEPARATION_M:
            raise ScenarioError(f"nodes: node {nodes[b].id} starts on node {nodes[a].id}")


def scenario_dir() -> Path:
    """The folder of shipped scenarios (``scenarios/`` at the project root)."""
    return Path(__file__).resolve().parents[2] / "scenarios"


MAX_FILE_BYTES = 16 * 1024 * 1024


def load_scenario(path_or_name: str | Path | None = None) -> Scenario:
    """Load a scenario from a TOML path, or a shipped one by name (default ``paper``).

    Every failure is a :class:`ScenarioError` with one line: a missing file, a folder, a
    binary or non-UTF-8 file, invalid TOML, or a field that breaks the schema.
    """
    if path_or_name is None:
        path_or_name = "paper"
    p = Path(path_or_name)
    if not p.exists():
        candidate = scenario_dir() / f"{path_or_name}.toml"
        if not is_safe_name(str(path_or_name)):
            raise ScenarioError(f"no scenario file or shipped scenario named {str(path_or_name)!r}")
        if candidate.is_file():
            p = candidate
        else:
            try:  # an installed package carries the shipped scenarios as package data
                text = resources.files("uwbledger").joinpath(f"scenarios/{path_or_name}.toml").read_text()
            except (OSError, ModuleNotFoundError):
                raise ScenarioError(f"no scenario file or shipped scenario named {str(path_or_name)!r}") from None
            return parse_scenario(tomllib.loads(text), source=str(path_or_name))
    try:
        if p.is_dir():
            raise ScenarioError(f"{p}: is a folder, not a scenario file")
        with open(p, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {describe_os_error(exc)}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(f"{p}: larger than {MAX_FILE_BYTES // 2**20} MiB; not a scenario file")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not a text (UTF-8) file; a scenario is TOML") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    try:
        return parse_scenario(data, source=str(p))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
