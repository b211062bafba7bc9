"""A motion prior that follows the motion: constant-velocity Kalman filters, one per node.

The warm-started solves take a Gaussian prior on every node's position (MAP).
A constant-position prior of fixed width drags a moving robot back towards
where it was; here every node carries a planar constant-velocity state
(x, y, vx, vy) with white-acceleration process noise, so the prior is centred
on where the node should be now and is as wide as the filter's prediction
uncertainty. The process noise adapts to the motion: when a fix's normalised
innovation squared (NIS) exceeds the chi-square gate, the prediction
covariance is inflated by NIS / gate before the update (a manoeuvre -- a
robot starting, stopping or turning -- widens the prior at once instead of
being fought), and the filter keeps a slowly decaying scale of that
inflation for the next ticks.

Frame: whatever frame the fixes are in (the relative UWB frame), metres,
seconds. Vectorised over the nodes; pure numpy, no I/O. Written by hand: a
4-state linear Kalman filter is a few lines of matrix algebra, and the
filter libraries (filterpy, ...) are per-object and unmaintained.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

#: chi-square 99 % quantile, 2 degrees of freedom
NIS_GATE_2D = 9.21


class ConstantVelocityTracker:
    """One constant-velocity Kalman filter per node (planar), with innovation-adaptive process noise.

    ``accel_sigma_mps2``: white-acceleration density of the process noise
    (m/s^2); ``max_inflation``: cap of the adaptive covariance scale;
    ``decay``: per-update decay of that scale towards 1; ``init_speed_sigma_mps``:
    velocity uncertainty of a node's first fix; a fix with NIS above
    ``gate * max_inflation`` is not fused (outlier), and after ``max_misses``
    such fixes in a row the node's filter restarts at its fix.
    """

    def __init__(self, n: int, *, accel_sigma_mps2: float = 0.3, max_inflation: float = 100.0,
                 decay: float = 0.7, init_speed_sigma_mps: float = 0.5, gate: float = NIS_GATE_2D,
                 max_misses: int = 3):
        if n < 0 or not (accel_sigma_mps2 > 0 and max_inflation >= 1 and 0 <= decay < 1 and gate > 0):
            raise ValueError("tracker: need n >= 0, accel_sigma > 0, max_inflation >= 1, 0 <= decay < 1, gate > 0")
        self.n = int(n)
        self.q = float(accel_sigma_mps2) ** 2
        self.max_inflation = float(max_inflation)
        self.decay = float(decay)
        self.v0 = float(init_speed_sigma_mps) ** 2
        self.gate = float(gate)
        self.x = np.zeros((n, 4))
        self.P = np.tile(np.eye(4) * 1e6, (n, 1, 1))
        self.t = np.zeros(n)
        self.started = np.zeros(n, bool)
        self.scale = np.ones(n)
        self.misses = np.zeros(n, int)
        self.max_misses = int(max_misses)

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        dt = np.maximum(float(t) - self.t, 0.0)
        F = np.tile(np.eye(4), (self.n, 1, 1))
        F[:, 0, 2] = F[:, 1, 3] = dt
        # white-acceleration process noise per axis: q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
        Q = np.zeros((self.n, 4, 4))
        for p, v in ((0, 2), (1, 3)):
            Q[:, p, p] = dt ** 3 / 3
            Q[:, p, v] = Q[:, v, p] = dt ** 2 / 2
            Q[:, v, v] = dt
        Q *= (self.q * self.scale)[:, None, None]
        x = np.einsum("nij,nj->ni", F, self.x)
        P = F @ self.P @ F.transpose(0, 2, 1) + Q
        return x, P

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Prior at time t (s), without changing the state: (position (n, 2) m, cov (n, 2, 2) m^2, started (n,)).

        Nodes never updated have ``started`` False (and an uninformative covariance).
        """
        x, P = self._predicted(t)
        return x[:, :2].copy(), P[:, :2, :2].copy(), self.started.copy()

    def update(self, t: float, fix_xy: ArrayLike, fix_cov: ArrayLike, mask: ArrayLike | None = None) -> np.ndarray:
        """Fuse fixes (n, 2) m with covariances (n, 2, 2) m^2 at time t (s); ``mask`` (n,) which nodes have one.

        Returns each node's NIS (NaN where no fix or first fix). Non-finite
        fixes or covariances are skipped (never enter the state).
        """
        z = np.asarray(fix_xy, float)[:, :2]
        Rm = np.asarray(fix_cov, float)
        m = np.ones(self.n, bool) if mask is None else np.asarray(mask, bool).copy()
        m &= np.isfinite(z).all(1) & np.isfinite(Rm).all((1, 2))
        x, P = self._predicted(t)
        nis = np.full(self.n, np.nan)
        first = m & ~self.started
        if first.any():
            x[first] = np.column_stack([z[first], np.zeros((int(first.sum()), 2))])
            P[first] = 0.0
            P[first, :2, :2] = Rm[first]
            P[first, 2, 2] = P[first, 3, 3] = self.v0
        upd = m & self.started
        if upd.any():
            nu = z[upd] - x[upd, :2]
            Pu = P[upd]
            S = Pu[:, :2, :2] + Rm[upd]
            e = np.einsum("ni,nij,nj->n", nu, np.linalg.inv(S), nu)
            # adaptive process noise: a manoeuvre (NIS beyond the gate) widens this prediction at once;
            # a fix beyond what any manoeuvre explains (NIS > gate * max_inflation) is an outlier: not
            # fused, unless the node's fixes have disagreed with the track that long (then: re-started)
            infl = np.clip(e / self.gate, 1.0, self.max_inflation)
            wild = e > self.gate * self.max_inflation
            idx = np.flatnonzero(upd)
            self.misses[idx[~wild]] = 0
            self.misses[idx[wild]] += 1
            restart = idx[wild & (self.misses[idx] > self.max_misses)]
            skip = idx[wild & (self.misses[idx] <= self.max_misses)]
            if len(restart):
                self.started[restart] = False
                self.misses[restart] = 0
            infl[wild] = 1.0
            Pu = Pu * infl[:, None, None]
            S = Pu[:, :2, :2] + Rm[upd]
            K = Pu[:, :, :2] @ np.linalg.inv(S)
            x[upd] = x[upd] + np.einsum("nij,nj->ni", K, nu)
            IKH = np.tile(np.eye(4), (int(upd.sum()), 1, 1))
            IKH[:, :, :2] -= K
            P[upd] = IKH @ Pu
            self.scale[upd] = np.maximum(1.0, self.decay * self.scale[upd] + (1 - self.decay) * infl)
            nis[upd] = e
        if upd.any():
            for node in skip:
                x[node], P[node] = self.x[node], self.P[node]
            m[skip] = False
            if len(restart):
                x[restart] = np.column_stack([z[restart], np.zeros((len(restart), 2))])
                P[restart] = 0.0
                P[restart, :2, :2] = Rm[restart]
                P[restart, 2, 2] = P[restart, 3, 3] = self.v0
                self.started[restart] = True
        keep = m
        self.x[keep], self.P[keep] = x[keep], 0.5 * (P[keep] + P[keep].transpose(0, 2, 1))
        self.t[keep] = float(t)
        self.started |= m
        return nis

    def prior_sigma(self, t: float, floor_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(predicted position (n, 2) m, isotropic prior sigma (n,) m) at time t; sigma inf for unstarted nodes.

        The isotropic sigma is the square root of the predicted covariance's
        largest eigenvalue (never narrower than the filter in any direction).
        """
        pos, cov, started = self.predict(t)
        lam = np.linalg.eigvalsh(cov)[:, -1]
        sig = np.sqrt(np.maximum(lam, floor_m ** 2))
        return pos, np.where(started, sig, np.inf)
