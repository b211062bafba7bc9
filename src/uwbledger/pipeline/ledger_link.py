"""The pipeline's side of the ledger: record a tick's positions, allocate on the ledger, read the roles back.

Per tick (Algorithm 1 with the two contracts of the paper):

1. every organisation that owns nodes records *its own* nodes' positions
   (``pathtracking:RecordPositions``, one transaction per organisation, signed
   by ``OrgN/client`` -- the contract's ACL); all are submitted with
   ``submit_async`` before any commit status is awaited, so a tick's records
   share one block (:meth:`uwbledger.ledger.client.LedgerClient.record_tick`);
2. a member (``Org1/client``) triggers ``roleallocation:AllocateRoles(tick)``;
   the contract computes the roles from the latest positions on the ledger
   with the on-ledger configuration;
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
#: embedded ledger: the tick's blocks are fsynced on a helper thread while the loop goes on;
#: this is the time the next tick's publish (or finish) still waited for that fsync
LABEL_DURABLE = "ledger: durable ack of the tick (fsync wait)"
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
    """Connects one UWB chain to a ledger session (embedded or Fabric) through :class:`LedgerClient`."""

    def __init__(self, session: Any, scenario: Scenario, cfg: Any, latency: dict[str, list[float]],
                 source: str = "uwb"):
        from uwbledger.ledger.client import LedgerClient

        self.session = session
        self.scenario = scenario
        self.cfg = cfg
        self.latency = latency
        #: embedded: fsync each tick's blocks in the background (EmbeddedLedger.sync_in_background)
        self._background_sync = callable(getattr(session, "sync_in_background", None))
        for lab in LABELS + ((LABEL_DURABLE,) if self._background_sync else ()):
            latency.setdefault(lab, [])
        self.source = source
        self.node_ids = scenario.node_ids
        self.client = LedgerClient(session, scenario)
        self._ensure_config()
        self.ticks = 0
        self.cpu_s = 0.0  #: CPU time of the calling thread in the ledger calls of :meth:`publish`, seconds

    def _wanted_config(self) -> dict[str, Any]:
        return {"k": self.scenario.k, "always_active": sorted(self.scenario.always_active),
                "cost": self.cfg.cost, "solver": self.cfg.solver, "hysteresis": float(self.cfg.hysteresis),
                "source": self.source}

    def _ensure_config(self) -> None:
        """Make the on-ledger role configuration the chain's (an admin transaction, on the record)."""
        from uwbledger.ledger.client import config_body, set_config, team_decision

        want = self._wanted_config()
        first = self.scenario.orgs[0].name
        roles = self.session.gateway(f"{first}/admin").get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
        try:
            have = json.loads(roles.evaluate_transaction("GetConfig"))
        except GatewayError:
            have = {}
        if any(have.get(k) != v for k, v in want.items()):
            if not have:  # the deployment's first configuration
                set_config(roles, **want)
            else:  # a team-wide change: a majority of the node-owning organisations' admins
                owners = {self.scenario.owner_of(nid).name for nid in self.scenario.node_ids}
                team_decision(self.session, [o.name for o in self.scenario.orgs if o.name in owners],
                              ROLE_ALLOCATION, "SetConfig", config_body(**want))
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
        q = (quality_ppm(ok, sigma) / 1e6).tolist()
        e = np.asarray(est, float).tolist()  # Python floats, the same values (one conversion per tick)
        positions = {int(nid): (e[i][0], e[i][1], e[i][2], q[i]) for i, nid in enumerate(self.node_ids)}
        c0 = time.thread_time()
        try:
            if self._background_sync:
                self._ack_previous()
            t0 = time.perf_counter()
            # records of all owning organisations in one block, then the allocation: both
            # committed and visible. Embedded: one fsync per tick covers both blocks; it runs on
            # a helper thread while the loop measures and localizes the next tick, and the next
            # publish (or finish) waits for it before any further ledger call. Other backends
            # wait for their own commit in each call.
            self.client.record_tick(int(tick), float(t), {self.source: positions}, durable=False)
            t1 = time.perf_counter()
            self.client.allocate_roles(int(tick), durable=not self._background_sync)
            t2 = time.perf_counter()
            a = self.client.get_assignment(int(tick))
            t3 = time.perf_counter()
            if self._background_sync:
                self.session.sync_in_background()
        except (GatewayError, ValueError) as exc:
            raise LedgerLinkError(f"tick {tick}: ledger call failed: {exc}") from exc
        finally:
            self.cpu_s += time.thread_time() - c0
        if int(a.tick) != tick:
            raise LedgerLinkError(f"tick {tick}: ledger returned the assignment of tick {a.tick}")
        lat = {LABEL_RECORD: t1 - t0, LABEL_ALLOCATE: t2 - t1, LABEL_READ: t3 - t2}
        for k, v in lat.items():
            self.latency[k].append(v)
        self.ticks += 1
        return tuple(int(x) for x in a.active), lat

    def read_assignments(self, t0: int, t1: int) -> dict[int, tuple[int, ...]]:
        """Assignments of ticks ``t0..t1`` (inclusive) as stored on the ledger: tick -> active ids."""
        roles = self.client._roles[self.client.allocator_org]
        out: dict[int, tuple[int, ...]] = {}
        step = 5000
        for a in range(t0, t1 + 1, step):
            b = min(t1, a + step - 1)
            raw = roles.evaluate_transaction("GetAssignments", str(a), str(b))
            for x in json.loads(raw)["assignments"]:
                out[int(x["tick"])] = tuple(int(v) for v in x["active"])
        return out

    def _ack_previous(self) -> None:
        """Wait until the previous tick's blocks are fsynced (embedded background sync); timed."""
        t0 = time.perf_counter()
        self.session.sync()  # waits for the background fsync; a no-op once it is done
        if self.ticks:
            self.latency[LABEL_DURABLE].append(time.perf_counter() - t0)

    def finish(self) -> None:
        """Make the last tick durable: after this every published tick is durably committed."""
        if self._background_sync:
            try:
                self._ack_previous()
            except GatewayError as exc:
                raise LedgerLinkError(f"ledger: the last tick could not be made durable: {exc}") from exc
