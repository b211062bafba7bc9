"""Passive TDoA localization of a listener from range differences to active nodes.

A listener l overhearing the exchange between active nodes i and j measures
``d = |x - a_j| - |x - a_i|`` (metres; see :func:`uwbledger.radio.simulate_tdoa`).
``pairs[p] = (i, j)`` indexes the rows of ``anchors`` (the active nodes'
positions, metres, in the relative UWB frame).

* :func:`tdoa_locate` -- closed-form initialisation (spherical intersection
  with a reference anchor: the pairwise differences are first reduced to
  differences against one reference by least squares on the pair graph, then
  the linearised squared-range equations give the position as a function of
  the reference range R, and ``|x - a_ref| = R`` fixes R by a quadratic),
  refined by Levenberg-Marquardt / trust-region least squares over all pairs
  (``scipy.optimize.least_squares``, robust losses available).
* :func:`tdoa_grid_search` -- the authors' method kept as a baseline: evaluate
  the sum of squared TDoA residuals on a regular grid (5 cm by default) and
  take the minimum.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.localization.estimate import (
    Estimate,
    FloatArray,
    Loss,
    as_anchors,
    as_prior,
    check_dim,
    check_loss,
    cov_from_jacobian,
    embed_cov,
    failed,
    geometry_rank,
    levenberg_marquardt,
)

_TOL = dict(xtol=1e-12, ftol=1e-12, gtol=1e-12)


def inside_hull(points_xy: ArrayLike, p_xy: ArrayLike, tol_m: float = 1e-9) -> bool:
    """Whether the planar point ``p_xy`` lies in the convex hull of ``points_xy`` (m, 2), metres."""
    pts = np.asarray(points_xy, dtype=np.float64)[:, :2]
    p = np.asarray(p_xy, dtype=np.float64)[:2]
    if len(pts) < 3 or geometry_rank(pts) < 2:
        return False
    from scipy.spatial import ConvexHull, QhullError  # lazy: scipy's import is ~0.5 s

    try:
        hull = ConvexHull(pts)
    except QhullError:
        return False
    return bool(np.all(hull.equations[:, :2] @ p + hull.equations[:, 2] <= tol_m))


def _validate(anchors: ArrayLike, pairs: ArrayLike, diffs: ArrayLike) -> tuple[FloatArray, np.ndarray, FloatArray]:
    a = as_anchors(anchors)
    pr = np.asarray(pairs)
    if pr.ndim != 2 or pr.shape[1] != 2:
        raise ValueError(f"pairs must have shape (P, 2) of anchor indices, got {pr.shape}")
    if pr.size and not np.issubdtype(pr.dtype, np.integer):
        if not np.all(np.equal(np.mod(pr, 1), 0)):
            raise ValueError("pairs must be integer anchor indices")
    pr = pr.astype(np.int64)
    if pr.size and (pr.min() < 0 or pr.max() >= len(a)):
        raise ValueError(f"pairs index anchors 0..{len(a) - 1}, got range {pr.min()}..{pr.max()}")
    if np.any(pr[:, 0] == pr[:, 1]):
        raise ValueError("pairs: a TDoA pair needs two different anchors")
    d = np.asarray(diffs, dtype=np.float64)
    if d.shape != (len(pr),):
        raise ValueError(f"diffs must have shape ({len(pr)},), got {d.shape}")
    if np.any(np.isinf(d)):
        raise ValueError("diffs: infinite range difference (use NaN for a missing one)")
    keep = ~np.isnan(d)
    return a, pr[keep], d[keep]


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Connected-component label of each of n anchors under the pair graph."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in pairs:
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[ri] = rj
    return np.array([find(i) for i in range(n)])


def _closed_form(a: FloatArray, pairs: np.ndarray, d: FloatArray, dim: int, z: float) -> list[FloatArray]:
    """Candidate positions (dim,) from the spherical-intersection closed form; may be empty."""
    used = np.unique(pairs)
    counts = np.bincount(pairs.ravel(), minlength=len(a))
    comp = _components(len(a), pairs)
    ref = int(np.argmax(counts))
    members = [int(u) for u in used if comp[u] == comp[ref]]
    if len(members) < dim + 1:
        return []
    others = [u for u in members if u != ref]
    col = {u: c for c, u in enumerate(others)}
    sel = np.array([comp[i] == comp[ref] for i, _ in pairs])
    B = np.zeros((int(sel.sum()), len(others)))
    for r, (i, j) in enumerate(pairs[sel]):
        if j != ref:
            B[r, col[int(j)]] += 1.0
        if i != ref:
            B[r, col[int(i)]] -= 1.0
    delta, *_ = np.linalg.lstsq(B, d[sel], rcond=None)  # delta_u = |x-a_u| - |x-a_ref|
    ap = a[others] - a[ref]
    G = -2.0 * ap[:, :dim]
    g = 2.0 * delta
    h = delta ** 2 - np.sum(ap ** 2, axis=1)
    uz = 0.0
    if dim == 2:
        uz = z - a[ref, 2]
        h = h + 2.0 * ap[:, 2] * uz
    if np.linalg.matrix_rank(G) < dim:
        return []
    Gp = np.linalg.pinv(G)
    u0, u1 = Gp @ h, Gp @ g
    qa, qb, qc = float(u1 @ u1 - 1.0), float(2.0 * u0 @ u1), float(u0 @ u0 + uz ** 2)
    roots: list[float] = []
    if abs(qa) < 1e-12:
        if abs(qb) > 1e-12:
            roots = [-qc / qb]
    else:
        disc = qb * qb - 4 * qa * qc
        if disc >= 0:
            s = np.sqrt(disc)
            roots = [(-qb + s) / (2 * qa), (-qb - s) / (2 * qa)]
        else:
            roots = [-qb / (2 * qa)]
    cands = [a[ref, :dim] + u0 + u1 * R for R in roots if R >= -1e-9]
    if len(others) >= dim + 1:
        # over-determined: joint linear LS in (u, R) is a further (noise-robust) candidate
        M = np.column_stack([G, -g])
        sol, *_ = np.linalg.lstsq(M, h, rcond=None)
        cands.append(a[ref, :dim] + sol[:dim])
    return [c for c in cands if np.all(np.isfinite(c))]


def tdoa_locate(anchors: ArrayLike, pairs: ArrayLike, diffs: ArrayLike, x0: ArrayLike | None = None, *,
                dim: int = 2, z: float = 0.0, loss: Loss = "linear", f_scale: float = 0.1,
                sigma_m: float = 0.05, prior_sigma_m: float | None = None,
                max_distance_m: float | None = None, max_nfev: int = 200) -> Estimate:
    """Position of a passive listener from TDoA range differences (metres, frame of ``anchors``).

    Parameters
    ----------
    anchors: (m, 3) positions of the active nodes, metres.
    pairs: (P, 2) int, row p = (i, j): the exchange between anchors i and j.
    diffs: (P,) measured ``|x - a_j| - |x - a_i|``, metres; NaN = missing.
    x0: optional prior position (3,) -- a further start, and the tie-break when
        two positions fit equally (the minimal case has two solutions).
    dim: 2 = planar with the listener height ``z`` known; 3 = full 3-D.
    loss, f_scale: robust loss for ``scipy.optimize.least_squares`` (metres).
    sigma_m: TDoA noise used to scale the covariance, metres.
    prior_sigma_m: if given (metres) with ``x0``, ``x0`` also enters the fit as
        a Gaussian prior of that standard deviation per axis (a MAP estimate):
        temporal continuity that keeps a listener outside the anchors' hull,
        where the hyperbolae are nearly parallel, from running off.
    max_distance_m: a solution farther than this from the anchors' centroid
        is a run-off along a hyperbola's asymptote, not a position: it is
        flagged and replaced by ``x0`` / the centroid. Default: 5 x the largest
        distance between two anchors.

    Needs ``dim + 1`` anchors in the pairs, not collinear (2-D) / coplanar
    (3-D), and at least ``dim`` independent differences; else ``ok=False``.
    The ``reason`` notes when the estimate lies outside the anchors' convex hull.
    """
    check_dim(dim)
    check_loss(loss)
    a, pr, d = _validate(anchors, pairs, diffs)
    prior = as_prior(x0)
    if dim == 2 and not np.isfinite(z):
        raise ValueError(f"z must be finite, got {z!r}")
    used = np.unique(pr) if len(pr) else np.zeros(0, int)
    P = len(pr)
    centroid = a[used].mean(axis=0) if len(used) else (a.mean(axis=0) if len(a) else np.zeros(3))
    if dim == 2:
        centroid = np.append(centroid[:2], z)
    fallback = prior if prior is not None else centroid
    fb_name = "prior x0" if prior is not None else "anchor centroid"
    if len(used) < dim + 1:
        return failed(fallback, f"only {len(used)} anchor(s) in the TDoA pairs, need >= {dim + 1}; "
                                f"position is the {fb_name}", P)
    if geometry_rank(a[used][:, :dim]) < dim:
        what = "collinear" if dim == 2 else "coplanar"
        return failed(fallback, f"anchors are {what}: position not determined; position is the {fb_name}", P)
    if P < dim:
        return failed(fallback, f"only {P} TDoA measurement(s), need >= {dim}; position is the {fb_name}", P)
    ai, aj = a[pr[:, 0]], a[pr[:, 1]]
    if dim == 2:
        dzi2, dzj2 = (z - ai[:, 2]) ** 2, (z - aj[:, 2]) ** 2
    else:
        dzi2 = dzj2 = np.zeros(P)
    ai2, aj2 = ai[:, :dim], aj[:, :dim]
    if prior_sigma_m is not None and not (np.isfinite(prior_sigma_m) and prior_sigma_m > 0):
        raise ValueError(f"prior_sigma_m must be a positive length in metres, got {prior_sigma_m!r}")
    use_prior = prior_sigma_m is not None and prior is not None
    w_prior = sigma_m / prior_sigma_m if use_prior else 0.0  # prior rows in TDoA-residual units
    eye = np.eye(dim)

    def fun_tdoa(x: FloatArray) -> FloatArray:
        return (np.sqrt(np.sum((x - aj2) ** 2, axis=1) + dzj2)
                - np.sqrt(np.sum((x - ai2) ** 2, axis=1) + dzi2) - d)

    def jac_tdoa(x: FloatArray) -> FloatArray:
        rj = np.sqrt(np.sum((x - aj2) ** 2, axis=1) + dzj2)
        ri = np.sqrt(np.sum((x - ai2) ** 2, axis=1) + dzi2)
        return (x - aj2) / np.maximum(rj, 1e-12)[:, None] - (x - ai2) / np.maximum(ri, 1e-12)[:, None]

    if use_prior:
        def fun(x: FloatArray) -> FloatArray:
            return np.concatenate([fun_tdoa(x), w_prior * (x - prior[:dim])])

        def jac(x: FloatArray) -> FloatArray:
            return np.vstack([jac_tdoa(x), w_prior * eye])
    else:
        fun, jac = fun_tdoa, jac_tdoa

    cands = _closed_form(a, pr, d, dim, z)
    if prior is not None:
        cands.append(prior[:dim].copy())
    if not cands:
        cands = [fallback[:dim].copy()]
    costs = [float(np.sum(fun(c) ** 2)) for c in cands]
    best = min(costs)
    thr = max(4.0 * best, P * (3.0 * sigma_m) ** 2, 1e-18)
    sols: list[tuple[float, FloatArray, bool, str, FloatArray]] = []  # cost, x, ok, message, start
    for c, cst in sorted(zip(cands, costs), key=lambda t: t[1]):
        if cst > thr or any(min(np.linalg.norm(c - s[1]), np.linalg.norm(c - s[4])) < 0.1 for s in sols):
            continue  # too poor a start, or the basin of a solution already found
        if loss == "linear":
            xs, success, message = levenberg_marquardt(lambda v: (fun(v), jac(v)), c, max_iter=max_nfev)
        else:
            from scipy.optimize import least_squares  # lazy: ~0.5 s of import, needed only here

            res = least_squares(fun, c, jac=jac, method="trf", loss=loss, f_scale=f_scale,
                                max_nfev=max_nfev, **_TOL)
            xs, success, message = res.x, bool(res.success), str(res.message)
        if np.all(np.isfinite(xs)):
            sols.append((float(np.sum(fun(xs) ** 2)), xs, success, message, c))
    if not sols:
        return failed(fallback, f"solver diverged; position is the {fb_name}", P)
    sols.sort(key=lambda s: s[0])
    # distinct solutions that fit equally well within the noise (chi^2 differs by < 1):
    # the hyperbolae intersect twice and the data cannot tell which crossing is the listener
    tie = [s for s in sols[1:] if np.linalg.norm(s[1] - sols[0][1]) > 0.05
           and s[0] <= sols[0][0] + max(sigma_m ** 2, 1e-12)]
    chosen = sols[0]
    notes: list[str] = []
    ok = chosen[2]
    if tie:
        if prior is not None:
            chosen = min([sols[0], *tie], key=lambda s: float(np.linalg.norm(s[1] - prior[:dim])))
            notes.append("two solutions fit; chose the one nearer the prior")
        else:
            ok = False
            notes.append("two solutions fit equally well and no prior x0 to choose; returned the lower-cost one")
    x = chosen[1]
    span = float(np.max(np.linalg.norm(a[used][:, None, :dim] - a[used][None, :, :dim], axis=2)))
    limit = 5.0 * span if max_distance_m is None else float(max_distance_m)
    off = float(np.linalg.norm(x - centroid[:dim]))
    if off > limit:
        return failed(fallback, f"solution ran off to {off:.1f} m from the anchors (limit {limit:.1f} m: "
                                f"TDoA far-field ambiguity); position is the {fb_name}", P)
    resid = fun_tdoa(x)
    rms = float(np.sqrt(np.mean(resid ** 2)))
    cov, dop, good = cov_from_jacobian(jac(x), sigma_m)
    pos = np.append(x, z) if dim == 2 else x.copy()
    if not good:
        return Estimate(pos, np.diag([np.inf] * 3), float("inf"), False,
                        "ill-conditioned geometry at the solution (position poorly determined)", rms, P)
    if not chosen[2]:
        notes.append(f"solver stopped early: {chosen[3]}")
    if not inside_hull(a[used][:, :2], pos[:2]):
        notes.append("outside the convex hull of the anchors (TDoA accuracy degrades)")
    return Estimate(pos, embed_cov(cov, dim), dop, bool(ok), "; ".join(notes) or "ok", rms, P)


def tdoa_grid_search(anchors: ArrayLike, pairs: ArrayLike, diffs: ArrayLike, *, step: float = 0.05,
                     bounds: tuple[float, float, float, float] | None = None, margin_m: float = 1.0,
                     z: float = 0.0, sigma_m: float = 0.05) -> Estimate:
    """The authors' baseline: minimum of the squared TDoA residuals on a planar grid.

    ``step`` (metres, default 5 cm as in the released code); ``bounds`` =
    (x_min, x_max, y_min, y_max) metres, default the anchors' bounding box grown
    by ``margin_m``. The listener height ``z`` is known. No refinement: the
    result is quantised to the grid (error up to step / sqrt(2) noise-free).
    """
    a, pr, d = _validate(anchors, pairs, diffs)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step must be a positive length in metres, got {step!r}")
    used = np.unique(pr) if len(pr) else np.zeros(0, int)
    P = len(pr)
    centroid = np.append(a[used, :2].mean(axis=0), z) if len(used) else np.array([0.0, 0.0, z])
    if len(used) < 3:
        return failed(centroid, f"only {len(used)} anchor(s) in the TDoA pairs, need >= 3; position is the anchor centroid", P)
    if geometry_rank(a[used][:, :2]) < 2:
        return failed(centroid, "anchors are collinear: position not determined; position is the anchor centroid", P)
    if bounds is None:
        lo = a[used, :2].min(axis=0) - margin_m
        hi = a[used, :2].max(axis=0) + margin_m
        bounds = (lo[0], hi[0], lo[1], hi[1])
    x_min, x_max, y_min, y_max = (float(b) for b in bounds)
    if not (x_max > x_min and y_max > y_min):
        raise ValueError(f"bounds must be (x_min, x_max, y_min, y_max) with max > min, got {bounds}")
    xs = np.arange(x_min, x_max + step / 2, step)
    ys = np.arange(y_min, y_max + step / 2, step)
    ai, aj = a[pr[:, 0]], a[pr[:, 1]]
    dzi2, dzj2 = (z - ai[:, 2]) ** 2, (z - aj[:, 2]) ** 2
    best_cost, best_xy = np.inf, np.array([xs[0], ys[0]])
    chunk = max(1, 200_000 // max(P * len(xs), 1))
    for r0 in range(0, len(ys), chunk):
        gy = ys[r0:r0 + chunk]
        X, Y = np.meshgrid(xs, gy)  # (ny, nx)
        gx, gyy = X.ravel()[:, None], Y.ravel()[:, None]
        rj = np.sqrt((gx - aj[:, 0]) ** 2 + (gyy - aj[:, 1]) ** 2 + dzj2)
        ri = np.sqrt((gx - ai[:, 0]) ** 2 + (gyy - ai[:, 1]) ** 2 + dzi2)
        cost = np.sum((rj - ri - d) ** 2, axis=1)
        q = int(np.argmin(cost))
        if cost[q] < best_cost:
            best_cost, best_xy = float(cost[q]), np.array([gx[q, 0], gyy[q, 0]])
    x = best_xy
    rj = np.sqrt(np.sum((x - aj[:, :2]) ** 2, axis=1) + dzj2)
    ri = np.sqrt(np.sum((x - ai[:, :2]) ** 2, axis=1) + dzi2)
    J = (x - aj[:, :2]) / np.maximum(rj, 1e-12)[:, None] - (x - ai[:, :2]) / np.maximum(ri, 1e-12)[:, None]
    cov, dop, good = cov_from_jacobian(J, sigma_m)
    rms = float(np.sqrt(best_cost / max(P, 1)))
    pos = np.append(x, z)
    if not good:
        return Estimate(pos, np.diag([np.inf] * 3), float("inf"), False,
                        "ill-conditioned geometry at the grid minimum", rms, P)
    on_edge = x[0] <= x_min + step / 2 or x[0] >= xs[-1] - step / 2 or x[1] <= y_min + step / 2 or x[1] >= ys[-1] - step / 2
    reason = "ok (grid-quantised)" + ("; minimum on the grid boundary (true position may lie outside)" if on_edge else "")
    return Estimate(pos, embed_cov(cov, 2), dop, not on_edge, reason, rms, P)
