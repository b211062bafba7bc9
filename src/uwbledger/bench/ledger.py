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

The tick loop, ``bench_session(session, scenario, ...)``, works on any backend's session
and lives in :mod:`uwbledger.bench.ledger_session` (the Fabric bench,
:mod:`uwbledger.bench.fabric`, uses it too); ``bench_embedded`` creates a fresh
embedded ledger.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from uwbledger.bench.ledger_session import bench_session, latency_row

PAPER_FABRIC_MEDIAN_MS = 32.0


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
