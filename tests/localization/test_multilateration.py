"""uwbledger.localization.multilateration: one node vs anchors, and the joint active frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.localization.conftest import dist_matrix, min_sep, planar_spread
from uwbledger.localization import multilaterate, solve_active_frame, symmetrize_ranges

xy = st.floats(-6, 6, allow_nan=False, allow_infinity=False)


def _jac_cond(anchors: np.ndarray, x: np.ndarray) -> float:
    u = (x[:2] - anchors[:, :2]) / np.linalg.norm(x - anchors, axis=1)[:, None]
    s = np.linalg.svd(u, compute_uv=False)
    return float(s[0] / max(s[-1], 1e-300))


# --------------------------------------------------------------------------- multilaterate
@settings(max_examples=100, deadline=None)
@given(st.integers(3, 8).flatmap(lambda m: arrays(np.float64, (m, 2), elements=xy)),
       st.tuples(xy, xy), st.floats(-0.5, 0.5), st.booleans())
def test_noise_free_multilateration_recovers_position(A2, x2, z, heights):
    m = len(A2)
    rng = np.random.default_rng(m)
    A = np.column_stack([A2, rng.uniform(-0.5, 0.5, m) if heights else np.zeros(m)])
    x = np.array([*x2, z])
    assume(planar_spread(A) > 0.3 and min_sep(np.vstack([A, x])) > 0.1)
    assume(_jac_cond(A, x) < 1e3)
    e = multilaterate(A, dist_matrix(np.vstack([A, x]))[-1, :-1], dim=2, z=z)
    assert e.ok, e.reason
    assert np.linalg.norm(e.position - x) < 1e-6
    assert e.residual_rms_m < 1e-6 and np.isfinite(e.dop)


@st.composite
def spread_anchors_3d(draw) -> np.ndarray:
    """4-8 anchors (m): a regular tetrahedron of half-size 1-4 m, turned and moved at random, plus up to
    four anchors anywhere. Built spread rather than filtered (the tetrahedron's centred anchors have
    sum a a^T = 4 s^2 I, and adding anchors never lowers that spread), so few inputs are rejected."""
    s = draw(st.floats(1.0, 4.0))
    q = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 4)))
    assume(np.linalg.norm(q) > 0.1)
    w, x, y, z = q / np.linalg.norm(q)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    base = s * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) @ rot.T
    extra = draw(st.integers(0, 4).flatmap(lambda m: arrays(np.float64, (m, 3), elements=xy)))
    shift = np.array(draw(st.tuples(*[st.floats(-2, 2)] * 3)))
    return np.vstack([base + shift, extra])


@settings(max_examples=60, deadline=None)
@given(spread_anchors_3d(), st.tuples(xy, xy, xy))
def test_noise_free_multilateration_3d(A, x):
    x = np.array(x)
    c = A - A.mean(axis=0)
    assume(np.linalg.svd(c, compute_uv=False)[-1] > 0.5 and min_sep(np.vstack([A, x])) > 0.1)
    u = (x - A) / np.linalg.norm(x - A, axis=1)[:, None]
    s = np.linalg.svd(u, compute_uv=False)
    assume(s[0] / s[-1] < 1e3)
    e = multilaterate(A, np.linalg.norm(A - x, axis=1), dim=3)
    assert e.ok, e.reason
    assert np.linalg.norm(e.position - x) < 1e-6


def test_uses_all_ranges_and_bias_correction():
    rng = np.random.default_rng(0)
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.6, 3.8, 0], [-0.3, 3.5, 0], [1.7, 4.5, 0], [1.7, -1.0, 0]], float)
    x = np.array([1.5, 1.7, 0.0])
    errs = {3: [], 6: []}
    for _ in range(200):
        r = np.linalg.norm(A - x, axis=1) + 0.3 + rng.normal(0, 0.1, len(A))
        for m in errs:
            e = multilaterate(A[:m], r[:m], bias_m=0.3)
            errs[m].append(np.linalg.norm(e.position - x))
    # more ranges -> clearly better (the released code used only 2-3 of them)
    assert np.sqrt(np.mean(np.square(errs[6]))) < 0.8 * np.sqrt(np.mean(np.square(errs[3])))
    # an uncorrected constant bias cannot be explained by any position: it stays in the residuals
    r = np.linalg.norm(A - x, axis=1) + 0.3
    good = multilaterate(A, r, bias_m=0.3)
    assert np.linalg.norm(good.position - x) < 1e-6 and good.residual_rms_m < 1e-6
    assert multilaterate(A, r).residual_rms_m > 0.25


def test_robust_loss_beats_linear_under_nlos():
    rng = np.random.default_rng(12345)
    A = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0], [2, -1, 0], [5, 2, 0], [2, 5, 0], [-1, 2, 0]], float)
    err_lin, err_rob = [], []
    for _ in range(200):
        x = np.append(rng.uniform(0.5, 3.5, 2), 0.0)
        r = np.linalg.norm(A - x, axis=1) + rng.normal(0, 0.05, len(A))
        nlos = rng.random(len(A)) < 0.25
        r[nlos] += 0.5 + rng.exponential(1.0, nlos.sum())
        err_lin.append(np.linalg.norm(multilaterate(A, r, loss="linear").position - x))
        err_rob.append(np.linalg.norm(multilaterate(A, r, loss="soft_l1", f_scale=0.1).position - x))
    rmse_lin = np.sqrt(np.mean(np.square(err_lin)))
    rmse_rob = np.sqrt(np.mean(np.square(err_rob)))
    # measured with this seed: RMSE 0.45 vs 0.75 m, median 0.06 vs 0.44 m
    assert rmse_rob < 0.75 * rmse_lin, (rmse_rob, rmse_lin)
    assert np.median(err_rob) < 0.3 * np.median(err_lin), (np.median(err_rob), np.median(err_lin))


@pytest.mark.parametrize("case", ["collinear", "two", "missing"])
def test_degenerate_multilateration_flagged_never_nan(case):
    x = np.array([1.0, 1.0, 0.0])
    if case == "collinear":
        A = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
        r = np.linalg.norm(A - x, axis=1)
    elif case == "two":
        A = np.array([[0, 0, 0], [3, 0, 0]], float)
        r = np.linalg.norm(A - x, axis=1)
    else:
        A = np.array([[0, 0, 0], [3, 0, 0], [0, 3, 0], [3, 3, 0]], float)
        r = np.linalg.norm(A - x, axis=1)
        r[[1, 2]] = np.nan
    e = multilaterate(A, r)
    assert not e.ok and e.reason
    assert np.all(np.isfinite(e.position))
    e = multilaterate(A, r, x0=[0.5, 0.5, 0.0])
    assert not e.ok and np.allclose(e.position, [0.5, 0.5, 0.0]) and "prior" in e.reason


@pytest.mark.parametrize("kw,msg", [
    (dict(anchors=np.zeros((3, 2)), ranges=np.ones(3)), "anchors"),
    (dict(anchors=np.eye(3), ranges=np.ones(2)), "shape"),
    (dict(anchors=np.eye(3), ranges=[1, -1, 1]), "negative"),
    (dict(anchors=np.eye(3), ranges=[1, np.inf, 1]), "infinite"),
    (dict(anchors=np.eye(3), ranges=np.ones(3), loss="l2"), "loss"),
    (dict(anchors=np.eye(3), ranges=np.ones(3), dim=4), "dim"),
    (dict(anchors=np.eye(3), ranges=np.ones(3), x0=[np.nan, 0, 0]), "x0"),
])
def test_multilaterate_bad_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        multilaterate(**kw)


# --------------------------------------------------------------------------- active frame
def _frame_truth(data, k):
    x2 = data.draw(st.floats(0.8, 6.0))
    others = data.draw(arrays(np.float64, (k - 2, 2), elements=xy))
    P = np.zeros((k, 3))
    P[1, 0] = x2
    P[2:, :2] = others
    return P


@settings(max_examples=50, deadline=None)
@given(st.data(), st.integers(3, 7))
def test_noise_free_frame_recovered_with_prior(data, k):
    P = _frame_truth(data, k)
    assume(min_sep(P) > 0.3 and planar_spread(P) > 0.3)
    assume(all(abs(P[n, 1]) > 0.2 for n in range(2, k)))  # nobody on the x axis: well determined
    ids = list(range(1, k + 1))
    rng = np.random.default_rng(k)
    prior = {i: P[n] + np.append(rng.normal(0, 0.1, 2), 0.0) for n, i in enumerate(ids)}
    out = solve_active_frame(ids, dist_matrix(P), prior)
    for n, i in enumerate(ids):
        assert out[i].ok, out[i].reason
        assert np.linalg.norm(out[i].position - P[n]) < 1e-6, (i, out[i].position, P[n])


@settings(max_examples=60, deadline=None)
@given(st.data(), st.integers(3, 7))
def test_noise_free_frame_without_prior_is_exact_up_to_the_conventional_mirror(data, k):
    P = _frame_truth(data, k)
    assume(min_sep(P) > 0.3 and planar_spread(P) > 0.3)
    assume(all(abs(P[n, 1]) > 0.2 for n in range(2, k)))
    ids = list(range(1, k + 1))
    out = solve_active_frame(ids, dist_matrix(P))
    # convention: the first node (after 1, 2) farther than 3 sigma (0.45 m) from the axis has y > 0
    first = next((n for n in range(2, k) if abs(P[n, 1]) > 0.45), 2)
    expect = P * ([1, -1, 1] if P[first, 1] < 0 else [1, 1, 1])
    for n, i in enumerate(ids):
        assert out[i].ok, out[i].reason
        assert np.linalg.norm(out[i].position - expect[n]) < 1e-6
    # the designated-node rule gives the true sign
    out = solve_active_frame(ids, dist_matrix(P), y_sign={3: int(np.sign(P[2, 1]))})
    for n, i in enumerate(ids):
        assert np.linalg.norm(out[i].position - P[n]) < 1e-6


def test_reflection_negative_y_nodes_keep_their_sign():
    # the released code computed y from acos, so y >= 0 always; here y < 0 nodes stay below the axis
    P = np.array([[0, 0, 0], [3.4, 0, 0], [1.0, -1.5, 0], [2.0, -2.5, 0], [0.5, 1.0, 0], [2.8, 1.9, 0]], float)
    ids = [1, 2, 3, 4, 5, 6]
    rng = np.random.default_rng(7)
    R = dist_matrix(P) + np.triu(rng.normal(0, 0.03, (6, 6)), 1) * 0
    prior = {i: P[n] + [0.2, -0.2, 0.0] for n, i in enumerate(ids)}
    out = solve_active_frame(ids, R, prior)
    assert out[3].position[1] < 0 and out[4].position[1] < 0 and out[5].position[1] > 0
    assert "prior" in out[3].reason
    # a single node's prior suffices
    out = solve_active_frame(ids, R, {4: [2.0, -2.4, 0.0]})
    assert np.allclose([out[i].position for i in ids], P, atol=1e-6)
    out = solve_active_frame(ids, R, y_sign={3: -1})
    assert np.allclose([out[i].position for i in ids], P, atol=1e-6)


def test_frame_with_noise_bias_and_missing_range():
    P = np.array([[0, 0, 0], [3.4, 0, 0], [0.9, 1.0, 0], [2.4, 1.0, 0], [3.9, 1.6, 0], [1.7, 2.0, 0]], float)
    ids = [1, 2, 3, 4, 5, 6]
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(50):
        R = dist_matrix(P) + 0.377 + rng.normal(0, 0.057, (6, 6))
        R[2, 4] = R[4, 2] = np.nan
        out = solve_active_frame(ids, R, {i: P[n] for n, i in enumerate(ids)}, bias_m=0.377)
        assert all(e.ok for e in out.values())
        assert out[1].position.tolist() == [0.0, 0.0, 0.0] and out[2].position[1] == 0.0
        errs += [np.linalg.norm(out[i].position - P[n]) for n, i in enumerate(ids)]
        assert all(np.all(np.isfinite(e.covariance)) for e in out.values())
    assert np.sqrt(np.mean(np.square(errs))) < 0.1


def test_frame_degenerate_cases_flagged_never_nan():
    ids = [1, 2, 3, 4]
    # all nodes collinear
    P = np.array([[0, 0, 0], [3, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    out = solve_active_frame(ids, dist_matrix(P))
    assert not out[3].ok and not out[4].ok
    assert all(np.all(np.isfinite(e.position)) for e in out.values())
    # a node with no ranges at all; a node with only two
    P = np.array([[0, 0, 0], [3, 0, 0], [1, 2, 0], [2, -1.5, 0]], float)
    R = dist_matrix(P)
    R[3, :] = R[:, 3] = np.nan
    out = solve_active_frame(ids, R, {4: [2.0, -1.0, 0.0]})
    assert not out[4].ok and "no ranges" in out[4].reason
    assert np.allclose(out[4].position, [2.0, -1.0, 0.0])
    assert out[3].ok  # nodes 1, 2, 3 alone still form a frame
    R = dist_matrix(P)
    R[3, 2] = R[2, 3] = np.nan
    out = solve_active_frame(ids, R)
    assert not out[4].ok and "flip" in out[4].reason
    assert all(np.all(np.isfinite(e.position)) for e in out.values())
    # everything missing
    R = np.full((4, 4), np.nan)
    out = solve_active_frame(ids, R)
    assert not any(out[i].ok for i in (2, 3, 4))
    assert all(np.all(np.isfinite(e.position)) for e in out.values())


def test_frame_3d_option_matches_prior_frame():
    P = np.array([[0, 0, 0], [3.4, 0, 0], [1.0, 1.5, 0.4], [2.0, 2.5, -0.3], [0.5, 1.0, 1.2], [2.5, -1.0, 0.8]], float)
    ids = [1, 2, 3, 4, 5, 6]
    out = solve_active_frame(ids, dist_matrix(P), {i: P[n] for n, i in enumerate(ids)}, dim=3)
    assert np.allclose([out[i].position for i in ids], P, atol=1e-6)
    assert all(out[i].ok for i in ids)


def test_frame_known_heights_and_custom_frame_nodes():
    P = np.array([[0, 0, 0.1], [3.4, 0, 0.1], [1.0, 1.5, 0.3], [2.0, 2.5, 0.3], [0.5, -1.0, 0.3]], float)
    ids = [1, 2, 3, 4, 5]
    out = solve_active_frame(ids, dist_matrix(P), z={1: 0.1, 2: 0.1, 3: 0.3, 4: 0.3, 5: 0.3})
    assert np.allclose([out[i].position for i in ids], P, atol=1e-6)
    # frame nodes given explicitly, listed in another order
    out = solve_active_frame([5, 3, 1, 4, 2], dist_matrix(P[[4, 2, 0, 3, 1]]), z=P[[4, 2, 0, 3, 1], 2],
                             origin_id=1, axis_id=2)
    # the convention looks at node_ids order: node 5 comes first, so node 5 gets y > 0
    assert np.allclose([out[i].position for i in ids], P * [1, -1, 1], atol=1e-6)
    out = solve_active_frame([5, 3, 1, 4, 2], dist_matrix(P[[4, 2, 0, 3, 1]]), z=P[[4, 2, 0, 3, 1], 2],
                             origin_id=1, axis_id=2, y_sign={3: 1})
    assert np.allclose([out[i].position for i in ids], P, atol=1e-6)


def test_symmetrize_ranges():
    R = np.array([[0, 1.0, np.nan], [1.2, 0, np.nan], [2.0, np.nan, 0]])
    S = symmetrize_ranges(R)
    assert S[0, 1] == S[1, 0] == pytest.approx(1.1)
    assert S[0, 2] == S[2, 0] == 2.0 and np.isnan(S[1, 2]) and np.isnan(S[0, 0])


@pytest.mark.parametrize("kw,msg", [
    (dict(node_ids=[1, 1, 2], ranges=np.zeros((3, 3))), "distinct"),
    (dict(node_ids=[1], ranges=np.zeros((1, 1))), "two frame nodes"),
    (dict(node_ids=[1, 2, 3], ranges=np.zeros((2, 2))), "shape"),
    (dict(node_ids=[1, 2, 3], ranges=-np.ones((3, 3))), "negative"),
    (dict(node_ids=[1, 2, 3], ranges=np.ones((3, 3)), origin_id=9), "origin_id"),
    (dict(node_ids=[1, 2, 3], ranges=np.ones((3, 3)), prior={3: [np.nan, 0, 0]}), "prior"),
    (dict(node_ids=[1, 2, 3], ranges=np.ones((3, 3)), z={1: 0.0}), "height"),
    (dict(node_ids=[1, 2, 3], ranges=np.ones((3, 3)), y_sign={3: 0}), "y_sign"),
])
def test_frame_bad_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        solve_active_frame(**kw)
