"""Profile of the role-allocation heuristic (tiers-triangles) on the `bench roles` swarm layouts.

    .venv/bin/python benchmarks/heuristic_profile.py [--ns 50,100,200,500] [--runs 21]
                                                     [--against-rev GIT_REV]

Per n (layout ``swarm_positions(n, seed=n)``, k = 8, nodes 0 and 1 always active) it
prints one JSON object with:

* ``cold_us`` / ``warm_us``: median process CPU time of ``heuristic_solve`` cold and warm
  (from the set found on positions perturbed by 5 cm, as in ``bench roles``), the cost and
  the number of local-search iterations;
* work counts of one cold solve (deterministic, independent of the machine): scans,
  grid points evaluated exactly, incoming nodes (columns) evaluated exactly, and how many
  centroid-to-listener distances that is against an unscreened scan of every swap;
* ``scan_screened_us`` vs ``scan_exact_us``: the local search from the same start with the
  screened scans and with every swap evaluated exactly (the grid disabled), measured in the
  same run, and their ratio;
* with ``--against-rev``: the cold heuristic of that git revision of
  ``src/uwbledger/roles/heuristic.py`` (loaded from git into a private module), its cost and
  median, and the speed ratio;
* with ``--against-rev`` and ``--quality S``: instead, cold costs of both on S more layouts
  per n (``swarm_positions(n, seed=n + i)``, i = 1..S): how often each is better, the mean
  and worst relative cost difference.

Figures depend on the machine and its load; run `uptime` alongside.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np

from uwbledger.roles import heuristic as H
from uwbledger.roles import _screen as S
from uwbledger.roles.swarm import SWARM_ALWAYS_ACTIVE, swarm_positions

ROOT = Path(__file__).resolve().parents[1]
K = 8


def cpu_median_us(fn: Callable[[], Any], runs: int) -> tuple[float, Any]:
    out = fn()  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.process_time_ns()
        out = fn()
        times.append((time.process_time_ns() - t0) / 1000.0)
    return statistics.median(times), out


def work_counts(pos: np.ndarray) -> dict[str, int]:
    """Counts of one cold solve, by wrapping the heuristic's internals (restored afterwards)."""
    counts = {"scans": 0, "exact_columns": 0, "exact_distances": 0, "grid_points": 0,
              "unscreened_distances": 0}
    orig_best, orig_pruned, orig_ensure = H._tri_best_swap, H._pruned_min, S.TangentGrid._ensure

    def best_swap(p2, active, free_act, passive, cand, *args):
        counts["scans"] += 1
        counts["unscreened_distances"] += len(cand) * len(passive) * (len(active) * (len(active) - 1) // 2)
        return orig_best(p2, active, free_act, passive, cand, *args)

    def pruned(lb, exact, limit, margin):
        def counted(J):
            counts["exact_columns"] += len(J)
            return exact(J)
        return orig_pruned(lb, counted, limit, margin)

    def ensure(self, miss):
        before = self.evaluated
        orig_ensure(self, miss)
        counts["grid_points"] += self.evaluated - before
        counts["exact_distances"] += (self.evaluated - before) * self.p2.shape[0]

    H._tri_best_swap, H._pruned_min, S.TangentGrid._ensure = best_swap, pruned, ensure
    try:
        H.heuristic_solve(pos, K, SWARM_ALWAYS_ACTIVE, "tiers-triangles")
    finally:
        H._tri_best_swap, H._pruned_min, S.TangentGrid._ensure = orig_best, orig_pruned, orig_ensure
    n = pos.shape[0]
    counts["exact_distances"] += counts["exact_columns"] * (K * (K - 1) // 2) * (n - K)
    return counts


def module_at_rev(rev: str) -> ModuleType:
    """``uwbledger.roles.heuristic`` as of git revision ``rev``, as a private module of the package."""
    src = subprocess.run(["git", "show", f"{rev}:src/uwbledger/roles/heuristic.py"], cwd=ROOT,
                         check=True, capture_output=True, text=True).stdout
    name = "uwbledger.roles._heuristic_at_rev"
    spec = importlib.util.spec_from_loader(name, loader=None)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "uwbledger.roles"
    sys.modules[name] = mod
    exec(compile(src, f"{rev}:heuristic.py", "exec"), mod.__dict__)
    return mod


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ns", default="50,100,200,500")
    ap.add_argument("--runs", type=int, default=21)
    ap.add_argument("--against-rev", default=None, help="git revision of heuristic.py to compare with")
    ap.add_argument("--quality", type=int, default=0, help="compare costs on this many seeds per n")
    args = ap.parse_args()
    old = module_at_rev(args.against_rev) if args.against_rev else None
    if args.quality:
        if old is None:
            ap.error("--quality needs --against-rev")
        for n in (int(x) for x in args.ns.split(",")):
            rel = []
            for i in range(1, args.quality + 1):
                pos = swarm_positions(n, seed=n + i)
                new_cost = H.heuristic_solve(pos, K, SWARM_ALWAYS_ACTIVE, "tiers-triangles")[1]
                old_cost = old.heuristic_solve(pos, K, SWARM_ALWAYS_ACTIVE, "tiers-triangles")[1]
                rel.append((new_cost - old_cost) / old_cost)
            r = np.asarray(rel)
            print(json.dumps(dict(n=n, k=K, layouts=len(r), rev=args.against_rev,
                                  new_better=int((r < -1e-9).sum()), rev_better=int((r > 1e-9).sum()),
                                  equal=int((abs(r) <= 1e-9).sum()), mean_rel_diff=float(r.mean()),
                                  worst_rel_diff=float(r.max()), best_rel_diff=float(r.min()))), flush=True)
        return 0
    rows = []
    for n in (int(x) for x in args.ns.split(",")):
        pos = swarm_positions(n, seed=n)
        aa = SWARM_ALWAYS_ACTIVE
        runs = args.runs if n < 500 else max(5, args.runs // 2)
        cold_us, (active, cost, iters) = cpu_median_us(lambda: H.heuristic_solve(pos, K, aa, "tiers-triangles"), runs)
        prev = H.heuristic_solve(pos + np.random.default_rng(n).normal(0.0, 0.05, pos.shape), K, aa,
                                 "tiers-triangles")[0]
        warm_us, (_, warm_cost, warm_iters) = cpu_median_us(
            lambda: H.heuristic_solve(pos, K, aa, "tiers-triangles", warm_start=prev), runs)
        row: dict[str, Any] = dict(n=n, k=K, cold_us=round(cold_us, 1), cost=round(cost, 3), iterations=iters,
                                   warm_us=round(warm_us, 1), warm_cost=round(warm_cost, 3),
                                   warm_iterations=warm_iters, active=list(active))
        row.update(work_counts(pos))
        # the local search alone from one start, screened vs every swap exact (same run)
        p2 = pos - pos.mean(axis=0)
        start = (H._initial_cluster(p2, K, aa, S.TangentGrid(p2)) if n > H.TWO_STARTS_MAX_N
                 else H._initial(p2, K, aa))
        scr_us, scr = cpu_median_us(lambda: H.local_search(pos, K, aa, "tiers-triangles", start=start), runs)
        saved = H.GRID_MIN_DISTANCES
        H.GRID_MIN_DISTANCES = 1 << 62
        try:
            ex_us, ex = cpu_median_us(lambda: H.local_search(pos, K, aa, "tiers-triangles", start=start),
                                      max(3, runs // 4))
        finally:
            H.GRID_MIN_DISTANCES = saved
        assert scr[0] == ex[0], "screened and exact scans must reach the same set"
        row.update(scan_screened_us=round(scr_us, 1), scan_exact_us=round(ex_us, 1),
                   scan_speedup=round(ex_us / scr_us, 2))
        if old is not None:
            old_us, old_out = cpu_median_us(lambda: old.heuristic_solve(pos, K, aa, "tiers-triangles"),
                                            max(3, runs // 3))
            row.update(rev=args.against_rev, rev_cold_us=round(old_us, 1), rev_cost=round(old_out[1], 3),
                       rev_active=list(old_out[0]), speedup_vs_rev=round(old_us / cold_us, 2))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
