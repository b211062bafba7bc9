import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.scenario import load_scenario, parse_scenario
from uwbledger.sim.robots import RobotLimits, simulate_trajectories


@pytest.fixture(scope="module")
def paper_traj():
    sc = load_scenario("paper")
    return sc, simulate_trajectories(sc, 60.0, 1.0 / sc.mocap_hz)


def test_lock_step_no_robot_heads_on_before_all_reached(paper_traj):
    sc, tr = paper_traj
    robots = [i for i, nd in enumerate(sc.nodes) if not nd.fixed]
    changes = np.flatnonzero(np.diff(tr.target_index) != 0) + 1
    assert len(changes) >= 2, "robots should complete several waypoint rounds in 60 s"
    tol = RobotLimits.from_scenario(sc).waypoint_tolerance_m
    for s in changes:
        prev = tr.target_index[s - 1]
        # every robot was at its waypoint `prev` when the planner advanced
        for i in robots:
            wp = sc.nodes[i].waypoints[prev % len(sc.nodes[i].waypoints)]
            assert np.hypot(*(tr.pos[s, i, :2] - wp)) <= tol + 1e-9
    # and while a round is under way, some robot is still travelling
    for a, b in zip(changes[:-1], changes[1:]):
        assert not tr.reached[a:b - 1][:, robots].all(axis=1).any()


def test_differential_drive_limits(paper_traj):
    sc, tr = paper_traj
    lim = RobotLimits.from_scenario(sc)
    step = np.hypot(*(np.diff(tr.pos[:, :, :2], axis=0).transpose(2, 0, 1)))
    assert step.max() <= lim.max_speed_mps * tr.dt * (1 + 1e-9)
    assert tr.speed.min() >= 0.0  # no reversing
    assert np.abs(tr.turn_rate).max() <= lim.max_turn_rate_rps + 1e-12
    dth = np.abs((np.diff(tr.heading, axis=0) + np.pi) % (2 * np.pi) - np.pi)
    assert dth.max() <= lim.max_turn_rate_rps * tr.dt * (1 + 1e-9)
    # fixed nodes never move
    assert np.all(tr.pos[:, 0] == [0.0, 0.0, 0.0])
    assert np.allclose(tr.pos[:, 1], sc.nodes[1].position)
    # the robots actually move (speed reached close to the limit)
    assert tr.speed.max() > 0.9 * lim.max_speed_mps


def test_bad_limits_named():
    with pytest.raises(ValueError, match="max_speed_mps"):
        RobotLimits(max_speed_mps=-1.0)
    sc = load_scenario("paper")
    with pytest.raises(ValueError, match="duration_s"):
        simulate_trajectories(sc, float("nan"), 0.01)


def _one_robot(wps):
    return parse_scenario({
        "orgs": [{"name": "A"}],
        "nodes": [
            {"id": 1, "owner": "A", "fixed": True, "position": [0, 0, 0]},
            {"id": 2, "owner": "A", "fixed": True, "position": [3, 0, 0]},
            {"id": 3, "owner": "A", "start": [1.0, 1.0, 0.0], "waypoints": wps},
        ],
        "roles": {"k": 2, "always_active": [1, 2]},
    })


@settings(max_examples=15, deadline=None)
@given(st.lists(st.tuples(st.floats(-2, 4), st.floats(-2, 4)), min_size=1, max_size=3))
def test_reaches_any_waypoint(wps):
    sc = _one_robot([list(w) for w in wps])
    tr = simulate_trajectories(sc, 80.0, 0.02)
    # each of the first waypoints is reached within 80 s (<= ~8.5 m path at 0.25 m/s plus turning)
    first = np.array(wps[0])
    d = np.hypot(*(tr.pos[:, 2, :2] - first).T)
    assert d.min() <= RobotLimits().waypoint_tolerance_m + 1e-9
    assert np.isfinite(tr.pos).all()
