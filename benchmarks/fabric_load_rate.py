"""Acknowledged record + allocate ticks per second at 5 Hz offered: the pipelined load against
the sequential tick, same network, same run.

Brings up a network -- the one-machine ``fabric up`` network (six organisations, one orderer), or
with ``--multihost`` the consortium of six organisations and three etcdraft orderers on network
namespaces -- and runs :class:`uwbledger.bench.fabric_load.LoadGenerator` in alternating rounds:
``sequential`` (records, wait for their commits, then a synchronous allocation of the same tick)
and ``pipelined`` (the records of tick t with the allocation of tick t-1, one block round trip
per tick). Prints, per mode, the ticks offered, sent and acknowledged per second (a tick counts
when its allocation and every organisation's record were acknowledged), the latency p50 and the
failures by type, with the load average (``/proc/loadavg``) before and after.

    .venv/bin/python benchmarks/fabric_load_rate.py [--seconds 20] [--rounds 2] [--multihost] [--json]

Needs the Fabric install (and root for ``--multihost``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

MODES = ("sequential", "pipelined")


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


@contextlib.contextmanager
def _network(tmp: Path, multihost_net: bool) -> Iterator[Path]:
    """A running network's client view (state directory), taken down at the end."""
    from uwbledger.ledger.fabric import multihost
    from uwbledger.ledger.fabric import network as fabnet

    if not multihost_net:
        fabnet.up(tmp / "one", port_base=fabnet.free_port_base([25000, 26000, 27000]))
        try:
            yield tmp / "one"
        finally:
            fabnet.down(tmp / "one", wipe=False)
        return
    net, c = multihost.hostnet_consortium(6, 3, prefix=f"uwl{os.getpid() % 10000}")
    with net:
        try:
            yield multihost.up_consortium(tmp / "multi", c, net=net).view
        finally:
            multihost.down_consortium(tmp / "multi")


def _round(session: Any, scenario: Any, mode: str, seconds: float, first_tick: int) -> tuple[dict[str, Any], int]:
    from uwbledger.bench.fabric_load import LoadGenerator

    gen = LoadGenerator(session, scenario, first_tick=first_tick, pipelined=mode == "pipelined").start()
    time.sleep(seconds)
    gen.mark("end")
    report = gen.stop()
    row = {**report.rate_before("end"), "failures": report.errors_by_type()}
    lat = report.latencies(before=report.marks["end"])
    row["latency_p50_s"] = round(float(statistics.median(lat)), 3) if lat.size else None
    return row, gen.next_tick + 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of load per round (default 20)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds per mode (default 2)")
    ap.add_argument("--multihost", action="store_true", help="the consortium on network namespaces")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from uwbledger.bench.fabric_load import load_scenario
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.install import install

    install()
    tmp = Path(tempfile.mkdtemp(prefix="uwbledger-load-rate-"))
    out: dict[str, Any] = {"network": "multi-host" if args.multihost else "one-machine", "load_before": _load(),
                           "utc_start": time.strftime("%H:%M:%S", time.gmtime()), "seconds": args.seconds}
    rows: dict[str, list[dict[str, Any]]] = {m: [] for m in MODES}
    with _network(tmp, args.multihost) as view:
        scenario = load_scenario([f"Org{i}" for i in range(1, 7)])
        with open_fabric_ledger(view, scenario) as session:
            tick = 0
            for _ in range(args.rounds):
                for mode in MODES:
                    row, tick = _round(session, scenario, mode, args.seconds, tick)
                    rows[mode].append(row)
    out.update(rows=rows, load_after=_load(), utc_end=time.strftime("%H:%M:%S", time.gmtime()))
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['network']}, {args.rounds} alternating rounds of {args.seconds:g} s at 5 Hz offered, "
          f"{out['utc_start']}-{out['utc_end']} UTC, load {out['load_before']} -> {out['load_after']}")
    for mode, rs in rows.items():
        print(f"  {mode:<10} acknowledged ticks/s {[r['acked_hz'] for r in rs]}  sent {[r['sent_hz'] for r in rs]}  "
              f"latency p50 s {[r['latency_p50_s'] for r in rs]}  failures {[r['failures'] for r in rs]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
