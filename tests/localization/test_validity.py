from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization.validity import check_passive_fixes, hull_outside_distance, tdoa_gdop

SQUARE = np.array([[0.0, 0, 0], [4, 0, 0], [4, 3.5, 0], [0, 3.5, 0]])
PAIRS4 = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])


def _brute_distance(poly: np.ndarray, p: np.ndarray) -> float:
    s = np.linspace(0, 1, 2001)[:, None]
    edges = [poly[i] + s * (poly[(i + 1) % len(poly)] - poly[i]) for i in range(len(poly))]
    return float(np.min(np.linalg.norm(np.concatenate(edges) - p, axis=1)))


@settings(max_examples=80, deadline=None)
@given(st.floats(-6, 10), st.floats(-6, 10))
def test_hull_distance_is_zero_inside_and_euclidean_outside(x: float, y: float) -> None:
    d = hull_outside_distance(SQUARE[:, :2], np.array([[x, y]]))[0]
    inside = 0 <= x <= 4 and 0 <= y <= 3.5
    if inside:
        assert d == 0.0
    else:
        assert abs(d - _brute_distance(SQUARE[:, :2], np.array([x, y]))) < 2e-3


@settings(max_examples=60, deadline=None)
@given(st.floats(0.2, 3.8), st.floats(0.2, 3.3))
def test_fixes_inside_a_good_square_are_supported(x: float, y: float) -> None:
    v = check_passive_fixes(np.array([[x, y, 0.0]]), SQUARE, PAIRS4)
    assert v.ok[0] and v.reason[0] == "ok" and v.gdop[0] < 2


def test_far_outside_triangle_run_off_and_track_jump_are_flagged() -> None:
    tri = np.array([[0.0, 0, 0], [3, 0, 0], [1.5, 2.5, 0]])
    pairs = np.array([(0, 1), (0, 2), (1, 2)])
    fixes = np.array([[1.5, 1.0, 0], [3.5, 0.5, 0], [17.6, 3.0, 0], [1.4, 0.9, 0]])
    pred = np.array([[1.5, 1.0], [3.5, 0.5], [2.6, 1.0], [np.nan, np.nan]])
    v = check_passive_fixes(fixes, tri, pairs, predicted_xy=pred, predicted_sigma_m=np.full(4, 0.05))
    assert v.ok.tolist() == [True, True, False, True]
    assert "outside the active hull" in v.reason[2] and "ill-conditioned" in v.reason[2]
    assert "inconsistent with its track" in v.reason[2]
    assert np.isnan(v.track_dev_m[3])
    # 1.5 m outside the middle of an edge, no track: flagged for the hull
    nrm = np.array([2.5, 1.5]) / np.hypot(2.5, 1.5)
    p = np.array([2.25, 1.25]) + 1.5 * nrm
    w = check_passive_fixes(np.array([[p[0], p[1], 0]]), tri, pairs)
    assert not w.ok[0] and w.reason[0].startswith("1.50 m outside the active hull")


def test_singular_geometry_is_ill_conditioned() -> None:
    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    g = tdoa_gdop(line, np.array([(0, 1), (0, 2)]), np.array([[5.0, 0, 0]]))
    assert np.isinf(g[0])
    v = check_passive_fixes(np.array([[5.0, 0, 0]]), line, np.array([(0, 1), (0, 2)]))
    assert not v.ok[0] and "ill-conditioned" in v.reason[0] and "outside" in v.reason[0]
