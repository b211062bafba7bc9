"""One Kalman filter for a whole team: ranges and TDoA fused at their own times, handedness kept.

A relative frame from ranges is defined up to a rigid motion and a mirror.
Solving every tick's snapshot on its own and choosing the mirror afterwards
fails at near-collinear moments, where a snapshot cannot tell its mirror from
itself, and it wastes time: with ranges slower than the loop, a snapshot
holds ranges of different ages. Here the team is one state -- every node's
planar position and velocity (constant velocity, white-acceleration process
noise) -- and every two-way range ``|p_i - p_j|`` and every passive TDoA
``|p_l - p_j| - |p_l - p_i|`` is fused at the time it was measured, one
scalar extended-Kalman update each. The update is local (linearised at the
prediction), so the estimate never jumps to the mirror image: the handedness
is chosen once, when the filter starts, and carried through degenerate
moments by the motion model.

* **Robust.** A measurement whose normalised innovation exceeds ``huber_c``
  is down-weighted (its variance raised until it sits at ``huber_c``; NLOS
  ranges are long-tailed), one beyond ``gate`` is refused.
* **Adaptive process noise.** A node whose measurements keep disagreeing with
  the prediction (a robot starting, stopping, turning) has its process noise
  raised for the next ticks (``scale``, decaying back to 1).
* **Gauge.** Ranges do not observe the team's common translation, rotation,
  velocity or spin. After every tick the state is moved to the team's
  centre-of-mass frame without net spin (exact linear maps for translation
  and velocity), and the covariance along those unobservable directions is
  collapsed (zero-innovation pseudo-measurements), so it stays bounded and a
  node's covariance is its uncertainty *relative to the team*.

Metres, seconds, a relative frame of the filter's own (the caller maps it to
the named frame). Pure numpy, no I/O. Written by hand: the filter libraries
(filterpy, ...) are per-object, unmaintained and have no sequential scalar
robust update; this is a few lines of matrix algebra on a 4n state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass
class UpdateStats:
    """Per node, over the measurements of the last :meth:`TeamFilter.begin_tick`."""

    fused: np.ndarray  #: (n,) measurements fused that involved the node
    refused: np.ndarray  #: (n,) measurements refused by the gate that involved the node
    nis: np.ndarray  #: (n,) sum of the squared normalised innovations of the fused ones


class TeamFilter:
    """Joint constant-velocity EKF over n nodes; see the module docstring.

    ``z`` (n,) known heights, m; ``accel_sigma_mps2`` process noise; ``sigma_tof_m`` /
    ``sigma_tdoa_m`` measurement noise; ``huber_c`` / ``gate`` in standard deviations.
    """

    def __init__(self, n: int, z: ArrayLike, *, accel_sigma_mps2: float = 0.3, sigma_tof_m: float = 0.06,
                 sigma_tdoa_m: float = 0.05, huber_c: float = 2.0, gate: float = 5.0, max_scale: float = 30.0,
                 decay: float = 0.7):
        if n < 1 or not (accel_sigma_mps2 > 0 and sigma_tof_m > 0 and sigma_tdoa_m > 0 and 0 < huber_c < gate):
            raise ValueError("team filter: need n >= 1, positive sigmas and 0 < huber_c < gate")
        self.n = int(n)
        self.z = np.broadcast_to(np.asarray(z, float), (self.n,)).copy()
        self.q = float(accel_sigma_mps2) ** 2
        self.r_tof, self.r_tdoa = float(sigma_tof_m) ** 2, float(sigma_tdoa_m) ** 2
        self.c, self.gate, self.max_scale, self.decay = float(huber_c), float(gate), float(max_scale), float(decay)
        self.x = np.zeros(4 * self.n)  #: [x, y, vx, vy] per node
        self.P = np.eye(4 * self.n) * 1e4
        self.t = 0.0
        self.started = np.zeros(self.n, bool)
        self.scale = np.ones(self.n)
        self.stats = UpdateStats(np.zeros(self.n, int), np.zeros(self.n, int), np.zeros(self.n))
        #: unit vector of a line the team is (nearly) on: while set, measurements do not move any node
        #: across it (positions and velocities normal to it follow the motion model alone)
        self.hold_normal_to: np.ndarray | None = None

    # -- state access ------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        """(n, 2) planar positions, m (filter frame)."""
        return self.x.reshape(self.n, 4)[:, :2].copy()

    def position_cov(self) -> np.ndarray:
        """(n, 2, 2) planar covariance of each node relative to the team, m^2."""
        idx = 4 * np.arange(self.n)[:, None] + np.arange(2)[None]
        return self.P[idx[:, :, None], idx[:, None, :]]

    def start_nodes(self, nodes: ArrayLike, xy: ArrayLike, pos_var_m2: ArrayLike, vel_var: float = 0.0625) -> None:
        """(Re)start ``nodes`` at positions xy (m, filter frame) at rest, uncorrelated with the rest."""
        nodes = np.asarray(nodes, int)
        xy = np.asarray(xy, float).reshape(len(nodes), 2)
        pv = np.broadcast_to(np.asarray(pos_var_m2, float), (len(nodes),))
        for a, p, v in zip(nodes.tolist(), xy, pv.tolist()):
            s = slice(4 * a, 4 * a + 4)
            self.x[s] = [p[0], p[1], 0.0, 0.0]
            self.P[s, :] = 0.0
            self.P[:, s] = 0.0
            self.P[s, s] = np.diag([v, v, vel_var, vel_var])
            self.started[a] = True
            self.scale[a] = 1.0

    # -- time update -------------------------------------------------------------------------------
    def predict(self, t: float) -> None:
        """Move the state to time t (s) by the constant-velocity model (never backwards)."""
        dt = float(t) - self.t
        if dt <= 0:
            return
        n = self.n
        X = self.x.reshape(n, 4)
        X[:, :2] += dt * X[:, 2:]
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Fb = np.kron(np.eye(n), F)
        q = np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        Q4 = np.zeros((4, 4))
        Q4[np.ix_([0, 2], [0, 2])] = q
        Q4[np.ix_([1, 3], [1, 3])] = q
        self.P = Fb @ self.P @ Fb.T + np.kron(np.diag(self.q * self.scale), Q4)
        self.t = float(t)

    def predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n, 2) m, covariances (n, 2, 2) m^2) predicted at t (s), the state unchanged."""
        snap = self.snapshot()
        self.predict(t)
        out = self.positions(), self.position_cov()
        self.restore(snap)
        return out

    def begin_tick(self) -> None:
        """Reset the per-tick statistics and let the adaptive process noise decay towards 1."""
        self.scale = np.maximum(1.0, 1.0 + self.decay * (self.scale - 1.0))
        self.stats = UpdateStats(np.zeros(self.n, int), np.zeros(self.n, int), np.zeros(self.n))

    # -- measurement updates -----------------------------------------------------------------------
    def _scalar(self, h: float, H: np.ndarray, y: float, r: float, nodes: tuple[int, ...]) -> bool:
        """One robust scalar EKF update (H over the full state); True if fused."""
        PH = self.P @ H
        hph = float(H @ PH)
        nu = float(y) - h
        S = hph + r
        e2 = nu * nu / S
        nd = list(nodes)
        if e2 > self.gate ** 2:
            self.stats.refused[nd] += 1
            return False
        if e2 > self.c ** 2:  # Huber: the variance that puts this innovation at c sigma
            r = max(r, nu * nu / self.c ** 2 - hph)
            S = hph + r
            self.scale[nd] = np.minimum(self.max_scale, np.maximum(self.scale[nd], e2 / self.c ** 2))
        K = PH / S
        if self.hold_normal_to is not None:  # no gain across the line: the motion model carries that part
            u = self.hold_normal_to
            nrm = np.array([-u[1], u[0]])
            Kb = K.reshape(-1, 2)
            K = (Kb - np.outer(Kb @ nrm, nrm)).reshape(-1)
        self.x += K * nu
        IKH = np.eye(len(self.x)) - np.outer(K, H)
        self.P = IKH @ self.P @ IKH.T + r * np.outer(K, K)  # Joseph form: stays symmetric positive
        self.stats.fused[nd] += 1
        self.stats.nis[nd] += e2
        return True

    def _dist(self, a: int, b: int) -> tuple[float, np.ndarray]:
        """3-D distance between nodes a and b (m) and its gradient w.r.t. a's planar position."""
        X = self.x.reshape(self.n, 4)
        d = X[a, :2] - X[b, :2]
        r = float(np.sqrt(d @ d + (self.z[a] - self.z[b]) ** 2))
        return r, d / max(r, 1e-6)

    def update_range(self, t: float, a: int, b: int, r: float) -> bool:
        """Fuse a (bias-corrected) range r (m) between nodes a and b measured at t (s)."""
        if not (np.isfinite(r) and self.started[a] and self.started[b]) or a == b:
            return False
        self.predict(t)
        h, g = self._dist(a, b)
        H = np.zeros(len(self.x))
        H[4 * a:4 * a + 2], H[4 * b:4 * b + 2] = g, -g
        return self._scalar(h, H, r, self.r_tof, (a, b))

    def update_tdoa(self, t: float, listener: int, a: int, b: int, d: float) -> bool:
        """Fuse a TDoA ``|p_l - p_b| - |p_l - p_a|`` = d (m) heard by ``listener`` at t (s)."""
        l = listener
        if not (np.isfinite(d) and self.started[[l, a, b]].all()) or len({l, a, b}) < 3:
            return False
        self.predict(t)
        rb, gb = self._dist(l, b)
        ra, ga = self._dist(l, a)
        H = np.zeros(len(self.x))
        H[4 * l:4 * l + 2] = gb - ga
        H[4 * b:4 * b + 2] = -gb
        H[4 * a:4 * a + 2] = ga
        return self._scalar(rb - ra, H, d, self.r_tdoa, (l,))

    # -- gauge -------------------------------------------------------------------------------------
    def fix_gauge(self) -> None:
        """Centre-of-mass frame without net spin; collapse the covariance along the gauge directions.

        Only started nodes take part (the others carry no information)."""
        on = np.flatnonzero(self.started)
        if len(on) < 2:
            return
        n = self.n
        X = self.x.reshape(n, 4)
        # exact linear maps: subtract the mean position and the mean velocity of the started nodes
        C = np.eye(4 * n)
        for a in on:
            for b in on:
                for c in range(4):
                    C[4 * a + c, 4 * b + c] -= 1.0 / len(on)
        self.x = C @ self.x
        self.P = C @ self.P @ C.T
        X = self.x.reshape(n, 4)
        p = X[on, :2]
        perp = np.column_stack([-p[:, 1], p[:, 0]])
        inertia = float((p * p).sum())
        if inertia > 1e-6:  # remove the net spin: v_i -= w x p_i, w = sum p x v / sum |p|^2
            w = float((perp * X[on, 2:]).sum()) / inertia
            X[on, 2:] -= w * perp
            G = np.eye(4 * n)
            for q, a in enumerate(on):
                for b_, b in enumerate(on):
                    G[4 * a + 2:4 * a + 4, 4 * b + 2:4 * b + 4] -= np.outer(perp[q], perp[b_]) / inertia
            self.P = G @ self.P @ G.T
        # zero-innovation pseudo-measurements of the gauge directions: bound the covariance only
        rows = []
        for c in range(4):
            g = np.zeros(4 * n)
            g[4 * on + c] = 1.0
            rows.append(g)
        if inertia > 1e-6:
            for off in (0, 2):
                g = np.zeros(4 * n)
                g[4 * on + off], g[4 * on + off + 1] = perp[:, 0], perp[:, 1]
                rows.append(g / np.sqrt(inertia))
        Gm = np.array(rows)
        S = Gm @ self.P @ Gm.T + 1e-8 * np.eye(len(Gm))
        K = self.P @ Gm.T @ np.linalg.inv(S)
        self.P = self.P - K @ S @ K.T
        self.P = 0.5 * (self.P + self.P.T)

    def snapshot(self) -> tuple:
        """The filter's full state (to undo a tick)."""
        return (self.x.copy(), self.P.copy(), self.t, self.started.copy(), self.scale.copy())

    def restore(self, snap: tuple) -> None:
        self.x, self.P, self.t, self.started, self.scale = (s.copy() if isinstance(s, np.ndarray) else s
                                                            for s in snap)

    def reflect(self, u: ArrayLike) -> None:
        """Mirror the whole state (positions and velocities) about the line through the origin along u."""
        u = np.asarray(u, float) / np.linalg.norm(u)
        M = 2.0 * np.outer(u, u) - np.eye(2)
        B = np.kron(np.eye(2 * self.n), M)  # the same 2x2 map on every (x, y) and (vx, vy)
        self.x = B @ self.x
        self.P = B @ self.P @ B.T


def thinness(xy: np.ndarray) -> tuple[float, np.ndarray]:
    """RMS distance (m) of planar points (m, 2) from their principal line, and that line's direction."""
    c = xy - xy.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    return float(s[-1] / np.sqrt(len(xy))), vt[0]
