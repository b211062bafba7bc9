"""The spread lower bound of tiers-triangles (uwbledger.bench.roles_bounds): each inequality, the pointwise bound,
the cell bounds, the exact s-minimisation, and the global bound against exhaustive optima."""

from __future__ import annotations

from itertools import combinations
import math

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.roles import allocate
from uwbledger.bench.roles_bounds import (_SpreadBound, _min_spread_term, spread_bound_at, spread_lower_bound,
                                 triangles_global_lower_bound)
from uwbledger.roles.costs import batch_cost
from uwbledger.roles.swarm import swarm_positions

vec = st.tuples(st.floats(-50, 50), st.floats(-50, 50)).map(np.asarray)


@settings(max_examples=60, deadline=None)
@given(kf=st.integers(2, 9), jf=st.integers(1, 3), seed=st.integers(0, 10_000))
def test_triangle_group_identities(kf, jf, seed):
    """(a): the group's centroid offsets d_T sum to 0, their scatter is Q_F Y, |d_T| <= c_F s."""
    if jf > kf:
        return
    y = np.random.default_rng(seed).normal(0, 3, (kf, 2))
    y -= y.mean(axis=0)
    s2 = float((y * y).sum())
    d = np.asarray([y[list(J)].sum(axis=0) / 3.0 for J in combinations(range(kf), jf)])
    Q = math.comb(kf - 2, jf - 1) / 9.0
    assert np.allclose(d.sum(axis=0), 0.0, atol=1e-9)
    assert np.allclose(d.T @ d, Q * (y.T @ y), rtol=1e-9, atol=1e-9)
    c = math.sqrt(jf * (kf - jf) / kf) / 3.0
    assert float(np.sqrt((d * d).sum(axis=1)).max()) <= c * math.sqrt(s2) * (1 + 1e-9) + 1e-12


@settings(max_examples=200, deadline=None)
@given(v=vec, d=vec)
def test_curvature_inequality(v, d):
    """(b): |v + d| >= r + u.d + d^T (I - u u^T) d / (2 (r + |d|))."""
    r = float(np.hypot(*v))
    if r < 1e-6:
        return
    u = v / r
    rhs = r + u @ d + (d @ d - (u @ d) ** 2) / (2 * (r + float(np.hypot(*d))))
    assert float(np.hypot(*(v + d))) >= rhs - 1e-9 * (1 + r + float(np.hypot(*d)))


@settings(max_examples=200, deadline=None)
@given(w=vec, e=vec)
def test_subtraction_inequality(w, e):
    """(c): |w + e| <= |w| + u.e + |e|^2 / (2 |w|)."""
    wn = float(np.hypot(*w))
    if wn < 1e-6:
        return
    assert float(np.hypot(*(w + e))) <= wn + (w / wn) @ e + (e @ e) / (2 * wn) + 1e-9 * (1 + wn + e @ e / wn)


def _instance(seed: int, n: int, k: int, n_aa: int):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 10, (n, 2))
    if seed % 3 == 0:  # swarm-like: corner nodes always active
        pos[:4] = [[0, 0], [10, 0], [10, 10], [0, 10]]
    if seed % 5 == 0:  # coincident and collinear nodes
        pos[n // 2] = pos[n // 2 - 1]
        pos[-3:, 1] = pos[-3, 1]
    return pos, tuple(range(n_aa))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(7, 40), k=st.integers(3, 11), n_aa=st.integers(0, 4),
       set_seed=st.integers(0, 10_000))
def test_pointwise_spread_bound_below_cost(seed, n, k, n_aa, set_seed):
    """Phi(mu_S) <= C(S) for random active sets S, mu_S the mean of S's free nodes."""
    k = min(k, n - 1)
    n_aa = min(n_aa, k - 1)
    pos, aa = _instance(seed, n, k, n_aa)
    rng = np.random.default_rng(set_seed)
    for _ in range(5):
        free = rng.choice(np.arange(n_aa, n), size=k - n_aa, replace=False)
        S = np.sort(np.concatenate([np.asarray(aa, dtype=np.intp), free]))
        cost = float(batch_cost(pos, S[None, :], "tiers-triangles")[0])
        phi = float(spread_bound_at(pos, k, aa, pos[free].mean(axis=0))[0])
        assert phi <= cost * (1 + 1e-9) + 1e-9, (phi, cost)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(8, 40), half=st.floats(1e-3, 2.0),
       pt_seed=st.integers(0, 10_000))
def test_cell_bound_below_every_point_of_the_cell(seed, n, half, pt_seed):
    pos, aa = _instance(seed, n, 8, 2)
    bound = _SpreadBound(pos, 8, aa)
    rng = np.random.default_rng(pt_seed)
    b = rng.uniform(0, 10, (3, 2))
    cell = bound(b, half)
    pts = b[:, None, :] + rng.uniform(-half, half, (3, 6, 2))
    vals = bound(pts.reshape(-1, 2), 0.0).reshape(3, 6)
    assert np.all(cell[:, None] <= vals + 1e-9 * np.abs(vals))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_min_spread_term_is_a_tight_lower_bound(seed):
    """The s-minimisation is below the minimum of the spread term on a dense grid, and close to it."""
    rng = np.random.default_rng(seed)
    C, L, G, kf = 2, 4, 4, 6
    s = np.sort(rng.uniform(0, 30, (C, L + 1)), axis=1)
    s[:, 0] = 0.0
    lam = np.sort(rng.uniform(0, 10, (C, L)), axis=1)[:, ::-1]
    qkappa = rng.uniform(0, 2, (C, G, L))
    wlo = rng.uniform(0, 10, (C, G))
    wlo[:, 0] = 0.0
    N = np.asarray([20.0, 15.0, 15.0, 6.0])
    E = rng.uniform(1, 3, G) * N
    got = _min_spread_term(lam, qkappa, s, wlo, N, E, kf, n_sub=256)
    A, A2 = np.sqrt(kf * N * E), N * math.sqrt(kf)
    for c in range(C):
        dense, slope = [], 0.0
        for i in range(L):
            x = np.linspace(s[c, i], s[c, i + 1], 2001)[:, None]
            forms = [A * x, A2 * x + qkappa[c, :, i] * x * x]
            with np.errstate(divide="ignore", invalid="ignore"):
                forms += [np.where(wlo[c] > 0, E / (2 * wlo[c]) * x * x, np.inf),
                          np.where(wlo[c] > 0, N / (2 * wlo[c]) * x * x, np.inf) + qkappa[c, :, i] * x * x]
            loss = np.minimum.reduce(forms).sum(axis=1)
            h = lam[c, i] * x[:, 0] ** 2 - loss
            dense.append(float(h.min()))
            dx = max(float(x[1, 0] - x[0, 0]), 1e-12)
            slope = max(slope, 2 * lam[c, i] * float(x[-1, 0]) + float(np.abs(np.diff(loss)).max()) / dx)
        dmin = min(dense)
        assert got[c] <= dmin + 1e-9 * abs(dmin)
        # closeness: on a sub-interval the grid bound loses at most the gain's plus the loss's variation
        width = float(np.diff(s[c]).max()) / 256
        assert got[c] >= dmin - slope * width - 1e-9


def test_global_bounds_below_exhaustive_optimum():
    """Below the exhaustive optimum, and not trivially (swarm layouts, with and without corners)."""
    for n, k, aa, frac in [(16, 4, (0, 1), 0.7), (20, 5, (), 0.65), (24, 4, (0, 1, 2), 0.95)]:
        pos = swarm_positions(n, seed=n)
        opt = allocate(pos, k, always_active=aa, solver="exhaustive").cost
        sp = spread_lower_bound(pos, k, aa, rounds=8, n_s=32)
        assert frac * opt <= sp <= opt * (1 + 1e-9), (n, k, aa, sp, opt)
    rng = np.random.default_rng(23)
    for i in range(3):
        n = int(rng.integers(9, 14))
        k = int(rng.integers(3, 7))
        pos, aa = _instance(i, n, k, int(rng.integers(0, 3)))
        opt = allocate(pos, k, always_active=aa, solver="exhaustive").cost
        sp = spread_lower_bound(pos, k, aa, rounds=8, n_s=32)
        glb = triangles_global_lower_bound(pos, k, aa)
        assert 0 <= sp <= opt * (1 + 1e-9)
        assert 0 <= glb <= opt * (1 + 1e-9)


def test_spread_bound_proves_one_percent_at_n200():
    """Scale: the heuristic's set on the n = 200 swarm layout is within 1 % of a proven bound."""
    pos = swarm_positions(200, seed=200)
    h = allocate(pos, 8, always_active=(0, 1), solver="heuristic")
    lb = spread_lower_bound(pos, 8, (0, 1))
    assert lb <= h.cost
    assert (h.cost - lb) / lb <= 0.01


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(5, 12), k=st.integers(3, 6), n_aa=st.integers(0, 4))
def test_spread_bound_is_finite_and_below_optimum_on_small_degenerate_sets(seed, n, k, n_aa):
    """Few free actives (kf = 1, 2, 3: groups whose centroids do not move), coincident nodes."""
    k = min(k, n - 1)
    n_aa = min(n_aa, k - 1)
    pos, aa = _instance(seed, n, k, n_aa)
    with np.errstate(all="raise"):  # no silent inf / NaN on the way
        sp = spread_lower_bound(pos, k, aa, rounds=6)
    assert math.isfinite(sp)
    assert 0 <= sp <= allocate(pos, k, always_active=aa, solver="exhaustive").cost * (1 + 1e-9)


def test_lower_bounds_reject_bad_input_with_a_clear_message():
    import pytest

    pos = swarm_positions(12, seed=12)
    bad = pos.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="node 5"):
        triangles_global_lower_bound(bad, 4, (0, 1))
    with pytest.raises(ValueError, match="shape"):
        spread_lower_bound(pos[:, :1], 4, (0, 1))
    with pytest.raises(ValueError, match="k = 13"):
        triangles_global_lower_bound(pos, 13, (0, 1))
    with pytest.raises(ValueError, match="out of range"):
        spread_lower_bound(pos, 4, (0, 12))
    with pytest.raises(ValueError, match="repeated"):
        spread_lower_bound(pos, 4, (1, 1))
    # (n, 3) positions: only x, y are used, as by every cost
    pos3 = np.hstack([pos, np.full((12, 1), 7.0)])
    assert spread_lower_bound(pos3, 4, (0, 1), rounds=4) == spread_lower_bound(pos, 4, (0, 1), rounds=4)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 11), k=st.integers(1, 11), n_aa=st.integers(0, 4),
       grid=st.booleans())
def test_exact_enumeration_equals_exhaustive(seed, n, k, n_aa, grid):
    """Same set (lexicographic ties) and cost as the exhaustive solver, every k and always-active count."""
    from uwbledger.bench.roles_bounds import triangles_exact_enumeration

    k = min(k, n)
    n_aa = min(n_aa, k)
    rng = np.random.default_rng(seed)
    pos = np.round(rng.uniform(0, 4, (n, 2))) if grid else rng.uniform(0, 10, (n, 2))  # grid: many ties
    aa = tuple(range(n_aa))
    ref = allocate(pos, k, always_active=aa, solver="exhaustive")
    act, cost = triangles_exact_enumeration(pos, k, aa)
    assert act == ref.active
    assert abs(cost - ref.cost) <= 1e-9 * max(1.0, ref.cost)


def test_exact_enumeration_on_a_swarm_layout_and_its_limits():
    import pytest
    from uwbledger.bench.roles_bounds import triangles_exact_enumeration

    pos = swarm_positions(20, seed=20)
    ref = allocate(pos, 8, always_active=(0, 1), solver="exhaustive")
    assert triangles_exact_enumeration(pos, 8, (0, 1)) == (ref.active, pytest.approx(ref.cost, rel=1e-12))
    with pytest.raises(ValueError, match="max_sets"):
        triangles_exact_enumeration(pos, 8, (0, 1), max_sets=1000)
    with pytest.raises(ValueError, match="ENUM_MAX_FREE"):
        triangles_exact_enumeration(np.random.default_rng(0).uniform(0, 30, (140, 2)), 3, (0, 1))
