"""The tdoa-crlb swap table of the heuristic equals the cost of every swapped set, computed directly."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.roles.costs import _passive_table, batch_cost, crlb_from_sums, unit_vectors, unit_xy
from uwbledger.roles.heuristic import _swap_costs


@settings(max_examples=60, deadline=None)
@given(n=st.integers(6, 30), k=st.integers(3, 5), seed=st.integers(0, 2**31 - 1), dup=st.booleans())
def test_crlb_swap_table_equals_the_cost_of_each_swapped_set(n, k, seed, dup):
    rng = np.random.default_rng(seed)
    p = np.round(rng.uniform(-5, 5, (n, 2)), 1)
    if dup:
        p[1] = p[0]  # coincident nodes: zero unit vectors
    active = sorted(rng.choice(n, k, replace=False).tolist())
    free = active[1:]
    passive = [i for i in range(n) if i not in active]
    cand = sorted(rng.choice(passive, min(len(passive), 5), replace=False).tolist())
    got = _swap_costs(p, active, free, passive, cand, "tdoa-crlb", {})
    want = np.array([[batch_cost(p, np.asarray([sorted(set(active) - {a} | {b})]), "tdoa-crlb")[0] for b in cand]
                     for a in free])
    assert got.shape == want.shape
    # incremental sums (S - t(a) + t(b)) lose a few digits where J is nearly singular; the local
    # search re-evaluates every accepted set exactly, so the table only has to rank swaps
    np.testing.assert_allclose(got, want, rtol=1e-6)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(4, 20), seed=st.integers(0, 2**31 - 1))
def test_unit_xy_equals_unit_vectors_and_batch_cost_its_direct_form(n, seed):
    rng = np.random.default_rng(seed)
    p = np.round(rng.uniform(0, 3, (n, 2)), 1)  # coarse grid: coincident nodes happen
    u = unit_vectors(p)
    every = np.arange(n)
    ux, uy = unit_xy(p, every[:, None], every[None, :])
    assert np.array_equal(ux, u[..., 0]) and np.array_equal(uy, u[..., 1])
    assert np.all(np.isfinite(u)) and np.all(u[every, every] == 0.0)
    sets = np.sort(np.array([rng.choice(n, 3, replace=False) for _ in range(4)]), axis=1)
    pas = _passive_table(n, sets)
    ua = u[pas[:, :, None], sets[:, None, :]]
    x, y = ua[..., 0], ua[..., 1]
    direct = crlb_from_sums((x * x).sum(-1), (x * y).sum(-1), (y * y).sum(-1), x.sum(-1), y.sum(-1), 3).sum(axis=1)
    assert np.array_equal(batch_cost(p, sets, "tdoa-crlb"), direct)
