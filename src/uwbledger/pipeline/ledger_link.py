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
type; labels are in :data:`LABELS`. The link talks to the ledger only through a
:class:`~uwbledger.ledger.client.LedgerClient` (:func:`uwbledger.ledger.open_client`),
which declares what its backend can do (e.g. the embedded ledger's background fsync).
"""

from __future__ import annotations

import time
from typing import Any, Mapping, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.ledger.api import GatewayError
from uwbledger.ledger.client import Assignment, LedgerClient
from uwbledger.scenario import Scenario

LABEL_RECORD = "ledger: record positions (submit→commit)"
LABEL_ALLOCATE = "ledger: allocate roles (submit→commit)"
LABEL_READ = "ledger: read back roles (evaluate)"
#: background-sync backends (embedded): the tick's blocks are fsynced on a helper thread while
#: the loop goes on; this is the time the next tick's publish (or finish) still waited for that fsync
LABEL_DURABLE = "ledger: durable ack of the tick (fsync wait)"
LABEL_SUSPECTS = "ledger: read suspects (evaluate)"
LABELS = (LABEL_RECORD, LABEL_ALLOCATE, LABEL_READ)
QUALITY_SCALE_M = 0.1


class LedgerLinkError(UwbledgerError, RuntimeError):
    """A ledger call failed or returned something the pipeline cannot use; the message says which."""


def quality_ppm(ok: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Quality (parts per million) of each estimate from its planar standard deviation ``sigma`` (m); 0 if held."""
    q = 1e6 / (1.0 + (np.where(np.isfinite(sigma), sigma, 1e9) / QUALITY_SCALE_M) ** 2)
    return np.where(ok, np.clip(np.round(q), 0, 1_000_000), 0).astype(np.int64)


class LedgerLink:
    """Connects one UWB chain to a ledger through its :class:`LedgerClient` (the chain's :class:`LedgerPort`)."""

    def __init__(self, client: LedgerClient, scenario: Scenario, cfg: Any, latency: dict[str, list[float]],
                 source: str = "uwb", trust: Mapping[str, int] | None = None):
        """``trust``: the consistency check's parameters (:func:`uwbledger.trust.check_config`): the
        role configuration gets ``"trust": true``, each tick's ranges are recorded with its positions
        (``trust:RecordTick``) and the suspects read back after the allocation. None: no defence."""
        self.client = client
        self.trust = trust is not None
        self.suspects: tuple[int, ...] = ()  #: the trust contract's suspects after the last tick (ids)
        self.scenario = scenario
        self.cfg = cfg
        self.latency = latency
        self._background_sync = client.capabilities.background_sync
        for lab in LABELS + ((LABEL_DURABLE,) if self._background_sync else ()) + \
                ((LABEL_SUSPECTS,) if self.trust else ()):
            latency.setdefault(lab, [])
        self.source = source
        self.node_ids = scenario.node_ids
        want = {"k": self.scenario.k, "always_active": sorted(self.scenario.always_active),
                "cost": self.cfg.cost, "solver": self.cfg.solver, "hysteresis": float(self.cfg.hysteresis),
                "source": self.source, **({"trust": True} if self.trust else {})}
        try:  # the on-ledger role configuration becomes the chain's (an admin transaction, on the record)
            self.config = client.ensure_config(want)
            if trust is not None:  # the check's parameters: a team decision, on the record
                self.trust_config = client.ensure_trust_config(trust)
        except RuntimeError as exc:
            raise LedgerLinkError(str(exc)) from exc
        self.ticks = 0
        self.last_assignment: Assignment  #: set by each publish: the assignment read back (roles, cost, tx id)
        self.cpu_s = 0.0  #: CPU time of the calling thread in the ledger calls of :meth:`publish`, seconds

    def publish(self, tick: int, t: float, est: np.ndarray, ok: np.ndarray, sigma: np.ndarray, *,
                ranges: Sequence[tuple[int, int, float]] | None = None,
                tdoa: Sequence[tuple[int, int, int, float]] = ()) -> tuple[tuple[int, ...], dict[str, float]]:
        """Record positions, allocate on the ledger, read the roles back.

        ``est`` (n, 3) metres (finite), ``ok`` (n,) fresh estimate, ``sigma`` (n,) m; ``ranges``
        ``(from, to, m)``: the tick's evidence (with trust on; then :attr:`suspects` is read back too);
        ``tdoa`` ``(listener, i, j, m)``: what the passive listeners heard (evidence too).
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
            # committed and visible. Background sync: one fsync per tick covers both blocks; it
            # runs on a helper thread while the loop measures and localizes the next tick, and
            # the next publish (or finish) waits for it before any further ledger call. Other
            # backends wait for their own commit in each call.
            self.client.record_tick(int(tick), float(t), {self.source: positions}, durable=False,
                                    ranges=(list(ranges) if ranges is not None else []) if self.trust else None,
                                    tdoa=list(tdoa) if self.trust else [])
            t1 = time.perf_counter()
            self.client.allocate_roles(int(tick), durable=not self._background_sync)
            t2 = time.perf_counter()
            a = self.client.get_assignment(int(tick))
            t3 = time.perf_counter()
            if self.trust:
                self.suspects = self.client.get_suspects()
                self.latency[LABEL_SUSPECTS].append(time.perf_counter() - t3)
            self.client.sync_in_background()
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
        self.last_assignment = a
        return tuple(int(x) for x in a.active), lat

    def read_assignments(self, t0: int, t1: int) -> dict[int, tuple[int, ...]]:
        """Assignments of ticks ``t0..t1`` (inclusive) as stored on the ledger: tick -> active ids."""
        return self.client.get_assignments(t0, t1)

    def _ack_previous(self) -> None:
        """Wait until the previous tick's blocks are durable (background sync); timed."""
        t0 = time.perf_counter()
        self.client.wait_durable()  # waits for the background fsync; a no-op once it is done
        if self.ticks:
            self.latency[LABEL_DURABLE].append(time.perf_counter() - t0)

    def finish(self) -> None:
        """Make the last tick durable: after this every published tick is durably committed."""
        if self._background_sync:
            try:
                self._ack_previous()
            except GatewayError as exc:
                raise LedgerLinkError(f"ledger: the last tick could not be made durable: {exc}") from exc
