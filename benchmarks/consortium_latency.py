"""Transaction latency on the multi-host consortium against the one-machine network, same run.

Brings up both networks side by side: the one-machine ``fabric up`` network (six organisations,
one orderer, shared chaincode servers, every process on 127.0.0.1) and a consortium of six
organisations and three etcdraft orderers, each member in its own network namespace, built from
its own folder (:mod:`uwbledger.ledger.fabric.multihost`). Then runs the ledger bench's tick loop
(paper scenario, 5 Hz: each owner's record transaction, then the role allocation) in alternating
rounds on the two, so both see the same machine load, and prints p50 / p99 per network, with the
load average (``/proc/loadavg``) before and after and each bring-up's wall time.

    .venv/bin/python benchmarks/consortium_latency.py [--ticks 50] [--rounds 2] [--json]

Needs root (namespaces) and the Fabric install.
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
from typing import Any


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=50, help="ticks per round (default 50)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds per network (default 2)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from uwbledger.bench.ledger_session import bench_session
    from uwbledger.ledger.fabric import multihost
    from uwbledger.ledger.fabric import network as fabnet
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.install import install
    from uwbledger.scenario import load_scenario

    install()
    scenario = load_scenario()
    tmp = Path(tempfile.mkdtemp(prefix="uwbledger-consortium-bench-"))
    out: dict[str, Any] = {"load_before": _load(), "ticks_per_round": args.ticks, "rounds": args.rounds}
    net, c = multihost.hostnet_consortium(6, 3, prefix=f"uwb{os.getpid() % 10000}")
    with net:
        try:
            t0 = time.monotonic()
            fabnet.up(tmp / "one", port_base=fabnet.free_port_base([25000, 26000, 27000]))
            out["bringup_s"] = {"one-machine": round(time.monotonic() - t0, 1)}
            cn = multihost.up_consortium(tmp / "multi", c, net=net)
            out["bringup_s"]["multi-host"] = round(cn.seconds, 1)
            sessions = {"one-machine": open_fabric_ledger(tmp / "one", scenario),
                        "multi-host": open_fabric_ledger(cn.view, scenario)}
            rounds: dict[str, list[list[dict[str, Any]]]] = {k: [] for k in sessions}
            try:
                for r in range(args.rounds):
                    for name, session in sessions.items():
                        rounds[name].append(bench_session(session, scenario, "fabric", ticks=args.ticks,
                                                          first_tick=r * 3 * args.ticks))  # each round: ticks + lone records
            finally:
                for s in sessions.values():
                    s.close()
            out["rounds_rows"] = rounds
        finally:
            multihost.down_consortium(tmp / "multi")
            fabnet.down(tmp / "one", wipe=False)
    out["load_after"] = _load()
    _print(out, args.json)
    return 0


def _print(out: dict[str, Any], as_json: bool) -> None:
    """Per operation and network: p50 / p99 of each round (ms), and the median of the round p50s."""
    summary: dict[str, dict[str, Any]] = {}
    for name, rounds in out.pop("rounds_rows").items():
        for rows in rounds:
            for row in rows:
                if "p50_ms" in row:
                    e = summary.setdefault(row["op"], {}).setdefault(name, {"p50_ms": [], "p99_ms": [], "n": 0})
                    e["p50_ms"].append(round(row["p50_ms"], 1))
                    e["p99_ms"].append(round(row["p99_ms"], 1))
                    e["n"] += row["n"]
    out["summary"] = summary
    if as_json:
        print(json.dumps(out, indent=2))
        return
    print(f"bring-up: {out['bringup_s']}; load before {out['load_before']}, after {out['load_after']}; "
          f"{out['rounds']} alternating rounds of {out['ticks_per_round']} ticks at 5 Hz")
    for op, per in summary.items():
        for name, e in per.items():
            print(f"  {op:<26} {name:<12} p50 {statistics.median(e['p50_ms']):7.1f} ms  "
                  f"(rounds p50 {e['p50_ms']}, p99 {e['p99_ms']}, n={e['n']})")


if __name__ == "__main__":
    sys.exit(main())
