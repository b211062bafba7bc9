"""``uwbledger bench ledger``: submit->commit latency of the ledger backends.

For each tick (paced at ``--hz``, default 5 Hz, like the pipeline) the bench
records one tick of positions for every node (one transaction per owning
organisation: 6 for the paper's 8 nodes), waits for their commit, then runs role
allocation and waits for its commit. Figures (milliseconds):

- ``record_tick``: first submit -> last commit of the tick's record transactions
  (embedded: committed and visible, not yet fsynced -- see ``--durable-records``);
- ``record_tx``: each record transaction's own submit -> commit (embedded: the
  tick is recorded through ``LedgerClient.record_tick``, i.e. one
  ``submit_batch``, so a transaction's submit is the batch's);
- ``allocate_roles``: submit -> durable commit of the role allocation (its
  fsync also makes the tick's records durable);
- ``tick_acknowledged``: first record submit -> allocation durably committed;
- ``record_tx_alone``: one record transaction submitted and waited for on its own
  (one block, one fsync per transaction);
- ``throughput``: committed transactions per second of busy time (n = tx count);
  embedded: also ``signatures_per_tick`` / ``verifies_per_tick``, the ECDSA
  operations counted in :mod:`uwbledger.ledger.identity` during the ticks.

``record_tick`` and ``allocate_roles`` also carry ``cpu_p50_ms`` / ``cpu_mean_ms``:
CPU time of this process per call (robust to other load on a shared machine,
where the wall-clock figures include the time spent waiting for a core).

Baselines measured in the same run on this machine: one ECDSA P-256 sign, one
verify, and one empty durable SQLite commit (WAL, synchronous=FULL), so the
ledger figures can be read against the cost of their ingredients. The paper's
Fabric + Go median (~32 ms, not measured here) is quoted for reference only.

``bench_session(session, scenario, ...)`` works on any backend's session (the
Fabric bench, :mod:`uwbledger.bench.fabric`, reuses it with ``paced``,
``tick_positions`` and ``latency_row``); ``bench_embedded`` creates a fresh
embedded ledger.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from uwbledger.ledger.client import LedgerClient, encode_positions

PAPER_FABRIC_MEDIAN_MS = 32.0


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=["embedded", "fabric", "both"], default="embedded")
    parser.add_argument("--json", action="store_true", help="print a JSON list of rows")
    parser.add_argument("--ticks", type=int, default=150, help="ticks to run (default 150 = 30 s at 5 Hz)")
    parser.add_argument("--hz", type=float, default=5.0, help="tick rate; 0 = as fast as possible")
    parser.add_argument("--scenario", default=None, help="scenario (default: paper, 6 organisations)")
    parser.add_argument("--policy", default="majority", help="embedded endorsement policy")
    parser.add_argument("--execution", choices=["each", "once"], default="each",
                        help="embedded: every endorsing peer executes (each, default) or one execution signed by all")
    parser.add_argument("--durable-records", action="store_true",
                        help="embedded: fsync the records before allocating (two fsyncs per tick)")
    parser.add_argument("--dir", type=Path, default=None, help="ledger directory (default: a temporary one)")


def latency_row(backend: str, op: str, samples_s: list[float], **extra: Any) -> dict[str, Any]:
    """One bench row: p50 / p99 / mean of ``samples_s`` in milliseconds, plus ``extra`` fields."""
    ms = np.asarray(samples_s, dtype=float) * 1e3
    row = {"backend": backend, "op": op, "p50_ms": round(float(np.percentile(ms, 50)), 4),
           "p99_ms": round(float(np.percentile(ms, 99)), 4), "mean_ms": round(float(ms.mean()), 4),
           "n": int(ms.size)}
    row.update(extra)
    return row


def baselines(n: int = 300) -> list[dict[str, Any]]:
    """Cost of the ingredients on this machine, measured now."""
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    msg = os.urandom(1500)
    alg = ec.ECDSA(hashes.SHA256())
    sign, verify = [], []
    sig = key.sign(msg, alg)
    for _ in range(n):
        t = time.perf_counter()
        sig = key.sign(msg, alg)
        sign.append(time.perf_counter() - t)
        t = time.perf_counter()
        key.public_key().verify(sig, msg, alg)
        verify.append(time.perf_counter() - t)
    commits = []
    with tempfile.TemporaryDirectory() as d:
        db = sqlite3.connect(Path(d) / "b.sqlite", isolation_level=None)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.execute("CREATE TABLE t (v BLOB)")
        for _ in range(min(n, 200)):
            t = time.perf_counter()
            db.execute("BEGIN")
            db.execute("INSERT INTO t VALUES (?)", (os.urandom(4000),))
            db.execute("COMMIT")
            commits.append(time.perf_counter() - t)
        db.close()
    return [latency_row("baseline", "ecdsa_p256_sign", sign),
            latency_row("baseline", "ecdsa_p256_verify", verify),
            latency_row("baseline", "sqlite_durable_commit", commits)]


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


def bench_embedded(*, ticks: int = 150, hz: float = 5.0, scenario: Any = None, policy: str = "majority",
                   execution: str = "each", path: Path | None = None,
                   durable_records: bool = False) -> list[dict[str, Any]]:
    """Fresh embedded ledger for ``scenario`` (default: paper, 6 orgs), majority endorsement."""
    from uwbledger.ledger.embedded import open_embedded_ledger
    from uwbledger.scenario import load_scenario

    scenario = scenario or load_scenario()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(path) if path else Path(tmp) / "ledger"
        led = open_embedded_ledger(root, scenario, policy=policy, execution=execution)
        try:
            rows = bench_session(led, scenario, "embedded", ticks=ticks, hz=hz, durable_records=durable_records)
            for r in rows:
                r.update({"policy": policy, "endorsements": led.config.required_endorsements(),
                          "orgs": len(led.config.orgs), "execution": execution})
        finally:
            led.close()
    return rows


def bench_fabric(*, ticks: int = 150, hz: float = 5.0, scenario: Any = None, **kw: Any) -> list[dict[str, Any]]:
    """Fabric backend (:func:`uwbledger.bench.fabric.bench_fabric`)."""
    try:
        from uwbledger.bench.fabric import bench_fabric as run
    except ImportError as exc:
        raise RuntimeError(f"fabric benchmark is not available: {exc}") from exc
    return run(ticks=ticks, hz=hz, scenario=scenario, **kw)


def main(args: argparse.Namespace) -> int:
    from uwbledger.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    rows = baselines()
    if args.backend in ("embedded", "both"):
        rows += bench_embedded(ticks=args.ticks, hz=args.hz, scenario=scenario, policy=args.policy,
                               execution=args.execution, path=args.dir, durable_records=args.durable_records)
    if args.backend in ("fabric", "both"):
        try:
            rows += bench_fabric(ticks=args.ticks, hz=args.hz, scenario=scenario)
        except RuntimeError as exc:
            print(f"uwbledger bench ledger: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    base = {r["op"]: r for r in rows if r["backend"] == "baseline"}
    print(f"ledger benchmark: {args.ticks} ticks at {args.hz} Hz, scenario {scenario.name!r} "
          f"({len(scenario.orgs)} organisations)")
    for r in rows:
        if r["op"] == "throughput":
            print(f"  {r['backend']:9s} {'throughput':22s} {r['tx_per_s']:9.1f} tx/s over {r['n']} tx "
                  f"({r['busy_s']} s busy); CPU {r.get('cpu_ms_per_tick', float('nan')):.3f} ms/tick, "
                  f"{r.get('cpu_ms_per_tx', float('nan')):.3f} ms/tx"
                  + (f"; {r['signatures_per_tick']} ECDSA signs, {r['verifies_per_tick']} verifies per tick"
                     if "signatures_per_tick" in r else ""))
            continue
        if "p50_ms" not in r:  # count rows (e.g. the Fabric backend's re-endorsements)
            extra = ", ".join(f"{k}={v}" for k, v in r.items() if k not in ("backend", "op"))
            print(f"  {r['backend']:9s} {r['op']:22s} {extra}")
            continue
        line = f"  {r['backend']:9s} {r['op']:22s} p50 {r['p50_ms']:8.3f} ms  p99 {r['p99_ms']:8.3f} ms  n={r['n']}"
        if "cpu_p50_ms" in r:
            line += f"  (CPU p50 {r['cpu_p50_ms']:.3f} ms)"
        if r["backend"] != "baseline":
            line += (f"  = {r['p50_ms'] / base['ecdsa_p256_sign']['p50_ms']:.1f} signs, "
                     + (f"{PAPER_FABRIC_MEDIAN_MS / r['p50_ms']:.1f}x below" if r["p50_ms"] <= PAPER_FABRIC_MEDIAN_MS
                        else f"{r['p50_ms'] / PAPER_FABRIC_MEDIAN_MS:.1f}x above")
                     + " the paper's Fabric median (32 ms)")
        print(line)
    return 0
