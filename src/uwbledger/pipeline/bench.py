"""``uwbledger bench pipeline``: speed of ``uwbledger run`` with and without the ledger.

Runs the same scenario (default: the paper's, 120 s simulated) twice in this
process -- in-process only (``--ledger none``, the baseline) and on the
embedded ledger -- and prints wall and CPU time, the factor faster than real
time, milliseconds per tick, the ledger's share, and the ledger call
latencies. The two runs must produce identical roles (checked).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated seconds per run (default 120)")
    parser.add_argument("--variants", default="improved,paper")
    parser.add_argument("--ledgers", default="none,embedded", help="comma-separated, first is the baseline")


def main(args: argparse.Namespace) -> int:
    from uwbledger.pipeline.run import run_experiment
    from uwbledger.scenario import load_scenario

    sc = load_scenario(args.scenario)
    variants = tuple(v for v in args.variants.split(",") if v)
    ledgers = [x for x in args.ledgers.split(",") if x]
    rows = []
    roles = {}
    with tempfile.TemporaryDirectory(prefix="uwbledger-bench-") as tmp:
        for led in ledgers:
            out = Path(tmp) / led
            w0, c0 = time.perf_counter(), time.process_time()
            res = run_experiment(sc, out, ledger=led, duration_s=args.duration, variants=variants)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            s = res.summary
            roles[led] = (out / "roles.csv").read_bytes()
            ledger_ms = sum(v["mean"] for k, v in s["latency_ms"].items() if k.startswith("ledger:") and v["n"])
            rows.append((led, s["ticks"], s["simulated_s"], wall, cpu, ledger_ms, s["latency_ms"]))
    base = rows[0]
    print(f"scenario {sc.name}, {base[1]} ticks ({base[2]:g} s simulated), chains {','.join(variants)}")
    print(f"{'ledger':10s} {'wall s':>8s} {'cpu s':>8s} {'x real':>7s} {'ms/tick':>8s} {'ledger ms/tick':>15s} {'vs base':>8s}")
    for led, ticks, sim_s, wall, cpu, lms, _ in rows:
        print(f"{led:10s} {wall:8.2f} {cpu:8.2f} {sim_s / wall:7.1f} {1e3 * wall / ticks:8.2f} {lms:15.2f} "
              f"{wall / base[3]:7.2f}x")
    for led, *_, lat in rows:
        for k, v in lat.items():
            if k.startswith("ledger:") and v["n"]:
                print(f"  {led}: {k}: p50 {v['p50']:.3f} ms, p99 {v['p99']:.3f} ms")
    same = len(set(roles.values())) == 1
    print(f"roles.csv identical across ledgers: {same}")
    print(json.dumps({"rows": [{"ledger": r[0], "wall_s": round(r[3], 3), "cpu_s": round(r[4], 3),
                                "x_real_time": round(r[2] / r[3], 2)} for r in rows]}))
    return 0 if same else 1
