"""tdoa_locate_many: many listeners at once, with the scalar solver's decision rule."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization import tdoa_locate
from uwbledger.localization.tdoa_many import tdoa_locate_many


def _setup(seed: int, L: int, noise: float, anchor_err: float):
    rng = np.random.default_rng(seed)
    A = np.c_[rng.uniform(0, 20, (8, 2)), np.zeros(8)]
    A[:4, :2] = [[0, 0], [20, 0], [20, 20], [0, 20]]  # listeners well inside the hull
    truth = rng.uniform(3, 17, (L, 2))
    pairs = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)])
    d = lambda p, a: np.hypot(p[:, None, 0] - a[None, :, 0], p[:, None, 1] - a[None, :, 1])  # noqa: E731
    D = d(truth, A)[:, pairs[:, 1]] - d(truth, A)[:, pairs[:, 0]] + rng.normal(0, noise, (L, len(pairs)))
    D[rng.random(D.shape) < 0.1] = np.nan
    A_seen = A.copy()
    A_seen[:, :2] += rng.normal(0, anchor_err, (8, 2))  # what an uncalibrated chain's active solve gives
    prior = truth + rng.uniform(-0.8, 0.8, truth.shape)
    return A_seen, pairs, D, prior, truth


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), L=st.integers(1, 12), loss=st.sampled_from(["linear", "soft_l1"]))
def test_noise_free_listeners_are_found_from_a_rough_prior(seed, L, loss):
    A, pairs, D, prior, truth = _setup(seed, L, 0.0, 0.0)
    res = tdoa_locate_many(A, pairs, D, prior, np.zeros(L), loss=loss)
    assert res.ok.all()
    np.testing.assert_allclose(res.pos[:, :2], truth, atol=1e-3)
    assert np.all(np.isfinite(res.pos)) and np.all(res.pos[:, 2] == 0.0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6), L=st.integers(1, 8))
def test_agrees_with_the_scalar_solver_on_biased_anchors(seed, L):
    A, pairs, D, prior, truth = _setup(seed, L, 0.03, 0.05)
    res = tdoa_locate_many(A, pairs, D, prior, np.zeros(L), sigma_m=0.05)
    for q in range(L):
        row = np.isfinite(D[q])
        e = tdoa_locate(A, pairs[row], D[q, row], np.array([*prior[q], 0.0]), dim=2, z=0.0, sigma_m=0.05)
        assert res.ok[q] == e.ok
        if e.ok:
            assert np.hypot(*(res.pos[q, :2] - e.position[:2])) < 0.01


def test_unfixable_listener_keeps_its_prior():
    A, pairs, D, prior, truth = _setup(1, 3, 0.0, 0.0)
    D[1] = np.nan  # heard nothing
    res = tdoa_locate_many(A, pairs, D, prior, np.full(3, 0.2))
    assert not res.ok[1] and np.array_equal(res.pos[1, :2], prior[1]) and res.pos[1, 2] == 0.2
    assert res.ok[[0, 2]].all()
