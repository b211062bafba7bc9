"""``uwbledger bench pipeline``: speed of ``uwbledger run`` with and without the ledger.

Runs the same scenario (default: the paper's, 120 s simulated) twice in this
process -- in-process only (``--ledger none``, the baseline) and on the
embedded ledger -- each with the secondary chains in line (``--workers 0``) and
in a child process (``1``), and prints wall and CPU time (this process, and
with the reaped child processes), the factor faster than real time,
milliseconds per tick, the ledger's share, the ledger call latencies, and the
main thread's CPU per tick by stage (measurement simulation, UWB chains,
reference, ledger calls, the rest of the loop). All
runs must produce identical roles (checked). The first row is the baseline.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated seconds per run (default 120)")
    parser.add_argument("--variants", default="improved,paper")
    parser.add_argument("--ledgers", default="none,embedded", help="comma-separated, first is the baseline")
    parser.add_argument("--workers", default="0,1",
                        help="comma-separated child processes for the secondary chains (0 = in line), per ledger")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main(args: argparse.Namespace) -> int:
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    sc = load_scenario(args.scenario)
    variants = tuple(v for v in args.variants.split(",") if v)
    ledgers = [x for x in args.ledgers.split(",") if x]
    try:
        workers = [int(w) for w in args.workers.split(",") if w]
    except ValueError:
        print(f"--workers: comma-separated non-negative integers, got {args.workers!r}")
        return 2
    if not workers or min(workers) < 0:
        print(f"--workers: comma-separated non-negative integers, got {args.workers!r}")
        return 2
    rows = []
    roles = {}
    stages: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="uwbledger-bench-") as tmp:
        for led in ledgers:
            for w in workers:
                label = f"{led}/w{w}"
                out = Path(tmp) / f"{led}-w{w}"
                w0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu_s()
                res = run_experiment(sc, out, ledger=led, duration_s=args.duration, variants=variants, workers=w)
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                cpu_all = cpu + _children_cpu_s() - k0
                s = res.summary
                roles[label] = (out / "roles.csv").read_bytes()
                ledger_ms = sum(v["mean"] for k, v in s["latency_ms"].items() if k.startswith("ledger:") and v["n"])
                rows.append((label, s["ticks"], s["simulated_s"], wall, cpu, cpu_all, ledger_ms, s["latency_ms"]))
                stages[label] = s["main_process_cpu"]
    base = rows[0]
    print(f"scenario {sc.name}, {base[1]} ticks ({base[2]:g} s simulated), chains {','.join(variants)}; "
          f"ledger/wN = N secondary chains in child processes")
    print(f"{'run':14s} {'wall s':>8s} {'cpu s':>8s} {'+child':>8s} {'x real':>7s} {'ms/tick':>8s} "
          f"{'ledger ms/tick':>15s} {'vs base':>8s}")
    for led, ticks, sim_s, wall, cpu, cpu_all, lms, _ in rows:
        print(f"{led:14s} {wall:8.2f} {cpu:8.2f} {cpu_all:8.2f} {sim_s / wall:7.1f} {1e3 * wall / ticks:8.2f} "
              f"{lms:15.2f} {wall / base[3]:7.2f}x")
    for led, *_, lat in rows:
        for k, v in lat.items():
            if k.startswith("ledger:") and v["n"]:
                print(f"  {led}: {k}: p50 {v['p50']:.3f} ms, p99 {v['p99']:.3f} ms")
    print("main-thread CPU per tick by stage, ms (child processes excluded):")
    names = list(next(iter(stages.values()))["per_tick_ms"])
    print(f"  {'run':14s} " + " ".join(f"{k[:22]:>22s}" for k in names) + f" {'non-ledger total':>17s}")
    for label, st in stages.items():
        print(f"  {label:14s} " + " ".join(f"{st['per_tick_ms'][k]:22.3f}" for k in names)
              + f" {st['non_ledger_per_tick_ms']:17.3f}")
    same = len(set(roles.values())) == 1
    print(f"roles.csv identical across runs: {same}")
    print(json.dumps({"rows": [{"run": r[0], "wall_s": round(r[3], 3), "cpu_s": round(r[4], 3),
                                "cpu_with_children_s": round(r[5], 3), "x_real_time": round(r[2] / r[3], 2),
                                "main_process_cpu": stages[r[0]]}
                               for r in rows]}))
    return 0 if same else 1
