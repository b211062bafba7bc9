"""The team Kalman filter: exact algebra (hypothesis) and ranges fused over time."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization.teamfilter import TeamFilter, thinness

coords = st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=3, max_size=6)


def _pairwise(xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(xy[:, None] - xy[None], axis=-1)


def _started(xy: np.ndarray, vel: np.ndarray | None = None) -> TeamFilter:
    f = TeamFilter(len(xy), np.zeros(len(xy)))
    f.start_nodes(np.arange(len(xy)), xy, 0.01)
    if vel is not None:
        f.x.reshape(-1, 4)[:, 2:] = vel
    return f


@settings(max_examples=60, deadline=None)
@given(coords, st.floats(0.0, 2 * np.pi), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_gauge_fix_keeps_the_shape_and_relative_velocities(pts, ang, vx, vy) -> None:
    xy = np.array(pts) + 0.01 * np.arange(len(pts))[:, None]  # never all coincident
    rng = np.random.default_rng(len(pts))
    vel = rng.normal(0, 0.2, xy.shape) + [vx, vy]
    f = _started(xy, vel)
    f.P += 1e-3 * np.eye(len(f.x))
    f.fix_gauge()
    p = f.positions()
    assert np.allclose(_pairwise(p), _pairwise(xy), atol=1e-9)
    assert np.allclose(p.mean(0), 0.0, atol=1e-9)
    v = f.x.reshape(-1, 4)[:, 2:]
    assert np.allclose(v.mean(0), 0.0, atol=1e-9)
    perp = np.column_stack([-p[:, 1], p[:, 0]])
    if (p * p).sum() > 1e-6:
        assert abs(float((perp * v).sum())) < 1e-9  # no net spin
    # the covariance stays symmetric, positive semi-definite and finite
    assert np.allclose(f.P, f.P.T) and np.all(np.isfinite(f.P))
    assert np.linalg.eigvalsh(f.P).min() > -1e-9


@settings(max_examples=60, deadline=None)
@given(coords, st.floats(-1, 1), st.floats(-1, 1))
def test_reflection_is_an_involution_that_keeps_every_range(pts, ux, uy) -> None:
    if abs(ux) + abs(uy) < 1e-3:
        ux = 1.0
    xy = np.array(pts)
    f = _started(xy)
    x0, P0 = f.x.copy(), f.P.copy()
    f.reflect([ux, uy])
    assert np.allclose(_pairwise(f.positions()), _pairwise(xy), atol=1e-9)
    f.reflect([ux, uy])
    assert np.allclose(f.x, x0) and np.allclose(f.P, P0)


@settings(max_examples=40, deadline=None)
@given(coords, st.floats(-3, 3))
def test_a_range_update_moves_towards_the_measurement_and_stays_finite(pts, err) -> None:
    xy = np.array(pts) + 0.01 * np.arange(len(pts))[:, None]
    f = _started(xy)
    d0 = float(np.hypot(*(xy[0] - xy[1])))
    target = max(d0 + err, 0.0)
    f.update_range(0.0, 0, 1, target)
    d1 = float(np.hypot(*(f.positions()[0] - f.positions()[1])))
    assert abs(d1 - target) <= abs(d0 - target) + 1e-9
    assert np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))
    assert np.linalg.eigvalsh(0.5 * (f.P + f.P.T)).min() > -1e-9


def test_noise_free_ranges_over_time_recover_a_moving_team_from_a_rough_start() -> None:
    rng = np.random.default_rng(3)
    n, dt = 4, 0.05
    p = np.array([[0.0, 0.0], [3.0, 0.2], [2.5, 2.8], [-0.4, 2.2]])
    v = rng.normal(0, 0.15, (n, 2))
    f = TeamFilter(n, np.zeros(n), sigma_tof_m=0.02)
    f.start_nodes(np.arange(n), p + rng.normal(0, 0.2, p.shape), 0.04)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    for s in range(600):
        t = (s + 1) * dt
        q = p + v * t
        a, b = pairs[s % len(pairs)]
        f.update_range(t, a, b, float(np.hypot(*(q[a] - q[b]))))
        if s % 6 == 5:
            f.fix_gauge()
    assert np.allclose(_pairwise(f.positions()), _pairwise(p + v * 600 * dt), atol=0.03)


def test_thinness_is_the_rms_distance_from_the_principal_line() -> None:
    d, u = thinness(np.array([[0.0, 0.1], [1.0, -0.1], [2.0, 0.1], [3.0, -0.1]]))
    assert abs(d - 0.1) < 0.02 and abs(abs(u[0]) - 1.0) < 0.01
    assert thinness(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))[0] < 1e-9
