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


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def simulate_trajectories(scenario: Scenario, duration_s: float, dt: float, limits: RobotLimits | None = None) -> Trajectory:
    """Drive every robot of ``scenario`` through its waypoints in lock-step.

    Args:
        duration_s: simulated time, seconds (> 0).
        dt: integration and sampling step, seconds (e.g. 1 / mocap_hz).
        limits: robot limits; default from the scenario's ``[robot]`` table.

    Returns a :class:`Trajectory` with ``floor(duration_s / dt) + 1`` samples.
    """
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive and finite, got {duration_s!r}")
    if not (np.isfinite(dt) and 0 < dt <= duration_s):
        raise ValueError(f"dt must be in (0, duration_s], got {dt!r}")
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
    # Scalar Python per robot: for a handful of robots this is several times
    # faster than numpy's per-call overhead on length-n arrays. The history goes
    # into flat Python lists (one entry per step and mover) and becomes arrays
    # once at the end: item assignment into numpy arrays costs more than the
    # kinematics itself.
    idx = 0
    tol = lim.waypoint_tolerance_m
    vmax, wmax, kh, kd = lim.max_speed_mps, lim.max_turn_rate_rps, lim.heading_gain, lim.distance_gain
    movers = [i for i in range(n) if robots[i]]
    m = len(movers)
    px = [float(v) for v in p[:, 0]]
    py = [float(v) for v in p[:, 1]]
    ths = [float(v) for v in th]
    # per round: the movers' targets, in mover order
    wp_x = [[float(wps[w, i, 0]) for i in movers] for w in range(n_wp)]
    wp_y = [[float(wps[w, i, 1]) for i in movers] for w in range(n_wp)]
    two_pi = 2.0 * math.pi
    hx: list[float] = []
    hy: list[float] = []
    hh: list[float] = []
    hv = [0.0] * (steps * m)
    hw = [0.0] * (steps * m)
    hr = [True] * (steps * m)
    hidx = [0] * steps
    hypot, atan2, cos, sin, pi = math.hypot, math.atan2, math.cos, math.sin, math.pi
    # state of the movers only, in mover order
    mx = [px[i] for i in movers]
    my = [py[i] for i in movers]
    mh = [ths[i] for i in movers]
    rng_m = range(m)
    half_dt = 0.5 * dt
    slot = 0
    for s in range(steps):
        tx, ty = wp_x[idx % n_wp], wp_y[idx % n_wp]
        all_reached = True
        for q in rng_m:
            if hypot(tx[q] - mx[q], ty[q] - my[q]) > tol:
                all_reached = False
                break
        if all_reached:
            idx += 1  # lock-step: everyone arrived, publish the next set of waypoints
            tx, ty = wp_x[idx % n_wp], wp_y[idx % n_wp]
        hidx[s] = idx % n_wp
        hx.extend(mx)
        hy.extend(my)
        hh.extend(mh)
        for q in rng_m:
            x, y, h = mx[q], my[q], mh[q]
            dx, dy = tx[q] - x, ty[q] - y
            dist = hypot(dx, dy)
            if dist <= tol:
                slot += 1
                continue  # arrived: wait here for the others
            hr[slot] = False
            err = (atan2(dy, dx) - h + pi) % two_pi - pi
            w = min(wmax, max(-wmax, kh * err))
            v = min(vmax, kd * dist) * max(0.0, cos(err))
            hv[slot] = v
            hw[slot] = w
            slot += 1
            mid = h + half_dt * w
            mx[q] = x + v * dt * cos(mid)
            my[q] = y + v * dt * sin(mid)
            mh[q] = (h + w * dt + pi) % two_pi - pi
    IDX[:] = hidx
    if m:
        P[:, movers, 0] = np.array(hx).reshape(steps, m)
        P[:, movers, 1] = np.array(hy).reshape(steps, m)
        TH[:, movers] = np.array(hh).reshape(steps, m)
        V[:, movers] = np.array(hv).reshape(steps, m)
        W[:, movers] = np.array(hw).reshape(steps, m)
        R[:, movers] = np.array(hr, dtype=bool).reshape(steps, m)
    for i in range(n):
        if not robots[i]:
            P[:, i] = p[i]
            TH[:, i] = th[i]
        else:
            P[:, i, 2] = p[i, 2]
    return Trajectory(t=t, pos=P, heading=TH, speed=V, turn_rate=W, target_index=IDX, reached=R,
                      node_ids=scenario.node_ids, dt=dt)
