#!/usr/bin/env python
"""Bring-up time of the one-machine network two ways, side by side in one run.

Usage (from the project root)::

    .venv/bin/python benchmarks/fabric_bringup.py [--rounds 1] [--orderers 1 3]

Alternating, each round from empty folders and taken down after:

* ``fabric up`` (``network.up``): six organisations' material in one folder, one orderer,
  three chaincode servers shared by every peer;
* the per-member steps on 127.0.0.1 (``multihost.up_consortium`` over ``local_consortium``):
  each organisation its own folder, CA, peer and three chaincode servers; each orderer node its
  own folder and CA; ``--orderers`` etcdraft nodes (each count is one variant).

Printed per variant: wall seconds from empty folder to "up" (each path's own end point:
``fabric up`` waits until every peer lists the chaincodes committed, the member steps also until
every organisation's gateway can plan endorsements by discovery), the processes running and
their resident memory, and the load average before and after. Figures depend on what else the
machine runs.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from uwbledger.ledger.fabric import multihost
from uwbledger.ledger.fabric import network as net
from uwbledger.ledger.fabric.consortium import local_consortium
from uwbledger.ledger.fabric.processes import read_specs, running_pid


def _rss_mib(folders: list[Path]) -> tuple[int, float]:
    """(processes running, their resident memory in MiB) over the folders' ``processes.json``."""
    n, rss = 0, 0.0
    for f in folders:
        for name, spec in read_specs(f).items():
            pid = running_pid(f, name, spec)
            if pid is not None:
                n += 1
                rss += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    return n, rss


def _one_machine(d: Path) -> tuple[float, int, float]:
    base = net.free_port_base(range(30000, 20000, -1000))
    t0 = time.monotonic()
    try:
        net.up(d, port_base=base)
        seconds = time.monotonic() - t0
        return (seconds, *_rss_mib([d]))
    finally:
        net.down(d, wipe=False)


def _members(d: Path, n_orderers: int) -> tuple[float, int, float]:
    base = net.free_port_base(range(30000, 20000, -1000))
    c = local_consortium(n_orgs=6, n_orderers=n_orderers, port_base=base)
    try:
        cn = multihost.up_consortium(d, c)
        return (cn.seconds, *_rss_mib(list(cn.members.values())))
    finally:
        multihost.down_consortium(d)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--orderers", type=int, nargs="+", default=[1, 3])
    args = ap.parse_args()
    variants = [("fabric up (one folder, 1 orderer, 3 shared chaincode servers)", lambda d: _one_machine(d))]
    variants += [(f"member steps on 127.0.0.1 ({k} orderer{'s' if k > 1 else ''}, 18 chaincode servers)",
                  lambda d, k=k: _members(d, k)) for k in args.orderers]
    results: dict[str, list[tuple[float, int, float, tuple[float, float]]]] = {name: [] for name, _ in variants}
    with tempfile.TemporaryDirectory(prefix="uwb-bringup-") as tmp:
        for r in range(args.rounds):
            for k, (name, fn) in enumerate(variants):
                load0 = os.getloadavg()[0]
                seconds, procs, rss = fn(Path(tmp) / f"r{r}v{k}")
                results[name].append((seconds, procs, rss, (load0, os.getloadavg()[0])))
                print(f"round {r + 1}: {name}: {seconds:.1f} s, {procs} processes, {rss:.0f} MiB resident, "
                      f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}", file=sys.stderr)
    print(f"{os.cpu_count()} cores")
    for name, rows in results.items():
        print(f"{name}: " + ", ".join(f"{s:.1f} s ({p} proc, {m:.0f} MiB, load {a:.1f}->{b:.1f})"
                                      for s, p, m, (a, b) in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
