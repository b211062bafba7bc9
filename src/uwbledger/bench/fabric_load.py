"""A 5 Hz record + allocate load on a Fabric network, logging every acknowledged transaction.

:class:`LoadGenerator` runs the session loop's ledger traffic in a thread: each tick,
:meth:`LedgerClient.record_tick` (one ``pathtracking:RecordPositions`` per organisation
owning nodes, endorsed concurrently and submitted together, each waited for until its
commit status) and then :meth:`LedgerClient.allocate_roles` (``roleallocation:AllocateRoles``)
-- exactly what the pipeline sends per tick, through the same Gateway client. Ticks start
on a fixed 5 Hz schedule; a tick that takes longer delays the next (the loop is sequential,
as the session loop is), and the achieved rate is reported.

Each organisation's robots are clients of their own: every organisation owning nodes gets a
session of its own (its own Gateway connections to its own peer, its own endorsing threads),
and its ``RecordPositions`` of each tick goes through it, as in a consortium where every owner
runs its robots' clients. ``session`` (the first organisation's) allocates. A tick waits for
its records at most ``tick_wait_s`` before it allocates; records still open are acknowledged
or failed in the background when they resolve. So an organisation whose peer is cut off --
its calls fail only at their deadlines -- does not stall the others. (The session loop, one
process for every owner, waits for every record of its tick.)

An *acknowledged* transaction is one whose commit status came back ``VALID``; each is
logged (:class:`Ack`: id, kind, tick, when it was started and acknowledged) and, if a
log path is given, appended to a JSON-lines file as it happens. Every other outcome is a
:class:`Failure` with the client error's type (:mod:`uwbledger.ledger.api`: ``EndorseError``,
``SubmitError``, ``CommitStatusError``, ``CommitError``, ...). Times are seconds on the
monotonic clock from the start of the load; ``wall`` is UTC seconds since the epoch.
"""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, CommitError, GatewayError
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
    ticks: int
    duration: float
    marks: dict[str, float] = field(default_factory=dict)  #: named moments (a fault injected, healed)

    @property
    def acked_ids(self) -> list[str]:
        return [a.tx_id for a in self.acks]

    def rate_hz(self) -> float:
        """Ticks whose allocation was acknowledged, per second."""
        return sum(a.kind == "allocate" for a in self.acks) / self.duration if self.duration else 0.0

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
        return {"ticks": self.ticks, "duration_s": round(self.duration, 2), "rate_hz": round(self.rate_hz(), 2),
                "acked": len(self.acks), "failures": self.errors_by_type(),
                "latency_p50_s": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                "latency_max_s": round(float(lat.max()), 3) if lat.size else None,
                "longest_gap_s": round(gap, 3), "longest_gap_at_s": round(at, 2),
                "marks": {k: round(v, 2) for k, v in self.marks.items()}}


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


class LoadGenerator:
    """Record + allocate at ``hz`` on ``session`` (a Fabric ledger session prepared for ``scenario``)."""

    def __init__(self, session: Any, scenario: Any, *, hz: float = HZ, first_tick: int = 0,
                 log_path: Path | None = None, tick_wait_s: float = 1.0) -> None:
        from uwbledger.ledger.fabric.backend import FabricLedgerSession

        self.client = LedgerClient(session, scenario)
        self.scenario = scenario
        self._own = {org: FabricLedgerSession(session.info.dir, timeouts=session.timeouts)
                     for org in sorted(set(self.client.owner.values()))}
        self.hz = hz
        self.next_tick = first_tick
        self.log_path = log_path
        self._acks: list[Ack] = []
        self._failures: list[Failure] = []
        self._marks: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._ticks = 0
        self._lock = threading.Lock()
        self._crash: BaseException | None = None
        self.tick_wait_s = tick_wait_s
        #: waits for the commit statuses (several ticks' worth may be open while a peer is away)
        self._resolver = ThreadPoolExecutor(32, thread_name_prefix="fabric-load-status")
        self._open: set[Future[None]] = set()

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
            return LoadReport(list(self._acks), list(self._failures), self._ticks, self.now(), dict(self._marks))

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - re-raised by stop(): a load that died must fail loudly
            self._crash = exc

    def _loop(self) -> None:
        period = 1.0 / self.hz
        i = 0
        while not self._stop.is_set():
            delay = i * period - self.now()
            if delay > 0 and self._stop.wait(delay):
                break
            self._tick(self.next_tick)
            self.next_tick += 1
            self._ticks += 1
            i = max(i + 1, int(self.now() / period))  # a late tick does not make the next ones rush

    def _tick(self, tick: int) -> None:
        t_start = self.now()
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

    def _closed(self, future: "Future[None]") -> None:
        with self._lock:
            self._open.discard(future)
        if future.exception() is not None and self._crash is None:
            self._crash = future.exception()

    def _ack(self, tx_id: str, kind: str, org: str, tick: int, t_start: float) -> None:
        ack = Ack(tx_id, kind, org, tick, t_start, self.now(), time.time())
        with self._lock:
            self._acks.append(ack)
            if self.log_path is not None:
                with open(self.log_path, "a") as f:
                    f.write(json.dumps(asdict(ack)) + "\n")

    def _fail(self, kind: str, org: str, tick: int, exc: GatewayError) -> None:
        with self._lock:
            self._failures.append(Failure(kind, org, tick, self.now(), type(exc).__name__, str(exc)[:300],
                                          exc.transaction_id or ""))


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
