"""The two-branch passage smoother: exact Jacobian (hypothesis) and the side a team came out on."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization.passage import Window, _Problem, decide, line_moments, mirrored_after, solve_branch

DT = 0.2


def _crossing(seed: int, T: float = 12.0, t_line: float = 6.0, sigma: float = 0.03, tdoa: bool = False):
    """Four robots side by side driving straight across a common line at t_line (truth, (W, 4, 2)),
    with ranges (20 per second, random pairs) and, optionally, TDoA heard by node 3 from pairs of 0-2."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, T + 1e-9, DT)
    x0 = np.array([0.0, 1.4, 2.9, 4.3])
    vy = np.array([0.22, -0.20, 0.18, -0.24])  # m/s across the line: robots at driving speed
    vx = np.array([0.02, 0.0, -0.02, 0.01])

    def at(tt):
        tt = np.asarray(tt, float)[..., None]
        return np.stack([x0 + vx * (tt - t_line), vy * (tt - t_line)], -1)

    truth = at(t)
    m = int(20 * T)
    tm = np.sort(rng.uniform(0, T, m))
    a = rng.integers(0, 4, m)
    b = (a + rng.integers(1, 4, m)) % 4
    if tdoa:
        a, b = rng.integers(0, 3, m), rng.integers(0, 3, m)
        b = np.where(a == b, (a + 1) % 3, b)
    pa, pb = at(tm)[np.arange(m), a], at(tm)[np.arange(m), b]
    rngs = np.column_stack([tm, a, b, np.linalg.norm(pa - pb, axis=1) + rng.normal(0, sigma, m)])
    td = np.zeros((0, 5))
    if tdoa:
        pl = at(tm)[:, 3]
        d = np.linalg.norm(pl - pb, axis=1) - np.linalg.norm(pl - pa, axis=1) + rng.normal(0, sigma, m)
        td = np.column_stack([tm, np.full(m, 3), a, b, d])
    return t, truth, rngs, td


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_jacobian_matches_finite_differences(seed, tdoa) -> None:
    t, truth, rngs, td = _crossing(seed, T=3.0, tdoa=tdoa)
    rng = np.random.default_rng(seed + 1)
    xy = truth + rng.normal(0, 0.1, truth.shape)
    z = rng.uniform(0, 0.5, 4)
    prob = _Problem(Window(t, xy, rngs, td), z, xy[:2], sigma_r=0.06, sigma_d=0.05, accel_sigma=0.1,
                    anchor_sigma=0.05)
    x = xy.ravel()
    J = prob.jacobian(x).toarray()
    eps = 1e-6
    num = np.column_stack([(prob.residuals(x + eps * e) - prob.residuals(x - eps * e)) / (2 * eps)
                           for e in np.eye(x.size)])
    assert J.shape == num.shape
    assert np.allclose(J, num, atol=1e-4 * max(1.0, np.abs(num).max()))


def test_a_team_that_drove_straight_across_comes_out_on_the_other_side() -> None:
    for seed in range(5):
        t, truth, rngs, _ = _crossing(seed)
        s_line = int(round(6.0 / DT))
        bounced, _ = mirrored_after(truth, s_line)  # the forward track of a filter that chose wrongly
        v = decide(Window(t, bounced, rngs, np.zeros((0, 5))), np.zeros(4))
        assert v.flip, v
        v = decide(Window(t, truth, rngs, np.zeros((0, 5))), np.zeros(4))
        assert not v.flip, v


def test_listener_tdoa_carries_the_side_too() -> None:
    t, truth, rngs, td = _crossing(3, tdoa=True)
    s_line = int(round(6.0 / DT))
    bounced, _ = mirrored_after(truth, s_line)
    assert decide(Window(t, bounced, rngs, td), np.zeros(4)).flip
    assert not decide(Window(t, truth, rngs, td), np.zeros(4)).flip


def test_the_smoothed_track_follows_the_ranges() -> None:
    t, truth, rngs, _ = _crossing(7)
    rng = np.random.default_rng(0)
    start = truth + rng.normal(0, 0.15, truth.shape)
    start[:2] = truth[:2]
    out, cost = solve_branch(Window(t, start, rngs, np.zeros((0, 5))), start, np.zeros(4), max_iter=100)
    assert np.isfinite(cost)
    err = np.sqrt(((out - truth) ** 2).sum(-1).mean())
    assert err < 0.5 * np.sqrt(((start - truth) ** 2).sum(-1).mean())


def test_a_window_without_measurements_is_decided_by_the_motion_prior_alone() -> None:
    t, truth, _, _ = _crossing(1)
    win = Window(t, truth, np.zeros((0, 4)), np.zeros((0, 5)))
    v = decide(win, np.zeros(4))
    assert np.isfinite(v.keep_cost) and np.isfinite(v.flip_cost)
    assert not v.flip  # the straight track costs nothing; its mirror has a kink


def test_line_moments_start_with_the_thinnest_tick() -> None:
    t, truth, _, _ = _crossing(2)
    m = line_moments(truth, 0.3)
    assert m[0] == int(round(6.0 / DT))
    assert all(0 < s < len(t) - 1 for s in m[1:])


def test_a_window_too_short_or_not_finite_is_never_flipped() -> None:
    t, truth, rngs, _ = _crossing(4, T=0.4)
    assert not decide(Window(t, truth, rngs, np.zeros((0, 5))), np.zeros(4)).flip
    t, truth, rngs, _ = _crossing(4)
    bad = truth.copy()
    bad[3, 1, 0] = np.nan
    assert not decide(Window(t, bad, rngs, np.zeros((0, 5))), np.zeros(4)).flip
