"""Differential-drive robots with Jetbot-like limits and the paper's lock-step planner.

Frame: the scenario's world frame, which coincides with the relative UWB frame
(node 1 at the origin, node 2 on +x, z up). Positions in metres, headings in
radians (counter-clockwise from +x), times in seconds.

The planner is the one of the paper's experiment: every robot has its own list
of waypoints; a robot that reached its current waypoint waits there, and no
robot heads for waypoint ``i + 1`` until *all* robots reached waypoint ``i``.
When the lists run out the planner starts again from the first waypoint, so a
scenario of any duration keeps the robots switching between inner and outer
positions.

The kinematics are integrated by hand (a unicycle with clipped commands is a
few lines; no robotics library models exactly these limits), vectorised over
the robots so one step costs a handful of numpy operations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uwbledger.scenario import Scenario


@dataclass(frozen=True)
class RobotLimits:
    """Jetbot-like differential-drive limits."""

    max_speed_mps: float = 0.25  #: forward speed limit, m/s (the drive does not reverse)
    max_turn_rate_rps: float = 1.5  #: yaw-rate limit, rad/s
    waypoint_tolerance_m: float = 0.05  #: a waypoint counts as reached within this radius, m
    heading_gain: float = 3.0  #: yaw-rate command per radian of heading error, 1/s
    distance_gain: float = 0.5  #: forward speed command per metre to go, 1/s

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_turn_rate_rps", "waypoint_tolerance_m", "heading_gain", "distance_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"robot limits: {name} must be a positive finite number, got {v!r}")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "RobotLimits":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(scenario.robot) - known
        if unknown:
            raise ValueError(f"[robot]: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**{k: float(v) for k, v in scenario.robot.items()})


@dataclass(frozen=True)
class Trajectory:
    """Ground-truth motion of every node, sampled at a fixed step.

    ``pos[s, i]`` is node ``i`` (0-based, scenario order) at time ``t[s]``;
    fixed nodes are included with constant positions.
    """

    t: np.ndarray  #: (S,) seconds, uniform step
    pos: np.ndarray  #: (S, n, 3) metres, world frame
    heading: np.ndarray  #: (S, n) radians
    speed: np.ndarray  #: (S, n) commanded forward speed over the step starting at t[s], m/s
    turn_rate: np.ndarray  #: (S, n) commanded yaw rate over the step starting at t[s], rad/s
    target_index: np.ndarray  #: (S,) lock-step waypoint index every robot heads for at t[s]
    reached: np.ndarray  #: (S, n) bool, node is within tolerance of its current waypoint (fixed: True)
    node_ids: tuple[int, ...]
    dt: float

    def at(self, times: np.ndarray | float) -> np.ndarray:
        """Positions (..., n, 3) at arbitrary ``times`` (s), linearly interpolated."""
        tt = np.asarray(times, dtype=float)
        f = np.clip(tt / self.dt, 0.0, len(self.t) - 1.0)
        i0 = np.minimum(np.floor(f).astype(int), len(self.t) - 2) if len(self.t) > 1 else np.zeros_like(f, dtype=int)
        w = (f - i0)[..., None, None]
        if len(self.t) == 1:
            return np.broadcast_to(self.pos[0], tt.shape + self.pos.shape[1:]).copy()
        return self.pos[i0] * (1.0 - w) + self.pos[i0 + 1] * w

    def at_nodes(self, times: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """Positions (E, 3) of node ``nodes[e]`` (0-based) at ``times[e]`` (s): ``at(times)[e, nodes[e]]``
        with the same arithmetic (so the same bits), without the (E, n, 3) array of every node."""
        tt = np.asarray(times, dtype=float)
        nd = np.asarray(nodes, dtype=np.intp)
        if len(self.t) == 1:
            return self.pos[0, nd].copy()
        f = np.clip(tt / self.dt, 0.0, len(self.t) - 1.0)
        i0 = np.minimum(np.floor(f).astype(int), len(self.t) - 2)
        w = (f - i0)[..., None]
        return self.pos[i0, nd] * (1.0 - w) + self.pos[i0 + 1, nd] * w


def simulate_trajectories(scenario: Scenario, duration_s: float, dt: float, limits: RobotLimits | None = None,
                          waypoint_seed: int | None = None) -> Trajectory:
    """Drive every robot of ``scenario`` through its waypoints in lock-step.

    Args:
        duration_s: simulated time, seconds (> 0).
        dt: integration and sampling step, seconds (e.g. 1 / mocap_hz).
        limits: robot limits; default from the scenario's ``[robot]`` table.
        waypoint_seed: seed of the random waypoints of a ``[random_waypoints]``
            scenario (default the scenario's seed); see :mod:`uwbledger.sim.waypoints`.

    Returns a :class:`Trajectory` with ``floor(duration_s / dt) + 1`` samples.
    """
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive and finite, got {duration_s!r}")
    if not (np.isfinite(dt) and 0 < dt <= duration_s):
        raise ValueError(f"dt must be in (0, duration_s], got {dt!r}")
    from uwbledger.sim.waypoints import with_random_waypoints

    scenario = with_random_waypoints(scenario, waypoint_seed)
    lim = limits or RobotLimits.from_scenario(scenario)
    nodes = scenario.nodes
    n = len(nodes)
    robots = np.array([not nd.fixed for nd in nodes])
    n_wp = max((len(nd.waypoints) for nd in nodes if not nd.fixed), default=0)
    p = np.zeros((n, 3))
    th = np.zeros(n)
    wps = np.zeros((max(n_wp, 1), n, 2))
    for i, nd in enumerate(nodes):
        if nd.fixed:
            assert nd.position is not None
            p[i] = nd.position
        else:
            assert nd.start is not None
            p[i] = (nd.start[0], nd.start[1], nd.height_m)
            th[i] = nd.start[2]
            if nd.waypoints:
                for w in range(max(n_wp, 1)):
                    wps[w, i] = nd.waypoints[w % len(nd.waypoints)]
            else:  # a robot without waypoints holds its start position
                wps[:, i] = nd.start[:2]
    if n_wp == 0:
        wps[0] = p[:, :2]
        n_wp = 1
    for i, nd in enumerate(nodes):
        if nd.fixed:
            wps[:, i] = p[i, :2]

    steps = int(np.floor(duration_s / dt + 1e-9)) + 1
    t = np.arange(steps) * dt
    P = np.empty((steps, n, 3))
    TH = np.empty((steps, n))
    V = np.zeros((steps, n))
    W = np.zeros((steps, n))
    IDX = np.empty(steps, dtype=np.int64)
    R = np.ones((steps, n), dtype=bool)
    # Round by round, robot by robot. Within a round every robot drives towards its own waypoint
    # independently of the others (the lock-step couples them only through the round's end), and a
    # robot that arrived stays put, so each robot is integrated alone until it arrives, then held
    # there until the last one arrives. That gives exactly the step-by-step schedule (the planner
    # checks arrivals once per step, at its start) while the per-step work is done only for robots
    # that move. Scalar Python: for a handful of robots this beats numpy's per-call overhead on
    # length-n arrays.
    tol = lim.waypoint_tolerance_m
    vmax, wmax, kh, kd = lim.max_speed_mps, lim.max_turn_rate_rps, lim.heading_gain, lim.distance_gain
    movers = [i for i in range(n) if robots[i]]
    wp_x = [[float(wps[w, i, 0]) for i in movers] for w in range(n_wp)]
    wp_y = [[float(wps[w, i, 1]) for i in movers] for w in range(n_wp)]
    mx = [float(p[i, 0]) for i in movers]
    my = [float(p[i, 1]) for i in movers]
    mh = [float(th[i]) for i in movers]
    hypot, atan2, cos, sin, pi = math.hypot, math.atan2, math.cos, math.sin, math.pi
    two_pi = 2.0 * math.pi
    half_dt = 0.5 * dt
    idx = 0
    start = 0  # first step of the current round (its commands head for waypoint idx)
    first = True  # round 0: the planner's first check is at step 0 itself
    while start < steps:
        tx, ty = wp_x[idx % n_wp], wp_y[idx % n_wp]
        arrive = []
        for q, i in enumerate(movers):
            x, y, h = mx[q], my[q], mh[q]
            gx, gy = tx[q], ty[q]
            xs: list[float] = []
            ys: list[float] = []
            hs: list[float] = []
            vs: list[float] = []
            ws: list[float] = []
            s = start
            while s < steps:
                dx, dy = gx - x, gy - y
                dist = hypot(dx, dy)
                if dist <= tol:
                    break  # arrived: waits here from step s on
                xs.append(x)
                ys.append(y)
                hs.append(h)
                err = (atan2(dy, dx) - h + pi) % two_pi - pi
                w = min(wmax, max(-wmax, kh * err))
                v = min(vmax, kd * dist) * max(0.0, cos(err))
                vs.append(v)
                ws.append(w)
                mid = h + half_dt * w
                x = x + v * dt * cos(mid)
                y = y + v * dt * sin(mid)
                h = (h + w * dt + pi) % two_pi - pi
                s += 1
            if xs:
                P[start:s, i, 0] = xs
                P[start:s, i, 1] = ys
                TH[start:s, i] = hs
                V[start:s, i] = vs
                W[start:s, i] = ws
                R[start:s, i] = False
            mx[q], my[q], mh[q] = x, y, h
            arrive.append(s)
        # the planner advances at the first step (after the round's first) at which all have arrived
        end = max(arrive, default=start)
        if not first:
            end = max(end, start + 1)
        end = min(end, steps)
        for q, i in enumerate(movers):  # arrived robots hold their pose (commands 0, reached)
            a = min(arrive[q], end)
            if a < end:
                P[a:end, i, 0] = mx[q]
                P[a:end, i, 1] = my[q]
                TH[a:end, i] = mh[q]
        IDX[start:end] = idx % n_wp
        if end >= steps:
            break
        # step `end`: everyone arrived -> next waypoint, heading there from this very step
        idx += 1
        start = end
        first = False
    for i in range(n):
        if not robots[i]:
            P[:, i] = p[i]
            TH[:, i] = th[i]
        else:
            P[:, i, 2] = p[i, 2]
    return Trajectory(t=t, pos=P, heading=TH, speed=V, turn_rate=W, target_index=IDX, reached=R,
                      node_ids=scenario.node_ids, dt=dt)
