"""The pipeline's side of the ledger: record a tick's positions, allocate on the ledger, read the roles back.

Per tick (Algorithm 1 with the two contracts of the paper):

1. every organisation that owns nodes records *its own* nodes' positions
   (``pathtracking:RecordPositions``, one transaction per organisation, signed
   by ``OrgN/client`` -- the contract's ACL); all are submitted with
   ``submit_async`` before any commit status is awaited, so a tick's records
   share one block;
2. one member (rotating over the organisations, to show any member may)
   triggers ``roleallocation:AllocateRoles(tick)``; the contract computes the
   roles from the latest positions on the ledger with the on-ledger
   configuration;
3. the roles for the next tick are read back with
   ``roleallocation:GetAssignment(tick)`` (evaluate) -- these, not the
   in-process allocation, are what the nodes switch to.

Positions go on the ledger as integer millimetres (relative UWB frame) and a
quality in parts per million derived from the estimate's planar standard
deviation ``sigma`` (m): ``1e6 / (1 + (sigma / 0.1 m)^2)`` for a fresh
estimate, 0 for a held (stale) one. Latencies (seconds) are logged per call
type; labels are in :data:`LABELS`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION, GatewayError
from uwbledger.scenario import Scenario

LABEL_RECORD = "ledger: record positions (submit→commit)"
LABEL_ALLOCATE = "ledger: allocate roles (submit→commit)"
LABEL_READ = "ledger: read back roles (evaluate)"
LABELS = (LABEL_RECORD, LABEL_ALLOCATE, LABEL_READ)
QUALITY_SCALE_M = 0.1


class LedgerLinkError(RuntimeError):
    """A ledger call failed or returned something the pipeline cannot use; the message says which."""


def open_session(backend: str, path: Path, scenario: Scenario) -> Any:
    """Open (creating) the ledger of ``backend`` ("embedded" or "fabric") at ``path`` for ``scenario``."""
    from uwbledger.ledger import open_ledger

    return open_ledger(backend, path, scenario, create=True)


def to_mm(x: np.ndarray) -> np.ndarray:
    """Metres -> integer millimetres (round half to even, as ``quantize_m`` expects)."""
    return np.round(np.asarray(x, float) * 1000.0).astype(np.int64)


def quantize_m(x: np.ndarray) -> np.ndarray:
    """The positions the contract sees: millimetre-rounded, back in metres."""
    return to_mm(x) / 1000.0


def quality_ppm(ok: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    q = 1e6 / (1.0 + (np.where(np.isfinite(sigma), sigma, 1e9) / QUALITY_SCALE_M) ** 2)
    return np.where(ok, np.clip(np.round(q), 0, 1_000_000), 0).astype(np.int64)


class LedgerLink:
    """Connects one UWB chain to a ledger session (embedded or Fabric)."""

    def __init__(self, session: Any, scenario: Scenario, cfg: Any, latency: dict[str, list[float]],
                 source: str = "uwb"):
        self.session = session
        self.scenario = scenario
        self.cfg = cfg
        self.latency = latency
        for lab in LABELS:
            latency.setdefault(lab, [])
        self.source = source
        self.node_ids = scenario.node_ids
        orgs_with_nodes = []
        for o in scenario.orgs:
            mine = [i for i, nid in enumerate(self.node_ids) if scenario.owner_of(nid).name == o.name]
            if mine:
                orgs_with_nodes.append((o.name, np.array(mine)))
        self._owned = orgs_with_nodes
        self._path = {}
        self._roles = {}
        for name, _ in orgs_with_nodes:
            net = session.gateway(f"{name}/client").get_network(CHANNEL)
            self._path[name] = net.get_contract(PATH_TRACKING)
            self._roles[name] = net.get_contract(ROLE_ALLOCATION)
        self._org_names = [o.name for o in scenario.orgs if o.name in self._roles]
        self._ensure_config()
        self.ticks = 0

    def _wanted_config(self) -> dict[str, Any]:
        return {"k": self.scenario.k, "always_active": sorted(self.scenario.always_active),
                "cost": self.cfg.cost, "solver": self.cfg.solver, "hysteresis": float(self.cfg.hysteresis),
                "source": self.source}

    def _ensure_config(self) -> None:
        """Make the on-ledger role configuration the chain's (an admin transaction, on the record)."""
        want = self._wanted_config()
        first = self.scenario.orgs[0].name
        roles = self.session.gateway(f"{first}/admin").get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
        try:
            have = json.loads(roles.evaluate_transaction("GetConfig"))
        except GatewayError:
            have = {}
        if any(have.get(k) != v for k, v in want.items()):
            roles.submit_transaction("SetConfig", json.dumps(want, sort_keys=True))
            have = json.loads(roles.evaluate_transaction("GetConfig"))
            if any(have.get(k) != v for k, v in want.items()):
                raise LedgerLinkError(f"ledger role configuration {have} does not match the chain's {want}")
        self.config = have

    def publish(self, tick: int, t: float, est: np.ndarray, ok: np.ndarray,
                sigma: np.ndarray) -> tuple[tuple[int, ...], dict[str, float]]:
        """Record positions, allocate on the ledger, read the roles back.

        ``est`` (n, 3) metres (finite), ``ok`` (n,) fresh estimate, ``sigma`` (n,) m.
        Returns (active node ids for the next tick, {label: seconds}).
        """
        if not np.all(np.isfinite(est)):
            raise LedgerLinkError(f"tick {tick}: refusing to put a non-finite position on the ledger")
        mm = to_mm(est)
        q = quality_ppm(ok, sigma)
        t_ms = int(round(t * 1000.0))
        lat: dict[str, float] = {}
        t0 = time.perf_counter()
        pending = []
        try:
            for name, idx in self._owned:
                body = {"tick": int(tick), "t_ms": t_ms, "source": self.source,
                        "positions": [{"node": int(self.node_ids[i]), "x_mm": int(mm[i, 0]), "y_mm": int(mm[i, 1]),
                                       "z_mm": int(mm[i, 2]), "quality_ppm": int(q[i])} for i in idx]}
                pending.append(self._path[name].submit_async("RecordPositions", json.dumps(body, sort_keys=True)))
            for p in pending:
                st = p.get_status()
                if not st.successful:
                    raise LedgerLinkError(f"tick {tick}: RecordPositions {st.transaction_id} invalid: {st.code}")
        except GatewayError as exc:
            raise LedgerLinkError(f"tick {tick}: recording positions failed: {exc}") from exc
        t1 = time.perf_counter()
        org = self._org_names[tick % len(self._org_names)]
        try:
            self._roles[org].submit_transaction("AllocateRoles", str(int(tick)))
            t2 = time.perf_counter()
            raw = self._roles[org].evaluate_transaction("GetAssignment", str(int(tick)))
            t3 = time.perf_counter()
        except GatewayError as exc:
            raise LedgerLinkError(f"tick {tick}: role allocation on the ledger failed: {exc}") from exc
        a = json.loads(raw)
        if int(a["tick"]) != tick:
            raise LedgerLinkError(f"tick {tick}: ledger returned the assignment of tick {a['tick']}")
        lat = {LABEL_RECORD: t1 - t0, LABEL_ALLOCATE: t2 - t1, LABEL_READ: t3 - t2}
        for k, v in lat.items():
            self.latency[k].append(v)
        self.ticks += 1
        return tuple(int(x) for x in a["active"]), lat

    def read_assignments(self, t0: int, t1: int) -> dict[int, tuple[int, ...]]:
        """Assignments of ticks ``t0..t1`` (inclusive) as stored on the ledger: tick -> active ids."""
        org = self._org_names[0]
        out: dict[int, tuple[int, ...]] = {}
        step = 5000
        for a in range(t0, t1 + 1, step):
            b = min(t1, a + step - 1)
            raw = self._roles[org].evaluate_transaction("GetAssignments", str(a), str(b))
            for x in json.loads(raw)["assignments"]:
                out[int(x["tick"])] = tuple(int(v) for v in x["active"])
        return out

    def finish(self) -> None:
        """Nothing is left in flight after :meth:`publish`; kept for symmetry with other sinks."""
