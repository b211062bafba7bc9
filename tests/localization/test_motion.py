"""The adaptive constant-velocity motion prior on moving data: never worse than no prior."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.localization.motion import ConstantVelocityTracker
from uwbledger.localization.warmstart import tdoa_batch
from uwbledger.radio import RadioParams, simulate_tdoa


def random_waypoint_path(rng: np.random.Generator, T: int, dt: float, speed: float = 0.25,
                         box: tuple[float, float] = (5.0, 4.0), pause_s: float = 1.0) -> np.ndarray:
    """(T, 2) positions (m) of a robot driving at ``speed`` between random waypoints, pausing at each."""
    p = rng.uniform(0, box)
    goal = rng.uniform(0, box)
    wait = 0.0
    out = np.empty((T, 2))
    for t in range(T):
        out[t] = p
        if wait > 0:
            wait -= dt
            continue
        d = goal - p
        dist = float(np.hypot(*d))
        if dist <= speed * dt:
            p, goal, wait = goal.copy(), rng.uniform(0, box), pause_s
        else:
            p = p + d / dist * speed * dt
    return out


def run_listener(seed: int, anchors_xy: np.ndarray, T: int = 300, dt: float = 0.2, rounds: int = 6,
                 speed: float = 0.25, box: tuple[float, float] = (6.0, 5.0)) -> dict[str, float]:
    """RMSE (m) of a moving TDoA listener's fixes: no prior, constant-position prior 0.1 m, tracker."""
    rng = np.random.default_rng(seed)
    params = RadioParams()
    path = random_waypoint_path(rng, T, dt, speed=speed, box=box)
    k = len(anchors_xy)
    A = np.column_stack([anchors_xy, np.zeros(k)])
    pairs = np.array([(i, j) for i in range(k) for j in range(i + 1, k)])
    trk = ConstantVelocityTracker(1)
    prev = {"none": path[0].copy(), "const": path[0].copy()}
    err = {"none": [], "const": [], "tracker": []}
    for t in range(T):
        L = np.array([[*path[t], 0.0]])
        d = simulate_tdoa(np.repeat(L[None], rounds * len(pairs), 0).reshape(rounds, len(pairs), 3),
                          np.tile(A[pairs[:, 0]], (rounds, 1, 1)), np.tile(A[pairs[:, 1]], (rounds, 1, 1)),
                          rng, params)
        D = np.median(d, axis=0)[None]
        for name, sig in (("none", None), ("const", 0.1)):
            r = tdoa_batch(A, pairs, D, prev[name][None], np.zeros(1), loss="soft_l1", sigma_m=params.tdoa_sigma_m,
                           prior_sigma_m=sig)
            prev[name] = r.pos[0, :2] if r.ok[0] else prev[name]
            err[name].append(np.hypot(*(prev[name] - path[t])))
        # the tracker: solve without a prior from the prediction, then fuse the fix with its covariance
        pred, _, started = trk.predict(t * dt)
        x0 = pred if started[0] else path[0][None]
        r = tdoa_batch(A, pairs, D, x0, np.zeros(1), loss="soft_l1", sigma_m=params.tdoa_sigma_m)
        trk.update(t * dt, r.pos[:, :2], r.cov_xy, r.ok)
        est = trk.x[0, :2] if trk.started[0] else x0[0]  # before its first fix a node holds its start
        err["tracker"].append(np.hypot(*(est - path[t])))
    return {k_: float(np.sqrt(np.mean(np.square(v)))) for k_, v in err.items()}


SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.5], [0.0, 3.5]])
TRIANGLE = np.array([[0.0, 0.0], [3.0, 0.0], [1.5, 2.5]])


@pytest.mark.parametrize("anchors,box", [(SQUARE, (6.0, 5.0)), (TRIANGLE, (3.5, 3.0))],
                         ids=["k4-often-outside", "k3-around"])
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_tracker_never_worse_than_no_prior_on_moving_listener(anchors: np.ndarray, box: tuple[float, float],
                                                             seed: int) -> None:
    # (three anchors with the listener far outside their triangle give two exact TDoA solutions: there
    # no prior picks the right one reliably; such fixes are flagged by localization.validity instead)
    e = run_listener(seed, anchors, box=box)
    assert e["tracker"] <= e["none"], e


def test_constant_position_prior_drags_a_fast_robot_the_tracker_does_not() -> None:
    e = run_listener(7, SQUARE, speed=0.5)
    assert e["const"] > e["none"]  # the fixed-width prior fights the motion
    assert e["tracker"] < e["const"] and e["tracker"] <= e["none"], e


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 1.0), st.floats(0.01, 0.3))
def test_straight_line_is_followed_without_lag(seed: int, speed: float, noise: float) -> None:
    rng = np.random.default_rng(seed)
    trk = ConstantVelocityTracker(2)
    v = np.array([[speed, 0.0], [0.0, -speed]])
    for t in range(200):
        truth = v * t * 0.2
        trk.update(t * 0.2, truth + rng.normal(0, noise, (2, 2)), np.tile(np.eye(2) * noise ** 2, (2, 1, 1)))
    pos, sig = trk.prior_sigma(200 * 0.2)
    assert np.all(np.hypot(*(pos - v * 40.0).T) < 5 * sig + 1e-6)
    sv = np.sqrt(np.stack([trk.P[:, 2, 2], trk.P[:, 3, 3]], 1))
    assert np.all(np.abs(trk.x[:, 2:] - v) < 5 * sv)


def test_a_manoeuvre_widens_the_prior_and_bad_fixes_never_enter() -> None:
    trk = ConstantVelocityTracker(1)
    for t in range(20):
        trk.update(t * 0.2, np.array([[0.0, 0.0]]), np.eye(2)[None] * 1e-4)
    _, s_still = trk.prior_sigma(4.0)
    trk.update(4.0, np.array([[0.2, 0.0]]), np.eye(2)[None] * 1e-4)  # the robot starts off fast
    _, s_after = trk.prior_sigma(4.2)
    assert s_after[0] > 1.4 * s_still[0] and trk.scale[0] > 1.5
    # a fix no manoeuvre explains is not fused; three more in a row restart the node there
    x = trk.x.copy()
    trk.update(4.2, np.array([[5.0, 0.0]]), np.eye(2)[None] * 1e-4)
    assert np.array_equal(trk.x, x)
    for t in (4.4, 4.6, 4.8):
        trk.update(t, np.array([[5.0, 0.0]]), np.eye(2)[None] * 1e-4)
    assert trk.x[0, 0] == pytest.approx(5.0, abs=0.01)
    x = trk.x.copy()
    trk.update(5.0, np.array([[np.nan, 0.0]]), np.eye(2)[None])
    assert np.array_equal(trk.x, x) and np.all(np.isfinite(trk.P))
    with pytest.raises(ValueError):
        ConstantVelocityTracker(1, accel_sigma_mps2=0.0)
