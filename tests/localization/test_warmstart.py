import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization import solve_active_frame, tdoa_locate
from uwbledger.localization.warmstart import active_frame_gn, irls_weights, tdoa_batch

coord = st.floats(-3.0, 6.0, allow_nan=False)


def _frame(pts):
    P = np.zeros((len(pts) + 2, 3))
    P[1, 0] = 3.4
    P[2:, :2] = pts
    return P


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 4.0), st.floats(0.5, 4.0)), min_size=2, max_size=4),
       st.floats(-0.08, 0.08), st.floats(-0.08, 0.08))
def test_active_frame_noise_free_recovers_truth_from_nearby_prior(pts, dx, dy):
    P = _frame(np.array(pts))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(d, np.nan)
    prior = P.copy()
    prior[1:, 0] += dx
    prior[2:, 1] += dy
    r = active_frame_gn(d, prior, np.zeros(len(P)))
    sep = np.min(d[np.isfinite(d)])
    if sep > 0.2:
        assert r.ok.all()
        assert np.allclose(r.pos, P, atol=2e-3)
        assert np.all(np.isfinite(r.cov_xy[r.ok]))


def test_active_frame_matches_localization_room_with_noise():
    rng = np.random.default_rng(3)
    P = _frame(np.array([[1.0, 2.0], [2.5, 3.0]]))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + rng.normal(0, 0.05, (4, 4))
    d = (d + d.T) / 2
    np.fill_diagonal(d, np.nan)
    ours = active_frame_gn(d, P, np.zeros(4))
    ref = solve_active_frame([1, 2, 3, 4], d, {i + 1: P[i] for i in range(4)}, dim=2)
    for i in range(4):
        assert np.allclose(ours.pos[i], ref[i + 1].position, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 3.1), st.floats(0.3, 3.5)), min_size=1, max_size=4))
def test_tdoa_batch_noise_free_inside_hull(listeners):
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.4, 3.8, 0], [0, 3.8, 0.0]])
    X = np.array(listeners)
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]]
    r = tdoa_batch(A, pairs, D, X + 0.05, np.zeros(len(X)))
    assert r.ok.all()
    assert np.allclose(r.pos[:, :2], X, atol=1e-3)


def test_tdoa_batch_agrees_with_tdoa_locate_and_handles_missing():
    rng = np.random.default_rng(5)
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0], [0.5, 2.5, 0.0]])
    X = np.array([[1.5, 1.2], [2.2, 1.8]])
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]] + rng.normal(0, 0.03, (2, len(pairs)))
    D[1, 2] = np.nan
    r = tdoa_batch(A, pairs, D, X, np.zeros(2), loss="soft_l1")
    assert r.ok.all()  # a missing difference does not invalidate the fix
    r = tdoa_batch(A, pairs, D, X, np.zeros(2))
    assert r.ok.all()
    for q in range(2):
        m = np.isfinite(D[q])
        e = tdoa_locate(A, pairs[m], D[q, m], np.append(X[q], 0.0), dim=2)
        assert np.allclose(r.pos[q, :2], e.position[:2], atol=2e-3)


def test_tdoa_batch_flags_garbage():
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0.0]])
    pairs = np.array([(0, 1), (0, 2), (1, 2)])
    D = np.array([[5.0, -7.0, 9.0]])  # impossible differences (|d| > baseline)
    r = tdoa_batch(A, pairs, D, np.array([[1.0, 1.0]]), np.zeros(1))
    assert not r.ok[0]
    assert np.all(np.isfinite(r.pos))


def test_irls_weights():
    r = np.array([0.0, 0.1, 1.0])
    assert np.allclose(irls_weights(r, "linear", 0.1), 1)
    w = irls_weights(r, "soft_l1", 0.1)
    assert w[0] == 1 and w[2] < w[1] < 1
