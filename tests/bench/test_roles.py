"""``uwbledger bench roles --json`` prints the rows the issues ask for (figures are not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

from uwbledger.roles.scaling import scaling_rows


def test_bench_roles_json_quick():
    proc = subprocess.run([sys.executable, "-m", "uwbledger.cli", "bench", "roles", "--json", "--quick"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout)
    assert isinstance(rows, list) and rows
    for r in rows:
        assert {"n", "k", "impl", "median_us", "cost", "gap"} <= set(r)
        assert r["median_us"] > 0
    paper = {(r["n"], r["k"], r["impl"]) for r in rows if "setting" in r}
    assert paper == {(6, 4, "baseline"), (6, 4, "exhaustive"), (8, 4, "baseline"), (8, 4, "exhaustive")}
    # baseline and vectorised found the same optimum
    for n in (6, 8):
        costs = [r["cost"] for r in rows if "setting" in r and r["n"] == n]
        assert abs(costs[0] - costs[1]) <= 1e-9 * costs[0]
    scale = [r for r in rows if "setting" not in r]
    assert {r["n"] for r in scale} == {8, 16}
    for r in scale:
        assert r["gap_to"] == "optimum" and r["gap"] is not None and r["gap"] >= -1e-9


def test_scaling_rows_rates():
    rows = scaling_rows([8, 50, 200], 200.0, 25.0)
    assert [r["k"] for r in rows] == [8, 8, 8]
    r8, r50, r200 = rows
    assert abs(r8["all_active_hz"] - 2 * 200.0 / (8 * 7)) < 1e-12
    assert abs(r50["active_hz"] - 2 * 200.0 / (8 * 7)) < 1e-12
    # role allocation keeps every node's rate constant in n; all-active falls as 1 / n^2
    assert r50["min_rate_allocated_hz"] == r200["min_rate_allocated_hz"]
    assert r200["all_active_hz"] < r50["all_active_hz"] < r8["all_active_hz"]
    assert r200["rate_gain"] > 100


def test_scale_row_without_exact_solver_uses_the_proven_bound(monkeypatch):
    """n = 50: no exact solver runs, so the gap is to the largest proven lower bound, stated in the row."""
    from uwbledger.bench import roles as bench

    monkeypatch.setattr(bench, "SCALE_NS", (50,))
    monkeypatch.setattr(bench, "_time", _once)
    monkeypatch.setattr(bench, "ENUM_MAX_SETS", 0)  # as if n = 50 were too large to enumerate
    monkeypatch.setattr(bench, "BENCH_SPREAD_INTERVALS", 16)  # a coarser (still proven) bound: faster
    rows = bench.scale_rows(False, 50)
    assert {r["impl"] for r in rows} == {"heuristic", "auto", "heuristic-warm"}
    for r in rows:
        assert r["gap_to"] == "lower-bound" and r["lower_bound_kind"] in ("independent", "coupled", "spread")
        assert 0 < r["lower_bound"] <= r["cost"]
        assert abs(r["gap"] - (r["cost"] - r["lower_bound"]) / r["lower_bound"]) <= 1e-5


def test_scale_row_proved_by_exact_enumeration(monkeypatch):
    """n = 30: no allocate() solver is exact there, the enumeration proves the optimum."""
    from uwbledger.bench import roles as bench

    monkeypatch.setattr(bench, "SCALE_NS", (30,))
    monkeypatch.setattr(bench, "_time", _once)
    rows = bench.scale_rows(False, 30)
    assert {r["impl"] for r in rows} == {"heuristic", "auto", "exact-enumeration"}
    opt = next(r for r in rows if r["impl"] == "exact-enumeration")
    assert opt["optimal"] and opt["runs"] == 1 and opt["median_us"] > 0
    for r in rows:
        assert r["gap_to"] == "optimum" and "lower_bound" not in r
        assert r["cost"] >= opt["cost"] * (1 - 1e-12)
        assert abs(r["gap"] - (r["cost"] - opt["cost"]) / opt["cost"]) <= 1e-5


def _once(fn, runs, budget_s):
    """Stand-in for bench._time: one call, no timing figures asserted."""
    from uwbledger.bench import roles as bench

    out = fn()
    bench._time.last_wall_us = 1.0
    return 1.0, 1, out
