"""Exact solvers agree with exhaustive; the heuristic is swap-optimal and within its promised gap; auto."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uwbledger.roles import COSTS, AllocationError, allocate, batch_cost
from uwbledger.roles import api as allocate_mod
from uwbledger.bench.roles_bounds import triangles_global_lower_bound
from uwbledger.roles.bnb import branch_and_bound
from uwbledger.roles.heuristic import heuristic_solve

#: the heuristic's promised worst relative gap to the optimum on random instances (docs/roles.md)
PROMISED_GAP = 0.02

coord = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False, allow_infinity=False)


@st.composite
def problems(draw, n_min: int = 3, n_max: int = 9):
    n = draw(st.integers(n_min, n_max))
    pos = draw(arrays(np.float64, (n, 2), elements=coord))
    k = draw(st.integers(1, n))
    aa = tuple(sorted(draw(st.sets(st.integers(0, n - 1), max_size=min(k, 2)))))
    return pos, k, aa


def _tied(pos, a, b, cost) -> bool:
    ca, cb = batch_cost(pos, np.asarray([a, b]), cost)
    return abs(ca - cb) <= 1e-7 * max(abs(ca), abs(cb)) + 1e-9


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.sampled_from(COSTS))
def test_branch_and_bound_equals_exhaustive(problem, cost):
    pos, k, aa = problem
    ex = allocate(pos, k, cost=cost, always_active=aa)
    bb = allocate(pos, k, cost=cost, always_active=aa, solver="branch-and-bound")
    assert bb.solver_used == "branch-and-bound" and bb.optimal
    assert bb.active == ex.active or _tied(pos, bb.active, ex.active, cost)
    assert math.isclose(bb.cost, ex.cost, rel_tol=1e-7, abs_tol=1e-9)


@pytest.mark.parametrize("cost", COSTS)
def test_branch_and_bound_equals_exhaustive_on_larger_instances(cost):
    rng = np.random.default_rng(21)
    for _ in range(3):
        pos = rng.uniform(0, 10, (13, 2))
        ex = allocate(pos, 6, cost=cost, always_active=(0, 1))
        bb = allocate(pos, 6, cost=cost, always_active=(0, 1), solver="branch-and-bound")
        assert bb.active == ex.active
        assert math.isclose(bb.cost, ex.cost, rel_tol=1e-9)


def _swap_optimal(pos, active, aa, cost) -> bool:
    n = len(pos)
    cur = batch_cost(pos, np.asarray([active]), cost)[0]
    free = [a for a in active if a not in aa]
    passive = [p for p in range(n) if p not in active]
    swaps = [tuple(sorted(set(active) - {a} | {b})) for a in free for b in passive]
    if not swaps:
        return True
    costs = batch_cost(pos, np.asarray(swaps), cost)
    return bool((costs >= cur - 1e-9 * abs(cur) - 1e-9).all())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(n_max=14), st.sampled_from(COSTS))
def test_heuristic_result_is_swap_optimal(problem, cost):
    pos, k, aa = problem
    h = allocate(pos, k, cost=cost, always_active=aa, solver="heuristic")
    assert h.solver_used == "heuristic" and not h.optimal and h.lower_bound is None
    assert set(aa) <= set(h.active) and len(h.active) == k
    assert _swap_optimal(pos, h.active, aa, cost)


@pytest.mark.parametrize("cost", COSTS)
def test_heuristic_gap_within_promise_on_random_instances(cost):
    rng = np.random.default_rng(1234)
    worst = 0.0
    for _ in range(60):
        n = int(rng.integers(6, 13))
        k = int(rng.integers(3, n))
        pos = rng.uniform(-5, 5, (n, 2))
        aa = tuple(range(int(rng.integers(0, 3))))
        ex = allocate(pos, k, cost=cost, always_active=aa)
        h = allocate(pos, k, cost=cost, always_active=aa, solver="heuristic")
        assert h.cost >= ex.cost * (1 - 1e-9) - 1e-12  # never better than the optimum
        worst = max(worst, (h.cost - ex.cost) / max(ex.cost, 1e-12))
    assert worst <= PROMISED_GAP


def test_heuristic_is_deterministic_and_translation_invariant():
    from uwbledger.roles.swarm import swarm_positions

    pos = swarm_positions(60, seed=3)
    a = heuristic_solve(pos, 8, (0, 1), "tiers-triangles")
    b = heuristic_solve(pos.copy(), 8, (0, 1), "tiers-triangles")
    c = heuristic_solve(pos + np.array([100.0, -40.0]), 8, (0, 1), "tiers-triangles")
    assert a == b
    assert c[0] == a[0]


@pytest.mark.parametrize("cost", COSTS)
def test_heuristic_is_swap_optimal_on_a_larger_swarm(cost):
    # n > 64: one start (the greedy construction for tiers-triangles) and float32-screened scans
    from uwbledger.roles.swarm import swarm_positions

    pos = swarm_positions(80, seed=4)
    h = allocate(pos, 8, cost=cost, always_active=(0, 1), solver="heuristic")
    assert _swap_optimal(pos, h.active, (0, 1), cost)
    warm = allocate(pos + 0.03, 8, cost=cost, always_active=(0, 1), solver="heuristic", previous=h.active)
    assert _swap_optimal(pos + 0.03, warm.active, (0, 1), cost)


def test_auto_says_which_solver_it_used():
    rng = np.random.default_rng(5)
    small = allocate(rng.uniform(0, 5, (8, 2)), 4, solver="auto")
    assert small.solver_used == "exhaustive" and small.optimal
    from uwbledger.roles.swarm import swarm_positions

    big = allocate(swarm_positions(120, seed=1), 8, always_active=(0, 1), solver="auto")
    assert big.solver_used == "heuristic" and not big.optimal
    mid = allocate(rng.uniform(0, 5, (14, 2)), 5, always_active=(0,), solver="auto", cost="tdoa-crlb")
    assert mid.solver_used in ("exhaustive", "branch-and-bound") and mid.optimal
    # forcing auto past the exhaustive limit still returns a proven optimum when B&B finishes
    old = allocate_mod.AUTO_EXHAUSTIVE_TERMS
    try:
        allocate_mod.AUTO_EXHAUSTIVE_TERMS = 0
        pos = rng.uniform(0, 5, (10, 2))
        forced = allocate(pos, 4, solver="auto")
        assert forced.solver_used == "branch-and-bound" and forced.optimal
    finally:
        allocate_mod.AUTO_EXHAUSTIVE_TERMS = old
    assert forced.active == allocate(pos, 4).active


def test_budget_exhausted_gives_a_valid_lower_bound():
    rng = np.random.default_rng(8)
    for cost in COSTS:
        pos = rng.uniform(0, 10, (16, 2))
        opt = allocate(pos, 7, cost=cost, always_active=(0, 1)).cost
        res = branch_and_bound(pos, 7, (0, 1), cost, max_work=1)
        assert not res.finished
        assert res.lower_bound <= opt * (1 + 1e-9) + 1e-9
        assert res.cost >= opt * (1 - 1e-9) - 1e-9


def test_branch_and_bound_solver_raises_when_not_proven(monkeypatch):
    monkeypatch.setattr(allocate_mod, "BNB_BUDGET", 2.0)
    pos = np.random.default_rng(2).uniform(0, 10, (16, 2))
    with pytest.raises(AllocationError, match="not proven"):
        allocate(pos, 7, always_active=(0, 1), solver="branch-and-bound")


def test_triangles_global_lower_bound_is_below_the_optimum():
    rng = np.random.default_rng(17)
    for _ in range(15):
        n = int(rng.integers(6, 13))
        k = int(rng.integers(3, n))
        pos = rng.uniform(-5, 5, (n, 2))
        aa = tuple(range(int(rng.integers(0, 3))))
        opt = allocate(pos, k, always_active=aa).cost
        lb = triangles_global_lower_bound(pos, k, aa)
        assert 0 <= lb <= opt * (1 + 1e-9)


def test_exhaustive_refuses_huge_enumerations():
    pos = np.random.default_rng(0).uniform(0, 10, (60, 2))
    with pytest.raises(ValueError, match="exhaustive"):
        allocate(pos, 10, solver="exhaustive")


@st.composite
def swap_problems(draw):
    n = draw(st.integers(4, 30))
    pos = draw(arrays(np.float64, (n, 2), elements=coord))
    if draw(st.booleans()):  # coincident nodes
        dup = draw(st.integers(0, n - 1))
        pos[draw(st.integers(0, n - 1))] = pos[dup]
    k = draw(st.integers(1, min(n, 10)))
    aa = tuple(sorted(draw(st.sets(st.integers(0, n - 1), max_size=min(k, 2)))))
    return pos, k, aa


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(swap_problems(), st.booleans())
def test_heuristic_admits_no_improving_swap_brute_force(problem, screened):
    """tiers-triangles, n <= 30: every single swap of the result, evaluated from scratch, is no better.

    ``screened`` forces the large-n code path onto these small instances: the tangent-grid
    screened scans (normally from ~33 nodes at k = 8) and the cluster start (normally n > 64).
    """
    from uwbledger.roles import heuristic as H

    pos, k, aa = problem
    old = H.GRID_MIN_DISTANCES, H.TWO_STARTS_MAX_N
    try:
        if screened:
            H.GRID_MIN_DISTANCES, H.TWO_STARTS_MAX_N = 0, 3
        h = allocate(pos, k, always_active=aa, solver="heuristic")
    finally:
        H.GRID_MIN_DISTANCES, H.TWO_STARTS_MAX_N = old
    assert set(aa) <= set(h.active) and len(h.active) == k and np.isfinite(h.cost)
    assert math.isclose(h.cost, batch_cost(pos, np.asarray([h.active]), "tiers-triangles")[0], rel_tol=1e-12,
                        abs_tol=1e-12)
    assert _swap_optimal(pos, h.active, aa, "tiers-triangles")


def test_screened_scan_finds_the_exact_best_swap():
    """The bound-screened neighbourhood scan returns the same best swap as evaluating every swap."""
    from uwbledger.roles import heuristic as H
    from uwbledger.roles._screen import TangentGrid
    from uwbledger.roles.swarm import swarm_positions

    rng = np.random.default_rng(44)
    improving = 0
    for trial in range(24):
        n = int(rng.integers(20, 90))
        pos = swarm_positions(n, seed=trial) if trial % 2 else rng.uniform(-15, 15, (n, 2))
        p2 = pos - pos.mean(axis=0)
        k = int(rng.integers(4, 10))
        aa = (0, 1)
        # an active set near a local optimum (few improving swaps) or a random one (many)
        if trial % 3:
            active = list(H.heuristic_solve(pos, k, aa, "tiers-triangles")[0])
            out = int(rng.choice([a for a in active if a not in aa]))
            active = sorted(set(active) - {out} | {int(rng.choice([p for p in range(n) if p not in active]))})
        else:
            active = sorted(set(aa) | set(rng.choice(np.arange(2, n), k - 2, replace=False).tolist()))
        free = [a for a in active if a not in aa]
        passive = [p for p in range(n) if p not in active]
        cache = {"xy": (np.ascontiguousarray(p2[:, 0]), np.ascontiguousarray(p2[:, 1]))}
        cur = float(batch_cost(p2, np.asarray([active]), "tiers-triangles")[0])
        full = H._tri_best_swap(p2, active, free, passive, passive, cur, cache, None, 0.0)
        scr = H._tri_best_swap(p2, active, free, passive, passive, cur, dict(cache), TangentGrid(p2),
                               H._bound_margin(p2, k))
        # the swap found, re-evaluated from scratch, has the cost the scan reported
        new = sorted(set(active) - {free[full[1]]} | {passive[full[2]]})
        assert math.isclose(full[0], batch_cost(p2, np.asarray([new]), "tiers-triangles")[0], rel_tol=1e-11)
        if full[0] < cur - H.tie_tol(cur):
            improving += 1
            assert math.isclose(scr[0], full[0], rel_tol=1e-12)
            # the same swap, unless two swaps tie to rounding (then either is the minimum)
            assert (scr[1], scr[2]) == (full[1], full[2]) or math.isclose(
                batch_cost(p2, np.asarray([sorted(set(active) - {free[scr[1]]} | {passive[scr[2]]})]),
                           "tiers-triangles")[0], full[0], rel_tol=1e-12)
        else:  # no improving swap: the screened scan must not claim one
            assert not scr[0] < cur - H.tie_tol(cur)
    assert improving >= 8  # both branches are exercised


@pytest.mark.parametrize("n, before", [(50, 10755.433), (100, 31673.691), (200, 91770.161), (500, 367580.916)])
def test_cold_heuristic_no_worse_than_the_previous_version_on_the_bench_layouts(n, before):
    """Quality guard at scale: the cold heuristic on `bench roles` layouts (swarm, seed = n, k = 8,
    nodes 0 and 1 always active) is no worse than the greedy-start version it replaced (costs in m
    as recorded in docs/roles.md before the change)."""
    from uwbledger.roles.swarm import swarm_positions

    pos = swarm_positions(n, seed=n)
    h = allocate(pos, 8, always_active=(0, 1), solver="heuristic")
    assert h.cost <= before + 5e-4  # the recorded values are rounded to 1e-3 m
    if n <= 100:  # (the from-scratch check of every swap needs ~n^2 k^3 memory)
        assert _swap_optimal(pos, h.active, (0, 1), "tiers-triangles")


def test_heuristic_without_triangles_returns_the_lexicographically_smallest_set():
    """tiers-triangles with k < 3 has no triangles (every set costs 0): the heuristic answers
    like the exhaustive solver and the released code, at any n."""
    rng = np.random.default_rng(9)
    for n, k, aa in [(12, 1, ()), (12, 2, (5,)), (12, 2, (3, 9)), (300, 2, (7,))]:
        pos = rng.uniform(0, 30, (n, 2))
        h = allocate(pos, k, always_active=aa, solver="heuristic")
        assert h.cost == 0.0
        if n <= 12:
            assert h.active == allocate(pos, k, always_active=aa).active
        assert h.active == tuple(sorted(set(aa) | set([i for i in range(n) if i not in aa][:k - len(aa)])))
