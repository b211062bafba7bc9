"""rigid_core: the rows a tick's ranges can determine."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization.coverage import rigid_core


def _ranges(k: int, pairs: list[tuple[int, int]]) -> np.ndarray:
    R = np.full((k, k), np.nan)
    for a, b in pairs:
        R[a, b] = R[b, a] = 1.0
    return R


def test_all_pairs_ranged_keeps_everything():
    k = 8
    assert rigid_core(_ranges(k, [(a, b) for a in range(k) for b in range(a + 1, k)])) is None


def test_sparse_first_tick_keeps_the_frame_only():
    # 500 nodes, 40 exchanges on the first pairs of the round: nobody has three ranges
    pairs = [(a, b) for a in range(500) for b in range(a + 1, 500)][:40]
    keep = rigid_core(_ranges(500, pairs))
    assert keep is not None and keep[:2].all() and keep.sum() == 2


@settings(max_examples=60, deadline=None)
@given(k=st.integers(3, 14), seed=st.integers(0, 10**6), p=st.floats(0.05, 1.0))
def test_core_is_the_largest_set_where_every_free_row_has_three_ranges_inside(k, seed, p):
    rng = np.random.default_rng(seed)
    pairs = [(a, b) for a in range(k) for b in range(a + 1, k) if rng.random() < p]
    R = _ranges(k, pairs)
    keep = rigid_core(R)
    have = np.isfinite(R)
    if keep is None:
        assert (have.sum(axis=1) >= 3).all()
        return
    assert keep[:2].all()
    inside = have[:, keep].sum(axis=1)
    assert (inside[keep][2:] >= 3).all()  # every kept free row: three ranges to kept rows
    # maximal: adding back any dropped row alone would leave it with fewer than 3 ranges inside
    assert (inside[~keep] < 3).all()
