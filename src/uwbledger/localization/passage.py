"""Which side a team came out of a near-line passage on: a two-branch fixed-lag smoother.

Ranges fix a planar team only up to a mirror image. While the team is far
from collinear the filter carries its handedness from tick to tick, but when
the team passes (nearly) through a line the offsets across the line fall
below what ranges resolve, and afterwards the estimate and its mirror image
fit every new range equally well. What tells them apart is the motion *through*
the passage: a robot that drove straight across the line came out on the
other side; for the mirrored branch it would have had to stop at the line and
drive back. So once the team is thick again, this re-estimates the whole
window -- from a few seconds before the passage (where the handedness is
known) to now -- twice by robust nonlinear least squares over every range
and TDoA of the window plus a white-acceleration motion prior (soft-L1, so
robots may stop and turn): once started from the forward filter's track
("keep"), once from that track mirrored about the team's line from the
thinnest moment on ("flip"). The branch with the clearly lower cost wins.

Metres, seconds, the filter's own frame. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import solveh_banded


@dataclass(frozen=True)
class Window:
    """What the smoother sees: tick times t (W,) s, the forward track xy (W, n, 2) m, the window's
    bias-corrected ranges ``rng`` (E, 4) [t, a, b, r] and TDoA ``tdoa`` (M, 5) [t, l, a, b, d]
    (node indices; d = |p_l - p_b| - |p_l - p_a|, m)."""

    t: np.ndarray
    xy: np.ndarray
    rng: np.ndarray
    tdoa: np.ndarray


@dataclass(frozen=True)
class Verdict:
    keep_cost: float  #: robust cost of the "keep" branch (half sum of squared normalised residuals)
    flip_cost: float  #: the same for the mirrored branch
    flip: bool  #: the mirrored branch is better by more than the margin
    t_line: float  #: time of the thinnest moment (s)


def _interp(t: np.ndarray, tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tick interval index s (so tt[s] <= t <= tt[s+1]) and weight w of tt[s+1] for each time t."""
    s = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 2)
    w = np.clip((t - tt[s]) / np.maximum(tt[s + 1] - tt[s], 1e-9), 0.0, 1.0)
    return s, w


class _Problem:
    """Residuals of one window as fixed-width rows: for each block, the residuals r (m,), the state
    columns each depends on (m, K) and the partial derivatives there (m, K) (see the module docstring)."""

    def __init__(self, win: Window, z: np.ndarray, anchor: np.ndarray, *, sigma_r: float, sigma_d: float,
                 accel_sigma: float, anchor_sigma: float):
        self.W, self.n = win.xy.shape[0], win.xy.shape[1]
        self.N = 2 * self.W * self.n
        self.z = np.asarray(z, float)
        self.anchor = np.asarray(anchor, float).ravel()
        inside = lambda m: m[(m[:, 0] >= win.t[0]) & (m[:, 0] <= win.t[-1])]
        self.rng = inside(np.asarray(win.rng, float).reshape(-1, 4))
        self.tdoa = inside(np.asarray(win.tdoa, float).reshape(-1, 5))
        self.rs, self.rw = _interp(self.rng[:, 0], win.t)
        self.ds, self.dw = _interp(self.tdoa[:, 0], win.t)
        self.sr, self.sd, self.sa = float(sigma_r), float(sigma_d), float(anchor_sigma)
        dt = float(np.median(np.diff(win.t)))
        ka = 1.0 / (accel_sigma * dt ** 1.5)  # white acceleration: a second difference has variance ~ q dt^3
        s, a, c = (g.ravel() for g in np.meshgrid(np.arange(1, self.W - 1), np.arange(self.n), np.arange(2),
                                                   indexing="ij"))
        self.acc_cols = np.stack([self.col(s - 1, a, c), self.col(s, a, c), self.col(s + 1, a, c)], 1)
        self.acc_vals = np.tile(ka * np.array([1.0, -2.0, 1.0]), (len(s), 1))
        self.bandwidth = 4 * self.n  #: of the normal matrix: the prior ties ticks s-1 and s+1
        self._pat: tuple | None = None
        self.rng_nodes = tuple(self.rng[:, q].astype(int) for q in (1, 2))
        self.rng_cols = np.hstack([self._cols(self.rs, a) for a in self.rng_nodes])
        self.tdoa_nodes = tuple(self.tdoa[:, q].astype(int) for q in (1, 2, 3))
        l_, a_, b_ = self.tdoa_nodes
        self.tdoa_cols = np.hstack([self._cols(self.ds, v) for v in (l_, b_, a_)])  # the order of blocks()' values

    def col(self, s, a, c):
        return (np.asarray(s) * self.n + a) * 2 + c

    def _at(self, X: np.ndarray, s: np.ndarray, w: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Interpolated positions (m, 2) of nodes a at (s, w)."""
        return X[s, a] * (1.0 - w)[:, None] + X[s + 1, a] * w[:, None]

    def _cols(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The state columns (m, 4) an interpolated position of nodes a at s depends on."""
        return np.stack([self.col(s, a, 0), self.col(s, a, 1), self.col(s + 1, a, 0), self.col(s + 1, a, 1)], 1)

    @staticmethod
    def _vals(w: np.ndarray, g: np.ndarray) -> np.ndarray:
        return np.stack([(1 - w) * g[:, 0], (1 - w) * g[:, 1], w * g[:, 0], w * g[:, 1]], 1)

    def blocks(self, x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        X = x.reshape(self.W, self.n, 2)
        out = [((x[self.acc_cols] * self.acc_vals).sum(1), self.acc_cols, self.acc_vals)]
        na = len(self.anchor)
        out.append(((x[:na] - self.anchor) / self.sa, np.arange(na)[:, None], np.full((na, 1), 1.0 / self.sa)))
        if len(self.rng):
            a, b = self.rng_nodes
            d = self._at(X, self.rs, self.rw, a) - self._at(X, self.rs, self.rw, b)
            h = np.sqrt((d * d).sum(1) + (self.z[a] - self.z[b]) ** 2)
            g = d / np.maximum(h, 1e-6)[:, None] / self.sr
            out.append(((h - self.rng[:, 3]) / self.sr, self.rng_cols,
                        np.hstack([self._vals(self.rw, g), self._vals(self.rw, -g)])))
        if len(self.tdoa):
            l, a, b = self.tdoa_nodes
            pl = self._at(X, self.ds, self.dw, l)
            db, da = pl - self._at(X, self.ds, self.dw, b), pl - self._at(X, self.ds, self.dw, a)
            hb = np.sqrt((db * db).sum(1) + (self.z[l] - self.z[b]) ** 2)
            ha = np.sqrt((da * da).sum(1) + (self.z[l] - self.z[a]) ** 2)
            gb = db / np.maximum(hb, 1e-6)[:, None] / self.sd
            ga = da / np.maximum(ha, 1e-6)[:, None] / self.sd
            w = self.dw
            out.append(((hb - ha - self.tdoa[:, 4]) / self.sd, self.tdoa_cols,
                        np.hstack([self._vals(w, gb - ga), self._vals(w, -gb), self._vals(w, ga)])))
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([r for r, _, _ in self.blocks(x)])

    def jacobian(self, x: np.ndarray) -> sp.csr_matrix:
        """The sparse Jacobian (for checks; the solver works on the rows directly)."""
        rows, cols, vals, r0 = [], [], [], 0
        for r, c, v in self.blocks(x):
            rows.append(np.repeat(r0 + np.arange(len(r)), c.shape[1])); cols.append(c.ravel()); vals.append(v.ravel())
            r0 += len(r)
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, self.N))

    def _pattern(self, blocks) -> tuple[list, np.ndarray, np.ndarray]:
        """Where each row's products land in band storage; fixed for a window (the columns a residual
        depends on do not change between iterations): (per block (k, l), band indices, gradient columns)."""
        u, N = self.bandwidth, self.N
        pairs, idx = [], []
        for _, c, _ in blocks:
            k, l = np.triu_indices(c.shape[1])
            ci, cj = c[:, k], c[:, l]
            lo, hi = np.minimum(ci, cj), np.maximum(ci, cj)
            pairs.append((k, l))
            idx.append(((u - (hi - lo)) * N + hi).ravel())
        return pairs, np.concatenate(idx), np.concatenate([c.ravel() for _, c, _ in blocks])

    def normal(self, blocks, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(upper band (u + 1, N) of J^T W J in ``solveh_banded``'s layout, J^T W r) for IRLS weights."""
        if self._pat is None:
            self._pat = self._pattern(blocks)
        pairs, idx, gi = self._pat
        val, gv, r0 = [], [], 0
        for (r, _, v), (k, l) in zip(blocks, pairs):
            w = weights[r0:r0 + len(r)]
            r0 += len(r)
            val.append((w[:, None] * v[:, k] * v[:, l]).ravel())
            gv.append(((w * r)[:, None] * v).ravel())
        u, N = self.bandwidth, self.N
        band = np.bincount(idx, np.concatenate(val), minlength=(u + 1) * N).reshape(u + 1, N)
        return band, np.bincount(gi, np.concatenate(gv), minlength=N)


def _robust_lm(prob: _Problem, x: np.ndarray, f_scale: float, max_iter: int) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the soft-L1 loss by iteratively reweighted normal equations.

    Written by hand rather than with ``scipy.optimize.least_squares``: the smoother's normal
    matrix is banded (a residual ties at most two neighbouring ticks, the motion prior three), so
    it is assembled straight into band storage and solved by a banded Cholesky per iteration;
    the library's trust-region solver knows no band structure and was an order of magnitude
    slower on these windows -- too slow to decide a passage within a loop tick.
    Returns (x, cost) with cost = 0.5 sum f^2 rho((r/f)^2), rho(s) = 2 (sqrt(1 + s) - 1).
    """
    f2 = f_scale * f_scale

    def cost(r: np.ndarray) -> float:
        return float(0.5 * f2 * (2.0 * (np.sqrt(1.0 + r * r / f2) - 1.0)).sum())

    blocks = prob.blocks(x)
    r = np.concatenate([b[0] for b in blocks])
    c = cost(r)
    lam = 1e-3
    for _ in range(max_iter):
        band, g = prob.normal(blocks, 1.0 / np.sqrt(1.0 + r * r / f2))  # soft-L1 IRLS weights
        d = band[-1].copy()
        while True:
            band[-1] = d + lam * np.maximum(d, 1e-9)
            try:
                step = solveh_banded(band, -g, check_finite=False)
            except np.linalg.LinAlgError:
                step = np.full_like(x, np.nan)
            x_new = x + step
            blocks_new = prob.blocks(x_new)
            r_new = np.concatenate([b[0] for b in blocks_new])
            c_new = cost(r_new)
            if np.isfinite(c_new) and c_new <= c:
                break
            lam *= 4.0
            if lam > 1e8:
                return x, c
        done = c - c_new <= 1e-6 * max(c, 1.0)
        x, blocks, r, c, lam = x_new, blocks_new, r_new, c_new, max(lam / 3.0, 1e-9)
        if done:
            break
    return x, c


def solve_branch(win: Window, start: np.ndarray, z: np.ndarray, *, sigma_r: float = 0.06, sigma_d: float = 0.05,
                 accel_sigma: float = 0.01, anchor_sigma: float = 0.05, f_scale: float = 2.0,
                 anchor_ticks: int = 2, max_iter: int = 40) -> tuple[np.ndarray, float]:
    """Robust smoothing of the window from ``start`` (W, n, 2) m: (track (W, n, 2) m, cost).

    ``accel_sigma`` (m/s^2): the white-acceleration prior; robots drive straight between turns, so it
    is small, and the soft-L1 loss (``f_scale`` standard deviations) lets them stop and turn."""
    prob = _Problem(win, z, win.xy[:anchor_ticks], sigma_r=sigma_r, sigma_d=sigma_d, accel_sigma=accel_sigma,
                    anchor_sigma=anchor_sigma)
    x, c = _robust_lm(prob, np.asarray(start, float).ravel(), f_scale, max_iter)
    return x.reshape(start.shape), c


def mirrored_after(xy: np.ndarray, s_line: int) -> tuple[np.ndarray, np.ndarray]:
    """The track (W, n, 2) mirrored about the team's principal line at tick s_line from that tick on
    (the line through the team's centre there); returns (track, line direction)."""
    c = xy[s_line].mean(axis=0)
    _, _, vt = np.linalg.svd(xy[s_line] - c, full_matrices=False)
    u = vt[0]
    M = 2.0 * np.outer(u, u) - np.eye(2)
    out = xy.copy()
    out[s_line:] = (xy[s_line:] - c) @ M.T + c
    return out, u


def line_moments(xy: np.ndarray, thin_m: float, most: int = 3) -> list[int]:
    """Up to ``most`` ticks where the track (W, n, 2) is locally thinnest (RMS distance from its
    principal line, a local minimum below ``thin_m``), thinnest first; where the mirror could begin."""
    c = xy - xy.mean(axis=1, keepdims=True)
    th = np.linalg.svd(c, compute_uv=False)[:, -1] / np.sqrt(xy.shape[1])
    best = int(np.argmin(th))
    inner = [s for s in range(1, len(th) - 1) if th[s] < thin_m and th[s] <= th[s - 1] and th[s] <= th[s + 1]]
    return ([best] + sorted((s for s in inner if s != best), key=lambda s: th[s]))[:most]


def decide(win: Window, z: np.ndarray, *, thin_m: float = 0.3, margin: float = 3.0, most: int = 3,
           **kw) -> Verdict:
    """Smooth the window both ways (see the module docstring): the "keep" branch from the forward
    track, the "flip" branch from it mirrored at each of its :func:`line_moments` (the cheapest
    counts); flip when that is cheaper than keeping by ``margin``."""
    if len(win.t) < 4 or not np.all(np.isfinite(win.xy)):
        return Verdict(float("nan"), float("nan"), False, float(win.t[0]) if len(win.t) else float("nan"))
    _, keep = solve_branch(win, win.xy, z, **kw)
    best, t_line = np.inf, float(win.t[0])
    for s_line in line_moments(win.xy, thin_m, most):
        start, _ = mirrored_after(win.xy, s_line)
        _, cost = solve_branch(win, start, z, **kw)
        if cost < best:
            best, t_line = cost, float(win.t[s_line])
    return Verdict(keep, best, bool(best + margin < keep), t_line)
