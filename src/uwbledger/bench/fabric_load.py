"""A 5 Hz record + allocate load on a Fabric network, logging every acknowledged transaction.

:class:`LoadGenerator` sends the session loop's ledger traffic from a thread: per tick one
``pathtracking:RecordPositions`` per organisation owning nodes and one
``roleallocation:AllocateRoles``, through the same Gateway client the pipeline uses. Ticks
start on a fixed 5 Hz schedule; a tick whose dependencies (below) are late delays the next.

Each organisation's robots are clients of their own: every organisation owning nodes gets a
session of its own (its own Gateway connections to its own peer), and its ``RecordPositions``
of each tick goes through it, as in a consortium where every owner runs its robots' clients.
``session`` (the first organisation's) allocates.

**Pipelined** (the default). The transactions of one tick cannot all be in flight at once:
``RecordPositions`` reads the node's latest record (monotonic time) and ``AllocateRoles`` reads
every node's latest record and the latest assignment, so a transaction simulated before an
earlier one that writes those keys commits is invalidated (``MVCC_READ_CONFLICT``). So tick
``t``'s slot sends the records of tick ``t`` *and the allocation of tick t-1*, which go into
the same block:

* the slot first waits (at most ``wait_s`` after each was sent) until every organisation's
  record of tick ``t-1`` and the allocation of tick ``t-2`` are resolved;
* **the allocation of tick t-1 reads the positions committed when it is endorsed**: every
  organisation's tick ``t-1`` record once that was acknowledged (the allocating peer is made
  to have their blocks first, :class:`~uwbledger.ledger.fabric.gateway.ReadYourWrites`),
  otherwise that organisation's latest earlier record;
* its ``Submit`` goes out before the records of tick ``t`` are submitted, so the orderer puts
  it ahead of the records that overwrite what it read (with several orderers a record may
  still overtake it: it is then invalidated, counted as a failure, never acknowledged);
* every commit status is waited for in the background; nothing waits for it in the slot.

So one block round trip (endorse, order, commit) per tick instead of two. A transaction whose
predecessor of the same kind (the organisation's previous record, the previous allocation) is
still open is not sent (it goes to :attr:`LoadReport.not_sent`; that tick is not acknowledged),
since one of the two would be invalidated; an organisation whose latest record failed is not waited for (its
calls fail only at their deadlines, e.g. while its peer is cut off). A transaction whose commit
status has not come within ``resubmit_s`` (doubling) is submitted again, the same signed
envelope: one whose first copy was lost (an orderer killed with it) commits from the second,
one that was only slow commits once (Fabric marks the later copy ``DUPLICATE_TXID``; the commit
status of the id stays its first copy's).

Each transaction names its endorsers (:meth:`LoadGenerator._endorsers`: its organisation and the
next ones of a majority, in a rotation, leaving out those whose endorsement just failed), so the
gateway asks them all at once; without names it runs the proposal on its own peer first and
only then on the others (two endorsement round trips).

``pipelined=False``: the sequential tick (records, wait for their commits at most
``tick_wait_s``, then a synchronous ``AllocateRoles`` of the same tick), the baseline the
benchmark compares with.

An *acknowledged* transaction is one whose commit status came back ``VALID``; each is
logged (:class:`Ack`: id, kind, tick, when it was started and acknowledged) and, if a
log path is given, appended to a JSON-lines file as it happens. Every other outcome is a
:class:`Failure` with the client error's type (:mod:`uwbledger.ledger.api`: ``EndorseError``,
``SubmitError``, ``CommitStatusError``, ``CommitError``, ...). A tick is *acknowledged* when its
allocation and the record of every organisation were. Times are seconds on the monotonic
clock from the start of the load; ``wall`` is UTC seconds since the epoch.
"""

from __future__ import annotations

import json
import re
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwbledger.ledger.api import (
    CHANNEL,
    PATH_TRACKING,
    ROLE_ALLOCATION,
    CommitError,
    CommitStatusError,
    EndorseError,
    GatewayError,
    SubmitError,
)
from uwbledger.ledger.client import LedgerClient, encode_positions

HZ = 5.0


@dataclass(frozen=True)
class Ack:
    """One acknowledged (committed ``VALID``) transaction."""

    tx_id: str
    kind: str  #: "record" or "allocate"
    org: str  #: the organisation whose client sent it
    tick: int
    t_start: float  #: s since the load started: the tick's first submit
    t_ack: float  #: s since the load started: its commit status came back VALID
    wall: float  #: UTC epoch seconds at t_ack

    @property
    def latency(self) -> float:
        return self.t_ack - self.t_start


@dataclass(frozen=True)
class Failure:
    """A call that did not end in an acknowledged transaction."""

    kind: str
    org: str
    tick: int
    t: float  #: s since the load started, when the error reached the client
    error: str  #: the client error's class name
    message: str
    tx_id: str


@dataclass
class LoadReport:
    """What a load run saw; every figure in seconds."""

    acks: list[Ack]
    failures: list[Failure]
    ticks: int  #: ticks started
    duration: float
    marks: dict[str, float] = field(default_factory=dict)  #: named moments (a fault injected, healed)
    orgs: tuple[str, ...] = ()  #: the organisations recording every tick
    hz: float = HZ  #: the offered tick rate
    tick_starts: tuple[float, ...] = ()  #: when each tick's slot started sending
    #: (kind, organisation, tick, s since start): not sent, the previous one of its kind still open
    not_sent: tuple[tuple[str, str, int, float], ...] = ()

    @property
    def acked_ids(self) -> list[str]:
        return [a.tx_id for a in self.acks]

    def acked_ticks(self, after: float = 0.0, before: float = float("inf")) -> list[int]:
        """Ticks whose allocation and every organisation's record were acknowledged, the
        allocation's acknowledgement in ``[after, before)``, in order."""
        records: dict[int, set[str]] = {}
        alloc_at: dict[int, float] = {}
        for a in self.acks:
            if a.kind == "record":
                records.setdefault(a.tick, set()).add(a.org)
            elif a.kind == "allocate":
                alloc_at[a.tick] = a.t_ack
        need = set(self.orgs)
        return sorted(t for t, at in alloc_at.items()
                      if after <= at < before and need <= records.get(t, set()))

    def rate_hz(self, after: float = 0.0, before: float = float("inf")) -> float:
        """Acknowledged ticks (allocation and every record) per second in ``[after, before)``."""
        span = min(before, self.duration) - after
        return len(self.acked_ticks(after, before)) / span if span > 0 else 0.0

    def longest_gap(self, after: float = 0.0, before: float = float("inf")) -> tuple[float, float]:
        """``(gap, start)``: the longest time without an acknowledgement in ``[after, before]``
        (bounded by those moments too: a stretch with none at all counts from ``after``)."""
        times = sorted([after] + [a.t_ack for a in self.acks if after < a.t_ack < before]
                       + [min(before, self.duration)])
        gaps = np.diff(times)
        i = int(np.argmax(gaps))
        return float(gaps[i]), float(times[i])

    def latencies(self, after: float = 0.0, before: float = float("inf"), kind: str | None = None) -> np.ndarray:
        """Latencies of the acknowledgements started in ``[after, before)`` (s)."""
        return np.array([a.latency for a in self.acks
                         if after <= a.t_start < before and (kind is None or a.kind == kind)])

    def errors_by_type(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.failures:
            out[f.error] = out.get(f.error, 0) + 1
        return out

    def summary(self) -> dict[str, Any]:
        lat = self.latencies()
        gap, at = self.longest_gap()
        return {"offered_hz": self.hz, "offered_ticks": int(self.duration * self.hz), "ticks": self.ticks,
                "acked_ticks": len(self.acked_ticks()), "duration_s": round(self.duration, 2),
                "rate_hz": round(self.rate_hz(), 2), "acked": len(self.acks), "failures": self.errors_by_type(),
                "not_sent": len(self.not_sent),
                "latency_p50_s": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                "latency_max_s": round(float(lat.max()), 3) if lat.size else None,
                "longest_gap_s": round(gap, 3), "longest_gap_at_s": round(at, 2),
                "marks": {k: round(v, 2) for k, v in self.marks.items()}}

    def rate_before(self, mark: str) -> dict[str, float]:
        """Offered and acknowledged ticks per second from the start to the moment ``mark``."""
        t = self.marks[mark]
        started = sum(s < t for s in self.tick_starts)
        return {"offered_hz": self.hz, "sent_hz": round(started / t, 2) if t > 0 else 0.0,
                "acked_hz": round(self.rate_hz(before=t), 2), "window_s": round(t, 2)}


def tick_positions(scenario: Any, tick: int) -> dict[int, tuple[float, float, float, float]]:
    """Every node's (x, y, z, quality) at ``tick`` (metres): fixed nodes still, the others on
    small deterministic swings, so the allocation changes from tick to tick."""
    out = {}
    for nd in scenario.nodes:
        x, y = (nd.position or nd.start)[:2]
        if nd.position is None:
            x += 0.8 * ((tick * (nd.id - 1)) % 5 - 2) / 2
            y += 0.6 * ((tick * nd.id) % 3 - 1)
        out[nd.id] = (round(x, 3), round(y, 3), 0.0, 0.9)
    return out


@dataclass
class _Open:
    """A transaction in flight: its future resolves when it is acknowledged or failed."""

    future: "Future[bool]"  #: True once acknowledged
    t_start: float

    def ok(self) -> bool:
        return self.future.done() and self.future.result()


class LoadGenerator:
    """Record + allocate at ``hz`` on ``session`` (a Fabric ledger session prepared for ``scenario``)."""

    def __init__(self, session: Any, scenario: Any, *, hz: float = HZ, first_tick: int = 0,
                 log_path: Path | None = None, tick_wait_s: float = 1.0, pipelined: bool = True,
                 wait_s: float = 3.0, resubmit_s: float = 1.0, pin_endorsers: bool = True) -> None:
        """``tick_wait_s``: the sequential tick's longest wait for its records; ``wait_s``,
        ``resubmit_s``, ``pin_endorsers``: the pipelined load's (module doc); seconds."""
        from uwbledger.ledger.fabric.backend import FabricLedgerSession

        self.client = LedgerClient(session, scenario)
        self.scenario = scenario
        self.session = session
        self._own = {org: FabricLedgerSession(session.info.dir, timeouts=session.timeouts)
                     for org in sorted(set(self.client.owner.values()))}
        self.hz = hz
        self.next_tick = first_tick
        self.log_path = log_path
        self.pipelined = pipelined
        self.wait_s = wait_s
        self.resubmit_s = resubmit_s
        #: envelopes submitted again (no commit status within resubmit_s)
        self.resubmits = 0
        #: (kind, tick, sent, endorsed, submitted, commit status) of every pipelined transaction
        #: that got a status, seconds since the start
        self.steps: list[tuple[str, int, float, float, float, float]] = []
        self.pin_endorsers = pin_endorsers
        #: MSP id -> when an endorsement or a record of that organisation last failed (s since start)
        self._suspect: dict[str, float] = {}
        #: (kind, organisation, tick, s since start) of the transactions not sent: the previous one of
        #: their kind was still open
        self._not_sent: list[tuple[str, str, int, float]] = []
        self._acks: list[Ack] = []
        self._failures: list[Failure] = []
        self._marks: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._tick_starts: list[float] = []
        self._lock = threading.Lock()
        self._crash: BaseException | None = None
        self.tick_wait_s = tick_wait_s
        #: endorses, submits and waits for the commit statuses (several ticks' worth may be open
        #: while a peer is away)
        self._resolver = ThreadPoolExecutor(48, thread_name_prefix="fabric-load")
        self._open: set[Future[Any]] = set()
        #: per organisation (records) and "" (allocations): the transactions not yet resolved, oldest first
        self._inflight: dict[str, list[_Open]] = {}
        self._alloc_gw = session.gateway(f"{self.client.allocator_org}/client")
        #: per organisation (records) and "" (allocations): whether the latest resolved one failed
        self._last_failed: dict[str, bool] = {}

    def now(self) -> float:
        """Seconds since the load started."""
        return time.monotonic() - self._t0

    def mark(self, name: str) -> float:
        """Note a named moment (e.g. ``"kill"``, ``"heal"``); returns it."""
        t = self.now()
        self._marks[name] = t
        return t

    def acked_by(self, org: str, after: float) -> bool:
        """Whether ``org``'s client had a transaction acknowledged after ``after``."""
        with self._lock:
            return any(a.org == org and a.t_ack > after for a in self._acks)

    def acks_after(self, t: float) -> int:
        """How many acknowledgements came after ``t``."""
        with self._lock:
            return sum(a.t_ack > t for a in self._acks)

    def start(self) -> "LoadGenerator":
        self._stop.clear()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fabric-load", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> LoadReport:
        """Stop after the tick in flight (its calls finish or fail) and return the report."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            still_open = list(self._open)
        wait_futures(still_open)  # every status resolves within the client's deadlines
        self._resolver.shutdown(wait=True)
        for own in self._own.values():
            own.close()
        if self._crash is not None:
            raise RuntimeError(f"the load generator stopped on an unexpected error: {self._crash!r}") from self._crash
        with self._lock:
            return LoadReport(list(self._acks), list(self._failures), len(self._tick_starts), self.now(),
                              dict(self._marks), tuple(sorted(self._own)), self.hz, tuple(self._tick_starts),
                              tuple(self._not_sent))

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - re-raised by stop(): a load that died must fail loudly
            self._crash = exc

    def _loop(self) -> None:
        period = 1.0 / self.hz
        i = 0
        tick = self.next_tick
        while not self._stop.is_set():
            delay = i * period - self.now()
            if delay > 0 and self._stop.wait(delay):
                break
            if self.pipelined:
                self._slot(tick, alloc_tick=tick - 1 if tick > self.next_tick else None)
            else:
                self._tick_sequential(tick)
            tick += 1
            i = max(i + 1, int(self.now() / period))  # a late tick does not make the next ones rush
        if self.pipelined and tick > self.next_tick:
            self._slot(None, alloc_tick=tick - 1)  # the last tick's allocation
        self.next_tick = tick

    # -- pipelined ------------------------------------------------------------------------
    def _slot(self, tick: int | None, alloc_tick: int | None) -> None:
        """Send the records of ``tick`` and the allocation of ``alloc_tick`` (see the module doc)."""
        self._wait_predecessors()
        if tick is not None:
            self._tick_starts.append(self.now())
        submitted = threading.Event()  # the allocation's Submit has returned (or it was not sent)
        if alloc_tick is not None and self._may_send(""):
            self._send("allocate", self.client.allocator_org, alloc_tick, b"", submitted)
        else:
            submitted.set()
            if alloc_tick is not None:
                self._not_sent.append(("allocate", self.client.allocator_org, alloc_tick, self.now()))
        if tick is None:
            return
        per_org: dict[str, dict[int, tuple[float, float, float, float]]] = {}
        for node, p in tick_positions(self.scenario, tick).items():
            per_org.setdefault(self.client.owner[node], {})[node] = p
        for org in sorted(per_org):
            if self._may_send(org):
                self._send("record", org, tick, encode_positions(tick, tick / self.hz, "uwb", per_org[org]),
                           submitted)
            else:
                self._not_sent.append(("record", org, tick, self.now()))

    def _wait_predecessors(self) -> None:
        """Wait until the open transactions are resolved, each at most until ``wait_s`` after it
        was sent; an organisation whose latest record failed is not waited for."""
        with self._lock:
            latest = [ops[-1] for key, ops in self._inflight.items() if ops and not self._last_failed.get(key)]
        for op in latest:
            left = op.t_start + self.wait_s - self.now()
            if left > 0:
                wait_futures([op.future], timeout=left)

    def _may_send(self, key: str) -> bool:
        """Whether a new transaction of ``key`` (an organisation's records, "" allocations) may go."""
        with self._lock:
            ops = self._inflight.setdefault(key, [])
            ops[:] = [op for op in ops if not op.future.done()]
            return not ops

    def _send(self, kind: str, org: str, tick: int, body: bytes, submitted: threading.Event) -> None:
        t_start = self.now()
        endorsers = self._endorsers(org, tick)
        if kind == "allocate":
            contract = self._alloc_gw.get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
            proposal = contract.new_proposal("AllocateRoles", str(tick), endorsing_organizations=endorsers)
        else:
            gw = self._own[org].gateway(f"{org}/client")
            proposal = gw.get_network(CHANNEL).get_contract(PATH_TRACKING).new_proposal(
                "RecordPositions", body, endorsing_organizations=endorsers)
        future = self._resolver.submit(self._transact, kind, org, tick, t_start, proposal, submitted)
        with self._lock:
            self._inflight.setdefault("" if kind == "allocate" else org, []).append(_Open(future, t_start))
            self._open.add(future)
        future.add_done_callback(self._closed)


    def _endorsers(self, org: str, tick: int) -> list[str] | None:
        """MSP ids of a majority of organisations for a transaction of ``org``: its own first, then
        the others in a rotation with ``tick``, leaving out those whose endorsement failed since
        their own client's latest acknowledgement; None (the gateway plans) if too few are left
        or ``pin_endorsers`` is off.

        Named endorsers are asked all at once; without them the gateway runs the proposal on its
        own peer first and only then on the others it plans from the result (two round trips)."""
        if not self.pin_endorsers:
            return None
        info = self.session.info
        orgs = self.session.organisations
        ok = [o for o in orgs if o == org or info.orgs[o].msp_id not in self._suspect]
        need = len(orgs) // 2 + 1
        if len(ok) < need or org not in ok:
            return None
        others = [o for o in ok if o != org]
        k = tick % len(others) if others else 0
        return [info.orgs[o].msp_id for o in [org, *(others[k:] + others[:k])[:need - 1]]]

    def _status(self, tx: Any, commit: Any) -> Any:
        """The commit status of ``commit``, submitting ``tx`` (the same signed envelope) again each
        time none came within ``resubmit_s`` (doubling), up to the client's commit-status deadline."""
        deadline = time.monotonic() + self.session.timeouts.commit_status_s
        wait = self.resubmit_s
        while True:
            left = deadline - time.monotonic()
            try:
                return commit.get_status(timeout_s=max(0.05, min(wait, left)))
            except CommitStatusError as exc:
                if "DEADLINE_EXCEEDED" not in str(exc) or wait >= left:
                    raise
            try:
                tx.submit()
                self.resubmits += 1
                wait *= 2
            except SubmitError:  # no orderer took it now (e.g. no Raft leader yet): again shortly
                wait = self.resubmit_s / 4

    def _suspect_endorsers(self, exc: EndorseError, org: str) -> None:
        """Note the organisations an endorsement error names (the gateway's per-endorser details
        "address (MSP id): message" -- down, cut off, or still behind after the re-endorsements --
        or "no endorsing peers for org(s): ..."); none named: ``org``'s own peer did not answer."""
        named = {m for d in exc.details for m in re.findall(r"\((\w+)\): ", d)}  # a mismatch: a lagging peer
        named |= set(re.findall(r"org\(s\): ([\w, ]+)", str(exc))[0].split(", ")) if "org(s): " in str(exc) else set()
        if not named and not exc.details:
            named = {self.session.info.orgs[org].msp_id}
        t = self.now()
        for msp in named:
            self._suspect[msp.strip()] = t

    def _transact(self, kind: str, org: str, tick: int, t_start: float, proposal: Any,
                  submitted: threading.Event) -> bool:
        """Endorse, submit (an allocation first, records after it), wait for the commit status."""
        try:
            try:
                tx = proposal.endorse_with_retry()
                t_endorsed = self.now()
                if kind == "record":
                    submitted.wait(self.wait_s)
                commit = tx.submit()
                t_submitted = self.now()
            finally:
                if kind == "allocate":
                    submitted.set()
            status = self._status(tx, commit)
            self.steps.append((kind, tick, t_start, t_endorsed, t_submitted, self.now()))
            if not status.successful:
                raise CommitError(f"transaction {status.transaction_id} was invalidated: {status.code}",
                                  transaction_id=status.transaction_id, code=status.code)
        except GatewayError as exc:
            if isinstance(exc, EndorseError):
                self._suspect_endorsers(exc, org)
            self._fail(kind, org, tick, exc)
            return False
        if kind == "record" and self._alloc_gw.read_your_writes is not None:
            # the next allocation (on the allocator's peer) must see this record's block
            self._alloc_gw.read_your_writes.committed(proposal.contract.network.gateway, CHANNEL, status)
        self._ack(status.transaction_id, kind, org, tick, t_start)
        return True

    # -- sequential (the baseline) ----------------------------------------------------------
    def _tick_sequential(self, tick: int) -> None:
        t_start = self.now()
        self._tick_starts.append(t_start)
        per_org: dict[str, dict[int, tuple[float, float, float, float]]] = {}
        for node, p in tick_positions(self.scenario, tick).items():
            per_org.setdefault(self.client.owner[node], {})[node] = p
        orgs = sorted(per_org)
        pending = [self._own[o].gateway(f"{o}/client").get_network(CHANNEL).get_contract(PATH_TRACKING).submit_async(
            "RecordPositions", encode_positions(tick, tick / self.hz, "uwb", per_org[o])) for o in orgs]
        futures = [self._resolver.submit(self._resolve, org, sub, tick, t_start) for org, sub in zip(orgs, pending)]
        with self._lock:
            self._open.update(futures)
        for f in futures:
            f.add_done_callback(self._closed)
        wait_futures(futures, timeout=self.tick_wait_s)
        t_alloc = self.now()
        try:
            assignment = self.client.allocate_roles(tick)
            self._ack(assignment.tx_id, "allocate", self.client.allocator_org, tick, t_alloc)
        except GatewayError as exc:
            self._fail("allocate", self.client.allocator_org, tick, exc)

    def _resolve(self, org: str, sub: Any, tick: int, t_start: float) -> None:
        """Wait for one record's commit status; acknowledge it or record the failure."""
        try:
            status = sub.get_status()
            if not status.successful:
                raise CommitError(f"transaction {status.transaction_id} was invalidated: {status.code}",
                                  transaction_id=status.transaction_id, code=status.code)
            self._ack(status.transaction_id, "record", org, tick, t_start)
        except GatewayError as exc:
            self._fail("record", org, tick, exc)

    # -- the log ----------------------------------------------------------------------------
    def _closed(self, future: "Future[Any]") -> None:
        with self._lock:
            self._open.discard(future)
        if future.exception() is not None and self._crash is None:
            self._crash = future.exception()

    def _ack(self, tx_id: str, kind: str, org: str, tick: int, t_start: float) -> None:
        ack = Ack(tx_id, kind, org, tick, t_start, self.now(), time.time())
        with self._lock:
            self._acks.append(ack)
            self._suspect.pop(self.session.info.orgs[org].msp_id, None)  # its peer endorses again
            self._last_failed[org if kind == "record" else ""] = False
            if self.log_path is not None:
                with open(self.log_path, "a") as f:
                    f.write(json.dumps(asdict(ack)) + "\n")

    def _fail(self, kind: str, org: str, tick: int, exc: GatewayError) -> None:
        details = f" [{'; '.join(exc.details)}]" if exc.details else ""
        self._fail_now(kind, org, tick, type(exc).__name__, (str(exc) + details)[:600], exc.transaction_id or "")

    def _fail_now(self, kind: str, org: str, tick: int, error: str, message: str, tx_id: str = "") -> None:
        with self._lock:
            self._failures.append(Failure(kind, org, tick, self.now(), error, message, tx_id))
            self._last_failed[org if kind == "record" else ""] = True


#: tick-0 positions (metres, relative UWB frame) of the load's nodes: two fixed, one robot per organisation
LAYOUT = ((0.0, 0.0), (3.4, 0.0), (1.7, 1.4), (0.2, 3.1), (3.3, 3.0), (1.6, 3.8), (2.5, 2.0), (0.9, 2.2),
          (2.8, 0.9), (0.7, 1.0))


def load_scenario(orgs: list[str]) -> Any:
    """A scenario in which every organisation of ``orgs`` owns a robot (the first also the two
    fixed nodes), so every tick carries one record transaction per organisation."""
    from uwbledger.scenario import parse_scenario

    if not 1 <= len(orgs) <= len(LAYOUT) - 2:
        raise ValueError(f"load_scenario takes 1 to {len(LAYOUT) - 2} organisations, got {len(orgs)}")
    nodes: list[dict[str, Any]] = [{"id": i + 1, "owner": orgs[0], "fixed": True, "position": [*LAYOUT[i], 0.0]}
                                   for i in range(2)]
    for k, org in enumerate(orgs):
        x, y = LAYOUT[k + 2]
        nodes.append({"id": k + 3, "owner": org, "start": [x, y, 0.0], "waypoints": [[x, y]]})
    return parse_scenario({
        "name": "fabric-load", "seed": 1, "duration_s": 1.0,
        "roles": {"k": 4, "cost": "tiers-triangles", "solver": "exhaustive", "always_active": [1, 2],
                  "hysteresis": 0.0},
        "orgs": [{"name": o} for o in orgs], "nodes": nodes})
