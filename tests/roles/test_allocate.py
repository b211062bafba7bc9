"""allocate(): exhaustive solver vs the baseline port, cost definitions, invariances, validation, hysteresis."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uwbledger.roles import COSTS, Allocation, AllocationError, allocate, baseline_allocate, batch_cost
from uwbledger.roles.costs import CRLB_EPS

coord = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False, allow_infinity=False)


@st.composite
def problems(draw, n_max: int = 10, dims=(2, 3)):
    n = draw(st.integers(1, n_max))
    d = draw(st.sampled_from(dims))
    pos = draw(arrays(np.float64, (n, d), elements=coord))
    k = draw(st.integers(1, n))
    aa = tuple(sorted(draw(st.sets(st.integers(0, n - 1), max_size=min(k, 3)))))
    return pos, k, aa


def _same_or_tied(a: Allocation, b_active: tuple[int, ...], pos: np.ndarray, cost: str) -> bool:
    """Same set, or a different set whose cost (re-evaluated on ``pos``) ties within 1e-7 relative."""
    if a.active == tuple(b_active):
        return True
    ca, cb = batch_cost(pos[:, :2], np.asarray([a.active, b_active]), cost)
    return abs(ca - cb) <= 1e-7 * max(abs(ca), abs(cb)) + 1e-9


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_exhaustive_equals_baseline(problem):
    pos, k, aa = problem
    alloc = allocate(pos, k, always_active=aa)
    b_active, b_passive, b_err = baseline_allocate(pos, k, aa)
    assert _same_or_tied(alloc, b_active, pos, "tiers-triangles")
    assert math.isclose(alloc.cost, b_err, rel_tol=1e-9, abs_tol=1e-9)
    assert set(alloc.active) | set(alloc.passive) == set(range(len(pos)))
    assert set(aa) <= set(alloc.active) and len(alloc.active) == k
    assert alloc.solver_used == "exhaustive" and alloc.optimal


def test_exhaustive_equals_baseline_exactly_on_the_paper_layout():
    from uwbledger.scenario import load_scenario

    sc = load_scenario("paper")
    pos = np.array([nd.position if nd.fixed else nd.start for nd in sc.nodes])
    pos[:, 2] = 0.0
    for aa in ((), (0, 1)):
        alloc = allocate(pos, 4, always_active=aa)
        act, pas, err = baseline_allocate(pos, 4, aa)
        assert alloc.active == act and alloc.passive == pas
        assert math.isclose(alloc.cost, err, rel_tol=1e-12)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


@settings(max_examples=60, deadline=None)
@given(problems(n_max=9, dims=(2,)), st.sampled_from(COSTS), st.floats(0, 2 * math.pi),
       st.tuples(coord, coord))
def test_invariant_under_rotation_and_translation(problem, cost, theta, shift):
    pos, k, aa = problem
    if cost == "tdoa-crlb" and len(pos) > 1:
        # directions between nodes closer than a millimetre are rounding noise (no UWB
        # antennas are that close); the bound is then not a well-posed function of the layout
        d = np.sqrt(((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1))
        assume(d[np.triu_indices(len(pos), 1)].min() > 1e-3)
    moved = pos @ _rot(theta).T + np.asarray(shift)
    a = allocate(pos, k, cost=cost, always_active=aa)
    b = allocate(moved, k, cost=cost, always_active=aa)
    assert _same_or_tied(a, b.active, pos, cost)
    assert math.isclose(a.cost, b.cost, rel_tol=1e-6, abs_tol=1e-6)


def test_triangles_cost_matches_definition():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-3, 3, (7, 2))
    act = (0, 2, 3, 5)
    pas = [i for i in range(7) if i not in act]
    want = sum(np.linalg.norm(pos[p] - pos[list(t)].mean(axis=0)) for t in combinations(act, 3) for p in pas)
    assert math.isclose(batch_cost(pos, np.asarray([act]), "tiers-triangles")[0], want, rel_tol=1e-12)


def test_centroid_squared_matches_definition():
    rng = np.random.default_rng(4)
    pos = rng.uniform(-3, 3, (7, 2))
    act = (1, 2, 6)
    c = pos[list(act)].mean(axis=0)
    want = sum(float(((pos[p] - c) ** 2).sum()) for p in range(7) if p not in act)
    assert math.isclose(batch_cost(pos, np.asarray([act]), "centroid-squared")[0], want, rel_tol=1e-12)


def test_tdoa_crlb_matches_reference_anchor_formulation():
    """Independent derivation: range differences to anchor 0, noise covariance I + 11^T (unit range noise)."""
    rng = np.random.default_rng(5)
    pos = rng.uniform(-4, 4, (8, 2))
    act = (0, 3, 4, 7)
    want = 0.0
    for p in range(8):
        if p in act:
            continue
        u = np.array([(pos[p] - pos[a]) / np.linalg.norm(pos[p] - pos[a]) for a in act])
        h = u[1:] - u[0]
        cov = np.eye(len(act) - 1) + np.ones((len(act) - 1, len(act) - 1))
        fisher = h.T @ np.linalg.solve(cov, h) + CRLB_EPS * np.eye(2)
        want += float(np.trace(np.linalg.inv(fisher)))
    got = batch_cost(pos, np.asarray([act]), "tdoa-crlb")[0]
    assert math.isclose(got, want, rel_tol=1e-8)


def test_tdoa_crlb_prefers_enclosing_anchors():
    # listener at the centre of a square: the corners beat four collinear nodes
    pos = np.array([[0, 0], [4, 0], [4, 4], [0, 4], [2, 2], [1, 0.1], [3, 0.1], [2, 0.05]], dtype=float)
    alloc = allocate(pos, 4, cost="tdoa-crlb")
    assert alloc.active == (0, 1, 2, 3)


def test_edge_cases_k_equals_n_and_k_equals_always_active():
    pos = np.random.default_rng(1).uniform(0, 5, (6, 3))
    for cost in COSTS:
        full = allocate(pos, 6, cost=cost)
        assert full.active == tuple(range(6)) and full.passive == () and full.cost == 0.0
        fixed = allocate(pos, 2, cost=cost, always_active=(4, 1))
        assert fixed.active == (1, 4) and fixed.passive == (0, 2, 3, 5)
        for solver in ("branch-and-bound", "heuristic", "auto"):
            assert allocate(pos, 2, cost=cost, always_active=(1, 4), solver=solver).active == (1, 4)
            assert allocate(pos, 6, cost=cost, solver=solver).passive == ()


def test_fewer_than_three_active_nodes_have_no_triangles():
    pos = np.random.default_rng(2).uniform(0, 5, (6, 2))
    a = allocate(pos, 2, always_active=(3,))
    assert a.cost == 0.0 and a.active == (0, 3)  # all sets cost 0: lexicographically smallest
    assert allocate(pos, 1).active == (0,)


def test_ties_go_to_the_lexicographically_smallest_set():
    # a regular hexagon around a centre: many symmetric optimal sets
    ang = np.arange(6) * np.pi / 3
    pos = np.vstack([np.c_[np.cos(ang), np.sin(ang)], [[0.0, 0.0]]])
    for cost in COSTS:
        ex = allocate(pos, 3, cost=cost)
        for solver in ("branch-and-bound", "heuristic", "auto"):
            other = allocate(pos, 3, cost=cost, solver=solver)
            assert other.active == ex.active or other.cost > ex.cost * (1 + 1e-9)
        costs = batch_cost(pos, np.asarray(list(combinations(range(7), 3))), cost)
        ties = [s for s, c in zip(combinations(range(7), 3), costs) if c <= costs.min() * (1 + 1e-9) + 1e-12]
        assert ex.active == min(ties)


def test_deterministic_bytes():
    pos = np.random.default_rng(9).uniform(0, 5, (9, 2))
    runs = {repr(allocate(pos.copy(), 4, cost=c, solver=s)) for c in COSTS
            for s in ("exhaustive",) for _ in range(3)}
    assert len(runs) == len(COSTS)


@pytest.mark.parametrize("solver", ["exhaustive", "heuristic", "branch-and-bound", "auto"])
def test_hysteresis_keeps_previous_unless_better_by_margin(solver):
    rng = np.random.default_rng(11)
    pos = rng.uniform(0, 5, (8, 2))
    best = allocate(pos, 4, always_active=(0, 1), solver="exhaustive")
    # a worse admissible set
    others = [s for s in combinations(range(8), 4) if {0, 1} <= set(s) and s != best.active]
    costs = batch_cost(pos, np.asarray(others), "tiers-triangles")
    prev = others[int(np.argsort(costs)[1])]
    prev_cost = float(np.sort(costs)[1])
    margin = 1.0 - best.cost / prev_cost  # relative improvement of best over prev
    assert margin > 0
    keep = allocate(pos, 4, always_active=(0, 1), solver=solver, previous=prev, hysteresis=margin * 1.5)
    assert keep.active == prev and keep.kept_previous and math.isclose(keep.cost, prev_cost, rel_tol=1e-9)
    assert keep.best_cost is not None and keep.best_cost < keep.cost
    switch = allocate(pos, 4, always_active=(0, 1), solver=solver, previous=prev, hysteresis=margin * 0.5)
    assert switch.active == best.active and not switch.kept_previous
    same = allocate(pos, 4, always_active=(0, 1), solver=solver, previous=best.active, hysteresis=0.3)
    assert same.active == best.active and not same.kept_previous


@pytest.mark.parametrize("bad_index", [0, 3, 5])
def test_non_finite_positions_name_the_node(bad_index):
    pos = np.random.default_rng(0).uniform(0, 5, (6, 3))
    for bad in (np.nan, np.inf, -np.inf):
        p = pos.copy()
        p[bad_index, 1] = bad
        with pytest.raises(ValueError, match=f"node index {bad_index}"):
            allocate(p, 4)


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), "k = 0"),
    (dict(k=7), "k = 7"),
    (dict(k=2.5), "k"),
    (dict(k=2, always_active=(0, 1, 2)), "more than k"),
    (dict(k=3, always_active=(0, 6)), "out of range"),
    (dict(k=3, always_active=(-1,)), "out of range"),
    (dict(k=3, always_active=(1, 1)), "duplicate"),
    (dict(k=3, always_active=("a",)), "integer"),
    (dict(k=3, cost="bogus"), "cost"),
    (dict(k=3, solver="bogus"), "solver"),
    (dict(k=3, previous=(0, 1)), "previous"),
    (dict(k=3, previous=(0, 1, 1)), "duplicate"),
    (dict(k=3, previous=(0, 1, 9)), "out of range"),
    (dict(k=3, always_active=(5,), previous=(0, 1, 2)), "always-active"),
    (dict(k=3, hysteresis=-0.1), "hysteresis"),
    (dict(k=3, hysteresis=float("nan")), "hysteresis"),
])
def test_bad_arguments_are_rejected(kwargs, match):
    pos = np.random.default_rng(0).uniform(0, 5, (6, 2))
    k = kwargs.pop("k")
    with pytest.raises(AllocationError, match=match):
        allocate(pos, k, **kwargs)


@pytest.mark.parametrize("pos", [np.zeros((0, 2)), np.zeros((4,)), np.zeros((4, 4)), [["a", "b"]], [[1e200, 1e200]]])
def test_bad_position_arrays(pos):
    with pytest.raises(AllocationError, match="positions"):
        allocate(pos, 1)


@pytest.mark.parametrize("n", [1, 8, 40, 100])
def test_overflowing_coordinates_are_an_error_without_numpy_warnings(n):
    import warnings

    pos = np.full((n, 2), 1e200)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning from numpy would fail here
        with pytest.raises(AllocationError, match="too large"):
            allocate(pos, 1)


def test_input_array_is_not_modified():
    pos = np.random.default_rng(0).uniform(0, 5, (9, 3))
    before = pos.copy()
    for solver in ("exhaustive", "heuristic", "branch-and-bound", "auto"):
        allocate(pos, 4, always_active=(0, 1), solver=solver)
    assert np.array_equal(pos, before)


@settings(max_examples=40, deadline=None)
@given(problems(n_max=8))
def test_result_is_consistent(problem):
    pos, k, aa = problem
    for cost in COSTS:
        a = allocate(pos, k, cost=cost, always_active=aa)
        assert a.active == tuple(sorted(a.active)) and a.passive == tuple(sorted(a.passive))
        assert math.isfinite(a.cost) and a.cost >= 0
        assume(True)
        assert math.isclose(a.cost, batch_cost(pos[:, :2], np.asarray([a.active]), cost)[0],
                            rel_tol=1e-9, abs_tol=1e-9)
