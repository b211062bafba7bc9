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
_EYE2 = np.eye(2)[None]
_EYE2.flags.writeable = False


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
    L, P = D.shape
    z = np.asarray(z, float)
    mask = np.isfinite(D)
    full = all(mask.reshape(-1).tolist())  # nothing missing: the masking below is the identity
    Dm = D if full else np.where(mask, D, 0.0)
    # both ends of every pair in one array (columns 0..P-1: the i ends, P..2P-1: the j ends), so
    # one set of numpy calls gives both distances: fewer, larger calls (the cost is per call here)
    ends = A[np.concatenate([pr[:, 0], pr[:, 1]])]  # (2P, 3)
    e2 = ends[None, :, :2]
    dz2 = (z[:, None] - ends[None, :, 2]) ** 2  # (L, 2P)
    x = np.array(x0, float).reshape(L, 2)
    lam = np.full(L, 1e-3)

    def resid(xx: np.ndarray):
        v = xx[:, None, :] - e2  # (L, 2P, 2)
        d = np.sqrt((v * v).sum(-1) + dz2)
        u = v / np.maximum(d, 1e-9)[..., None]
        r = d[:, P:] - d[:, :P] - Dm
        if not full:
            r = np.where(mask, r, 0.0)
        return r, u[:, P:] - u[:, :P]  # J = (x - a_j)/r_j - (x - a_i)/r_i, (L, P, 2)

    xp = np.array(x0, float).reshape(L, 2)
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2  # prior weight in TDoA units
    wpe = wp * _EYE2

    def normal(r: np.ndarray, J: np.ndarray, w: np.ndarray, dxp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wJ = J * w[..., None]
        H = np.matmul(wJ.transpose(0, 2, 1), J)
        g = (wJ * r[..., None]).sum(axis=1)
        if wp:
            H = H + wpe
            g = g + wp * dxp
        return H, g

    # cost = sum(w r^2) + wp |x - xp|^2 per listener; the prior part and x - xp are kept for the
    # current x (they do not depend on the weights)
    r, J = resid(x)
    dxp = x - xp
    pc = wp * (dxp ** 2).sum(-1) if wp else None
    converged = np.zeros(L, bool)
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale)
        if not full:
            w = w * mask
        H, g = normal(r, J, w, dxp)
        # damped step: (H + lam * mean(diag H) * I) dx = -g, solved in closed form per listener
        h00, h01, h10, h11 = H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1]
        c = lam * (0.5 * (h00 + h11) + 1e-12)
        d00 = h00 + c
        d11 = h11 + c
        det = d00 * d11 - h01 * h10
        det = np.where(np.abs(det) > 1e-18, det, np.inf)
        g0, g1 = g[:, 0], g[:, 1]
        dx = np.empty_like(g)
        dx[:, 0] = -(d11 * g0 - h01 * g1) / det
        dx[:, 1] = -(d00 * g1 - h10 * g0) / det
        xn = x + dx
        rn, Jn = resid(xn)
        cn, co = (w * rn * rn).sum(-1), (w * r * r).sum(-1)
        if wp:
            dxpn = xn - xp
            pcn = wp * (dxpn ** 2).sum(-1)
            better = cn + pcn <= co + pc
        else:
            better = cn <= co
        # (bool reductions on a handful of listeners: tolist() + all() is ~8x cheaper than ndarray.all())
        if all(better.tolist()):
            x, r, J = xn, rn, Jn
            if wp:
                dxp, pc = dxpn, pcn
            lam = lam * 0.3
        else:
            x = np.where(better[:, None], xn, x)
            r = np.where(better[:, None], rn, r)
            J = np.where(better[:, None, None], Jn, J)
            if wp:
                dxp = np.where(better[:, None], dxpn, dxp)
                pc = np.where(better, pcn, pc)
            lam = np.where(better, lam * 0.3, lam * 10.0)
        converged = np.abs(dx).max(axis=1) < 1e-4
        if all(converged.tolist()):
            break
    w = irls_weights(r, loss, f_scale)
    if not full:
        w = w * mask
    wJ = J * w[..., None]  # the normal matrix at the solution (as in normal(), without the gradient)
    H = np.matmul(wJ.transpose(0, 2, 1), J)
    if wp:
        H = H + wpe
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    tr = H[:, 0, 0] + H[:, 1, 1]
    wellcond = det > 1e-8 * np.maximum(tr, 1e-300) ** 2
    inv = np.zeros_like(H)
    safe = np.where(wellcond, det, 1.0)
    inv[:, 0, 0], inv[:, 1, 1] = H[:, 1, 1] / safe, H[:, 0, 0] / safe
    inv[:, 0, 1] = inv[:, 1, 0] = -H[:, 0, 1] / safe
    cnt = np.full(L, P, dtype=np.intp) if full else mask.sum(-1)
    rms = np.sqrt((r * r).sum(-1) / np.maximum(cnt, 1))
    ok = converged & wellcond & (cnt >= 2) & np.isfinite(x).all(axis=1)
    # a residual far above the noise (robust losses: the median one) means a wrong basin or bad data
    if full and P:
        med = np.sort(np.abs(r), axis=1)[:, (P - 1) // 2]
    else:
        srt = np.sort(np.where(mask, np.abs(r), np.inf), axis=1)
        mid = np.maximum(cnt - 1, 0) // 2
        med = np.where(cnt > 0, srt[np.arange(L), mid], np.inf)
    ok &= med <= max_rms_sigma * sigma_m
    if loss == "linear":
        ok &= rms <= max_rms_sigma * sigma_m
    cov = sigma_m ** 2 * inv
    cov[~wellcond] = np.inf
    pos = np.concatenate([x, z[:, None]], axis=1)
    return BatchResult(pos=pos, cov_xy=cov, ok=ok, rms=rms)


@lru_cache(maxsize=64)
def _frame_structure(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-k constants of :func:`active_frame_gn` (built once, read-only).

    The upper-triangle edge indices (a, b); Gx, Gy = M[a] - M[b] for x and y
    (positions are linear in the parameters: P[:, c] = M[c] @ th, so the edge
    vectors P_a - P_b are G @ th with G = [Gx; Gy], exactly: every row of G has
    at most one +1 and one -1); and ``slots``, the flat index in the (k, 2)
    position array of every parameter (x of node 1, then x, y of nodes 2..k-1).
    """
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
    gx, gy = M[0, a_all] - M[0, b_all], M[1, a_all] - M[1, b_all]
    slots = np.array([2] + list(range(4, 2 * k)), dtype=np.int64)
    out = (a_all, b_all, gx, gy, np.concatenate([gx, gy]), slots)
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
    a_all, b_all, gx_all, gy_all, g_all, slots = _frame_structure(k)
    rr = R[a_all, b_all]
    m = np.isfinite(rr)
    if all(m.tolist()):  # the usual case: every pair ranged this tick
        a_idx, b_idx, Gx, Gy, G = a_all, b_all, gx_all, gy_all, g_all
    else:
        a_idx, b_idx, rr = a_all[m], b_all[m], rr[m]
        Gx, Gy = gx_all[m], gy_all[m]
        G = np.concatenate([Gx, Gy])
    E = len(rr)
    dz2 = (z[a_idx] - z[b_idx]) ** 2
    # parameter vector: x of node 1, then (x, y) of nodes 2..k-1
    nparam = 1 + 2 * (k - 2)
    th = np.asarray(prior, float)[:, :2].reshape(-1)[slots]

    # the Jacobian of the range of edge e is u_e . (P_a - P_b)' = u_x Gx + u_y Gy (see _frame_structure)
    def resid(t: np.ndarray):
        v = G @ t  # edge vectors P_a - P_b: x components, then y
        vx, vy = v[:E], v[E:]
        d = np.sqrt((vx * vx + vy * vy) + dz2)
        dd = np.maximum(d, 1e-9)
        J = (vx / dd)[:, None] * Gx + (vy / dd)[:, None] * Gy
        return d - rr, J

    th0 = th.copy()
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2
    # cost = sum(w r^2) + wp |th - th0|^2; the prior part (and th - th0) is kept for the current th,
    # it does not depend on the weights
    dcur = th - th0
    pcur = wp * (dcur ** 2).sum()

    r, J = resid(th)
    lam = 1e-3
    converged = False
    wpI = wp * np.eye(nparam)
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale)
        H = (J * w[:, None]).T @ J + wpI
        g = J.T @ (w * r) + wp * dcur
        Hd = H.copy()  # H + lam * diag(diag(H) + 1e-12), on a strided view of the diagonal
        dg = Hd.reshape(-1)[::nparam + 1]
        dg += lam * (dg + 1e-12)
        try:
            dth = -np.linalg.solve(Hd, g)
        except np.linalg.LinAlgError:
            break
        tn = th + dth
        rn, Jn = resid(tn)
        dn = tn - th0
        pn = wp * (dn ** 2).sum()
        if float((w * rn * rn).sum() + pn) <= float((w * r * r).sum() + pcur):
            th, r, J, dcur, pcur = tn, rn, Jn, dn, pn
            lam *= 0.3
        else:
            lam *= 10.0
        if all(abs(v) < 1e-4 for v in dth.tolist()):  # = np.abs(dth).max() < 1e-4, NaN included
            converged = True
            break
    w = irls_weights(r, loss, f_scale)
    H = (J * w[:, None]).T @ J + wpI
    flat = np.zeros(2 * k)
    flat[slots] = th
    pos = np.empty((k, 3))
    pos[:, :2] = flat.reshape(k, 2)
    pos[:, 2] = z
    cov = np.full((k, 2, 2), np.inf)
    cov[0] = 0.0
    ok = np.zeros(k, bool)
    ev = np.linalg.eigvalsh(H) if nparam else np.ones(1)
    good = converged and ev[0] > 1e-8 * max(ev[-1], 1e-300) and pos[1, 0] > 0
    rms_all = float(np.sqrt(np.mean(r * r))) if len(r) else float("inf")
    if len(r):
        srt = np.sort(np.abs(r))
        h = len(srt) // 2
        med = float(srt[h]) if len(srt) % 2 else float((srt[h - 1] + srt[h]) / 2.0)  # = np.median
    else:
        med = float("inf")
    plausible = med <= max_rms_sigma * sigma_m and (loss != "linear" or rms_all <= max_rms_sigma * sigma_m)
    if good and plausible:
        # every free node needs >= 3 ranges (2 for the axis node) to be determined without flip ambiguity
        deg = np.bincount(np.concatenate([a_idx, b_idx]), minlength=k)
        inv = np.linalg.inv(H) * sigma_m ** 2
        ok[:] = True
        cov[1] = np.diag([inv[0, 0], 0.0])
        for a in range(2, k):
            c0 = 2 * a - 3  # parameter column of node a's x; its y is c0 + 1
            cov[a] = inv[c0:c0 + 2, c0:c0 + 2]
            ok[a] = deg[a] >= 3 or k == 3
        ok[1] = deg[1] >= 1
    return BatchResult(pos=pos, cov_xy=cov, ok=ok, rms=np.full(k, rms_all))
