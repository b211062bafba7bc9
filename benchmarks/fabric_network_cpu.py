#!/usr/bin/env python
"""Where a Fabric transaction's time and CPU go, process by process.

Usage (from the project root)::

    .venv/bin/python benchmarks/fabric_network_cpu.py [--dir DIR] [--tx 100] [--port-base 29000] [--json]

Without ``--dir`` it brings up a fresh network in a temporary directory (and
takes it down afterwards); with ``--dir`` it uses a running one. Then, as
``Org1/client`` through the Python Gateway client (gateway peer1):

1. baseline: the network's idle CPU per second, per process (10 s, no load),
   and the latency of an evaluate (``GetNodes``: one peer, one chaincode call);
2. ``--tx`` sequential ``RecordPositions`` submits, each waiting for its commit
   status: submit->commit latency (p50/p90) and the CPU time (user + system,
   from ``/proc``) each network process spent per transaction, net of its
   idle rate.

Figures depend on what else the machine runs: the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from uwbledger.ledger.client import encode_positions
from uwbledger.ledger.fabric import network as net
from uwbledger.ledger.fabric.backend import connect


def _cpu(d: Path) -> dict[str, float]:
    return {n: p.get("cpu_s", 0.0) for n, p in net.status(d)["processes"].items() if p["running"]}


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def run(d: Path, n_tx: int) -> dict:
    adm = connect(d, "Org1/admin")
    c_adm = adm.get_network().get_contract("pathtracking")
    nodes = json.loads(c_adm.evaluate_transaction("GetNodes"))["nodes"]
    if nodes.get("1") != "Org1MSP" or nodes.get("2") != "Org1MSP":
        c_adm.submit_transaction("SetNodes", json.dumps({"nodes": {"1": "Org1MSP", "2": "Org1MSP"}}).encode())
    adm.close()
    gw = connect(d, "Org1/client")
    c = gw.get_network().get_contract("pathtracking")
    try:
        t0_ms = json.loads(c.evaluate_transaction("GetLatest", "1", "uwb"))["t_ms"] + 1000
    except Exception:  # noqa: BLE001 - no record yet
        t0_ms = 1_000_000

    ev = []
    for _ in range(30):
        t = time.perf_counter()
        c.evaluate_transaction("GetNodes")
        ev.append((time.perf_counter() - t) * 1e3)

    idle_a, t_a = _cpu(d), time.monotonic()
    time.sleep(10.0)
    idle_b, t_b = _cpu(d), time.monotonic()
    idle = {k: (idle_b[k] - idle_a[k]) / (t_b - t_a) for k in idle_a if k in idle_b}  # CPU s per s

    lat = []
    a, ta = _cpu(d), time.monotonic()
    for i in range(n_tx):
        body = encode_positions(i, (t0_ms + 200 * i) / 1000, "uwb",
                                {1: (0.0, 0.0, 0.0, 0.9), 2: (3.4, 0.001 * i, 0.0, 0.9)})
        t = time.perf_counter()
        status = c.submit_async("RecordPositions", body).get_status()
        lat.append((time.perf_counter() - t) * 1e3)
        if not status.successful:
            raise SystemExit(f"transaction {status.transaction_id} not valid: {status.code}")
    b, tb = _cpu(d), time.monotonic()
    gw.close()
    wall = tb - ta
    per_tx = {k: max(0.0, (b[k] - a[k]) - idle.get(k, 0.0) * wall) / n_tx * 1e3 for k in a if k in b}
    return {
        "load_average": os.getloadavg(),
        "evaluate_ms_p50": statistics.median(ev),
        "submit_commit_ms_p50": statistics.median(lat),
        "submit_commit_ms_p90": _pct(lat, 0.9),
        "n_tx": n_tx,
        "tx_per_s": n_tx / wall,
        "idle_cpu_ms_per_s": {k: v * 1e3 for k, v in idle.items()},
        "cpu_ms_per_tx": per_tx,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", help="a running network's state directory (default: bring up a temporary one)")
    ap.add_argument("--tx", type=int, default=100)
    ap.add_argument("--port-base", type=int, default=29000)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-chaincode-tls", action="store_true", help="temporary network: plain TCP peer<->chaincode link")
    ap.add_argument("--batch-timeout", default=net.DEFAULT_BATCH_TIMEOUT, help="temporary network: orderer BatchTimeout")
    args = ap.parse_args()
    if args.tx < 1:
        ap.error("--tx must be >= 1")
    tmp = None
    if args.dir:
        d = net.state_dir(args.dir)
    else:
        tmp = tempfile.mkdtemp(prefix="uwb-fabric-bench-")
        d = Path(tmp) / "net"
        print(f"bringing up a network in {d} (ports {args.port_base}+)", file=sys.stderr)
        net.up(d, port_base=args.port_base, chaincode_tls=not args.no_chaincode_tls, batch_timeout=args.batch_timeout)
    try:
        res = run(d, args.tx)
    finally:
        if tmp is not None:
            net.down(d, wipe=True)
            os.rmdir(tmp)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    la = res["load_average"]
    print(f"load average {la[0]:.1f} {la[1]:.1f} {la[2]:.1f} on {os.cpu_count()} cores")
    print(f"evaluate GetNodes          p50 {res['evaluate_ms_p50']:7.1f} ms   (baseline: one peer, one chaincode call)")
    print(f"submit->commit             p50 {res['submit_commit_ms_p50']:7.1f} ms   p90 {res['submit_commit_ms_p90']:.1f} ms"
          f"   = {res['submit_commit_ms_p50'] / res['evaluate_ms_p50']:.1f}x the evaluate;"
          f" {res['tx_per_s']:.1f} tx/s sequential")
    print("CPU per transaction (net of idle), idle CPU:")
    tot = 0.0
    for k, v in res["cpu_ms_per_tx"].items():
        tot += v
        print(f"  {k:15s} {v:7.2f} ms/tx   idle {res['idle_cpu_ms_per_s'].get(k, 0.0):6.1f} ms/s")
    print(f"  {'all':15s} {tot:7.2f} ms/tx")
    return 0


if __name__ == "__main__":
    sys.exit(main())
