"""Warm-started, vectorised Gauss-Newton solves for the 5 Hz loop.

Why by hand: after the first tick every node has a prior from the previous
tick (robots move ~5 cm per tick), so a few damped Gauss-Newton steps from the
prior converge. ``scipy.optimize.least_squares`` (used by
:mod:`uwbledger.localization`) solves one small problem per call with several
milliseconds of Python overhead; here all listeners of a tick are solved at
once with 2x2 normal equations in numpy, which is what makes 3000 ticks x
several chains fit in seconds. Robust losses are applied by iteratively
reweighted least squares with the same weight functions as scipy's
``soft_l1`` / ``huber`` / ``cauchy``. Every solve reports whether it converged
with a plausible residual; the caller falls back to the localization room's
solvers (``solve_active_frame`` / ``tdoa_locate``) when it did not.

Frame: the relative UWB frame (node 1 at the origin, node 2 on +x), metres;
planar solves with each node's height z known.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

ROBUST = ("linear", "soft_l1", "huber", "cauchy")


def irls_weights(res: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """IRLS weights rho'(z) with z = (res / f_scale)^2 for scipy's loss names."""
    if loss == "linear":
        return np.ones_like(res)
    z = (res / f_scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    raise ValueError(f"loss must be one of {ROBUST}, got {loss!r}")


@dataclass(frozen=True)
class BatchResult:
    pos: np.ndarray  #: (m, 3) metres
    cov_xy: np.ndarray  #: (m, 2, 2) m^2, sigma^2 (J^T W J)^-1
    ok: np.ndarray  #: (m,) converged, well-conditioned, plausible residual
    rms: np.ndarray  #: (m,) residual RMS, metres


def tdoa_batch(anchors: np.ndarray, pairs: np.ndarray, diffs: np.ndarray, x0: np.ndarray, z: np.ndarray, *,
               loss: str = "linear", f_scale: float = 0.1, sigma_m: float = 0.05, iters: int = 12,
               max_rms_sigma: float = 6.0, prior_sigma_m: float | None = None) -> BatchResult:
    """All listeners of one tick by damped Gauss-Newton from their priors.

    anchors (k, 3) active positions, m; pairs (P, 2) anchor indices (i, j);
    diffs (L, P) measured ``|x - a_j| - |x - a_i|`` (m), NaN = missing;
    x0 (L, 2) start (previous estimate), m; z (L,) listener heights, m.
    ``prior_sigma_m``: if given, ``x0`` is also a Gaussian prior of that standard
    deviation (m) per axis (MAP), which keeps fixes outside the anchors' hull,
    where the hyperbolae are nearly parallel, from running off along the
    poorly determined direction.
    """
    A = np.asarray(anchors, float)
    pr = np.asarray(pairs, int)
    D = np.asarray(diffs, float)
    L = D.shape[0]
    mask = np.isfinite(D)
    Dm = np.where(mask, D, 0.0)
    ai, aj = A[pr[:, 0]], A[pr[:, 1]]  # (P, 3)
    dzi2 = (z[:, None] - ai[None, :, 2]) ** 2  # (L, P)
    dzj2 = (z[:, None] - aj[None, :, 2]) ** 2
    x = np.array(x0, float).reshape(L, 2)
    lam = np.full(L, 1e-3)

    def resid(xx: np.ndarray):
        vi = xx[:, None, :] - ai[None, :, :2]
        vj = xx[:, None, :] - aj[None, :, :2]
        ri = np.sqrt((vi * vi).sum(-1) + dzi2)
        rj = np.sqrt((vj * vj).sum(-1) + dzj2)
        r = np.where(mask, rj - ri - Dm, 0.0)
        J = vj / np.maximum(rj, 1e-9)[..., None] - vi / np.maximum(ri, 1e-9)[..., None]
        return r, J

    def wcost(r: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (w * r * r).sum(-1)

    xp = np.array(x0, float).reshape(L, 2)
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2  # prior weight in TDoA units

    def normal(r: np.ndarray, J: np.ndarray, w: np.ndarray, xx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wJ = J * w[..., None]
        H = np.matmul(wJ.transpose(0, 2, 1), J)
        g = (wJ * r[..., None]).sum(axis=1)
        if wp:
            H = H + wp * np.eye(2)[None]
            g = g + wp * (xx - xp)
        return H, g

    def wcost(r: np.ndarray, w: np.ndarray, xx: np.ndarray) -> np.ndarray:
        c = (w * r * r).sum(-1)
        return c + wp * ((xx - xp) ** 2).sum(-1) if wp else c

    r, J = resid(x)
    converged = np.zeros(L, bool)
    eye = np.eye(2)[None]
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale) * mask
        H, g = normal(r, J, w, x)
        Hd = H + (lam * (0.5 * (H[:, 0, 0] + H[:, 1, 1]) + 1e-12))[:, None, None] * eye
        det = Hd[:, 0, 0] * Hd[:, 1, 1] - Hd[:, 0, 1] * Hd[:, 1, 0]
        det = np.where(np.abs(det) > 1e-18, det, np.inf)
        dx = np.empty_like(g)
        dx[:, 0] = -(Hd[:, 1, 1] * g[:, 0] - Hd[:, 0, 1] * g[:, 1]) / det
        dx[:, 1] = -(Hd[:, 0, 0] * g[:, 1] - Hd[:, 1, 0] * g[:, 0]) / det
        xn = x + dx
        rn, Jn = resid(xn)
        better = wcost(rn, w, xn) <= wcost(r, w, x)
        x = np.where(better[:, None], xn, x)
        r = np.where(better[:, None], rn, r)
        J = np.where(better[:, None, None], Jn, J)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        converged = np.abs(dx).max(axis=1) < 1e-4
        if converged.all():
            break
    w = irls_weights(r, loss, f_scale) * mask
    H, _ = normal(r, J, w, x)
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    tr = H[:, 0, 0] + H[:, 1, 1]
    wellcond = det > 1e-8 * np.maximum(tr, 1e-300) ** 2
    inv = np.zeros_like(H)
    safe = np.where(wellcond, det, 1.0)
    inv[:, 0, 0], inv[:, 1, 1] = H[:, 1, 1] / safe, H[:, 0, 0] / safe
    inv[:, 0, 1] = inv[:, 1, 0] = -H[:, 0, 1] / safe
    cnt = mask.sum(-1)
    rms = np.sqrt((r * r).sum(-1) / np.maximum(cnt, 1))
    ok = converged & wellcond & (cnt >= 2) & np.all(np.isfinite(x), axis=1)
    # a residual far above the noise (robust losses: the median one) means a wrong basin or bad data
    srt = np.sort(np.where(mask, np.abs(r), np.inf), axis=1)
    mid = np.maximum(cnt - 1, 0) // 2
    med = np.where(cnt > 0, srt[np.arange(L), mid], np.inf)
    ok &= med <= max_rms_sigma * sigma_m
    if loss == "linear":
        ok &= rms <= max_rms_sigma * sigma_m
    cov = sigma_m ** 2 * inv
    cov[~wellcond] = np.inf
    pos = np.concatenate([x, np.asarray(z, float)[:, None]], axis=1)
    return BatchResult(pos=pos, cov_xy=cov, ok=ok, rms=rms)


@lru_cache(maxsize=64)
def _frame_structure(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-k constants of :func:`active_frame_gn` (built once, read-only): the upper-triangle edge
    indices (a, b), the parameter column of every (node, coord) (-1 = fixed by the frame) and
    G = M[a] - M[b] for x and y (positions are linear in the parameters: P[:, c] = M[c] @ th)."""
    nparam = 1 + 2 * (k - 2)
    a_all, b_all = np.triu_indices(k, 1)
    col = -np.ones((k, 2), int)
    col[1, 0] = 0
    col[2:] = np.arange(1, nparam).reshape(k - 2, 2)
    M = np.zeros((2, k, nparam))
    for a in range(k):
        for c in range(2):
            if col[a, c] >= 0:
                M[c, a, col[a, c]] = 1.0
    out = (a_all, b_all, col, M[0, a_all] - M[0, b_all], M[1, a_all] - M[1, b_all])
    for arr in out:
        arr.flags.writeable = False
    return out


def active_frame_gn(R: np.ndarray, prior: np.ndarray, z: np.ndarray, *, loss: str = "linear",
                    f_scale: float = 0.2, sigma_m: float = 0.15, iters: int = 15,
                    max_rms_sigma: float = 6.0, prior_sigma_m: float | None = None) -> BatchResult:
    """Active nodes jointly in the relative frame by damped Gauss-Newton from ``prior``.

    Node order: row 0 is the frame origin (x = y = 0), row 1 the axis node
    (y = 0, x > 0), the rest are free. R (k, k) symmetric ranges (m), NaN =
    missing (bias already removed); prior (k, 3) m; z (k,) heights, m.
    ``prior_sigma_m``: if given, ``prior`` is also a Gaussian prior (MAP) of
    that standard deviation per coordinate, metres.
    """
    k = R.shape[0]
    a_all, b_all, col, gx_all, gy_all = _frame_structure(k)
    rr = R[a_all, b_all]
    m = np.isfinite(rr)
    a_idx, b_idx, rr = a_all[m], b_all[m], rr[m]
    dz2 = (z[a_idx] - z[b_idx]) ** 2
    # parameter vector: x of node 1, then (x, y) of nodes 2..k-1
    nparam = 1 + 2 * (k - 2)

    def unpack(th: np.ndarray) -> np.ndarray:
        P = np.zeros((k, 2))
        P[1, 0] = th[0]
        P[2:] = th[1:].reshape(k - 2, 2)
        return P

    th = np.concatenate([[prior[1, 0]], prior[2:, :2].reshape(-1)])

    # the Jacobian of the range of edge e is u_e . (P_a - P_b)' = u_x Gx + u_y Gy (see _frame_structure)
    Gx = gx_all[m]
    Gy = gy_all[m]

    def resid(t: np.ndarray):
        P = unpack(t)
        v = P[a_idx] - P[b_idx]
        d = np.sqrt((v * v).sum(-1) + dz2)
        r = d - rr
        dd = np.maximum(d, 1e-9)
        J = (v[:, 0] / dd)[:, None] * Gx + (v[:, 1] / dd)[:, None] * Gy
        return r, J

    th0 = th.copy()
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2

    def wcost(r: np.ndarray, w: np.ndarray, t: np.ndarray) -> float:
        return float((w * r * r).sum() + wp * ((t - th0) ** 2).sum())

    r, J = resid(th)
    lam = 1e-3
    converged = False
    wpI = wp * np.eye(nparam)
    diag = np.arange(nparam)
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale)
        H = (J * w[:, None]).T @ J + wpI
        g = J.T @ (w * r) + wp * (th - th0)
        Hd = H.copy()  # H + lam * diag(diag(H) + 1e-12), without building the diagonal matrix
        Hd[diag, diag] += lam * (H[diag, diag] + 1e-12)
        try:
            dth = -np.linalg.solve(Hd, g)
        except np.linalg.LinAlgError:
            break
        tn = th + dth
        rn, Jn = resid(tn)
        if wcost(rn, w, tn) <= wcost(r, w, th):
            th, r, J = tn, rn, Jn
            lam *= 0.3
        else:
            lam *= 10.0
        if np.abs(dth).max() < 1e-4:
            converged = True
            break
    w = irls_weights(r, loss, f_scale)
    H = (J * w[:, None]).T @ J + wpI
    P = unpack(th)
    pos = np.concatenate([P, z[:, None]], axis=1)
    cov = np.full((k, 2, 2), np.inf)
    cov[0] = 0.0
    ok = np.zeros(k, bool)
    ev = np.linalg.eigvalsh(H) if nparam else np.ones(1)
    good = converged and ev[0] > 1e-8 * max(ev[-1], 1e-300) and P[1, 0] > 0
    rms_all = float(np.sqrt(np.mean(r * r))) if len(r) else float("inf")
    if len(r):
        srt = np.sort(np.abs(r))
        h = len(srt) // 2
        med = float(srt[h]) if len(srt) % 2 else float((srt[h - 1] + srt[h]) / 2.0)  # = np.median
    else:
        med = float("inf")
    plausible = med <= max_rms_sigma * sigma_m and (loss != "linear" or rms_all <= max_rms_sigma * sigma_m)
    # every free node needs >= 3 ranges (2 for the axis node) to be determined without flip ambiguity
    deg = np.bincount(np.concatenate([a_idx, b_idx]), minlength=k)
    if good and plausible:
        inv = np.linalg.inv(H) * sigma_m ** 2
        ok[:] = True
        cov[1] = np.diag([inv[0, 0], 0.0])
        for a in range(2, k):
            c0 = 2 * a - 3  # = col[a, 0]; col[a, 1] = c0 + 1
            cov[a] = inv[c0:c0 + 2, c0:c0 + 2]
            ok[a] = deg[a] >= 3 or k == 3
        ok[1] = deg[1] >= 1
    return BatchResult(pos=pos, cov_xy=cov, ok=ok, rms=np.full(k, rms_all))
