from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.evaluation import relative_errors
from uwbledger.localization.mds import classical_mds


def _ranges(P: np.ndarray, z: np.ndarray) -> np.ndarray:
    Q = np.column_stack([P, z])
    return np.linalg.norm(Q[:, None] - Q[None], axis=-1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 10))
def test_exact_ranges_recover_the_shape(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    P = rng.uniform(-4, 4, (n, 2))
    if np.linalg.svd(P - P.mean(0), compute_uv=False)[-1] < 0.3:
        return  # nearly collinear draw: not this property
    z = rng.uniform(0, 0.5, n)
    res = classical_mds(_ranges(P, z), z)
    assert res.ok and res.stress_m < 1e-6
    err = relative_errors(res.xy[None], P[None], list(range(n)))
    assert err.overall < 1e-6


def test_missing_pair_filled_and_noise_bounded() -> None:
    rng = np.random.default_rng(3)
    P = np.array([[0.0, 0], [4, 0], [4, 3], [0, 3], [2, 1.5]])
    R = _ranges(P, np.zeros(5)) + rng.normal(0, 0.05, (5, 5))
    R = 0.5 * (R + R.T)
    R[0, 2] = R[2, 0] = np.nan
    res = classical_mds(R)
    assert res.ok and res.filled_pairs == 1
    assert relative_errors(res.xy[None], P[None], list(range(5))).overall < 0.5


def test_degenerate_inputs_fail_cleanly() -> None:
    assert not classical_mds(np.zeros((2, 2))).ok
    R = _ranges(np.array([[0.0, 0], [1, 0], [2, 0], [3, 0]]), np.zeros(4))
    bad = classical_mds(R)
    assert not bad.ok and "collinear" in bad.reason and np.all(np.isfinite(bad.xy))
    R2 = np.full((4, 4), np.nan)
    R2[0, 1] = R2[1, 0] = 1.0
    assert "connect" in classical_mds(R2).reason


def test_series_keeps_one_handedness() -> None:
    from uwbledger.localization.mds import mds_series

    rng = np.random.default_rng(0)
    P = np.array([[0.0, 0], [4, 0], [4, 3], [0, 3], [1, 1]])
    snaps = []
    truth = []
    for t in range(20):
        Q = P + 0.05 * t * np.array([1.0, 0.3]) * (np.arange(5)[:, None] % 2)
        truth.append(Q)
        snaps.append(_ranges(Q, np.zeros(5)) + 0.0 * rng.normal(size=(5, 5)))
    xy, ok = mds_series(np.array(snaps))
    assert ok.all()
    err = relative_errors(xy, np.array(truth), list(range(5)))
    assert err.overall < 1e-6  # one mirror fits every snapshot
