"""uwbledger.localization.tdoa: TDoA least squares and the grid-search baseline."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.localization.conftest import min_sep, planar_spread
from uwbledger.localization import inside_hull, tdoa_grid_search, tdoa_locate
from uwbledger.radio import RadioParams, round_pairs, simulate_tdoa

xy = st.floats(-6, 6, allow_nan=False, allow_infinity=False)


def _diffs(A, pairs, x):
    return np.linalg.norm(x - A[pairs[:, 1]], axis=1) - np.linalg.norm(x - A[pairs[:, 0]], axis=1)


def _all_pairs(m):
    return np.array(list(itertools.combinations(range(m), 2)))


def _tdoa_cond(A, pairs, x):
    u = (x - A) / np.linalg.norm(x - A, axis=1)[:, None]
    J = (u[pairs[:, 1]] - u[pairs[:, 0]])[:, :2]
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[0] / max(s[-1], 1e-300))


@settings(max_examples=100, deadline=None)
@given(st.integers(4, 8).flatmap(lambda m: arrays(np.float64, (m, 2), elements=xy)),
       st.lists(st.floats(0.05, 1.0), min_size=8, max_size=8), st.booleans())
def test_noise_free_tdoa_inside_hull_recovers_position(A2, w, star):
    m = len(A2)
    A = np.column_stack([A2, np.zeros(m)])
    wts = np.array(w[:m]) / np.sum(w[:m])
    x = np.append(wts @ A2, 0.0)  # a convex combination: inside the hull
    assume(planar_spread(A) > 0.5 and min_sep(np.vstack([A, x])) > 0.2)
    pairs = np.array([(0, j) for j in range(1, m)]) if star else _all_pairs(m)
    assume(_tdoa_cond(A, pairs, x) < 1e3)
    # noise-free data, and the estimator is told so (sigma_m): with sigma_m = 5 cm a far-away
    # local minimum can fit within the noise and is then honestly reported as a tie
    e = tdoa_locate(A, pairs, _diffs(A, pairs, x), sigma_m=1e-4)
    assert e.ok, e.reason
    assert np.linalg.norm(e.position - x) < 1e-6
    assert inside_hull(A, x)


@settings(max_examples=40, deadline=None)
@given(st.integers(5, 8), st.integers(0, 2**32 - 1))
def test_noise_free_tdoa_3d(m, seed):
    rng = np.random.default_rng(seed)
    A = rng.uniform(-5, 5, (m, 3))
    x = rng.dirichlet(np.ones(m)) @ A
    c = A - A.mean(axis=0)
    assume(np.linalg.svd(c, compute_uv=False)[-1] > 0.8 and min_sep(np.vstack([A, x])) > 0.2)
    pairs = _all_pairs(m)
    u = (x - A) / np.linalg.norm(x - A, axis=1)[:, None]
    s = np.linalg.svd(u[pairs[:, 1]] - u[pairs[:, 0]], compute_uv=False)
    assume(s[0] / s[-1] < 1e3)
    e = tdoa_locate(A, pairs, _diffs(A, pairs, x), dim=3, sigma_m=1e-4)
    assert e.ok, e.reason
    assert np.linalg.norm(e.position - x) < 1e-6


def test_round_schedule_pairs_and_radio_model_agree():
    # the pairs of one TWR round among the 4 active nodes, measured by the radio model
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.6, 3.8, 0], [-0.3, 3.5, 0]], float)
    ids = [1, 2, 5, 7]
    pairs_ids = round_pairs(ids)
    pairs = np.array([(ids.index(i), ids.index(j)) for i, j in pairs_ids])
    x = np.array([1.7, 2.0, 0.0])
    d = simulate_tdoa(x, A[pairs[:, 0]], A[pairs[:, 1]], np.random.default_rng(0), RadioParams.noise_free())
    e = tdoa_locate(A, pairs, d)
    assert e.ok and np.linalg.norm(e.position - x) < 1e-9


def test_outside_hull_is_noted_and_worse():
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.6, 3.8, 0], [-0.3, 3.5, 0]], float)
    pairs = _all_pairs(4)
    rng = np.random.default_rng(1)
    err = {}
    for name, x in (("in", np.array([1.7, 1.9, 0.0])), ("out", np.array([6.5, 5.5, 0.0]))):
        es = []
        for _ in range(100):
            d = _diffs(A, pairs, x) + rng.normal(0, 0.05, len(pairs))
            e = tdoa_locate(A, pairs, d, x0=x)
            es.append(np.linalg.norm(e.position - x))
        err[name] = np.sqrt(np.mean(np.square(es)))
        note = tdoa_locate(A, pairs, _diffs(A, pairs, x)).reason
        assert ("outside the convex hull" in note) == (name == "out")
    assert err["out"] > 3 * err["in"]
    assert err["in"] < 0.1


def test_prior_keeps_outside_listener_from_running_off():
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.6, 3.8, 0], [-0.3, 3.5, 0]], float)
    pairs = _all_pairs(4)
    rng = np.random.default_rng(4)
    plain, map_ = [], []
    for _ in range(100):
        x = np.array([rng.uniform(4.5, 6.5), rng.uniform(4.5, 6.0), 0.0])
        d = _diffs(A, pairs, x) + rng.normal(0, 0.05, len(pairs))
        x0 = x + np.append(rng.normal(0, 0.1, 2), 0.0)
        plain.append(np.linalg.norm(tdoa_locate(A, pairs, d, x0).position - x))
        map_.append(np.linalg.norm(tdoa_locate(A, pairs, d, x0, prior_sigma_m=0.3).position - x))
    # measured with this seed: 0.17 m vs 0.30 m
    assert np.sqrt(np.mean(np.square(map_))) < 0.7 * np.sqrt(np.mean(np.square(plain)))
    # a solution beyond max_distance_m is a run-off: flagged, and the prior is returned instead
    x = np.array([6.0, 5.0, 0.0])
    e = tdoa_locate(A, pairs, _diffs(A, pairs, x), x0=x + 0.05, max_distance_m=1.0)
    assert not e.ok and "ran off" in e.reason and np.allclose(e.position, x + 0.05)
    with pytest.raises(ValueError, match="prior_sigma_m"):
        tdoa_locate(A, pairs, _diffs(A, pairs, x), x0, prior_sigma_m=0.0)


def test_grid_search_baseline_agrees_with_ls_noise_free():
    rng = np.random.default_rng(5)
    checked = 0
    while checked < 15:
        A = np.column_stack([rng.uniform(-3, 3, (4, 2)), np.zeros(4)])
        if planar_spread(A) < 1.0:
            continue
        w = rng.dirichlet(np.ones(4))
        x = np.append(w @ A[:, :2], 0.0)
        pairs = _all_pairs(4)
        if min_sep(np.vstack([A, x])) < 0.3 or _tdoa_cond(A, pairs, x) > 20:
            continue
        d = _diffs(A, pairs, x)
        ls = tdoa_locate(A, pairs, d)
        grid = tdoa_grid_search(A, pairs, d, step=0.05)
        assert ls.ok and grid.ok, (ls.reason, grid.reason)
        assert np.linalg.norm(ls.position - x) < 1e-6
        assert np.linalg.norm(grid.position - ls.position) <= 0.05, (grid.position, ls.position)
        checked += 1


def test_missing_diffs_and_robust_loss():
    A = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0], [2, -1, 0], [5, 2, 0]], float)
    pairs = _all_pairs(6)
    x = np.array([2.0, 1.5, 0.0])
    d = _diffs(A, pairs, x)
    d[[0, 3, 7]] = np.nan
    e = tdoa_locate(A, pairs, d)
    assert e.ok and np.linalg.norm(e.position - x) < 1e-6 and e.n_measurements == len(pairs) - 3
    rng = np.random.default_rng(11)
    lin, rob = [], []
    for _ in range(100):
        dn = _diffs(A, pairs, x) + rng.normal(0, 0.05, len(pairs))
        bad = rng.random(len(pairs)) < 0.15
        dn[bad] += rng.choice([-1, 1], bad.sum()) * (0.5 + rng.exponential(1.0, bad.sum()))
        lin.append(np.linalg.norm(tdoa_locate(A, pairs, dn).position - x))
        rob.append(np.linalg.norm(tdoa_locate(A, pairs, dn, loss="soft_l1", f_scale=0.1).position - x))
    assert np.median(rob) < 0.5 * np.median(lin), (np.median(rob), np.median(lin))


@pytest.mark.parametrize("case", ["collinear", "two", "one_diff", "all_nan"])
def test_degenerate_tdoa_flagged_never_nan(case):
    x = np.array([1.0, 1.0, 0.0])
    if case == "collinear":
        A = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
        pairs = _all_pairs(4)
    elif case == "two":
        A = np.array([[0, 0, 0], [3, 0, 0]], float)
        pairs = _all_pairs(2)
    else:
        A = np.array([[0, 0, 0], [3, 0, 0], [0, 3, 0]], float)
        pairs = np.array([[0, 1], [0, 2]]) if case == "one_diff" else _all_pairs(3)
    d = _diffs(A, pairs, x)
    if case == "one_diff":
        d[1] = np.nan
    if case == "all_nan":
        d[:] = np.nan
    for est in (tdoa_locate(A, pairs, d), tdoa_grid_search(A, pairs, d)):
        assert not est.ok and est.reason
        assert np.all(np.isfinite(est.position))
    e = tdoa_locate(A, pairs, d, x0=[0.3, 0.2, 0.0])
    assert not e.ok and np.allclose(e.position, [0.3, 0.2, 0.0])


def test_minimal_case_two_solutions_needs_prior():
    # 3 anchors, 2 independent differences: the hyperbolae can cross twice
    A = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0]], float)
    pairs = np.array([[0, 1], [0, 2]])
    found_tie = False
    rng = np.random.default_rng(2)
    for _ in range(200):
        x = np.append(rng.uniform(-6, 8, 2), 0.0)
        d = _diffs(A, pairs, x)
        e = tdoa_locate(A, pairs, d)
        assert np.all(np.isfinite(e.position))
        if "two solutions" in e.reason:
            found_tie = True
            assert not e.ok
            e2 = tdoa_locate(A, pairs, d, x0=x + 0.1)
            assert e2.ok and np.linalg.norm(e2.position - x) < 1e-6
        elif e.ok:
            assert np.linalg.norm(e.position - x) < 1e-6
    assert found_tie


@pytest.mark.parametrize("kw,msg", [
    (dict(pairs=np.zeros((3, 3), int)), "pairs"),
    (dict(pairs=np.array([[0, 9]])), "index anchors"),
    (dict(pairs=np.array([[1, 1]])), "two different"),
    (dict(diffs=np.ones(2)), "diffs"),
    (dict(diffs=np.array([np.inf, 0, 0, 0, 0, 0])), "infinite"),
    (dict(loss="l3"), "loss"),
    (dict(x0=[0, 0]), "x0"),
])
def test_tdoa_bad_input(kw, msg):
    args = dict(anchors=np.array([[0, 0, 0], [3, 0, 0], [3, 3, 0], [0, 3, 0]], float),
                pairs=_all_pairs(4), diffs=np.zeros(6))
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        tdoa_locate(**args)


def test_grid_bad_step():
    with pytest.raises(ValueError, match="step"):
        tdoa_grid_search(np.eye(3), _all_pairs(3), np.zeros(3), step=0.0)
