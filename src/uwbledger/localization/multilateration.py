"""Range-based localization: one node against known anchors, and the active network.

* :func:`multilaterate` -- one node from ranges to anchors with known
  positions: linearised closed form (mean-subtracted squared-range equations,
  ordinary least squares) refined by Levenberg-Marquardt /
  trust-region least squares (``scipy.optimize.least_squares``) over **all**
  usable ranges, optionally with a robust loss for NLOS ranges.
* :func:`solve_active_frame` -- all active nodes jointly from the ranges
  among them (anchor-free network localization). The frame is pinned by the
  two frame nodes: the origin node (node 1) fixed at the origin, the axis node
  (node 2) constrained to the +x axis; the remaining mirror ambiguity is
  resolved by the rule documented there and in docs/localization.md.

Positions are metres. Ranges are metres, NaN = missing. A calibrated
constant range bias ``bias_m`` (``RadioParams.tof_bias_m``) is subtracted
before solving.
"""

from __future__ import annotations

from typing import Mapping, Sequence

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
    robust_cost,
    z_array,
)

_TOL = dict(xtol=1e-12, ftol=1e-12, gtol=1e-12)


def _as_ranges(ranges: ArrayLike, shape: tuple[int, ...], name: str = "ranges") -> FloatArray:
    r = np.asarray(ranges, dtype=np.float64)
    if r.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {r.shape}")
    if np.any(np.isinf(r)):
        raise ValueError(f"{name}: infinite range (use NaN for a missing range)")
    if np.any(r[~np.isnan(r)] < 0):
        raise ValueError(f"{name}: negative range {r[~np.isnan(r)].min()!r} m")
    return r


def _check_bias(bias_m: float) -> None:
    if not np.isfinite(bias_m):
        raise ValueError(f"bias_m must be finite, got {bias_m!r}")


# ---------------------------------------------------------------------------
# one node against known anchors
# ---------------------------------------------------------------------------


def _multilat_closed_form(a: FloatArray, r: FloatArray) -> FloatArray:
    """Linear LS on squared ranges, mean-subtracted: -2 (a_i - abar) x = r_i^2 - |a_i|^2 - mean(...)."""
    sq = r ** 2 - np.sum(a ** 2, axis=1)
    A = -2.0 * (a - a.mean(axis=0))
    b = sq - sq.mean()
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x


def multilaterate(anchors: ArrayLike, ranges: ArrayLike, x0: ArrayLike | None = None, *,
                  dim: int = 2, z: float = 0.0, loss: Loss = "linear", f_scale: float = 0.2,
                  bias_m: float = 0.0, sigma_m: float = 0.15, max_nfev: int = 200) -> Estimate:
    """Position of one node from ranges to anchors with known positions.

    Parameters
    ----------
    anchors: (m, 3) anchor positions, metres (any Cartesian frame; the result is in it).
    ranges: (m,) measured ranges to the anchors, metres; NaN = missing.
    x0: optional prior position (3,), metres -- used as an alternative start
        (the better of closed form and prior is refined).
    dim: 2 = planar solve with the node's height ``z`` (metres) known; 3 = full 3-D.
    loss, f_scale: robust loss of ``scipy.optimize.least_squares`` and its
        scale (metres); ``"huber"``/``"soft_l1"`` down-weight NLOS ranges.
    bias_m: constant calibrated range bias subtracted from every range, metres.
    sigma_m: range noise used to scale the covariance, metres.

    Needs ``dim + 1`` usable anchors not on one line (2-D) / plane (3-D);
    otherwise the estimate is flagged (``ok=False``) with a finite placeholder.
    """
    check_dim(dim)
    check_loss(loss)
    _check_bias(bias_m)
    a = as_anchors(anchors)
    r = _as_ranges(ranges, (len(a),))
    prior = as_prior(x0)
    if dim == 2 and not np.isfinite(z):
        raise ValueError(f"z must be finite, got {z!r}")
    use = ~np.isnan(r)
    a, r = a[use], np.maximum(r[use] - bias_m, 0.0)
    m = len(a)
    fallback = prior if prior is not None else (np.append(a[:, :2].mean(axis=0), z) if m and dim == 2
                                                 else (a.mean(axis=0) if m else np.zeros(3)))
    fb_name = "prior x0" if prior is not None else "anchor centroid"
    if m < dim + 1:
        return failed(fallback, f"only {m} usable range(s), need >= {dim + 1} for {dim}-D multilateration; "
                                f"position is the {fb_name}", m)
    ax = a[:, :dim]
    if geometry_rank(ax) < dim:
        what = "collinear" if dim == 2 else "coplanar"
        return failed(fallback, f"anchors are {what}: position not determined; position is the {fb_name}", m)
    if dim == 2:
        dz2 = (z - a[:, 2]) ** 2
        r_h = np.sqrt(np.maximum(r ** 2 - dz2, 0.0))
    else:
        dz2 = np.zeros(m)
        r_h = r

    def fun(x: FloatArray) -> FloatArray:
        return np.sqrt(np.sum((x - ax) ** 2, axis=1) + dz2) - r

    def jac(x: FloatArray) -> FloatArray:
        d = np.sqrt(np.sum((x - ax) ** 2, axis=1) + dz2)
        return (x - ax) / np.maximum(d, 1e-12)[:, None]

    starts = [_multilat_closed_form(ax, r_h)]
    if loss != "linear" and m >= dim + 2:
        # a robust loss is non-convex: NLOS ranges pull the all-range closed form away, so
        # also start from the leave-one-out closed forms and keep the lowest robust cost
        for q in range(m):
            keep = np.arange(m) != q
            if geometry_rank(ax[keep]) == dim:
                starts.append(_multilat_closed_form(ax[keep], r_h[keep]))
    if prior is not None:
        starts.append(prior[:dim])
    starts = [s for s in starts if np.all(np.isfinite(s))]
    if not starts:
        return failed(fallback, f"closed-form initialisation failed; position is the {fb_name}", m)
    x_init = min(starts, key=lambda s: robust_cost(fun(s), loss, f_scale))
    if loss == "linear":
        x, success, message = levenberg_marquardt(lambda v: (fun(v), jac(v)), x_init, max_iter=max_nfev)
    else:
        from scipy.optimize import least_squares  # lazy: ~0.5 s of import, needed only here

        res = least_squares(fun, x_init, jac=jac, method="trf", loss=loss, f_scale=f_scale,
                            max_nfev=max_nfev, **_TOL)
        x, success, message = res.x, bool(res.success), str(res.message)
    if not np.all(np.isfinite(x)):
        return failed(fallback, f"solver diverged; position is the {fb_name}", m)
    resid = fun(x)
    rms = float(np.sqrt(np.mean(resid ** 2)))
    cov, dop, good = cov_from_jacobian(jac(x), sigma_m)
    pos = np.append(x, z) if dim == 2 else x.copy()
    if not good:
        return Estimate(pos, np.diag([np.inf] * 3), float("inf"), False,
                        "ill-conditioned geometry at the solution (position poorly determined)", rms, m)
    reason = "ok" if success else f"solver stopped early: {message}"
    return Estimate(pos, embed_cov(cov, dim), dop, bool(success), reason, rms, m)


# ---------------------------------------------------------------------------
# the active network, jointly, in the relative frame
# ---------------------------------------------------------------------------


def symmetrize_ranges(ranges: ArrayLike) -> FloatArray:
    """Combine r_ij and r_ji (mean of the finite ones; NaN if both missing); diagonal NaN."""
    r = np.asarray(ranges, dtype=np.float64)
    both = np.stack([r, r.T])
    cnt = np.sum(~np.isnan(both), axis=0)
    s = np.where(cnt > 0, np.nansum(both, axis=0) / np.maximum(cnt, 1), np.nan)
    np.fill_diagonal(s, np.nan)
    return s


def _circle_candidates(c1: FloatArray, r1: float, c2: FloatArray, r2: float) -> list[FloatArray]:
    """The two (or one, tangent/non-intersecting: closest) planar intersections of two circles."""
    d_vec = c2 - c1
    d = float(np.hypot(*d_vec))
    if d < 1e-9:
        return [c1 + np.array([r1, 0.0])]
    ex = d_vec / d
    ey = np.array([-ex[1], ex[0]])
    x = (r1 ** 2 - r2 ** 2 + d ** 2) / (2 * d)
    h2 = r1 ** 2 - x ** 2
    if h2 <= 0:
        return [c1 + ex * x]
    h = np.sqrt(h2)
    return [c1 + ex * x + ey * h, c1 + ex * x - ey * h]


def solve_active_frame(node_ids: Sequence[int], ranges: ArrayLike,
                       prior: Mapping[int, ArrayLike] | None = None, *, dim: int = 2,
                       z: float | Mapping[int, float] | ArrayLike = 0.0, loss: Loss = "linear",
                       f_scale: float = 0.2, bias_m: float = 0.0, sigma_m: float = 0.15,
                       origin_id: int | None = None, axis_id: int | None = None,
                       y_sign: Mapping[int, int] | None = None, max_nfev: int = 100) -> dict[int, Estimate]:
    """Positions of all active nodes in the relative UWB frame, from the ranges among them.

    Frame: the origin node (``origin_id``, default ``node_ids[0]``, node 1 in
    the paper) is at x = y = 0, the axis node (``axis_id``, default
    ``node_ids[1]``, node 2) on the +x axis (y = 0, x > 0). With ``dim=2`` (the
    default: the paper's robots are planar) every node's height is known
    (``z``: a number, a mapping id -> z or an array, metres) and x, y are
    estimated; with ``dim=3`` x, y, z are estimated, the origin node is at
    (0, 0, 0) and the axis node at (x, 0, 0).

    Solved jointly by least squares over **all** finite ranges (r_ij and r_ji
    are averaged), started from ``prior`` (mapping id -> previous position,
    metres, in this frame) where given, and also from a sequential
    trilateration; of two solutions that fit equally well within the noise,
    the one nearer the prior wins.

    Mirror ambiguity (ranges cannot tell y from -y; in 3-D also any rotation
    about the x axis): the first applicable rule wins --

    1. ``prior`` positions of nodes off the x axis: the mirror (in 3-D: the
       rotation about x, plus mirror) that best matches them (temporal continuity);
    2. ``y_sign``: mapping id -> +1/-1, a designated node with known sign of y;
    3. convention: the first node of ``node_ids`` (after the two frame nodes)
       that is clearly off the axis gets y > 0 (the ``reason`` says so).

    A node is flagged ``ok=False`` when it has fewer than 3 finite ranges to
    other active nodes (flip ambiguity; excepted: the frame nodes, and a free
    node ranged to both frame nodes when it is the only free node with
    ranges), when the geometry does not determine it (e.g. all nodes
    collinear), or when the solve fails. The origin node is always ``ok``.
    Positions are never NaN.

    Returns a mapping node id -> :class:`Estimate`.
    """
    check_dim(dim)
    check_loss(loss)
    _check_bias(bias_m)
    ids = [int(i) for i in node_ids]
    k = len(ids)
    if len(set(ids)) != k:
        raise ValueError(f"node_ids must be distinct, got {ids}")
    if k < 2:
        raise ValueError(f"need at least the two frame nodes, got node_ids={ids}")
    R = _as_ranges(ranges, (k, k))
    o_id = ids[0] if origin_id is None else int(origin_id)
    x_id = ids[1] if axis_id is None else int(axis_id)
    if o_id not in ids or x_id not in ids or o_id == x_id:
        raise ValueError(f"origin_id {o_id} and axis_id {x_id} must be two distinct members of node_ids {ids}")
    zs = z_array(z, ids)
    priors: dict[int, FloatArray] = {}
    for nid, p in (prior or {}).items():
        if int(nid) in ids:
            priors[int(nid)] = as_prior(p, f"prior[{nid}]")  # type: ignore[assignment]
    if y_sign is not None:
        for nid, s in y_sign.items():
            if int(nid) not in ids or s not in (1, -1):
                raise ValueError(f"y_sign: expected active node id -> +1/-1, got {nid!r}: {s!r}")

    # internal order: origin, axis, others in the caller's order
    order = [o_id, x_id] + [i for i in ids if i not in (o_id, x_id)]
    perm = [ids.index(i) for i in order]
    S = symmetrize_ranges(R)[np.ix_(perm, perm)]
    S = np.where(np.isnan(S), np.nan, np.maximum(S - bias_m, 0.0))
    Z = zs[perm]
    iu, ju = np.triu_indices(k, 1)
    fin = ~np.isnan(S[iu, ju])
    pi, pj, pr = iu[fin], ju[fin], S[iu, ju][fin]
    deg = np.bincount(np.concatenate([pi, pj]), minlength=k)

    # ---- initial guess ----------------------------------------------------
    seeds: dict[int, FloatArray] = {}
    if priors:
        pri = {n: priors[nid].copy() for n, nid in enumerate(order) if nid in priors}
        if dim == 3 and 2 in pri:
            # express the priors in the solve's gauge: node index 2 in the z = 0 plane, y > 0
            ang = np.arctan2(pri[2][2], pri[2][1])
            c, s_ = np.cos(-ang), np.sin(-ang)
            Rx = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
            pri = {n: Rx @ v for n, v in pri.items()}
        seeds = pri
    P0 = _sequential_init(S, Z, dim, seeds)
    # with priors, also solve from the prior-free sequential start (the priors may be stale);
    # the two solutions are compared after the solve (temporal continuity breaks near-ties)
    starts = [P0, _sequential_init(S, Z, dim, {})] if seeds else [P0]

    # ---- least squares ---------------------------------------------------------
    # unknowns: x of the axis node; (x, y) [dim 2] or (x, y, z) [dim 3] of the others.
    # In 3-D the gauge (rotation about x) is fixed by holding node index 2 at z=0 during
    # the solve; the solution is rotated about x afterwards (rule 1) when priors exist.
    free_cols: list[tuple[int, int]] = [(1, 0)]
    for n in range(2, k):
        free_cols += [(n, 0), (n, 1)]
        if dim == 3 and n != 2:
            free_cols.append((n, 2))
    rows, cols = np.array([c[0] for c in free_cols], int), np.array([c[1] for c in free_cols], int)

    def unpack(v: FloatArray) -> FloatArray:
        P = P0.copy()
        P[rows, cols] = v
        return P

    def fun(v: FloatArray) -> FloatArray:
        P = unpack(v)
        return np.linalg.norm(P[pi] - P[pj], axis=1) - pr

    # d r_p / d P[n, ax] = +u_p[ax] if n == pi[p], -u_p[ax] if n == pj[p]: a constant sign
    # pattern times the unit vectors, so the Jacobian is one vectorised product
    sign = (pi[:, None] == rows[None, :]).astype(float) - (pj[:, None] == rows[None, :]).astype(float)

    def jac(v: FloatArray) -> FloatArray:
        P = unpack(v)
        D = P[pi] - P[pj]
        u = D / np.maximum(np.linalg.norm(D, axis=1), 1e-12)[:, None]
        return sign * u[:, cols]

    nv = len(rows)
    reasons_global = ""
    if len(pr) == 0:
        P = P0
        J = np.zeros((0, nv))
        success = False
        reasons_global = "no finite ranges among the active nodes"
    else:
        sols = []
        for start in starts:
            v0 = start[rows, cols]
            if loss == "linear":
                v, ok_, message = levenberg_marquardt(lambda q: (fun(q), jac(q)), v0, max_iter=max_nfev)
            else:
                from scipy.optimize import least_squares  # lazy: ~0.5 s of import, needed only here

                res = least_squares(fun, v0, jac=jac, method="trf", loss=loss, f_scale=f_scale,
                                    max_nfev=max_nfev, **_TOL)
                v, ok_, message = res.x, bool(res.success), str(res.message)
            if np.all(np.isfinite(v)):
                sols.append((robust_cost(fun(v), loss, f_scale), unpack(v), ok_, message))
        if not sols:
            P = P0
            success = False
            reasons_global = "solver diverged; positions are the initial guess"
        else:
            best = min(s_[0] for s_ in sols)
            # solutions whose fit is as good within the noise (cost within 2 sigma^2, i.e.
            # chi^2 within 4): prefer the one that agrees with the priors
            near = [s_ for s_ in sols if s_[0] <= best + 2.0 * sigma_m ** 2]
            if len(near) > 1:
                def prior_err(sol_: tuple) -> float:
                    T_, _ = _resolve_mirror(sol_[1], order, priors, y_sign, dim, sigma_m)
                    Q = sol_[1] @ T_.T
                    return sum(float(np.sum((Q[n] - priors[order[n]]) ** 2))
                               for n in range(k) if order[n] in priors)
                chosen = min(near, key=prior_err)
            else:
                chosen = near[0]
            _, P, success, message = chosen
            if not success:
                reasons_global = f"solver stopped early: {message}"
        J = jac(P[rows, cols])

    # ---- x > 0 for the axis node: x -> -x is range-preserving too --------------------
    if P[1, 0] < 0:
        P = P * np.array([-1.0, 1.0, 1.0])
        J = J * np.where(cols == 0, -1.0, 1.0)[None, :]
    # ---- mirror / rotation rule -------------------------------------------------------
    T, frame_note = _resolve_mirror(P, order, priors, y_sign, dim, sigma_m)
    P = P @ T.T

    # ---- per-node covariance and flags ----------------------------------------------
    resid = np.linalg.norm(P[pi] - P[pj], axis=1) - pr if len(pr) else np.zeros(0)
    JtJ = J.T @ J
    w, V = np.linalg.eigh(JtJ) if nv else (np.zeros(0), np.zeros((0, 0)))
    wmax = float(w[-1]) if len(w) else 0.0
    null = w <= max(wmax, 1e-300) * 1e-10
    weak_nodes = set()
    if np.any(null):
        for q in np.where(null)[0]:
            comp = V[:, q]
            for (n, _ax), val in zip(free_cols, comp):
                if abs(val) > 1e-3:
                    weak_nodes.add(n)
        inv = np.linalg.pinv(JtJ, rcond=1e-10)
    else:
        inv = np.linalg.inv(JtJ) if nv else np.zeros((0, 0))

    # a free node ranged only to the two frame nodes is fixed up to the frame's own mirror
    # (resolved by the rule) when it is the only free node with ranges at all
    lone_free = int(np.sum(deg[2:] > 0)) == 1
    out: dict[int, Estimate] = {}
    for n, nid in enumerate(order):
        sel = (pi == n) | (pj == n)
        m_n = int(np.sum(sel))
        rms = float(np.sqrt(np.mean(resid[sel] ** 2))) if m_n else float("inf")
        qs = [q for q, c in enumerate(free_cols) if c[0] == n]
        axes = [c[1] for c in free_cols if c[0] == n]
        cov3 = np.zeros((3, 3))
        if qs:
            block = inv[np.ix_(qs, qs)]
            cov3[np.ix_(axes, axes)] = sigma_m ** 2 * block
            cov3 = T @ cov3 @ T.T  # same mirror / rotation as the positions
            dop = float(np.sqrt(max(np.trace(block), 0.0)))
        else:
            dop = 0.0
        pos = P[n].copy()
        problems: list[str] = []
        if reasons_global:
            problems.append(reasons_global)
        if n >= 1 and m_n == 0:
            problems.append("no ranges to any other active node")
        elif n >= 2 and m_n < 3 and not (m_n == 2 and lone_free and set(pi[sel]) | set(pj[sel]) == {0, 1, n}):
            problems.append(f"only {m_n} range(s) to other active nodes: flip ambiguity")
        if n in weak_nodes:
            problems.append("geometry does not determine this node (e.g. collinear with its neighbours)")
        if not np.all(np.isfinite(pos)):
            fb = priors.get(nid)
            pos = fb.copy() if fb is not None else np.array([0.0, 0.0, Z[n] if dim == 2 else 0.0])
            problems.append("non-finite solution replaced by " + ("the prior" if fb is not None else "the origin"))
        if n == 0:
            # the origin is the origin by definition, whatever happened to the solve
            out[nid] = Estimate(pos, np.zeros((3, 3)), 0.0, True,
                                "frame origin (by definition)" + (f"; {'; '.join(problems)}" if problems else ""),
                                rms, m_n)
            continue
        if problems:
            cov_bad = np.diag([np.inf, np.inf, np.inf if dim == 3 else 0.0])
            out[nid] = Estimate(pos, cov_bad, float("inf"), False, "; ".join(problems), rms, m_n)
        else:
            note = "frame origin (by definition)" if n == 0 else ("frame +x axis node" if n == 1 else "ok")
            if n >= 2 and frame_note:
                note += f"; {frame_note}"
            out[nid] = Estimate(pos, cov3, dop, True, note, rms, m_n)
    return {nid: out[nid] for nid in ids}


def _sequential_init(S: FloatArray, Z: FloatArray, dim: int, seeds: Mapping[int, FloatArray]) -> FloatArray:
    """Initial positions (k, 3) in the solve's gauge by sequential trilateration.

    Index 0 is the origin node, index 1 the axis node. ``seeds`` (index ->
    position) are taken as given; the rest are placed one by one, the node
    with most ranges to already placed nodes first: linear multilateration
    with >= 3 non-collinear placed neighbours, else a two-circle intersection
    (the candidate that best fits further neighbours), else a guess.
    """
    k = len(S)
    P0 = np.full((k, 3), np.nan)
    P0[:, 2] = Z if dim == 2 else 0.0
    P0[0, :] = [0.0, 0.0, Z[0] if dim == 2 else 0.0]
    for n, v in seeds.items():
        if n >= 1:
            P0[n, :2] = v[:2]
            if dim == 3:
                P0[n, 2] = v[2]
    if np.isnan(P0[1, 0]):
        r12 = S[0, 1]
        if np.isnan(r12):
            cand = S[0, 2:][~np.isnan(S[0, 2:])]
            r12 = float(np.median(cand)) if len(cand) else 1.0
        P0[1, 0] = np.sqrt(max(r12 ** 2 - (Z[1] - Z[0]) ** 2, 0.0)) if dim == 2 else r12
    P0[1, 0] = abs(P0[1, 0]) if abs(P0[1, 0]) > 1e-9 else 1e-3
    P0[1, 1] = 0.0
    if dim == 3:
        P0[1, 2] = 0.0
    placed = [n for n in range(k) if not np.isnan(P0[n, 0])]
    todo = [n for n in range(k) if n not in placed]
    while todo:
        scores = [int(np.sum(~np.isnan(S[n, placed]))) for n in todo]
        n = todo[int(np.argmax(scores))]
        nb = [q for q in placed if not np.isnan(S[n, q])]
        rh = np.array([np.sqrt(max(S[n, q] ** 2 - (P0[n, 2] - P0[q, 2]) ** 2, 0.0)) for q in nb])
        pts = P0[nb, :2]
        if len(nb) >= 3 and geometry_rank(pts) == 2:
            xy = _multilat_closed_form(pts, rh)
        elif len(nb) >= 2:
            cands = _circle_candidates(pts[0], rh[0], pts[1], rh[1])
            cost = [float(np.sum((np.hypot(*(c - pts).T) - rh) ** 2)) for c in cands]
            xy = cands[int(np.argmin(cost))]
        elif len(nb) == 1:
            xy = pts[0] + np.array([0.0, max(rh[0], 1e-3)])
        else:
            xy = np.array([0.0, 1.0])
        P0[n, :2] = xy
        placed.append(n)
        todo.remove(n)
    if dim == 3:
        # gauge: node index 2 in the z = 0 plane; nudge the others off it so z can move
        if k > 2:
            P0[2, 2] = 0.0
        P0[3:, 2] += 1e-3
    return P0


def _resolve_mirror(P: FloatArray, order: list[int], priors: Mapping[int, FloatArray],
                    y_sign: Mapping[int, int] | None, dim: int, sigma_m: float) -> tuple[FloatArray, str]:
    """The documented mirror rule: a 3x3 transform T (positions p -> T p) and a note on how it was decided."""
    k = len(order)
    eye = np.eye(3)
    if k < 3:
        return eye, ""
    mirror = np.diag([1.0, -1.0, 1.0]) if dim == 2 else np.diag([1.0, -1.0, -1.0])
    have = [n for n in range(2, k) if order[n] in priors]
    if dim == 3 and have:
        # best rotation about x (+ optional mirror) onto the priors, in the y-z plane
        A = P[have][:, 1:]
        B = np.array([priors[order[n]][1:] for n in have])
        best = None
        for refl in (1.0, -1.0):
            Am = A * np.array([1.0, refl])
            Hm = Am.T @ B
            ang = np.arctan2(Hm[0, 1] - Hm[1, 0], Hm[0, 0] + Hm[1, 1])
            c, s = np.cos(ang), np.sin(ang)
            Rm = np.array([[c, -s], [s, c]])
            err = float(np.sum((Am @ Rm.T - B) ** 2))
            if best is None or err < best[0]:
                best = (err, refl, Rm)
        assert best is not None
        T = np.eye(3)
        T[1:, 1:] = best[2] @ np.diag([1.0, best[1]])
        return T, "rotation about x / mirror chosen to match the prior"
    if dim == 3:
        # no prior: node index 2 (held at z = 0 by the gauge) gets y > 0 (a rotation by pi
        # about x), then the first node clearly off that plane gets z > 0 (a mirror z -> -z)
        T = np.diag([1.0, -1.0, -1.0]) if P[2, 1] < 0 else np.eye(3)
        Q = P @ T.T
        thr = max(3.0 * sigma_m, 1e-6)
        offz = [n for n in range(3, k) if abs(Q[n, 2]) > thr]
        if offz and Q[offz[0], 2] < 0:
            T = np.diag([1.0, 1.0, -1.0]) @ T
        return T, (f"frame by convention: node {order[2]} in the z = 0 plane with y > 0"
                   + (f", node {order[offz[0]]} has z > 0" if offz else ""))
    off = [n for n in have if abs(priors[order[n]][1]) > 1e-6]
    if off:
        e_keep = sum(float(np.sum((P[n] - priors[order[n]]) ** 2)) for n in off)
        e_flip = sum(float(np.sum((mirror @ P[n] - priors[order[n]]) ** 2)) for n in off)
        return (mirror if e_flip < e_keep else eye), "mirror chosen to match the prior"
    if y_sign:
        for n in range(2, k):
            s = y_sign.get(order[n])
            if s is not None and abs(P[n, 1]) > 1e-9:
                return (mirror if np.sign(P[n, 1]) != s else eye), f"mirror fixed by y_sign of node {order[n]}"
    thr = max(3.0 * sigma_m, 1e-6)
    cand = [n for n in range(2, k) if abs(P[n, 1]) > thr] or [n for n in range(2, k) if abs(P[n, 1]) > 1e-9]
    if cand:
        n = cand[0]
        return (mirror if P[n, 1] < 0 else eye), f"mirror by convention: node {order[n]} has y > 0"
    return eye, "mirror undetermined (all nodes on the x axis)"
