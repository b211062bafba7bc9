"""Whatever (valid-typed) measurements come in, no estimator returns a NaN position.

Arbitrary, mutually inconsistent, partly missing ranges and range
differences: each call either raises ValueError naming the problem or returns
finite estimates.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.localization import multilaterate, solve_active_frame, tdoa_grid_search, tdoa_locate

seeds = st.integers(0, 2**32 - 1)


def _finite(est) -> bool:
    return bool(np.all(np.isfinite(est.position)) and est.position.shape == (3,) and isinstance(est.ok, bool))


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(0, 7), st.floats(0, 0.9), st.sampled_from(["linear", "soft_l1"]), st.sampled_from([2, 3]))
def test_multilaterate_never_nan(seed, m, p_missing, loss, dim):
    rng = np.random.default_rng(seed)
    A = rng.uniform(-5, 5, (m, 3)) * rng.choice([0.0, 1.0], 3)  # sometimes flat / collinear / coincident
    r = rng.uniform(0, 10, m)
    r[rng.random(m) < p_missing] = np.nan
    x0 = rng.uniform(-5, 5, 3) if rng.random() < 0.5 else None
    assert _finite(multilaterate(A, r, x0, loss=loss, dim=dim))


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(2, 7), st.floats(0, 0.9), st.sampled_from(["linear", "soft_l1"]), st.sampled_from([2, 3]))
def test_solve_active_frame_never_nan(seed, k, p_missing, loss, dim):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0, 8, (k, k))
    R[rng.random((k, k)) < p_missing] = np.nan
    prior = {i: rng.uniform(-4, 4, 3) for i in range(1, k + 1) if rng.random() < 0.5}
    out = solve_active_frame(list(range(1, k + 1)), R, prior or None, loss=loss, dim=dim)
    assert set(out) == set(range(1, k + 1))
    assert all(_finite(e) for e in out.values())
    assert out[1].ok and np.allclose(out[1].position[:2], 0.0)  # the origin is the origin
    assert out[2].position[1] == 0.0 and out[2].position[0] >= 0.0  # the axis node is on +x


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(0, 6), st.floats(0, 0.9), st.sampled_from(["linear", "soft_l1"]))
def test_tdoa_never_nan(seed, m, p_missing, loss):
    rng = np.random.default_rng(seed)
    A = rng.uniform(-5, 5, (m, 3)) * np.array([1.0, rng.choice([0.0, 1.0]), 0.0])
    pairs = np.array([(i, j) for i in range(m) for j in range(i + 1, m)], dtype=int).reshape(-1, 2)
    d = rng.uniform(-6, 6, len(pairs))
    d[rng.random(len(pairs)) < p_missing] = np.nan
    x0 = rng.uniform(-5, 5, 3) if rng.random() < 0.5 else None
    assert _finite(tdoa_locate(A, pairs, d, x0, loss=loss))
    if m >= 1:
        assert _finite(tdoa_grid_search(A, pairs, d, step=0.25))
