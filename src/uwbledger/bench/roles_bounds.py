"""Certificates for the role allocation: lower bounds on the ``tiers-triangles`` optimum and its exact enumeration.

Used by ``uwbledger bench roles`` (the proven gap of the heuristic, the exact
optimum at n = 50 and 100; docs/roles.md) and by the tests of the solvers;
the library's allocation (:func:`uwbledger.roles.allocate`) does not need them.

* :func:`triangles_lower_bounds` / :func:`triangles_global_lower_bound`: admissible
  bounds from independent and coupled triangle groups and the spread bound;
* :func:`spread_lower_bound` / :func:`spread_bound_at`: the Lagrangian spread bound;
* :func:`triangles_exact_enumeration`: the exact optimum over packed (colex-ranked)
  1- to 4-node tables (up to :data:`ENUM_MAX_FREE` free nodes).
"""

from __future__ import annotations

import math
from itertools import combinations
from math import comb
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from uwbledger.roles.bnb import FloatArray
from uwbledger.roles.costs import batch_cost
from uwbledger.roles.heuristic import tie_tol

#: s-intervals of the spread bound (the free actives' scatter, 0 .. its largest possible value)
SPREAD_S_INTERVALS = 64
#: relative safety margin subtracted from the spread bound for floating-point rounding
#: (the sums have ~1e4 terms, relative rounding error ~1e-12)
SPREAD_FP_MARGIN = 1e-9


def _minimise_over_cells(cell_lb: Callable[[FloatArray, float], FloatArray],
                         point_value: Callable[[FloatArray], FloatArray],
                         lo: FloatArray, hi: FloatArray, rounds: int, rel_tol: float, max_cells: int,
                         n_probe: int = 4, floor: float = 0.0) -> float:
    """Proven lower bound on ``min_{mu in box} Phi(mu)`` by deterministic cell refinement.

    ``cell_lb(centres, half)`` (centres (C, 2), square cells of half-side ``half``) must return,
    per cell, a number <= Phi(mu) for every mu in that cell; ``point_value(points)`` must return
    Phi at the points (or upper bounds of it). Start: 8 x 8 square cells covering the box
    [lo, hi]; each round evaluates the cells' bounds and Phi at the ``n_probe`` cells with the
    smallest bound; cells whose bound exceeds the smallest Phi value found cannot hold the
    minimiser and are dropped, the others split in four. The minimiser always lies in a kept
    cell, so every round's smallest cell bound is a proven bound; the largest of them is
    returned. It stops early once Phi <= ``floor`` somewhere (the caller clips its bound at
    ``floor``: costs are >= 0, so a bound below 0 says nothing). Deterministic (fixed grid and number of rounds; no randomness, no clock).
    """
    side = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-9))
    g = 8
    xs = lo[0] + (np.arange(g) + 0.5) * side / g
    ys = lo[1] + (np.arange(g) + 0.5) * side / g
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    half = side / g / 2.0
    lb, ub = -math.inf, math.inf
    for _ in range(rounds):
        clb = cell_lb(centres, half)
        lb = max(lb, float(clb.min()))
        probe = centres[np.argsort(clb, kind="stable")[:n_probe]]
        ub = min(ub, float(point_value(probe).min()))
        if ub - lb <= rel_tol * abs(ub) or ub <= floor:
            break
        keep = centres[clb <= ub]
        if 4 * len(keep) > max_cells:
            break
        half /= 2.0
        offs = np.array([[-half, -half], [-half, half], [half, -half], [half, half]])
        centres = (keep[:, None, :] + offs[None, :, :]).reshape(-1, 2)
    return lb


def _min_trimmed_weber_lb(pts: FloatArray, m: int, lo: FloatArray, hi: FloatArray,
                          rounds: int = 12, rel_tol: float = 5e-3, max_cells: int = 4096) -> float:
    """Proven lower bound on ``min_{c in box} S(c)``, S(c) = sum of the m smallest |p - c| over pts.

    S is m-Lipschitz, so on a square cell with centre b and half-diagonal rho, S >= S(b) - m rho;
    minimised by :func:`_minimise_over_cells`.
    """
    def f(c: FloatArray) -> FloatArray:
        d = np.sqrt(((c[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1))
        if m < pts.shape[0]:
            d = np.partition(d, m - 1, axis=1)[:, :m]
        return d.sum(axis=1)

    lb = _minimise_over_cells(lambda c, h: f(c) - m * h * math.sqrt(2.0), f, lo, hi, rounds, rel_tol, max_cells)
    return max(lb, 0.0)


def _triangle_groups(p2: FloatArray, aa: tuple[int, ...], kf: int) -> list[tuple[int, FloatArray, int]]:
    """Triangles of an active set grouped by their subset F of always-active nodes (|F| <= 3).

    Returns ``(count, sum of the positions in F, |F|)`` per group; a group has
    C(kf, 3 - |F|) triangles (kf free active nodes).
    """
    groups = []
    for j in range(0, min(len(aa), 3) + 1):
        count = comb(kf, 3 - j)
        if count == 0:
            continue
        for F in combinations(aa, j):
            base = p2[list(F)].sum(axis=0) if F else np.zeros(2)
            groups.append((count, base, j))
    return groups


def _bound_input(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> tuple[FloatArray, tuple[int, ...]]:
    """Checked (n, 2) float positions and sorted always-active indices for the lower bounds.

    Raises ValueError naming the problem: shape, non-finite position (by node index), k outside
    [len(always_active), n] or [1, n], always-active index out of range or repeated.
    """
    pos = np.asarray(p2, dtype=float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or pos.shape[0] < 1:
        raise ValueError(f"positions must be an (n, 2) or (n, 3) array, got shape {pos.shape}")
    bad = np.flatnonzero(~np.isfinite(pos).all(axis=1))
    if len(bad):
        raise ValueError(f"position of node {int(bad[0])} is not finite: {pos[bad[0]].tolist()}")
    n = pos.shape[0]
    aa = tuple(sorted(int(i) for i in always_active))
    if len(set(aa)) != len(aa):
        raise ValueError(f"always_active has repeated indices: {always_active}")
    if aa and (aa[0] < 0 or aa[-1] >= n):
        raise ValueError(f"always_active index out of range 0..{n - 1}: {always_active}")
    if not (max(1, len(aa)) <= k <= n):
        raise ValueError(f"k = {k} must satisfy max(1, len(always_active)) <= k <= n = {n}")
    return pos[:, :2], aa


def triangles_lower_bounds(p2: FloatArray, k: int, always_active: tuple[int, ...],
                           spread_intervals: int = SPREAD_S_INTERVALS) -> dict[str, float]:
    """Three proven lower bounds (metres) on the tiers-triangles optimum, by name.

    ``"independent"`` (:func:`_independent_groups_lb`), ``"coupled"`` (:func:`_coupled_groups_lb`),
    ``"spread"`` (:func:`spread_lower_bound`, the tight one at large n). All 0 when k < 3 or
    k = n (every set costs 0).
    """
    p2, aa = _bound_input(p2, k, always_active)
    n = p2.shape[0]
    m = n - k
    if k < 3 or m == 0:
        return {"independent": 0.0, "coupled": 0.0, "spread": 0.0}
    cand = p2[[i for i in range(n) if i not in set(aa)]]
    blo, bhi = cand.min(axis=0), cand.max(axis=0)
    kf = k - len(aa)
    return {"independent": _independent_groups_lb(p2, cand, m, aa, kf, blo, bhi),
            "coupled": _coupled_groups_lb(p2, cand, m, aa, kf, blo, bhi),
            "spread": spread_lower_bound(p2, k, aa, n_s=spread_intervals)}


def triangles_global_lower_bound(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> float:
    """A proven lower bound on the tiers-triangles optimum (metres), at any n: the largest of
    :func:`triangles_lower_bounds`."""
    return max(triangles_lower_bounds(p2, k, always_active).values())


def _independent_groups_lb(p2: FloatArray, cand: FloatArray, m: int, aa: tuple[int, ...], kf: int,
                           blo: FloatArray, bhi: FloatArray) -> float:
    """Each triangle T contributes ``S(c_T)``, the sum of distances from its centroid to the
    passive nodes, at least the sum of the m = n - k smallest distances from c_T to the nodes
    that may be passive (all but the always-active ones). A group F has C(kf, 3 - |F|)
    triangles whose centroid lies in ``(sum_F p + (3 - |F|) box) / 3`` (box: bounding box of the
    free nodes); the bound is the sum over groups of count x (min of that sum over the region).
    """
    total = 0.0
    for count, base, j in _triangle_groups(p2, aa, kf):
        lo = (base + (3 - j) * blo) / 3.0
        hi = (base + (3 - j) * bhi) / 3.0
        total += count * _min_trimmed_weber_lb(cand, m, lo, hi)
    return total


def _coupled_groups_lb(p2: FloatArray, cand: FloatArray, m: int, aa: tuple[int, ...], kf: int,
                       blo: FloatArray, bhi: FloatArray, rounds: int = 12, rel_tol: float = 2e-3,
                       max_cells: int = 4096) -> float:
    """Groups coupled through the centroid mu of the free active nodes.

    The triangles of group F (always-active subset F plus 3 - |F| free active nodes) have
    mean centroid (sum_F p + (3 - |F|) mu) / 3, so by convexity (Jensen) each passive node
    is at least count_F times its distance to that point away from the group in total.
    Hence cost >= min_mu sum_F count_F S((sum_F p + (3 - |F|) mu) / 3), S the trimmed sum of
    :func:`_min_trimmed_weber_lb`; it is Lipschitz in mu, minimised by cell refinement.
    """
    groups = _triangle_groups(p2, aa, kf)
    if not groups:
        return 0.0
    w = np.asarray([g[0] for g in groups], dtype=float)
    base = np.asarray([g[1] for g in groups])
    free_w = np.asarray([3 - g[2] for g in groups], dtype=float)
    lip = float((w * m * free_w / 3.0).sum())

    def f(mu: FloatArray) -> FloatArray:  # mu: (C, 2) -> (C,)
        pts = (base[None, :, :] + free_w[None, :, None] * mu[:, None, :]) / 3.0  # (C, G, 2)
        d = np.sqrt(((pts[:, :, None, :] - cand[None, None, :, :]) ** 2).sum(axis=-1))  # (C, G, N)
        if m < cand.shape[0]:
            d = np.partition(d, m - 1, axis=-1)[..., :m]
        return (d.sum(axis=-1) * w[None, :]).sum(axis=1)

    lb = _minimise_over_cells(lambda c, h: f(c) - lip * h * math.sqrt(2.0), f, blo, bhi, rounds, rel_tol,
                              max_cells)
    return max(lb, 0.0)




class _SpreadBound:
    """The spread bound Phi(mu) of :func:`spread_lower_bound`, vectorised over cells of mu.

    Notation: V = the nodes that may be passive (all but ``aa``), F'(c) = sum_{p in V} |c - p|
    (the Weber function of V, convex); S the active set, its free part X = S - aa with kf nodes,
    mean mu, y_i = x_i - mu, scatter s^2 = sum_i |y_i|^2. For a triangle T of group F (its
    always-active subset, |F| = j, jf = 3 - j free nodes), c_T its centroid,
    m_F = (sum_F p + jf mu) / 3 the group's mean centroid, d_T = c_T - m_F. The cost is

        C(S) = sum_T F'(c_T) - sum_T sum_{q in X} |c_T - q|                      (1)

    (the passive nodes are V minus X). Facts used (each checked by a test):

    (a) sum_{T in F} d_T = 0 and sum_{T in F} d_T d_T^T = Q_F Y with Y = sum_i y_i y_i^T,
        Q_F = C(kf - 2, jf - 1) / 9 (so sum |d_T|^2 = Q_F s^2); |d_T| <= c_F s with
        c_F = sqrt(jf (kf - jf) / kf) / 3 (the largest norm of a sum of jf of kf zero-mean vectors).
    (b) for r = |v| > 0, u = v / r, any d: |v + d| >= r + u.d + d^T (I - u u^T) d / (2 (r + |d|))
        (|v + d| - r - u.d = b^2 / (|v + d| + r + u.d) with b the part of d normal to u, and the
        denominator is <= 2 |v + d| <= 2 (r + |d|)). Summed over p in V at m_F and over T, the
        linear terms cancel by (a): sum_T F'(c_T) >= sum_F count_F F'(m_F) + tr(Y sum_F Q_F M_F) >=
        ... + s^2 lambda_min(sum_F Q_F M_F), M_F = sum_p (I - u_p u_p^T) / (2 (r_p + c_F s)).
    (c) for w != 0, any e: |w + e| <= |w| + u.e + |e|^2 / (2 |w|) (squaring), and
        |w + e| <= |w| + |e|. With w = m_F - mu, e = d_T - y_q, summed over T in F and q in X the
        linear terms cancel again and sum |e|^2 = (kf Q_F + count_F) s^2, so the subtraction in
        (1) is at most sum_F count_F kf |w_F| + min(A_F s, B_F s^2) per group, with
        A_F = sqrt(kf count_F (kf Q_F + count_F)) (Cauchy-Schwarz), B_F = (kf Q_F + count_F) / (2 |w_F|).

    (d) per group, instead: expand only over the passive nodes P = V - X (Jensen and (b) over
        P): sum_{T in F} sum_{p in P} |c_T - p| >= count_F sum_{p in P} |m_F - p| + tr(Y Q_F M_F^P),
        with sum_{q in X} |m_F - q| = sum_q |w_F - y_q| <= kf |w_F| + min(sqrt(kf) s, s^2 / (2 |w_F|))
        (as (c), sum_q y_q = 0), and M_F^P >= M_F - kappa_F I, kappa_F the kf largest weights of
        M_F (Weyl). So a group may charge A'_F s + Q_F kappa_F s^2 or (B'_F + Q_F kappa_F) s^2,
        A'_F = count_F sqrt(kf), B'_F = count_F / (2 |w_F|), instead of (c)'s loss.

    Hence C(S) >= Phi(mu) = base(mu) + min_s [s^2 lambda(mu, s) - sum_F loss_F(s)],
    base(mu) = sum_F count_F (F'(m_F) - kf |w_F|), loss_F the smallest of the four forms of (c)
    and (d), s from 0 to its largest possible value (sqrt of the kf largest |p - mu|^2). On an
    interval [s0, s1] the bracket is at least s0^2 lambda(mu, s1) - loss(s1) (lambda falls and
    the losses grow with s), see :func:`_min_spread_term`; the s grid is the same for every mu.

    Over a square cell of mu (centre b, half-side h, half-diagonal rho), m_F moves by at most
    delta_F = jf rho / 3 and w_F by j rho / 3: F' >= its value at m_F(b) plus a subgradient step
    (convexity; the steps of all groups combine into one linear function of mu - b), and
    -|w_F(mu)| is concave, so the lower bound of base (linear + concave) is smallest at a corner
    of the cell; r_p is within delta_F of its value at the centre; the direction u_p turns by an angle
    with sine <= delta_F / r_p, which moves I - u u^T by at most that in norm (Weyl), and nodes
    with r_p <= delta_F are dropped from M_F (their terms are >= 0).
    """

    def __init__(self, p2: FloatArray, k: int, aa: tuple[int, ...], n_s: int = SPREAD_S_INTERVALS):
        n = p2.shape[0]
        self.V = p2[[i for i in range(n) if i not in set(aa)]]
        self.kf = kf = k - len(aa)
        groups = _triangle_groups(p2, aa, kf)
        self.N = np.asarray([g[0] for g in groups], dtype=float)
        self.base = np.asarray([g[1] for g in groups], dtype=float).reshape(-1, 2)
        self.j = np.asarray([g[2] for g in groups], dtype=float)
        self.jf = 3.0 - self.j
        if kf >= 2:
            self.Q = np.asarray([comb(kf - 2, int(jf) - 1) / 9.0 if jf >= 1 else 0.0 for jf in self.jf])
            self.cg = np.sqrt(self.jf * (kf - self.jf) / kf) / 3.0
        else:  # one free active node (or none): its scatter is 0
            self.Q = np.zeros(len(groups))
            self.cg = np.zeros(len(groups))
        self.E = kf * self.Q + self.N
        # one s grid for every mu (cells and points alike): s^2 = sum |x_i - mu|^2 <= kf diam^2,
        # diam the diagonal of the candidates' bounding box (which holds mu and every x_i)
        ext = self.V.max(axis=0) - self.V.min(axis=0) if len(self.V) else np.zeros(2)
        smax = math.sqrt(kf) * max(float(np.hypot(ext[0], ext[1])), 1e-9)
        self.s_grid = smax * np.arange(n_s + 1) / n_s
        self.n_s = n_s

    def __call__(self, b: FloatArray, half: float) -> FloatArray:
        """Lower bound of Phi over each square cell (centres ``b`` (C, 2), half-side ``half``);
        ``half = 0`` gives Phi at the points."""
        nv = self.V.shape[0]
        per_cell = max(1, len(self.N)) * self.n_s * nv
        chunk = max(1, 2_000_000 // per_cell)
        return np.concatenate([self._eval(b[i:i + chunk], half) for i in range(0, len(b), chunk)])

    def _eval(self, b: FloatArray, half: float) -> FloatArray:
        V, kf, N, j, jf, Q = self.V, self.kf, self.N, self.j, self.jf, self.Q
        rho = half * math.sqrt(2.0)
        z = (self.base[None, :, :] + jf[None, :, None] * b[:, None, :]) / 3.0  # m_F at the centre (C, G, 2)
        D = z[:, :, None, :] - V[None, None, :, :]  # (C, G, nv, 2)
        r = np.sqrt((D * D).sum(axis=-1))
        nz = r > 1e-12
        rs = np.where(nz, r, 1.0)
        u = np.where(nz[..., None], D / rs[..., None], 0.0)  # a subgradient of |. - p| (0 at p)
        grad = (u.sum(axis=2) * (N * jf / 3.0)[None, :, None]).sum(axis=1)  # d base / d mu part, (C, 2)
        w = (self.base[None, :, :] - j[None, :, None] * b[:, None, :]) / 3.0  # w_F = m_F - mu at b
        wn = np.sqrt((w * w).sum(axis=-1))  # (C, G)
        eps = j * rho / 3.0
        delta = jf * rho / 3.0
        # base over the cell >= (value at b) + grad.(mu - b) - sum_F count_F kf |w_F(mu)|: a linear
        # plus a concave function of mu, so its minimum over the square cell is at a corner
        corners = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]]) * half  # (4, 2)
        wc = w[:, None, :, :] - (j[None, None, :, None] / 3.0) * corners[None, :, None, :]  # (C, 4, G, 2)
        sub_c = (N * kf * np.sqrt((wc * wc).sum(axis=-1))).sum(axis=-1)  # (C, 4)
        base_lb = (N * r.sum(axis=-1)).sum(axis=1) + (grad @ corners.T - sub_c).min(axis=1)
        if kf < 2:
            return base_lb
        s = np.broadcast_to(self.s_grid[None, :], (len(b), self.n_s + 1))
        # largest possible scatter of kf candidate nodes about any mu of the cell: intervals
        # starting beyond it are left out (a cell keeps every interval its points keep)
        dv = np.sqrt(((b[:, None, :] - V[None, :, :]) ** 2).sum(axis=-1)) + rho  # (C, nv)
        if kf < dv.shape[1]:
            dv = -np.partition(-dv, kf - 1, axis=1)[:, :kf]
        smax = np.sqrt((dv * dv).sum(axis=1))
        reach = s[:, :-1] <= smax[:, None]  # (C, L); interval 0 (s from 0) always
        t = self.cg[None, :, None] * s[:, None, 1:]  # (C, G, L): bound on |d_T| in each s-interval
        valid = r > np.maximum(delta, 1e-12)[None, :, None]  # (nodes at m_F: no curvature term)
        r_w = np.where(valid, r, 1.0)  # dropped nodes get weight 0 below; keeps the division finite
        wgt = np.where(valid[:, :, None, :],
                       0.5 / (r_w[:, :, None, :] + delta[None, :, None, None] + t[..., None]), 0.0)  # (C,G,L,nv)
        ux, uy = u[..., 0], u[..., 1]
        P = np.stack([1.0 - ux * ux, -ux * uy, 1.0 - uy * uy], axis=-1)  # I - u u^T entries (C,G,nv,3)
        M = np.einsum("cglp,cgpk->cglk", wgt, P)
        sin_b = np.where(valid, np.minimum(1.0, delta[None, :, None] / rs), 0.0)
        corr = np.einsum("cglp,cgp->cgl", wgt, sin_b)
        Mq = (Q[None, :, None, None] * M).sum(axis=1)  # (C, L, 3)
        cq = (Q[None, :, None] * corr).sum(axis=1)
        a, bxy, c = Mq[..., 0], Mq[..., 1], Mq[..., 2]
        lam = np.maximum(0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + bxy * bxy) - cq, 0.0)  # (C, L)
        # passive-only route (d): dropping the kf nodes of X from M_F lowers lambda by at most the
        # kf largest weights of the group (Weyl, |I - u u^T| = 1)
        # computed with the largest weight any mu of the cell can give, 1 / (2 (max(r_p - delta, 0) + t)),
        # so that a cell's bound is never above Phi at a point of the cell (what the pruning of
        # _minimise_over_cells needs); these weights fall with r_p: take the kf nearest nodes
        r_near = np.maximum(r - delta[None, :, None], 0.0)
        if kf < r_near.shape[-1]:
            r_near = np.partition(r_near, kf - 1, axis=-1)[..., :kf]  # (C, G, kf)
        den = r_near[:, :, None, :] + t[..., None]
        kappa = np.where(den > 0, 0.5 / np.where(den > 0, den, 1.0), np.inf).sum(axis=-1)  # (C, G, L)
        # groups with Q_F = 0 (their triangles' centroids do not depend on the spread) charge nothing
        qkappa = np.where(Q[None, :, None] > 0, kappa * np.where(Q > 0, Q, 1.0)[None, :, None], 0.0)
        wlo = np.maximum(wn - eps[None, :], 0.0)  # (C, G): |w_F| over the cell is at least this
        return base_lb + _min_spread_term(lam, qkappa, s, wlo, self.N, self.E, kf, reach)


def _min_spread_term(lam: FloatArray, qkappa: FloatArray, s: FloatArray, wlo: FloatArray, N: FloatArray,
                     E: FloatArray, kf: int, reach: NDArray[np.bool_] | None = None, n_sub: int = 8) -> FloatArray:
    """Lower bound on ``min over s in [0, s_L]`` of the spread term, per row (cell).

    ``h(s) = lam_i s^2 - sum_F loss_F(s)`` on coarse interval i (``s`` (C, L + 1) its ends,
    ``lam`` (C, L) the curvature valid there), where each group's loss is the smallest of its
    four proven forms: (c) with Cauchy-Schwarz ``A_F s`` or the quadratic ``B_F s^2``, and (d)
    ``A'_F s + Q_F kappa_F s^2`` or ``(B'_F + Q_F kappa_F) s^2`` (``qkappa`` (C, G, L) = Q_F kappa_F;
    B and B' are infinite where |w_F| may be 0, ``wlo`` (C, G) is a lower bound on |w_F|).
    Every loss form grows with s and the gain lam_i s^2 too, so on a sub-interval [a, b] h is at
    least lam_i a^2 - sum_F loss_F(b); each coarse interval is split in ``n_sub`` sub-intervals.
    Intervals with ``reach`` False (C, L) are beyond the largest possible s and left out.
    """
    C, L = lam.shape
    A = np.sqrt(kf * N * E)  # (G,)
    A2 = N * math.sqrt(kf)
    pos = wlo > 1e-12
    wsafe = np.where(pos, wlo, 1.0)
    B = np.where(pos, E[None, :] / (2.0 * wsafe), np.inf)  # (C, G)
    B2 = np.where(pos, N[None, :] / (2.0 * wsafe), np.inf)
    frac = np.arange(n_sub + 1) / n_sub
    sub = s[:, :-1, None] + (s[:, 1:, None] - s[:, :-1, None]) * frac[None, None, :]  # (C, L, n_sub + 1)
    a, b = sub[..., :-1], sub[..., 1:]  # (C, L, R)
    bb = b[..., None]  # (C, L, R, 1) against groups
    with np.errstate(invalid="ignore"):
        quad = np.where(pos[:, None, None, :], B[:, None, None, :] * bb * bb, np.inf)
        quad2 = np.where(pos[:, None, None, :], B2[:, None, None, :] * bb * bb, np.inf)
    qk = np.transpose(qkappa, (0, 2, 1))[:, :, None, :] * bb * bb  # (C, L, R, G)
    loss = np.minimum(np.minimum(A[None, None, None, :] * bb, quad),
                      np.minimum(A2[None, None, None, :] * bb + qk, quad2 + qk)).sum(axis=-1)
    h = (lam[:, :, None] * a * a - loss).min(axis=2)  # (C, L)
    if reach is not None:
        h = np.where(reach, h, np.inf)
    return h.min(axis=1)


def spread_bound_at(p2: FloatArray, k: int, always_active: tuple[int, ...], mu: FloatArray) -> FloatArray:
    """Phi(mu) of :class:`_SpreadBound` at the points ``mu`` (P, 2): for every active set whose free
    (not always-active) nodes have mean mu, its tiers-triangles cost (metres) is >= Phi(mu)."""
    p2, aa = _bound_input(p2, k, always_active)
    if k < 3:
        raise ValueError(f"the spread bound needs k >= 3 (triangles), got k = {k}")
    return _SpreadBound(p2, k, aa)(np.atleast_2d(np.asarray(mu, dtype=float)), 0.0)


def spread_lower_bound(p2: FloatArray, k: int, always_active: tuple[int, ...], rounds: int = 16,
                       rel_tol: float = 2e-4, max_cells: int = 8192, n_s: int = SPREAD_S_INTERVALS) -> float:
    """Proven lower bound (metres) on the tiers-triangles optimum from the spread of the free actives.

    ``min_mu Phi(mu)`` (see :class:`_SpreadBound`) over the bounding box of the candidate
    nodes (the mean of the free actives lies in it), by :func:`_minimise_over_cells`; minus a
    relative margin of :data:`SPREAD_FP_MARGIN` for rounding. ``n_s`` s-intervals (more: a
    slightly higher bound, proportionally slower). Unlike the trimmed-sum bounds it
    removes from the passive set the active nodes themselves (which lie near the centroids in a
    good set) instead of the farthest ones, and charges the spread of the active nodes through
    the curvature of the Weber function; it is tight at large n (swarm layouts: 0.8 % at n = 200).
    """
    p2, aa = _bound_input(p2, k, always_active)
    n = p2.shape[0]
    if k < 3 or n - k == 0 or k - len(aa) < 1:
        return 0.0
    bound = _SpreadBound(p2, k, aa, n_s=n_s)
    lo, hi = bound.V.min(axis=0), bound.V.max(axis=0)
    lb = _minimise_over_cells(bound, lambda c: bound(c, 0.0), lo, hi, rounds, rel_tol, max_cells)
    if math.isnan(lb):  # a bug, never a bound: say so instead of publishing it
        raise FloatingPointError(f"spread bound is NaN (n = {n}, k = {k}, always_active = {aa})")
    return max(lb - SPREAD_FP_MARGIN * abs(lb), 0.0)


# ----------------------------------------------------------------------------------------------
# Exact tiers-triangles optimum by enumeration over 1- to 4-node terms (a proof tool for the benchmark)

#: the largest number of candidate sets :func:`triangles_exact_enumeration` enumerates
ENUM_MAX_SETS = 20_000_000
#: the most free nodes it accepts (its tables have C(nf, 4) entries: 3.6e6 for nf = 98, 29 MB)
ENUM_MAX_FREE = 128


def _colex(r: int, m: int) -> NDArray[np.intp]:
    """All r-subsets of range(m) in colex order (by largest element, then recursively), (C(m, r), r).

    In this order the subsets of range(m') for any m' <= m come first, so one table serves
    every prefix.
    """
    if r == 0:
        return np.zeros((1, 0), dtype=np.intp)
    sub = _colex(r - 1, m - 1) if m >= 1 else np.zeros((0, r - 1), dtype=np.intp)
    parts = [np.hstack([sub[:comb(e, r - 1)], np.full((comb(e, r - 1), 1), e, dtype=np.intp)])
             for e in range(r - 1, m)]
    return np.vstack(parts) if parts else np.zeros((0, r), dtype=np.intp)


def triangles_exact_enumeration(p2: FloatArray, k: int, always_active: tuple[int, ...],
                                max_sets: int = ENUM_MAX_SETS) -> tuple[tuple[int, ...], float]:
    """Exact tiers-triangles optimum (active set, cost in metres) by enumerating every admissible set.

    Not an :func:`allocate` solver (seconds to minutes); the benchmark uses it to prove the
    optimum where the exhaustive solver's tables would not fit. With X the free active nodes,
    V the nodes that may be passive, D_T = sum_{p in V - T} |c_T - p| and, for a 4-node set Z,
    W_Z = sum_{q in Z, q free} |q - centroid(Z - q)|, the cost is exactly

        C(S) = sum_{T subset S, |T| = 3} D_T - sum_{Z subset S, |Z| = 4} W_Z

    (the passive nodes are V - X: each (triangle T, active free q not in T) pair is one 4-node
    set Z = T + q with q designated). Grouping by the free part J of each subset gives tables
    H_j[J] (j = 1..4) over free nodes, so a set costs H_0 + sum_j sum_{J subset X} H_j[J]:
    C(k_f, 1..4) table look-ups instead of C(k, 3) (n - k) distances (tables packed by the
    colex rank of J). Every set is evaluated (in chunks); the best is re-evaluated by :func:`batch_cost` and ties (within
    :func:`tie_tol` of the minimum, which covers the different summation order) go to the
    lexicographically smallest set, as in every solver. Raises ValueError when the enumeration
    is larger than ``max_sets`` or there are more than :data:`ENUM_MAX_FREE` free nodes.
    """
    p2, aa = _bound_input(p2, k, always_active)
    n = p2.shape[0]
    free = np.asarray([i for i in range(n) if i not in set(aa)], dtype=np.intp)
    nf, kf = len(free), k - len(aa)
    total = comb(nf, kf)
    if total > max_sets:
        raise ValueError(f"enumeration of C({nf}, {kf}) = {total} sets exceeds max_sets = {max_sets}")
    if nf > ENUM_MAX_FREE:
        raise ValueError(f"{nf} free nodes: more than ENUM_MAX_FREE = {ENUM_MAX_FREE} (4-node table too large)")
    if kf == 0 or k < 3 or n == k:
        act = tuple(aa) if kf == 0 else tuple(sorted(aa + tuple(int(i) for i in free[:kf])))
        return act, float(batch_cost(p2, np.asarray([act], dtype=np.intp), "tiers-triangles")[0])
    P = p2[free]  # free nodes in table order
    A = p2[list(aa)] if aa else np.zeros((0, 2))

    def dsum(cent: FloatArray, excl: NDArray[np.intp]) -> FloatArray:
        """sum over free p not in excl (rows of table indices) of |cent - p|, cent (R, 2)."""
        d = np.sqrt(((cent[:, None, :] - P[None, :, :]) ** 2).sum(axis=-1))  # (R, nf)
        if excl.shape[1]:
            np.put_along_axis(d, excl, 0.0, axis=1)
        return d.sum(axis=1)

    def wsum(pts_free: FloatArray, base_sum: FloatArray, m_total: int) -> FloatArray:
        """W for 4-node sets: free members pts_free (R, j, 2), the other members' position sum
        base_sum (2,), m_total = 4: sum over free q of |q - (sum of the other three) / 3|."""
        tot = pts_free.sum(axis=1) + base_sum  # (R, 2)
        others = (tot[:, None, :] - pts_free) / 3.0
        return np.sqrt(((pts_free - others) ** 2).sum(axis=-1)).sum(axis=1)

    # packed tables: H[j][rank of J] with J a sorted j-subset of the free nodes and its colex rank
    # sum_i C(J_i, i + 1) (the row of J in _colex(j, nf))
    H: list[FloatArray] = [np.zeros(1)]
    blk = 1 << 15
    for j in range(1, min(4, kf) + 1):
        Jall = _colex(j, nf)
        val = np.zeros(len(Jall))
        for lo in range(0, len(Jall), blk):
            J = Jall[lo:lo + blk]
            for F in combinations(range(len(aa)), 3 - j) if j <= 3 else ():
                fsum = A[list(F)].sum(axis=0) if F else np.zeros(2)
                val[lo:lo + blk] += dsum((P[J].sum(axis=1) + fsum) / 3.0, J)
            if 4 - j <= len(aa):
                for F in combinations(range(len(aa)), 4 - j):
                    fsum = A[list(F)].sum(axis=0) if F else np.zeros(2)
                    val[lo:lo + blk] -= wsum(P[J], fsum, 4)
        H.append(val)
    h0 = 0.0
    for F in combinations(range(len(aa)), 3):
        c = A[list(F)].sum(axis=0)[None, :] / 3.0
        h0 += float(dsum(c, np.zeros((1, 0), dtype=np.intp))[0])
    binom = [np.asarray([comb(x, i + 1) for x in range(nf)], dtype=np.int64) for i in range(4)]
    # sets = a prefix of kf - rest free nodes (lexicographic) + a suffix of rest nodes above its
    # last one; the suffixes come from one colex table (those of range(m) are its first C(m, rest) rows)
    rest = min(kf, 4)
    suffix = _colex(rest, nf).astype(np.int32)
    pos_sets = [[np.asarray(c, dtype=np.intp) for c in combinations(range(kf), j)] for j in range(5)]
    best_val = math.inf
    near: list[tuple[float, tuple[int, ...]]] = []  # sets within the tie tolerance of the best so far
    chunk = 1 << 17
    for prefix in combinations(range(nf), kf - rest):
        last = prefix[-1] if prefix else -1
        cnt = comb(nf - last - 1, rest)
        for lo in range(0, cnt, chunk):
            hi = min(lo + chunk, cnt)
            X = np.hstack([np.broadcast_to(np.asarray(prefix, dtype=np.intp), (hi - lo, len(prefix))),
                           suffix[lo:hi].astype(np.intp) + (last + 1)])
            BX = [binom[i][X] for i in range(min(4, kf))]
            val = np.full(len(X), h0)
            for j in range(1, min(4, kf) + 1):
                Hj = H[j]
                for pos in pos_sets[j]:
                    rank = BX[0][:, pos[0]].copy()
                    for i in range(1, j):
                        rank += BX[i][:, pos[i]]
                    val += Hj[rank]
            best_val = min(best_val, float(val.min()))
            tol = tie_tol(best_val)
            sel = np.flatnonzero(val <= best_val + tol)
            near = [e for e in near if e[0] <= best_val + tol]
            near += [(float(val[i]), tuple(int(free[c]) for c in X[i])) for i in sel]
    best_rows = near
    sets = np.asarray([sorted(aa + r[1]) for r in best_rows], dtype=np.intp)
    costs = batch_cost(p2, sets, "tiers-triangles")
    cmin = float(costs.min())
    ties = sorted(tuple(int(v) for v in sets[i]) for i in np.flatnonzero(costs <= cmin + tie_tol(cmin)))
    act = ties[0]
    return act, float(batch_cost(p2, np.asarray([act], dtype=np.intp), "tiers-triangles")[0])
