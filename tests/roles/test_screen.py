"""The heuristic's screening bounds (roles/_screen.py): rigorous lower bounds of Weber sums."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uwbledger.roles._screen import TangentGrid, weber_sums

coord = st.floats(min_value=-30.0, max_value=30.0, allow_nan=False, allow_infinity=False)


def _direct(p2: np.ndarray, c: np.ndarray, cols) -> np.ndarray:
    return np.array([sum(float(np.hypot(*(p2[i] - ci))) for i in cols) for ci in c])


@st.composite
def layouts(draw, n_max: int = 25):
    n = draw(st.integers(1, n_max))
    pos = draw(arrays(np.float64, (n, 2), elements=coord))
    if draw(st.booleans()):  # duplicated nodes and nodes on grid points are the edge cases
        pos = np.vstack([pos, pos[: max(1, n // 2)]])
    excl = sorted(draw(st.sets(st.integers(0, len(pos) - 1), max_size=min(len(pos), 8))))
    return pos, np.asarray(excl, dtype=np.intp)


def test_weber_sums_equal_a_direct_sum():
    rng = np.random.default_rng(3)
    p2 = rng.uniform(-10, 10, (37, 2))
    c = rng.uniform(-12, 12, (2000, 2))  # more than one block
    got = weber_sums(p2[:, 0].copy(), p2[:, 1].copy(), c[:, 0].copy(), c[:, 1].copy())
    assert np.allclose(got, _direct(p2, c, range(37)), rtol=1e-13, atol=1e-12)
    assert weber_sums(np.zeros(0), np.zeros(0), c[:3, 0].copy(), c[:3, 1].copy()).tolist() == [0.0] * 3


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.integers(0, 2**31 - 1))
def test_tangent_bounds_are_below_the_exact_sum(layout, seed):
    pos, excl = layout
    grid = TangentGrid(pos)
    rng = np.random.default_rng(seed)
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    # queries inside the bounding box (where the heuristic asks), at nodes, at grid points, outside
    q = np.vstack([rng.uniform(lo, hi + 1e-9, (40, 2)), pos[:5],
                   np.c_[grid.gpx[:5], grid.gpy[:5]], rng.uniform(lo - 5, hi + 5, (10, 2))])
    keep = [i for i in range(len(pos)) if i not in set(excl.tolist())]
    exact = _direct(pos, q, keep)
    lb = grid.lower_bounds(q[:, 0].copy(), q[:, 1].copy(), excl)
    assert np.isfinite(lb).all()
    scale = 1e-9 * (1.0 + np.abs(pos).max()) * len(pos)
    assert (lb <= exact + scale).all()
    # at its own grid point the tangent plane is exact
    g = np.c_[grid.gpx[grid.have], grid.gpy[grid.have]]
    if len(g):
        at = grid.lower_bounds(g[:, 0].copy(), g[:, 1].copy(), excl)
        assert np.allclose(at, _direct(pos, g, keep), rtol=1e-9, atol=scale)


def test_incremental_exclusion_updates_match_a_fresh_grid():
    rng = np.random.default_rng(11)
    pos = rng.uniform(0, 20, (120, 2))
    q = rng.uniform(0, 20, (500, 2))
    grid = TangentGrid(pos)
    sets = [np.arange(8), np.r_[0:7, 50], np.r_[0:6, 50, 77], np.r_[1:6, 50, 77, 99], np.arange(8)]
    for excl in sets:  # swaps: incremental updates of the same grid
        got = grid.lower_bounds(q[:, 0].copy(), q[:, 1].copy(), excl)
        fresh = TangentGrid(pos).lower_bounds(q[:, 0].copy(), q[:, 1].copy(), excl)
        assert np.allclose(got, fresh, rtol=1e-12, atol=1e-9)
        exact = _direct(pos, q[:50], [i for i in range(120) if i not in set(excl.tolist())])
        assert (got[:50] <= exact + 1e-9).all()
        # and the bound is useful: within a few percent of the exact sum on this layout
        assert (got[:50] >= 0.97 * exact).all()


def test_coincident_nodes_give_a_finite_grid():
    grid = TangentGrid(np.zeros((10, 2)))
    lb = grid.lower_bounds(np.array([0.0, 1.0]), np.array([0.0, -2.0]), np.array([0, 1], dtype=np.intp))
    assert np.isfinite(lb).all()
    assert lb[0] <= 1e-12 and lb[1] <= 8 * np.sqrt(5.0) + 1e-9
