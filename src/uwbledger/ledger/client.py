"""Typed client wrapper over the Gateway API, used by the pipeline every tick.

Units on this side are SI: positions in metres in the relative UWB frame (node
1 at the origin, node 2 on +x, z up), times in seconds, quality in [0, 1]. The
wrapper converts to what the contracts store (integer millimetres, integer
milliseconds, quality in parts per million) and rejects NaN/inf or
out-of-range values *before* anything is sent, naming the node and field.

Works with any backend's ``Contract`` (embedded or Fabric). Transactions of one
tick must not depend on each other's writes (they are simulated against the
same committed state): record a tick's positions, wait for their commit, then
allocate roles -- :class:`LedgerClient` does exactly that.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence, cast

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.ledger.api import (
    CHANNEL,
    PATH_TRACKING,
    ROLE_ALLOCATION,
    TRUST,
    BackgroundSyncSession,
    BatchSession,
    Capabilities,
    CommitError,
    Contract,
    GatewayError,
    LatencyLog,
    LedgerSession,
    Status,
    capabilities_of,
)
from uwbledger.ledger.contracts import canonical_json
from uwbledger.ledger.contracts.pathtracking import SOURCES
#: Same bounds as the contract: 100 km, 1e15 ms.
MAX_ABS_M = 1e5
MAX_T_S = 1e12
#: the trust contract's range limit (1 km)
MAX_RANGE_M = 1e3


class LedgerInputError(UwbledgerError, ValueError):
    """A value the client was asked to send is invalid; nothing was sent."""


class LedgerStateError(UwbledgerError, RuntimeError):
    """The ledger holds something other than what the client asked for (message says what)."""


def to_mm(x: np.ndarray) -> np.ndarray:
    """Metres -> integer millimetres, the contracts' unit (round half to even, elementwise)."""
    return np.round(np.asarray(x, float) * 1000.0).astype(np.int64)


def quantize_m(x: np.ndarray) -> np.ndarray:
    """Positions as the ledger holds them: rounded to whole millimetres, back in metres."""
    return to_mm(x) / 1000.0


@dataclass(frozen=True)
class PositionRecord:
    """A stored position: metres (relative UWB frame), seconds, quality in [0, 1]."""

    node: int
    source: str
    tick: int
    t_s: float
    x: float
    y: float
    z: float
    quality: float
    msp_id: str
    tx_id: str

    @classmethod
    def from_json(cls, r: Mapping[str, Any]) -> "PositionRecord":
        return cls(r["node"], r["source"], r["tick"], r["t_ms"] / 1000.0, r["x_mm"] / 1000.0, r["y_mm"] / 1000.0,
                   r["z_mm"] / 1000.0, r["quality_ppm"] / 1e6, r["msp"], r["tx_id"])


@dataclass(frozen=True)
class Assignment:
    """A published role assignment (node ids, 1-based)."""

    tick: int
    active: tuple[int, ...]
    passive: tuple[int, ...]
    cost: float
    inputs_hash: str
    tx_id: str = ""

    @classmethod
    def from_json(cls, a: Mapping[str, Any]) -> "Assignment":
        return cls(a["tick"], tuple(a["active"]), tuple(a["passive"]), float(a["cost"]), a["inputs_hash"],
                   a.get("tx_id", ""))

    def role_of(self, node: int) -> str:
        """``"active"`` (two-way ranging) or ``"passive"`` (TDoA listener) for ``node``."""
        if node in self.active:
            return "active"
        if node in self.passive:
            return "passive"
        raise KeyError(f"node {node} is not in assignment of tick {self.tick}")


def _finite(what: str, value: Any, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LedgerInputError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise LedgerInputError(f"{what} is {v}: positions sent to the ledger must be finite")
    if not lo <= v <= hi:
        raise LedgerInputError(f"{what} = {v} is outside [{lo}, {hi}]")
    return v


def encode_positions(tick: int, t_s: float, source: str,
                     positions: Mapping[int, Sequence[float]]) -> bytes:
    """The ``RecordPositions`` argument for ``{node: (x, y, z, quality)}`` (metres, quality in [0, 1])."""
    if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
        raise LedgerInputError(f"tick must be a non-negative integer, got {tick!r}")
    if source not in SOURCES:
        raise LedgerInputError(f"source must be one of {SOURCES}, got {source!r}")
    t_ms = int(round(_finite("t_s", t_s, 0.0, MAX_T_S) * 1000.0))
    if not positions:
        raise LedgerInputError("no positions to record")
    items = []
    for node in sorted(positions):
        p = positions[node]
        if isinstance(node, bool) or not isinstance(node, int) or node < 1:
            raise LedgerInputError(f"node id must be a positive integer, got {node!r}")
        if len(p) != 4:
            raise LedgerInputError(f"node {node}: expected (x, y, z, quality), got {len(p)} values")
        x, y, z = (_finite(f"node {node} {ax}", v, -MAX_ABS_M, MAX_ABS_M) for ax, v in zip("xyz", p[:3]))
        q = _finite(f"node {node} quality", p[3], 0.0, 1.0)
        # canonical_json of {"node", "quality_ppm", "x_mm", "y_mm", "z_mm"} (sorted keys), formatted
        # directly: every field is an int (tests/ledger/test_client.py checks the equality)
        items.append(f'{{"node":{node:d},"quality_ppm":{int(round(q * 1e6)):d},"x_mm":{int(round(x * 1000)):d},'
                     f'"y_mm":{int(round(y * 1000)):d},"z_mm":{int(round(z * 1000)):d}}}')
    return f'{{"positions":[{",".join(items)}],"source":"{source}","t_ms":{t_ms:d},"tick":{tick:d}}}'.encode("ascii")


def encode_ranges(tick: int, t_s: float, ranges: Iterable[tuple[int, int, float]],
                  tdoa: Iterable[tuple[int, int, int, float]] = ()) -> bytes:
    """The ranges argument of ``trust:RecordTick``: ``(from, to, range)`` (metres, raw) -> integer mm;
    ``tdoa``: ``(listener, i, j, |p_l - p_j| - |p_l - p_i|)`` (metres) -> integer mm (key left out if empty)."""
    t_ms = int(round(_finite("t_s", t_s, 0.0, MAX_T_S) * 1000.0))
    rows = []
    for a, b, r in ranges:
        if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int) or not isinstance(b, int):
            raise LedgerInputError(f"range ends must be node ids, got {a!r}, {b!r}")
        rows.append([a, b, int(round(_finite(f"range {a}->{b}", r, 0.0, MAX_RANGE_M) * 1000.0))])
    heard = []
    for lst, a, b, r in tdoa:
        if any(isinstance(v, bool) or not isinstance(v, int) for v in (lst, a, b)):
            raise LedgerInputError(f"tdoa listener and ends must be node ids, got {lst!r}, {a!r}, {b!r}")
        heard.append([lst, a, b, int(round(_finite(f"tdoa {lst}: {a}->{b}", r, -MAX_RANGE_M, MAX_RANGE_M) * 1000.0))])
    return canonical_json({"ranges": sorted(rows), "t_ms": t_ms, "tick": int(tick),
                           **({"tdoa": sorted(heard)} if heard else {})})


def _check(status: Status) -> Status:
    if not status.successful:
        raise CommitError(f"transaction {status.transaction_id} was invalidated: {status.code}",
                          transaction_id=status.transaction_id, code=status.code)
    return status


def allocate_roles(contract: Contract, tick: int, *, durable: bool = True) -> Assignment:
    """Compute and publish the roles for ``tick`` from the latest positions on the ledger.

    ``durable=False`` (embedded backend only) returns once the allocation is
    committed and visible, before its fsync (see :meth:`LedgerClient.step`).
    """
    if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
        raise LedgerInputError(f"tick must be a non-negative integer, got {tick!r}")
    if durable:
        return Assignment.from_json(json.loads(contract.submit_transaction("AllocateRoles", str(tick))))
    sub = contract.submit_async("AllocateRoles", str(tick))
    _check(sub.get_status(durable=False))  # type: ignore[call-arg]
    return Assignment.from_json(json.loads(sub.result))


def get_assignment(contract: Contract, tick: int | None = None) -> Assignment:
    args = () if tick is None else (str(int(tick)),)
    return Assignment.from_json(json.loads(contract.evaluate_transaction("GetAssignment", *args)))


def get_latest(contract: Contract, node: int, source: str = "uwb") -> PositionRecord:
    return PositionRecord.from_json(json.loads(contract.evaluate_transaction("GetLatest", str(node), source)))


def get_path(contract: Contract, node: int, source: str, t0_s: float, t1_s: float) -> list[PositionRecord]:
    """Records of ``node`` with ``t0_s <= t <= t1_s`` (seconds), oldest first."""
    t0 = int(round(_finite("t0_s", t0_s, 0, MAX_T_S) * 1000))
    t1 = int(round(_finite("t1_s", t1_s, 0, MAX_T_S) * 1000))
    raw = json.loads(contract.evaluate_transaction("GetPath", str(node), source, str(t0), str(t1)))
    return [PositionRecord.from_json(r) for r in raw["records"]]


def set_config(contract: Contract, *, k: int, always_active: Iterable[int], cost: str,
               solver: str = "exhaustive", hysteresis: float = 0.0, source: str = "uwb",
               trust: bool = False) -> dict[str, Any]:
    """Admin: the deployment's role configuration (n is taken from the node registry); once set,
    changes go through :func:`team_decision`. ``trust``: see :func:`config_body`."""
    body = config_body(k=k, always_active=always_active, cost=cost, solver=solver, hysteresis=hysteresis,
                       source=source, trust=trust)
    return json.loads(contract.submit_transaction("SetConfig", canonical_json(body)))


def config_body(*, k: int, always_active: Iterable[int], cost: str, solver: str = "exhaustive",
                hysteresis: float = 0.0, source: str = "uwb", trust: bool = False) -> dict[str, Any]:
    """The ``roleallocation:SetConfig`` argument; ``trust``: every allocation runs the consistency
    check (``trust:Assess``) and never makes a suspect node active."""
    h = _finite("hysteresis", hysteresis, 0.0, 1e6)
    return {"k": int(k), "always_active": sorted(int(a) for a in always_active), "cost": cost,
            "solver": solver, "hysteresis": h, "source": source, **({"trust": True} if trust else {})}


def team_decision(session: Any, voters: Sequence[str], chaincode: str, function: str,
                  argument: Mapping[str, Any]) -> dict[str, Any]:
    """Make a team-wide change: ``Propose`` as the admin of ``voters[0]``, ``Approve`` as the admins of
    the next ones (each its own transaction) until the majority applies it; returns the proposal.

    ``voters``: organisation names owning nodes, e.g. ``["Org1", "Org2", ...]``; ``session`` holds
    their admin identities (the embedded ledger, or a Fabric network's session).
    """
    def contract(org: str) -> Contract:
        return session.gateway(f"{org}/admin").get_network(CHANNEL).get_contract(chaincode)

    prop = json.loads(contract(voters[0]).submit_transaction("Propose", function, canonical_json(dict(argument))))
    for org in voters[1:]:
        if prop["status"] == "applied":
            break
        prop = json.loads(contract(org).submit_transaction("Approve", prop["id"]))
    if prop["status"] != "applied":
        raise LedgerInputError(f"{chaincode}:{function} proposal {prop['id']} has {len(prop['approvals'])} of the "
                               f"{prop['need']} approvals it needs")
    return prop


class LedgerClient:
    """Per-tick driver for the pipeline: one record transaction per owning organisation, then roles.

    ``session`` is what :func:`uwbledger.ledger.open_ledger` returns; ``scenario``
    gives node ownership. What the backend can do beyond the
    :class:`~uwbledger.ledger.api.LedgerSession` protocol is read from its declared
    :class:`~uwbledger.ledger.api.Capabilities`. Every call's wall-clock duration
    (seconds) is added to :attr:`latency` under ``"record_tick"`` / ``"allocate_roles"``.
    """

    def __init__(self, session: LedgerSession, scenario: Any, *, allocator_org: str | None = None) -> None:
        self.session = session
        self.capabilities: Capabilities = capabilities_of(session)
        self.owner: dict[int, str] = {nd.id: nd.owner for nd in scenario.nodes}
        self._admin_org = scenario.orgs[0].name
        self._org_order = [o.name for o in scenario.orgs]
        self._path: dict[str, Contract] = {}
        self._roles: dict[str, Contract] = {}
        self._trust: dict[str, Contract] = {}
        for org in sorted(set(self.owner.values()) | {allocator_org or scenario.orgs[0].name}):
            net = session.gateway(f"{org}/client").get_network(CHANNEL)
            self._path[org] = net.get_contract(PATH_TRACKING)
            self._roles[org] = net.get_contract(ROLE_ALLOCATION)
            self._trust[org] = net.get_contract(TRUST)
        self.allocator_org = allocator_org or scenario.orgs[0].name
        self.latency = LatencyLog()
        #: the backend can report "committed, not yet fsynced"
        self._visible_ok = self.capabilities.visible_before_durable

    def record_tick(self, tick: int, t_s: float,
                    by_source: Mapping[str, Mapping[int, Sequence[float]]], *,
                    durable: bool = True,
                    ranges: Sequence[tuple[int, int, float]] | None = None,
                    tdoa: Sequence[tuple[int, int, int, float]] = ()) -> list[Status]:
        """Record ``{source: {node: (x, y, z, quality)}}`` for one tick; wait until all are committed.

        One transaction per (owning organisation, source), all in flight at
        once so they share one block. Every payload is validated before the
        first transaction is sent. Raises :class:`CommitError` if any
        transaction was invalidated. ``durable=False`` (embedded backend only)
        returns once the block is committed and visible but before its fsync;
        the next durable commit (e.g. :meth:`allocate_roles`) acknowledges it.
        ``ranges`` (``(from, to, metres)``, the raw ranges each node measured this
        tick): the ``uwb`` positions go with their owner's ranges to ``trust:RecordTick``
        (evidence for the consistency check) instead of ``pathtracking:RecordPositions``; ``tdoa``
        (``(listener, i, j, metres)``, what each passive listener heard) go with the listener's owner's.
        """
        t0 = time.perf_counter()
        calls: list[tuple[Contract, str, list[bytes]]] = []
        for source in sorted(by_source):
            per_org: dict[str, dict[int, Sequence[float]]] = {}
            for node, p in by_source[source].items():
                if node not in self.owner:
                    raise LedgerInputError(f"node {node} is not a node of the scenario")
                per_org.setdefault(self.owner[node], {})[node] = p
            for org in sorted(per_org):
                body = encode_positions(tick, t_s, source, per_org[org])
                if ranges is not None and source == "uwb":
                    mine = [r for r in ranges if self.owner.get(r[0]) == org]
                    heard = [r for r in tdoa if self.owner.get(r[0]) == org]
                    calls.append((self._trust[org], "RecordTick", [body, encode_ranges(tick, t_s, mine, heard)]))
                else:
                    calls.append((self._path[org], "RecordPositions", [body]))
        if self.capabilities.batch_submit:
            batch = cast(BatchSession, self.session).submit_batch
            # Fabric: endorse all of the tick's records concurrently and submit
            # them together, so they share one block (measured the best tick
            # latency on the real network, docs/fabric.md). Embedded: one batch
            # endorsement -- every endorsing peer executes each record and signs
            # one Merkle root for the batch (docs/ledger.md) -- and one block.
            subs = batch(calls)
        else:
            subs = [c.submit_async(fn, *args) for c, fn, args in calls]
        if durable or not self._visible_ok:
            statuses = [_check(s.get_status()) for s in subs]
        else:
            statuses = [_check(s.get_status(durable=False)) for s in subs]  # type: ignore[call-arg]
        self.latency.add("record_tick", time.perf_counter() - t0)
        return statuses

    def allocate_roles(self, tick: int, *, durable: bool = True) -> Assignment:
        """Allocate and publish the roles for ``tick``; ``durable=False``: committed and visible,
        not yet fsynced (embedded backend only; other backends always wait for their commit)."""
        t0 = time.perf_counter()
        out = allocate_roles(self._roles[self.allocator_org], tick, durable=durable or not self._visible_ok)
        self.latency.add("allocate_roles", time.perf_counter() - t0)
        return out

    def step(self, tick: int, t_s: float,
             by_source: Mapping[str, Mapping[int, Sequence[float]]]) -> Assignment:
        """One 5 Hz tick: record the positions, then allocate roles from them.

        Both are acknowledged together: on the embedded backend the records'
        block is committed without fsync and the allocation's durable commit
        makes both durable (one fsync per tick). When this returns, every
        transaction of the tick is durably committed.
        """
        self.record_tick(tick, t_s, by_source, durable=False)
        return self.allocate_roles(tick)

    def get_assignment(self, tick: int | None = None) -> Assignment:
        return get_assignment(self._roles[self.allocator_org], tick)

    def get_latest(self, node: int, source: str = "uwb") -> PositionRecord:
        return get_latest(self._path[self.allocator_org], node, source)

    def get_path(self, node: int, source: str, t0_s: float, t1_s: float) -> list[PositionRecord]:
        return get_path(self._path[self.allocator_org], node, source, t0_s, t1_s)

    def get_assignments(self, t0: int, t1: int, *, chunk: int = 5000) -> dict[int, tuple[int, ...]]:
        """Assignments of ticks ``t0..t1`` (inclusive) as stored on the ledger: tick -> active ids."""
        out: dict[int, tuple[int, ...]] = {}
        for a in range(t0, t1 + 1, chunk):
            b = min(t1, a + chunk - 1)
            raw = self._roles[self.allocator_org].evaluate_transaction("GetAssignments", str(a), str(b))
            for x in json.loads(raw)["assignments"]:
                out[int(x["tick"])] = tuple(int(v) for v in x["active"])
        return out

    def role_config(self) -> dict[str, Any]:
        """The role-allocation configuration on the ledger (``roleallocation:GetConfig``)."""
        return json.loads(self._roles[self.allocator_org].evaluate_transaction("GetConfig"))

    def trust_query(self, function: str, *args: str) -> dict[str, Any]:
        """A read of the trust contract (``GetSuspects``, ``GetSuspectHistory``, ``GetFlags``...), decoded."""
        return json.loads(self._trust[self.allocator_org].evaluate_transaction(function, *args))

    def get_suspects(self) -> tuple[int, ...]:
        """The node ids the trust contract holds suspect now, sorted."""
        return tuple(sorted(int(n) for n in self.trust_query("GetSuspects")["suspects"]))

    def ensure_trust_config(self, want: Mapping[str, int]) -> dict[str, Any]:
        """Make the consistency check's parameters ``want`` (``trust:SetConfig`` keys) where they differ:
        a :func:`team_decision` of the node-owning organisations. Returns the parameters as stored."""
        have = self.trust_query("GetConfig")
        if any(have.get(k) != v for k, v in want.items()):
            owners = set(self.owner.values())
            team_decision(self.session, [o for o in self._org_order if o in owners], TRUST, "SetConfig", want)
            have = self.trust_query("GetConfig")
            if any(have.get(k) != v for k, v in want.items()):
                raise LedgerStateError(f"ledger trust configuration {have} does not match the wanted {dict(want)}")
        return have

    def ensure_config(self, want: Mapping[str, Any]) -> dict[str, Any]:
        """Make the on-ledger role configuration ``want`` (keys of :func:`set_config`), only where it
        differs: the first configuration is an admin transaction of the first organisation, a change
        a :func:`team_decision` of the node-owning organisations (both on the record). Returns the
        configuration as stored; raises :class:`LedgerStateError` if the ledger kept another."""
        roles = self.session.gateway(f"{self._admin_org}/admin").get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
        try:
            have = json.loads(roles.evaluate_transaction("GetConfig"))
        except GatewayError:
            have = {}
        if any(have.get(k) != v for k, v in want.items()):
            if not have:  # the deployment's first configuration
                set_config(roles, **want)
            else:  # a team-wide change: a majority of the node-owning organisations' admins
                owners = set(self.owner.values())
                team_decision(self.session, [o for o in self._org_order if o in owners], ROLE_ALLOCATION,
                              "SetConfig", config_body(**want))
            have = json.loads(roles.evaluate_transaction("GetConfig"))
            if any(have.get(k) != v for k, v in want.items()):
                raise LedgerStateError(f"ledger role configuration {have} does not match the wanted {dict(want)}")
        return have

    def sync_in_background(self) -> None:
        """Start the fsync of everything committed so far on the backend's helper thread
        (:attr:`Capabilities.background_sync` backends; a no-op elsewhere: they commit durably)."""
        if self.capabilities.background_sync:
            cast(BackgroundSyncSession, self.session).sync_in_background()

    def wait_durable(self) -> None:
        """Wait until everything committed so far is durable (the background fsync, if any, is done)."""
        if self.capabilities.background_sync:
            cast(BackgroundSyncSession, self.session).sync()

    def close(self) -> None:
        """Close the session (the backend's files, connections and threads)."""
        self.session.close()
