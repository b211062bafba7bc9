"""Scenario files (TOML): nodes, owners, fixed frame nodes, waypoints, rates, roles.

A scenario is plain configuration shared by the simulator, the ledger set-up
(organisations and node ownership) and the pipeline. Node ids are 1-based as in
the paper; node 1 is the frame origin and node 2 lies on the +x axis.
Positions are metres in the world frame of the scenario (which the simulator
chooses to coincide with the relative UWB frame: node 1 at the origin, node 2
on +x).

Schema (see ``scenarios/paper.toml``)::

    name, description, seed, duration_s
    [rates]  loop_hz, f_uwb_max_hz, f_loc_min_hz, mocap_hz
    [roles]  k (optional, else floor(f_uwb_max_hz / f_loc_min_hz)), cost, solver,
             always_active (node ids), hysteresis
    [radio]  overrides of uwbledger.radio defaults
    [robot]  max_speed_mps, max_turn_rate_rps, waypoint_tolerance_m
    [[orgs]] name, msp_id
    [[nodes]] id, owner, fixed, position = [x, y, z]  (fixed nodes)
              start = [x, y, heading_rad], waypoints = [[x, y], ...]  (robots)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any


class ScenarioError(ValueError):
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
    source: str = ""  #: path or resource name the scenario was read from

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


def _req(table: dict[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise ScenarioError(f"{where}: missing required field {key!r}")
    return table[key]


def _floats(value: Any, length: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ScenarioError(f"{where}: expected a list of {length} numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise ScenarioError(f"{where}: values must be finite, got {value!r}")
    return out


def parse_scenario(data: dict[str, Any], source: str = "") -> Scenario:
    """Validate a scenario dictionary (as read from TOML) into a :class:`Scenario`."""
    rates = data.get("rates", {})
    roles = data.get("roles", {})
    orgs = tuple(
        OrgSpec(name=str(_req(o, "name", "orgs")), msp_id=str(o.get("msp_id", f"{o['name']}MSP")))
        for o in data.get("orgs", [])
    )
    if not orgs:
        raise ScenarioError("orgs: at least one organisation is required")
    org_names = {o.name for o in orgs}
    nodes = []
    seen: set[int] = set()
    for i, nd in enumerate(_req(data, "nodes", "scenario")):
        where = f"nodes[{i}]"
        nid = int(_req(nd, "id", where))
        if nid in seen or nid < 1:
            raise ScenarioError(f"{where}: node id {nid} is duplicated or not positive")
        seen.add(nid)
        owner = str(_req(nd, "owner", where))
        if owner not in org_names:
            raise ScenarioError(f"{where}: owner {owner!r} is not one of the orgs {sorted(org_names)}")
        fixed = bool(nd.get("fixed", False))
        if fixed:
            pos = _floats(_req(nd, "position", where), 3, f"{where}.position")
            nodes.append(NodeSpec(nid, owner, True, position=pos, height_m=pos[2]))
        else:
            start = _floats(_req(nd, "start", where), 3, f"{where}.start")
            wps = tuple(_floats(w, 2, f"{where}.waypoints") for w in nd.get("waypoints", []))
            nodes.append(NodeSpec(nid, owner, False, start=start, waypoints=wps,  # type: ignore[arg-type]
                                  height_m=float(nd.get("height_m", 0.0))))
    nodes.sort(key=lambda s: s.id)
    f_uwb = float(rates.get("f_uwb_max_hz", 200.0))
    f_loc = float(rates.get("f_loc_min_hz", 50.0))
    k = int(roles["k"]) if "k" in roles else k_from_rates(f_uwb, f_loc)
    always = tuple(int(a) for a in roles.get("always_active", ()))
    for a in always:
        if a not in seen:
            raise ScenarioError(f"roles.always_active: node {a} is not a node of the scenario")
    if not (len(always) <= k <= len(nodes)):
        raise ScenarioError(f"roles.k = {k} must be between len(always_active) = {len(always)} and n = {len(nodes)}")
    return Scenario(
        name=str(data.get("name", Path(source).stem if source else "scenario")),
        description=str(data.get("description", "")),
        seed=int(data.get("seed", 0)),
        duration_s=float(data.get("duration_s", 600.0)),
        loop_hz=float(rates.get("loop_hz", 5.0)),
        f_uwb_max_hz=f_uwb,
        f_loc_min_hz=f_loc,
        mocap_hz=float(rates.get("mocap_hz", 120.0)),
        k=k,
        cost=str(roles.get("cost", "tiers-triangles")),
        solver=str(roles.get("solver", "exhaustive")),
        always_active=always,
        hysteresis=float(roles.get("hysteresis", 0.0)),
        orgs=orgs,
        nodes=tuple(nodes),
        radio=dict(data.get("radio", {})),
        robot=dict(data.get("robot", {})),
        source=source,
    )


def scenario_dir() -> Path:
    """The folder of shipped scenarios (``scenarios/`` at the project root)."""
    return Path(__file__).resolve().parents[2] / "scenarios"


def load_scenario(path_or_name: str | Path | None = None) -> Scenario:
    """Load a scenario from a TOML path, or a shipped one by name (default ``paper``)."""
    if path_or_name is None:
        path_or_name = "paper"
    p = Path(path_or_name)
    if not p.exists():
        candidate = scenario_dir() / f"{path_or_name}.toml"
        if candidate.exists():
            p = candidate
        else:
            try:
                text = resources.files("uwbledger").joinpath(f"scenarios/{path_or_name}.toml").read_text()
                return parse_scenario(tomllib.loads(text), source=str(path_or_name))
            except (FileNotFoundError, ModuleNotFoundError) as exc:
                raise ScenarioError(f"no scenario file or shipped scenario named {path_or_name!r}") from exc
    with open(p, "rb") as fh:
        try:
            data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    return parse_scenario(data, source=str(p))
