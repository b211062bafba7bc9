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
        "roles": {"k": 3, "always_active": [1, 2]},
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


def _step_by_step_reference(scenario, duration_s, dt):
    """The planner and kinematics one step at a time for every robot (the straightforward version
    the round-by-round integration replaced): the oracle for byte equality."""
    import math

    lim = RobotLimits.from_scenario(scenario)
    nodes = scenario.nodes
    n = len(nodes)
    n_wp = max((len(nd.waypoints) for nd in nodes if not nd.fixed), default=0)
    p = np.zeros((n, 3))
    th = np.zeros(n)
    wps = np.zeros((max(n_wp, 1), n, 2))
    for i, nd in enumerate(nodes):
        if nd.fixed:
            p[i] = nd.position
        else:
            p[i] = (nd.start[0], nd.start[1], nd.height_m)
            th[i] = nd.start[2]
            for w in range(max(n_wp, 1)):
                wps[w, i] = nd.waypoints[w % len(nd.waypoints)] if nd.waypoints else nd.start[:2]
    n_wp = max(n_wp, 1)
    movers = [i for i, nd in enumerate(nodes) if not nd.fixed]
    steps = int(np.floor(duration_s / dt + 1e-9)) + 1
    P = np.empty((steps, n, 3))
    TH = np.empty((steps, n))
    V = np.zeros((steps, n))
    W = np.zeros((steps, n))
    IDX = np.empty(steps, dtype=np.int64)
    R = np.ones((steps, n), dtype=bool)
    px, py, ph = list(p[:, 0]), list(p[:, 1]), list(th)
    idx = 0
    for s in range(steps):
        if all(math.hypot(wps[idx % n_wp, i, 0] - px[i], wps[idx % n_wp, i, 1] - py[i])
               <= lim.waypoint_tolerance_m for i in movers):
            idx += 1
        IDX[s] = idx % n_wp
        for i in movers:
            x, y, h = px[i], py[i], ph[i]
            P[s, i, 0], P[s, i, 1], TH[s, i] = x, y, h
            dx, dy = wps[idx % n_wp, i, 0] - x, wps[idx % n_wp, i, 1] - y
            dist = math.hypot(dx, dy)
            if dist <= lim.waypoint_tolerance_m:
                continue
            R[s, i] = False
            err = (math.atan2(dy, dx) - h + math.pi) % (2 * math.pi) - math.pi
            w = min(lim.max_turn_rate_rps, max(-lim.max_turn_rate_rps, lim.heading_gain * err))
            v = min(lim.max_speed_mps, lim.distance_gain * dist) * max(0.0, math.cos(err))
            V[s, i], W[s, i] = v, w
            mid = h + 0.5 * w * dt
            px[i] = x + v * dt * math.cos(mid)
            py[i] = y + v * dt * math.sin(mid)
            ph[i] = (h + w * dt + math.pi) % (2 * math.pi) - math.pi
    for i in range(n):
        if nodes[i].fixed:
            P[:, i] = p[i]
            TH[:, i] = th[i]
        else:
            P[:, i, 2] = p[i, 2]
    return P, TH, V, W, IDX, R


_xy = st.tuples(st.floats(-1, 4), st.floats(-1, 4))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(_xy, st.floats(-3, 3), st.lists(_xy, max_size=3), st.booleans()), max_size=3),
       st.sampled_from([0.01, 0.05, 0.5, 3.0]), st.sampled_from([(0.02, 0.02), (0.1, 0.02), (6.0, 0.02), (20.0, 0.05)]))
def test_round_by_round_integration_equals_step_by_step(robots, tol, timing):
    nodes = [{"id": 1, "owner": "A", "fixed": True, "position": [0, 0, 0]},
             {"id": 2, "owner": "A", "fixed": True, "position": [3, 0, 0]}]
    for r, ((x, y), yaw, wps, on_first) in enumerate(robots):
        wps = [list(w) for w in wps]
        if wps and on_first:
            wps[0] = [x, y]  # starts on its first waypoint: the planner advances at step 0
        nodes.append({"id": 3 + r, "owner": "A", "start": [x, y, yaw], **({"waypoints": wps} if wps else {})})
    # robots may start on one spot here: the integrator is under test, not the layout
    sc = parse_scenario({"orgs": [{"name": "A"}], "nodes": nodes, "roles": {"k": min(3, len(nodes)),
                                                                            "always_active": [1, 2]},
                         "robot": {"waypoint_tolerance_m": tol}}, check_layout=False)
    duration, dt = timing
    tr = simulate_trajectories(sc, duration, dt)
    for got, want in zip((tr.pos, tr.heading, tr.speed, tr.turn_rate, tr.target_index, tr.reached),
                         _step_by_step_reference(sc, duration, dt)):
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_round_by_round_equals_step_by_step_on_the_paper_scenario():
    sc = load_scenario("paper")
    tr = simulate_trajectories(sc, 120.0, 0.02)
    for got, want in zip((tr.pos, tr.heading, tr.speed, tr.turn_rate, tr.target_index, tr.reached),
                         _step_by_step_reference(sc, 120.0, 0.02)):
        assert got.tobytes() == want.tobytes()


@settings(max_examples=40, deadline=None)
@given(times=st.lists(st.floats(-5.0, 700.0, allow_nan=False), min_size=1, max_size=30), seed=st.integers(0, 10**6))
def test_at_nodes_equals_at_bit_for_bit(paper_traj, times, seed):
    traj = paper_traj[1]
    t = np.asarray(times)
    nodes = np.random.default_rng(seed).integers(0, traj.pos.shape[1], len(t))
    want = traj.at(t)[np.arange(len(t)), nodes]
    assert np.array_equal(traj.at_nodes(t, nodes), want)
