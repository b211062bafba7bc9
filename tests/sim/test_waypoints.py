from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.scenario import ScenarioError, load_scenario, parse_scenario
from uwbledger.sim.robots import simulate_trajectories
from uwbledger.sim.waypoints import random_lockstep_waypoints, with_random_waypoints


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(1, 8))
def test_waypoints_in_the_area_and_apart(seed: int, m: int, rounds: int) -> None:
    w = random_lockstep_waypoints(m, rounds, (1.0, -2.0, 6.0, 2.0), np.random.default_rng(seed), 0.8)
    assert w.shape == (rounds, m, 2)
    assert np.all((w[..., 0] >= 1) & (w[..., 0] <= 6) & (w[..., 1] >= -2) & (w[..., 1] <= 2))
    for r in range(rounds):
        d = np.linalg.norm(w[r][:, None] - w[r][None], axis=-1)[np.triu_indices(m, 1)]
        assert m < 2 or d.min() >= 0.8


def test_impossible_separation_is_a_clear_error() -> None:
    with pytest.raises(ScenarioError, match="cannot place"):
        random_lockstep_waypoints(5, 1, (0, 0, 1, 1), np.random.default_rng(0), 3.0, max_tries=50)


def test_team_4_moving_robots_all_move_and_the_seed_draws_the_route() -> None:
    s = load_scenario("team-4-moving")
    assert s.node_ids == (2, 5, 6, 9) and s.frame_nodes == (5, 6) and not any(nd.fixed for nd in s.nodes)
    a = simulate_trajectories(s, 60.0, 0.05)
    b = simulate_trajectories(s, 60.0, 0.05, waypoint_seed=2)
    moved = np.linalg.norm(np.diff(a.pos[:, :, :2], axis=0), axis=-1).sum(axis=0)
    assert np.all(moved > 3.0)  # every robot drives (0.25 m/s limit, pauses at waypoints)
    assert np.abs(a.pos - b.pos).max() > 0.5
    assert np.array_equal(a.pos, simulate_trajectories(s, 60.0, 0.05).pos)
    inside = (a.pos[..., 0] >= -0.1) & (a.pos[..., 0] <= 5.1) & (a.pos[..., 1] >= -0.1) & (a.pos[..., 1] <= 4.1)
    assert inside.all()


def _base(**roles) -> dict:
    return {"orgs": [{"name": "A"}], "roles": {"k": 3, "always_active": [5, 6], **roles},
            "nodes": [{"id": i, "owner": "A", "start": [0.0, float(i), 0.0]} for i in (2, 5, 6, 9)]}


def test_frame_nodes_key_is_validated() -> None:
    assert parse_scenario(_base(frame_nodes=[6, 5])).frame_nodes == (6, 5)
    for bad, match in (([5, 9], "always_active"), ([5], "frame_nodes"), ([5, 5], "two different"),
                       ("5,6", "frame_nodes")):
        with pytest.raises(ScenarioError, match=match):
            parse_scenario(_base(frame_nodes=bad))


def test_random_waypoints_table_is_validated() -> None:
    d = _base()
    d["random_waypoints"] = {"rounds": 3, "area_m": [0, 0, 5]}
    with pytest.raises(ScenarioError, match="area_m"):
        parse_scenario(d)
    d["random_waypoints"] = {"rounds": 3, "area_m": [0, 0, 5, 4], "bogus": 1}
    with pytest.raises(ScenarioError, match="bogus"):
        parse_scenario(d)
    d["random_waypoints"] = {"rounds": 3, "area_m": [5, 0, 0, 4]}
    with pytest.raises(ScenarioError, match="x1 > x0"):
        with_random_waypoints(parse_scenario(d))
