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
import os
import resource
import sys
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
    parser.add_argument("--json", action="store_true",
                        help="scale rows as JSON: one default run (embedded ledger) per team size of --sizes and per "
                             "allocation cost (the scenario's, then the paper's tiers-triangles), per-stage CPU per "
                             "tick, tick p50/p99, real-time factor, listeners outside the hull, relative RMSE")
    parser.add_argument("--sizes", default=None, metavar="N,N,...",
                        help="team sizes of the scale rows (8 = the paper scenario, else swarm-N; default "
                             "8,50,200,500); implies the scale rows")
    parser.add_argument("--scale-duration", type=float, default=10.0, metavar="S",
                        help="simulated seconds per scale row (default 10)")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


SCALE_SIZES = (8, 50, 200, 500)
PAPER_COST = "tiers-triangles"


def _scale_row(sc, cost: str, duration_s: float, tmp: Path) -> dict:
    """One default run (embedded ledger, improved + paper chains, secondary in a child) of ``sc`` with ``cost``."""
    import dataclasses
    import os

    from uwbledger.evaluation import relative_errors
    from uwbledger.session.simulated import run_experiment

    scen = sc if cost == sc.cost else dataclasses.replace(sc, cost=cost)
    out = tmp / f"{sc.name}-{cost}"
    load0 = os.getloadavg()[0]
    w0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu_s()
    res = run_experiment(scen, out, ledger="embedded", duration_s=duration_s)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    s = res.summary
    ch = res.run.chains[0]
    rel = relative_errors(ch.est, res.run.truth, res.run.node_ids, roles=ch.used)  # every published position
    tt = s["tick_time"]
    return {"n": sc.n, "scenario": sc.name, "cost": cost, "scenario_default_cost": cost == sc.cost,
            "ticks": s["ticks"], "simulated_s": s["simulated_s"],
            "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
            "cpu_with_children_s": round(cpu + _children_cpu_s() - k0, 3),
            "x_real_time": round(s["simulated_s"] / wall, 3),
            # the loop alone (ticks only: no set-up, no output files), by wall clock and by the main
            # thread's CPU time (what it would be with a core to itself; the secondary chain has the other)
            "x_real_time_loop": round(s["simulated_s"] / max(tt["wall_total_s"], 1e-9), 3),
            "x_real_time_loop_cpu": round(s["simulated_s"] / max(tt["cpu_total_s"], 1e-9), 3),
            "secondary_chains_wait_s": s.get("secondary_chains_wait_s"),
            "main_thread_cpu_per_tick_ms": s["main_process_cpu"]["per_tick_ms"],
            "setup_cpu_s": s["main_process_cpu"]["setup_s"],
            "tick_wall_p50_ms": tt["wall_p50_ms"], "tick_wall_p99_ms": tt["wall_p99_ms"],
            "tick_cpu_p50_ms": tt["cpu_p50_ms"], "tick_cpu_p99_ms": tt["cpu_p99_ms"],
            "ticks_over_period": tt["over_period"],
            "passive_outside_hull": s["passive_outside_hull"], "rmse_passive_m": s["rmse_passive_m"],
            "relative_rmse_passive_m": _round(rel.per_role.get("passive")),
            "relative_rmse_active_m": _round(rel.per_role.get("active")),
            "load_avg_1min_start": round(load0, 2), "load_avg_1min_end": round(os.getloadavg()[0], 2)}


def _round(v: float | None) -> float | None:
    return None if v is None or v != v else round(float(v), 5)  # NaN (no samples): None


def scale_main(args: argparse.Namespace) -> int:
    """The scale rows (``--json`` / ``--sizes``): every size with the scenario's cost and the paper's."""
    from uwbledger.scenario import ScenarioError, load_scenario

    try:
        sizes = [int(x) for x in (args.sizes or ",".join(map(str, SCALE_SIZES))).split(",") if x]
        scen = [load_scenario("paper" if n == 8 else f"swarm-{n}") for n in sizes]
    except (ValueError, ScenarioError) as exc:
        print(f"uwbledger bench pipeline: --sizes: {exc}", file=sys.stderr)
        return 2
    if not (args.scale_duration > 0):
        print(f"uwbledger bench pipeline: --scale-duration must be positive, got {args.scale_duration}",
              file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory(prefix="uwbledger-bench-") as tmp:
        for sc in scen:
            for cost in dict.fromkeys([sc.cost, PAPER_COST]):
                rows.append(_scale_row(sc, cost, args.scale_duration, Path(tmp)))
                if not args.json:
                    r = rows[-1]
                    print(f"n={r['n']} cost={r['cost']} x_real_time={r['x_real_time']} tick p50/p99 "
                          f"{r['tick_wall_p50_ms']}/{r['tick_wall_p99_ms']} ms wall, {r['tick_cpu_p50_ms']}/"
                          f"{r['tick_cpu_p99_ms']} ms CPU, over 200 ms {r['ticks_over_period']}, outside hull "
                          f"{100 * r['passive_outside_hull']:.2f} %, relative RMSE passive "
                          f"{r['relative_rmse_passive_m']} m, load {r['load_avg_1min_start']}", flush=True)
    if args.json:
        json.dump({"what": "uwbledger run (embedded ledger, default chains) per team size and allocation cost; "
                           "CPU: main thread unless named; load: 1-minute load average of the machine",
                   "cpus": os.cpu_count(), "rows": rows}, sys.stdout, indent=1)
        print()
    return 0


def main(args: argparse.Namespace) -> int:
    if args.json or args.sizes:
        return scale_main(args)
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
