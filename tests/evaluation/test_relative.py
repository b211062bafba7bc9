from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.evaluation import align_per_tick, max_published_error, minority_mirror_share, relative_errors, rigid_fit_2d


def _rot(th: float) -> np.ndarray:
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def _kabsch_svd(e: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Textbook Kabsch by SVD (the oracle)."""
    ce, cr = e.mean(0), r.mean(0)
    H = (e - ce).T @ (r - cr)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    return R, cr - R @ ce


seeds = st.integers(0, 2**31 - 1)


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(3, 9), st.booleans())
def test_rigid_motion_per_tick_and_one_mirror_give_zero_error(seed: int, n: int, flip: bool) -> None:
    rng = np.random.default_rng(seed)
    T = 7
    ref = rng.uniform(-5, 5, (T, n, 2))
    est = np.empty_like(ref)
    for t in range(T):
        p = ref[t] * (np.array([-1.0, 1.0]) if flip else 1.0)
        est[t] = p @ _rot(rng.uniform(-np.pi, np.pi)).T + rng.uniform(-10, 10, 2)
    out = relative_errors(est, ref, list(range(10, 10 + n)))
    assert out.mirrored == flip
    assert out.overall < 1e-9
    assert all(v < 1e-9 for v in out.per_node.values())
    assert out.ticks_scored == T


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(3, 8))
def test_fit_matches_svd_kabsch_and_is_optimal(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    ref = rng.uniform(-3, 3, (m, 2))
    est = ref @ _rot(rng.uniform(-3, 3)).T + rng.normal(0, 0.3, (m, 2)) + 4.0
    R, t = rigid_fit_2d(est, ref)
    R2, t2 = _kabsch_svd(est, ref)
    sse = ((est @ R.T + t - ref) ** 2).sum()
    sse2 = ((est @ R2.T + t2 - ref) ** 2).sum()
    assert sse == pytest.approx(sse2, rel=1e-9, abs=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # any other rotation about the optimum is no better
    for dth in (-0.05, 0.05):
        Rp = R @ _rot(dth)
        tp = (ref - est @ Rp.T).mean(0)
        assert ((est @ Rp.T + tp - ref) ** 2).sum() >= sse - 1e-12


def test_one_displaced_node_per_role_and_invalid_ticks() -> None:
    # four nodes on a square; node 9 displaced by 0.4 m in every tick; roles: 9 passive
    ref = np.tile(np.array([[0.0, 0], [4, 0], [4, 4], [0, 4]]), (5, 1, 1))
    est = ref.copy()
    est[:, 3, 0] += 0.4
    roles = np.array([[True, True, True, False]] * 5)
    valid = np.ones((5, 4), bool)
    valid[4, :2] = False  # tick 4 has only two valid nodes: not scored
    out = relative_errors(est, ref, [2, 5, 6, 9], valid, roles)
    assert out.ticks_scored == 4 and out.ticks_total == 5
    # the fit spreads the displacement: the displaced node keeps most of it, none is 0
    assert 0.25 < out.per_node[9] < 0.4
    assert out.per_role["passive"] == pytest.approx(out.per_node[9])
    assert 0 < out.per_role["active"] < out.per_role["passive"]
    assert out.samples_per_node[2] == 4
    d = out.as_dict()
    assert d["per_node_m"]["9"] == pytest.approx(out.per_node[9], abs=1e-6) and "rigid" in d["measures"]


def test_shape_mismatch_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="est and ref"):
        align_per_tick(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(3, 7), st.booleans())
def test_largest_published_error_is_zero_for_a_rigid_copy_and_nan_where_nothing_was_published(
        seed: int, n: int, flip: bool) -> None:
    rng = np.random.default_rng(seed)
    T = 6
    ref = rng.uniform(-5, 5, (T, n, 2))
    est = np.stack([(ref[t] * (np.array([-1.0, 1.0]) if flip else 1.0)) @ _rot(rng.uniform(-3, 3)).T
                    + rng.uniform(-9, 9, 2) for t in range(T)])
    pub = rng.random((T, n)) < 0.6
    pub[:, 0] = False
    worst = max_published_error(est, ref, list(range(n)), pub)
    assert np.isnan(worst[0])
    for a in range(1, n):
        assert np.isnan(worst[a]) if not pub[:, a].any() else worst[a] < 1e-9


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(3, 7))
def test_largest_published_error_is_the_largest_aligned_distance_and_grows_with_what_is_published(
        seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    T = 8
    ref = rng.uniform(-5, 5, (T, n, 2))
    est = ref + rng.normal(0, 0.4, ref.shape)
    pub = rng.random((T, n)) < 0.5
    more = pub | (rng.random((T, n)) < 0.3)
    worst, worst_more = (max_published_error(est, ref, list(range(n)), p) for p in (pub, more))
    A, scored, _ = align_per_tick(est, ref)
    d = np.linalg.norm(A - ref, axis=-1)
    for a in range(n):
        sel = pub[:, a] & scored
        assert np.isnan(worst[a]) if not sel.any() else np.isclose(worst[a], d[sel, a].max())
        assert np.nan_to_num(worst[a], nan=-1.0) <= np.nan_to_num(worst_more[a], nan=-1.0) + 1e-12


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(3, 7), st.integers(4, 30))
def test_minority_mirror_share_counts_the_ticks_on_the_other_mirror(seed: int, n: int, T: int) -> None:
    rng = np.random.default_rng(seed)
    ref = rng.uniform(-3, 3, (T, n, 2))
    ref[:, :3] = [[0.0, 0.0], [2.0, 0.0], [0.5, 1.5]]  # never collinear: each tick has one clear handedness
    flipped = rng.random(T) < rng.uniform(0, 1)
    est = np.empty_like(ref)
    for s in range(T):
        e = ref[s] * ([-1.0, 1.0] if flipped[s] else [1.0, 1.0])
        est[s] = e @ _rot(rng.uniform(0, 2 * np.pi)).T + rng.uniform(-5, 5, 2)
    k = int(flipped.sum())
    assert minority_mirror_share(est, ref) == pytest.approx(min(k, T - k) / T)
    valid = np.ones((T, n), bool)
    valid[0] = False  # a tick with no valid node is not scored
    k0 = int(flipped[1:].sum())
    assert minority_mirror_share(est, ref, valid) == pytest.approx(min(k0, T - 1 - k0) / (T - 1))
