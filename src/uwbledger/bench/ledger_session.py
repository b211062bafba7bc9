"""The ledger bench's measurement: a paced tick loop on an open session of any backend.

``bench_session(session, scenario, backend, ...)`` records one tick of positions for every
node per tick (paced at ``hz``), allocates roles and returns latency rows in milliseconds
(:func:`latency_row`); :mod:`uwbledger.bench.ledger` (the ``uwbledger bench ledger``
command, embedded backend) and :mod:`uwbledger.bench.fabric` (the Fabric rows) both use it.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np

from uwbledger.ledger.client import LedgerClient, encode_positions


def paced(n: int, hz: float):
    """Yield 0..n-1, each no earlier than its slot on a fixed ``hz`` schedule (no pacing if hz <= 0).

    Slots are measured from the first one, so a late iteration does not shift
    the later ones (the ledger sees a steady 5 Hz, as the pipeline would).
    """
    period = 1.0 / hz if hz > 0 else 0.0
    start = time.perf_counter()
    for i in range(n):
        if period:
            delay = start + i * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        yield i


def latency_row(backend: str, op: str, samples_s: list[float], **extra: Any) -> dict[str, Any]:
    """One bench row: p50 / p99 / mean of ``samples_s`` in milliseconds, plus ``extra`` fields."""
    ms = np.asarray(samples_s, dtype=float) * 1e3
    row = {"backend": backend, "op": op, "p50_ms": round(float(np.percentile(ms, 50)), 4),
           "p99_ms": round(float(np.percentile(ms, 99)), 4), "mean_ms": round(float(ms.mean()), 4),
           "n": int(ms.size)}
    row.update(extra)
    return row


def tick_positions(scenario: Any, tick: int) -> dict[int, tuple[float, float, float, float]]:
    """Every node's (x, y, z, quality) at ``tick``: its start, moved 0.3 m on a slow circle (metres)."""
    out = {}
    for nd in scenario.nodes:
        x, y = (nd.position or nd.start)[:2]
        out[nd.id] = (x + 0.3 * math.sin(0.05 * tick + nd.id), y + 0.3 * math.cos(0.05 * tick + nd.id), 0.0, 0.9)
    return out


def bench_session(session: Any, scenario: Any, backend: str, *, ticks: int = 150, hz: float = 5.0,
                  first_tick: int = 0, durable_records: bool = False,
                  progress: Callable[[int], None] | None = None,
                  through_client: bool | None = None) -> list[dict[str, Any]]:
    """Run the tick loop on an open session (any backend) and return the latency rows.

    ``durable_records``: wait for the records' fsync before allocating (two
    fsyncs per tick) instead of the pipeline's flow (records committed and
    visible, the allocation's durable commit acknowledges both: one fsync).
    Backends other than the embedded one always wait for their own commit status.

    ``through_client`` (default: on for the embedded backend): record each tick
    with :meth:`LedgerClient.record_tick`, exactly as the pipeline does (on the
    embedded ledger: one ``submit_batch``, batch-endorsed); off: one
    ``submit_async`` per record transaction, then wait for each (kept for the
    Fabric room's rows, which measure their batch path separately).
    """
    from uwbledger.ledger.identity import COUNTS

    embedded = getattr(session, "backend", "") == "embedded"
    visible = embedded and not durable_records
    if through_client is None:
        through_client = embedded
    client = LedgerClient(session, scenario)
    per_tx: list[float] = []
    if through_client:
        # Time each transaction's own submit -> commit inside record_tick (instrumentation only:
        # the calls and their order are exactly the pipeline's).
        client.session = _TimedSession(session, per_tx)
        if getattr(session, "submit_batch", None) is None:
            for org in list(client._path):
                client._path[org] = _TimedContract(client._path[org], per_tx)  # type: ignore[assignment]
    owners: dict[str, dict[int, tuple]] = {}
    tick_s: list[float] = []
    alloc_s: list[float] = []
    tick_cpu: list[float] = []
    alloc_cpu: list[float] = []
    whole: list[float] = []
    busy = 0.0
    cpu = 0.0
    n_tx = 0
    n_rec = 0
    crypto0 = COUNTS.snapshot()
    for i in paced(ticks, hz):
        tick = first_tick + i
        pos = tick_positions(scenario, tick)
        owners.clear()
        for node, p in pos.items():
            owners.setdefault(client.owner[node], {})[node] = p
        t_s = tick / (hz or 5.0)
        c0 = time.process_time()
        t0 = time.perf_counter()
        if through_client:
            n_rec = len(client.record_tick(tick, t_s, {"uwb": pos}, durable=not visible))
        else:
            subs = []
            for org in sorted(owners):
                body = encode_positions(tick, t_s, "uwb", owners[org])
                subs.append((time.perf_counter(), client._path[org].submit_async("RecordPositions", body)))
            for ts, sub in subs:
                st = sub.get_status(durable=False) if visible else sub.get_status()
                if not st.successful:
                    raise RuntimeError(f"bench: record tx invalidated ({st.code}) at tick {tick}")
                per_tx.append(time.perf_counter() - ts)
            n_rec = len(subs)
        t1 = time.perf_counter()
        c1 = time.process_time()
        tick_s.append(t1 - t0)
        tick_cpu.append(c1 - c0)
        client.allocate_roles(tick)
        t2 = time.perf_counter()
        c2 = time.process_time()
        alloc_s.append(t2 - t1)
        alloc_cpu.append(c2 - c1)
        whole.append(t2 - t0)
        cpu += c2 - c0
        busy += t2 - t0
        n_tx += n_rec + 1
        if progress:
            progress(i)
    signs, verifies = (b - a for a, b in zip(crypto0, COUNTS.snapshot()))
    alone: list[float] = []
    org = sorted(owners)[0]
    for j in range(min(ticks, 100)):
        tick = first_tick + ticks + j
        body = encode_positions(tick, tick / (hz or 5.0), "uwb", owners[org])
        t = time.perf_counter()
        client._path[org].submit_async("RecordPositions", body).get_status()
        alone.append(time.perf_counter() - t)
    note = "committed, visible; fsynced with the allocation" if visible else "durably committed"
    # CPU time of this process (all threads) per call: on a loaded machine the wall-clock
    # latency also holds the time the process waited for a core; this does not.
    def cpu_of(samples: list[float]) -> dict[str, float]:
        ms = np.asarray(samples, dtype=float) * 1e3
        return {"cpu_p50_ms": round(float(np.percentile(ms, 50)), 4), "cpu_mean_ms": round(float(ms.mean()), 4)}

    return [
        latency_row(backend, "record_tick", tick_s, txs_per_tick=n_rec, positions_per_tick=len(pos), commit=note,
             **cpu_of(tick_cpu)),
        latency_row(backend, "record_tx", per_tx, commit=note,
             **({"submitted": "LedgerClient.record_tick" + (" (session.submit_batch: one batch)"
                                                            if getattr(session, "submit_batch", None) else "")}
                if through_client else {"submitted": "one submit_async per transaction"})),
        latency_row(backend, "allocate_roles", alloc_s, commit="durably committed (fsync covers the tick)",
             **cpu_of(alloc_cpu)),
        latency_row(backend, "tick_acknowledged", whole, commit="records + allocation durably committed"),
        latency_row(backend, "record_tx_alone", alone, commit="durably committed, own block"),
        {"backend": backend, "op": "throughput", "tx_per_s": round(n_tx / busy, 1), "n": n_tx,
         "busy_s": round(busy, 3), "ticks": ticks, "hz": hz,
         # CPU time of this process per tick (all threads): robust to other load on the machine
         "cpu_ms_per_tick": round(cpu / ticks * 1e3, 3), "cpu_ms_per_tx": round(cpu / n_tx * 1e3, 3),
         # ECDSA operations this process made through uwbledger.ledger.identity during the ticks
         # (counted, not derived): the embedded ledger's client, peer and verify work; on Fabric
         # the peers sign in their own processes and the client signs elsewhere, so not counted
         **({"signatures_per_tick": round(signs / ticks, 2), "verifies_per_tick": round(verifies / ticks, 2)}
            if embedded else {})},
    ]


class _TimedSubmitted:
    """A submitted transaction whose submit -> status time is appended to ``out`` (seconds)."""

    def __init__(self, sub: Any, t0: float, out: list[float]) -> None:
        self._sub, self._t0, self._out = sub, t0, out
        self.transaction_id = getattr(sub, "transaction_id", "")

    @property
    def result(self) -> bytes:
        return self._sub.result

    def get_status(self, *args: Any, **kwargs: Any) -> Any:
        st = self._sub.get_status(*args, **kwargs)
        self._out.append(time.perf_counter() - self._t0)
        return st


class _TimedSession:
    """Forwards to the session; times what its ``submit_batch`` (if it has one) returns."""

    def __init__(self, session: Any, out: list[float]) -> None:
        self._session, self._out = session, out

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._session, name)
        if name == "submit_batch":
            def submit_batch(calls: Any) -> list[Any]:
                t0 = time.perf_counter()
                return [_TimedSubmitted(s, t0, self._out) for s in value(calls)]
            return submit_batch
        return value


class _TimedContract:
    """Forwards to a contract; times each ``submit_async``'s transaction to its status."""

    def __init__(self, contract: Any, out: list[float]) -> None:
        self._contract, self._out = contract, out
        self.chaincode_name = contract.chaincode_name

    def __getattr__(self, name: str) -> Any:
        return getattr(self._contract, name)

    def submit_async(self, function: str, *args: Any) -> _TimedSubmitted:
        t0 = time.perf_counter()
        return _TimedSubmitted(self._contract.submit_async(function, *args), t0, self._out)
