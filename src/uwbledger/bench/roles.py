"""``uwbledger bench roles [--json] [--quick] [--scaling]``: role allocation latency and quality.

Rows (one JSON object each): ``{"n", "k", "impl", "median_us", "cost", "gap", ...}``.

* Baseline rows, n = 6 and 8, k = 4, no always-active nodes (the released code's
  setting), on the paper's start layout: ``impl = "baseline"`` (the straight port
  of the released loop) and ``impl = "exhaustive"`` (vectorised), measured in
  the same run; ``speedup`` = baseline median / exhaustive median.
* Scale rows, n in {8, 16, 24, 50, 100, 200, 500}: k by the paper's formula
  k = floor(f_UWB,max / f_LOC,min) with f_UWB,max = 200 Hz and f_LOC,min =
  25 Hz (k = 8); n = 8 uses the paper's own rates (200 / 50 Hz, k = 4).
  Layout: :func:`uwbledger.roles.swarm.swarm_positions` (n = 8: the paper's),
  nodes 0 and 1 always active. Solvers: exhaustive and branch and bound where
  they are practical, the heuristic and auto everywhere, and for n >= 50
  ``heuristic-warm`` (warm start from the previous tick's set, as in the 5 Hz
  loop, found on positions perturbed by 5 cm). ``gap`` is the relative cost
  gap to the exact optimum (``gap_to = "optimum"``) where exhaustive or branch
  and bound ran or, failing those, the exact enumeration of
  :func:`uwbledger.bench.roles_bounds.triangles_exact_enumeration` is feasible (at most
  ``--enumerate-max-sets`` sets, default ``ENUM_MAX_SETS``, and ``ENUM_MAX_FREE``
  free nodes: n = 50 by default; run once, its CPU time in a row
  ``impl = "exact-enumeration"``); otherwise to the
  largest proven lower bound of :func:`uwbledger.bench.roles_bounds.triangles_lower_bounds`
  (``gap_to = "lower-bound"``, an upper bound on the true gap; the row also gives
  ``lower_bound``, which bound it was (``lower_bound_kind``) and the CPU seconds
  spent on the bounds (``lower_bound_cpu_s``)).
* ``--scaling``: localization rate vs n with role allocation vs all nodes
  active (:mod:`uwbledger.roles.scaling`), with the auto allocator's latency.

Timing: around each call both the process CPU time (``time.process_time_ns``,
all threads of the process) and the wall clock (``time.perf_counter_ns``);
medians over the runs, after one warm-up call (which fills the caches).
``median_us`` is the CPU-time median: on a shared machine the wall clock also
counts the time the process waits for a core (``wall_median_us`` is printed
too). Figures depend on the machine and its load; they are printed, never
asserted by tests.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from typing import Any, Callable

import numpy as np

from uwbledger.bench.roles_bounds import (ENUM_MAX_FREE, ENUM_MAX_SETS, triangles_exact_enumeration,
                                          triangles_lower_bounds)
from uwbledger.roles.api import allocate, clear_memo
from uwbledger.roles.baseline import baseline_allocate
from uwbledger.roles.exhaustive import n_candidate_sets
from uwbledger.roles.swarm import SWARM_ALWAYS_ACTIVE, SWARM_F_LOC_MIN_HZ, SWARM_F_UWB_MAX_HZ, swarm_positions

PAPER_F_UWB_MAX_HZ = 200.0
PAPER_F_LOC_MIN_HZ = 50.0
SCALE_NS = (8, 16, 24, 50, 100, 200, 500)
#: s-intervals of the spread bound in the proof rows (twice the default: ~2x the CPU, a bound
#: ~0.05 % higher at n = 200)
BENCH_SPREAD_INTERVALS = 128


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON list instead of a table")
    parser.add_argument("--quick", action="store_true", help="few repetitions and n <= 16 only (for tests)")
    parser.add_argument("--scaling", action="store_true",
                        help="print localization rate vs n (role allocation vs all active) and allocation latency")
    parser.add_argument("--max-n", type=int, default=max(SCALE_NS), help="largest n of the scale rows")
    parser.add_argument("--enumerate-max-sets", type=lambda v: int(float(v)), default=ENUM_MAX_SETS,
                        help="prove the optimum by exact enumeration where it has at most this many sets "
                             f"(default {ENUM_MAX_SETS:.0e}: n = 50; 2e9 adds n = 100, ~15 min CPU)")


def paper_layout(n: int) -> np.ndarray:
    """(n, 2) start positions of the paper scenario (first n nodes), metres."""
    from uwbledger.scenario import load_scenario

    sc = load_scenario("paper")
    pos = np.array([(nd.position if nd.fixed else nd.start)[:2] for nd in sc.nodes], dtype=float)
    return pos[:n]


def _time(fn: Callable[[], Any], runs: int, budget_s: float) -> tuple[float, int, Any]:
    """Median CPU microseconds over up to ``runs`` calls (at least 1, stop after ``budget_s`` CPU s).

    The wall-clock median of the same calls is left in ``_time.last_wall_us``.
    """
    clear_memo()
    out = fn()  # warm-up
    cpu, wall = [], []
    used = 0.0
    for _ in range(runs):
        clear_memo()  # every timed call searches (a repeated input would be a memo look-up)
        c0 = time.process_time_ns()
        w0 = time.perf_counter_ns()
        out = fn()
        w1 = time.perf_counter_ns()
        c1 = time.process_time_ns()
        cpu.append((c1 - c0) / 1000.0)
        wall.append((w1 - w0) / 1000.0)
        used += (c1 - c0) / 1e9
        if used > budget_s:
            break
    _time.last_wall_us = statistics.median(wall)  # type: ignore[attr-defined]
    return statistics.median(cpu), len(cpu), out


def paper_rows(quick: bool) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for n in (6, 8):
        pos = paper_layout(n)
        k = 4
        b_med, b_runs, b_out = _time(lambda: baseline_allocate(pos, k), 5 if quick else 200, 10.0)
        b_wall = _time.last_wall_us  # type: ignore[attr-defined]
        v_med, v_runs, v_out = _time(lambda: allocate(pos, k), 50 if quick else 20000, 10.0)
        v_wall = _time.last_wall_us  # type: ignore[attr-defined]
        assert tuple(b_out[0]) == v_out.active, "baseline and exhaustive disagree"  # same set, same input
        rows.append(dict(n=n, k=k, impl="baseline", median_us=round(b_med, 2), cost=b_out[2], gap=0.0,
                         gap_to="optimum", wall_median_us=round(b_wall, 2), runs=b_runs,
                         setting="paper layout, no always-active nodes"))
        rows.append(dict(n=n, k=k, impl="exhaustive", median_us=round(v_med, 2), cost=v_out.cost, gap=0.0,
                         gap_to="optimum", wall_median_us=round(v_wall, 2), runs=v_runs,
                         speedup=round(b_med / v_med, 1), setting="paper layout, no always-active nodes"))
    return rows


def scale_rows(quick: bool, max_n: int, cost: str = "tiers-triangles",
               enumerate_max_sets: int | None = None, only: tuple[int, ...] | None = None) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    ns = [n for n in SCALE_NS if n <= (16 if quick else max_n) and (only is None or n in only)]
    for n in ns:
        if n == 8:
            pos, f_loc = paper_layout(8), PAPER_F_LOC_MIN_HZ
        else:
            pos, f_loc = swarm_positions(n, seed=n), SWARM_F_LOC_MIN_HZ
        f_uwb = SWARM_F_UWB_MAX_HZ
        k = int(math.floor(f_uwb / f_loc))
        aa = SWARM_ALWAYS_ACTIVE
        terms = n_candidate_sets(n, k, len(aa)) * math.comb(k, 3) * (n - k)
        impls = []
        if terms <= 10_000_000:
            impls.append("exhaustive")
        if n <= 24:
            impls.append("branch-and-bound")
        impls += ["heuristic", "auto"]
        results = {}
        for impl in impls:
            slow = impl in ("branch-and-bound",) or (impl == "exhaustive" and terms > 1_000_000)
            runs = 1 if slow else (3 if quick else 50)
            med, nruns, out = _time(lambda: allocate(pos, k, cost=cost, always_active=aa, solver=impl), runs,
                                    2.0 if quick else 5.0)
            results[impl] = (med, nruns, out, _time.last_wall_us)  # type: ignore[attr-defined]
        if n >= 50:
            # steady state of the 5 Hz loop: warm start from the previous tick's set, found on
            # positions 5 cm (1 sigma) away
            prev_pos = pos + np.random.default_rng(n).normal(0.0, 0.05, pos.shape)
            prev = allocate(prev_pos, k, cost=cost, always_active=aa, solver="heuristic").active
            med, nruns, out = _time(lambda: allocate(pos, k, cost=cost, always_active=aa, solver="heuristic",
                                                     previous=prev), 3 if quick else 50, 2.0 if quick else 5.0)
            results["heuristic-warm"] = (med, nruns, out, _time.last_wall_us)  # type: ignore[attr-defined]
        exact = [out.cost for (_, _, out, _) in results.values() if out.optimal]
        extra: dict[str, Any] = {}
        enum_row = None
        if not exact and cost == "tiers-triangles" and n - len(aa) <= ENUM_MAX_FREE \
                and n_candidate_sets(n, k, len(aa)) <= (ENUM_MAX_SETS if enumerate_max_sets is None
                                                        else enumerate_max_sets):
            # proof row: the exact optimum by enumeration (once, seconds to a minute; not a solver)
            c0, w0 = time.process_time(), time.perf_counter()
            e_act, e_cost = triangles_exact_enumeration(pos, k, aa, max_sets=n_candidate_sets(n, k, len(aa)))
            e_cpu, e_wall = time.process_time() - c0, time.perf_counter() - w0
            exact = [e_cost]
            enum_row = dict(n=n, k=k, impl="exact-enumeration", median_us=round(e_cpu * 1e6, 1), cost=e_cost,
                            gap=0.0, gap_to="optimum", wall_median_us=round(e_wall * 1e6, 1),
                            solver_used=None, optimal=True, runs=1, f_uwb_max_hz=f_uwb, f_loc_min_hz=f_loc,
                            cost_fn=cost, active=list(e_act))
        if exact:
            ref, ref_kind = min(exact), "optimum"
        elif cost == "tiers-triangles":
            c0 = time.process_time()
            bounds = triangles_lower_bounds(pos, k, aa, spread_intervals=BENCH_SPREAD_INTERVALS)
            kind = max(bounds, key=lambda name: bounds[name])
            ref, ref_kind = bounds[kind], "lower-bound"
            extra = dict(lower_bound=round(ref, 3), lower_bound_kind=kind,
                         lower_bound_cpu_s=round(time.process_time() - c0, 2))
        else:
            ref, ref_kind = None, None
        for impl, (med, nruns, out, wall) in results.items():
            gap = None if ref is None or ref <= 0 else (out.cost - ref) / ref
            rows.append(dict(n=n, k=k, impl=impl, median_us=round(med, 1), cost=out.cost,
                             gap=None if gap is None else round(gap, 6), gap_to=ref_kind,
                             wall_median_us=round(wall, 1),
                             solver_used=out.solver_used, optimal=out.optimal, runs=nruns,
                             f_uwb_max_hz=f_uwb, f_loc_min_hz=f_loc, cost_fn=cost, **extra))
        if enum_row is not None:
            rows.append(enum_row)
    return rows


def scaling_json(quick: bool, max_n: int) -> list[dict[str, Any]]:
    from uwbledger.roles.scaling import scaling_rows

    ns = [n for n in (8, 16, 24, 50, 100, 200, 500) if n <= (16 if quick else max_n)]
    rows = []
    for row in scaling_rows(ns, SWARM_F_UWB_MAX_HZ, SWARM_F_LOC_MIN_HZ):
        n, k = row["n"], row["k"]
        pos = swarm_positions(n, seed=n) if n >= 16 else paper_layout(n)
        med, nruns, out = _time(lambda: allocate(pos, k, always_active=SWARM_ALWAYS_ACTIVE, solver="auto"),
                                3 if quick else 11, 5.0)
        rows.append(dict(row, alloc_median_us=round(med, 1),
                         alloc_wall_median_us=round(_time.last_wall_us, 1),  # type: ignore[attr-defined]
                         solver_used=out.solver_used, runs=nruns))
    return rows


def main(args: argparse.Namespace) -> int:
    if args.scaling:
        rows = scaling_json(args.quick, args.max_n)
    else:
        rows = paper_rows(args.quick) + scale_rows(args.quick, args.max_n,
                                                   enumerate_max_sets=args.enumerate_max_sets)
        # the swarm scenarios' cost beside the paper's, cold (heuristic, auto) and warm-started
        rows += scale_rows(args.quick, args.max_n, cost="tdoa-crlb", only=(200, 500))
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
        return 0
    print(f"# uwbledger bench roles{' --scaling' if args.scaling else ''} "
          "(median_us: CPU-time medians in microseconds; wall_median_us: wall clock)")
    for r in rows:
        print("  ".join(f"{k}={v}" for k, v in r.items()))
    return 0
