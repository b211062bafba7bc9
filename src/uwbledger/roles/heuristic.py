"""Heuristic solver: deterministic start(s) + best-improvement swap local search.

Starts: for n <= :data:`TWO_STARTS_MAX_N`, a spread-out start (farthest-point
insertion) and the outermost nodes, the cheaper result wins; beyond, one start
(for ``tiers-triangles`` a cluster start, :func:`_initial_cluster`, from which a
few swaps reach swap optimality); with ``previous`` (warm start) that set.

The result is swap-optimal: no single exchange of a (non-fixed) active node
with a passive node lowers the cost by more than the tie tolerance. Every
iteration considers the *whole* swap neighbourhood (k_free x (n - k) moves)
with incremental cost formulas, so one iteration is a few vectorised numpy
operations instead of k (n - k) full cost evaluations:

* ``tiers-triangles``: for a swap (a out, b in) the triangles of A - a are
  re-weighted by the passive change (+a, -b); the new triangles {b, i, j} with
  i, j in A - a need the Weber sum ``F(c) = sum_p |p - c|`` over the passive
  nodes at their centroids c = (b + i + j)/3. Those sums are the expensive
  part (n C(k, 2) centroids of n terms), so a scan first bounds every swap from
  below with tangent planes of the convex F on a lazily evaluated grid
  (:mod:`._screen`), then evaluates exactly (float64) only the incoming nodes
  whose bound does not already exclude beating the best swap found so far, in
  increasing order of their bound. The minimum over the neighbourhood is thus
  found exactly, and a scan that finds no improving swap is a proof of
  swap-optimality (the bound is rigorous; the float margin is explained at
  :data:`BOUND_MARGIN_PER_TERM`). Every scan is a full one; small problems
  (:data:`GRID_MIN_DISTANCES`) are evaluated exactly without bounds.
* ``centroid-squared``: closed form in ``sum_A p`` and ``sum_A |p|^2``.
* ``tdoa-crlb``: per-listener sums of u u^T and u updated by one anchor.
  For these two, iterations first scan a restricted candidate list of incoming
  nodes, and the full neighbourhood is scanned before stopping, so the final
  set is verified swap-optimal over all moves.

Determinism: every decision depends on the input only (work counts, never the
clock); equal costs go to the first swap in (outgoing, incoming) index order.
"""

from __future__ import annotations

from itertools import combinations
from math import comb
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from ._screen import TangentGrid, weber_sums
from .costs import CRLB_EPS, batch_cost, crlb_from_sums, unit_xy

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

TIE_RTOL = 1e-9
TIE_ATOL = 1e-12
#: pruning margin of the ``tiers-triangles`` bounds, per distance term of a swap cost and per
#: metre of the layout's diameter D. A swap cost or its bound is a float64 sum of fewer than
#: C(k, 3) n terms, each computed from direct coordinate differences of centred positions
#: (|x| <= D) with an absolute error of a few eps D (eps = 2^-53 ~ 1.1e-16), and the grid
#: values add at most n such errors each: the total error is below ~1e-12 D per term even at
#: n = 10^4, so this margin (1e-9 D per term, >= 1000 times larger) cannot screen out a swap
#: that is better than the threshold; it only costs a few extra exact evaluations near ties.
BOUND_MARGIN_PER_TERM = 1e-9
#: problems whose full scan has fewer centroid-to-listener distances than this are scanned
#: exactly in one batch, without the grid: there its fixed overhead costs more than it saves
GRID_MIN_DISTANCES = 20_000
#: incoming nodes evaluated exactly first in a pruned scan (then all whose bound is below the best)
PRUNE_FIRST_CHUNK = 2
#: up to this many nodes the heuristic runs from two starts (beyond: one, for speed)
TWO_STARTS_MAX_N = 64


def tie_tol(c: float) -> float:
    """Costs within this of each other count as ties (lexicographic order decides)."""
    return TIE_RTOL * abs(c) + TIE_ATOL


def _hyp(dx: FloatArray, dy: FloatArray) -> FloatArray:
    """``sqrt(dx^2 + dy^2)`` elementwise (overwrites ``dx``; callers pass temporaries)."""
    dx *= dx
    dy = dy * dy
    dx += dy
    return np.sqrt(dx, out=dx)


def _pruned_min(lb: FloatArray, exact: Callable[[IntArray], FloatArray], limit: float,
                margin: float) -> tuple[float, int, int, FloatArray]:
    """Exact minimum of a (R, N) matrix known only through lower bounds ``lb`` and ``exact(cols)``.

    ``exact(J)`` returns the exact (R, len(J)) columns J. Columns are evaluated in increasing
    order of their smallest bound until every remaining bound is >= min(best so far, limit)
    (less ``margin``, see :data:`BOUND_MARGIN_PER_TERM`): so the returned (value, row, col) is
    the exact minimum whenever it is below ``limit``; otherwise value >= limit is proven (value is
    then the best evaluated, or inf). Equal values: the smallest (row, col). Also returns every
    column's smallest bound (a ranking of the columns).
    """
    col = lb.min(axis=0)
    order = np.argsort(col, kind="stable")
    vals_all: list[FloatArray] = []
    cols_all: list[IntArray] = []
    best = np.inf
    n = lb.shape[1]
    ranked = col[order] - margin  # sorted
    pos = 0
    chunk = n if margin == np.inf else PRUNE_FIRST_CHUNK  # inf margin: all columns at once
    while pos < n:
        # every column whose bound is below min(best so far, limit), at most ``chunk`` of them
        end = min(pos + chunk, int(np.searchsorted(ranked, min(best, limit), side="left")))
        if end <= pos:
            break
        J = order[pos:end]
        v = exact(J)
        vals_all.append(v)
        cols_all.append(J)
        best = min(best, float(v.min()))
        pos = end
        chunk = n
    if not vals_all:
        return np.inf, -1, -1, col
    vals = np.concatenate(vals_all, axis=1)
    cols = np.concatenate(cols_all)
    rows, idx = np.nonzero(vals == vals.min())
    key = rows * (n + 1) + cols[idx]
    pick = int(np.argmin(key))
    return float(vals[rows[pick], idx[pick]]), int(rows[pick]), int(cols[idx[pick]]), col


def _tri_tables(p2: FloatArray, active: list[int], free_act: list[int], passive: IntArray,
                cache: dict) -> tuple:
    """Per-active-set data of the tiers-triangles swap formula (cached by the active set).

    ``dt`` (t, n): distance of every node to every triangle centroid of A; ``mt`` (r, t) /
    ``mp`` (r, q): 0/1 masks of the triangles / pairs of A that survive removing free node r;
    ``base`` (r, 1): cost of the surviving triangles over the passive nodes plus the out-going
    node; ``pairs`` / ``psum``: pairs of A and their coordinate sums; ``total``: the cost of A
    itself (float64, direct differences).
    """
    key = ("tri", tuple(active), tuple(free_act))
    per_set = cache.get(key)
    if per_set is not None:
        return per_set
    k = len(active)
    A = np.asarray(active, dtype=np.intp)
    Fa = np.asarray(free_act, dtype=np.intp)
    fa_local = np.searchsorted(A, Fa)  # active is sorted
    mkey = ("masks", k, tuple(fa_local.tolist()))
    masks = cache.get(mkey)
    if masks is None:
        tri_local = np.asarray(list(combinations(range(k), 3)), dtype=np.intp)
        pairs_local = np.asarray(list(combinations(range(k), 2)), dtype=np.intp)
        mt = (~(tri_local[None, :, :] == fa_local[:, None, None]).any(-1)).astype(float)  # (r, t)
        mp = (~(pairs_local[None, :, :] == fa_local[:, None, None]).any(-1)).astype(float)  # (r, q)
        masks = cache[mkey] = (tri_local, pairs_local, mt, mp)
    tri_local, pairs_local, mt, mp = masks
    px, py = cache["xy"]
    tri = A[tri_local]
    dt = _hyp(px[tri].sum(axis=1)[:, None] / 3.0 - px, py[tri].sum(axis=1)[:, None] / 3.0 - py)  # (t, n)
    G = dt[:, passive].sum(axis=1)  # (t,)
    base = (mt @ G)[:, None] + (mt * dt[:, Fa].T).sum(axis=1)[:, None]
    pairs = A[pairs_local]
    psum = p2[pairs].sum(axis=1)
    per_set = (dt, mt, mp, base, pairs, psum, float(G.sum()))
    if len(cache) > 64:
        for stale in [key_ for key_ in cache if key_[0] == "tri"]:
            del cache[stale]
    cache[key] = per_set
    return per_set


def _tri_best_swap(p2: FloatArray, active: list[int], free_act: list[int], passive: list[int],
                   cand: list[int], cur: float, cache: dict, grid: TangentGrid | None, margin: float,
                   ) -> tuple[float, int, int, FloatArray]:
    """tiers-triangles: the cheapest swap (a in free_act) -> (b in cand, a subset of passive).

    Returns (new cost, index into free_act, index into cand, per-candidate ranking score).
    Exact (float64) whenever the cost is below ``cur - tie_tol(cur)``; otherwise the value
    returned is proven to be at least that (no improving swap into ``cand``). ``p2`` centred.
    """
    P = np.asarray(passive, dtype=np.intp)
    B = np.asarray(cand, dtype=np.intp)
    Fa = np.asarray(free_act, dtype=np.intp)
    dt, mt, mp, base, pairs, psum, _ = _tri_tables(p2, active, free_act, P, cache)
    q = pairs.shape[0]
    pbx, pby = p2[B, 0], p2[B, 1]
    # new centroids {b} + pair, as contiguous x / y arrays (|cand|, q): much faster than (..., 2)
    cx = (pbx[:, None] + psum[None, :, 0]) / 3.0
    cy = (pby[:, None] + psum[None, :, 1]) / 3.0
    ax, ay = p2[Fa, 0], p2[Fa, 1]
    # re-weighted old triangles and - |b - c| (b leaves the passive set): (r, |cand|)
    common = base - mt @ dt[:, B] - mp @ _hyp(cx - pbx[:, None], cy - pby[:, None]).T

    px, py = cache["xy"]
    lx, ly = px[P], py[P]  # the listeners

    def exact(J: IntArray) -> FloatArray:
        # + |a - c| (a joins the passive set) and the Weber sums over P, exactly
        jx, jy = cx[J], cy[J]
        d = _hyp(jx[None, :, :] - ax[:, None, None], jy[None, :, :] - ay[:, None, None])  # (r, |J|, q)
        w = weber_sums(lx, ly, jx.ravel(), jy.ravel()).reshape(len(J), q)
        return common[:, J] + np.einsum("rjq,rq->rj", d, mp) + mp @ w.T

    if grid is None:
        return _pruned_min(common, exact, np.inf, np.inf)  # every column, exactly
    # lower bounds: sum_{q not a} |a - c_bq| >= |sum_q (a - c_bq)| = n_q |a - (b + mean_q s_q)/3|
    # (triangle inequality), and tangent planes for the Weber sums (see _screen)
    nq = mp.sum(axis=1)
    sbar = (mp @ psum) / nq[:, None]  # (r, 2)
    add_lb = nq[:, None] * _hyp(ax[:, None] - (pbx[None, :] + sbar[:, 0, None]) / 3.0,
                                ay[:, None] - (pby[None, :] + sbar[:, 1, None]) / 3.0)
    lbw = grid.lower_bounds(cx.ravel(), cy.ravel(), np.asarray(active, dtype=np.intp)).reshape(cx.shape)
    return _pruned_min(common + add_lb + mp @ lbw.T, exact, cur - tie_tol(cur), margin)


def _swap_costs(p2: FloatArray, active: list[int], free_act: list[int], passive: list[int],
                cand: list[int], cost: str, cache: dict) -> FloatArray:
    """centroid-squared / tdoa-crlb: new cost of every swap (a in free_act) -> (b in cand).

    Shape (len(free_act), len(cand)); closed-form incremental updates.
    """
    n = p2.shape[0]
    k = len(active)
    A = np.asarray(active, dtype=np.intp)
    Fa = np.asarray(free_act, dtype=np.intp)
    P = np.asarray(passive, dtype=np.intp)
    B = np.asarray(cand, dtype=np.intp)
    if cost == "centroid-squared":
        sq = cache.setdefault("sq", (p2 * p2).sum(axis=1))
        v = p2[A].sum(axis=0)
        w = sq[A].sum()
        q_all = sq.sum()
        s_all = p2.sum(axis=0)
        vn = v[None, None, :] - p2[Fa][:, None, :] + p2[B][None, :, :]  # (r, c, 2)
        wn = w - sq[Fa][:, None] + sq[B][None, :]
        mu = vn / k
        return q_all - wn - 2.0 * (mu @ s_all) + (n + k) * (mu * mu).sum(axis=-1)
    if cost == "tdoa-crlb":
        return _crlb_swap_costs(p2, A, Fa, P, B, cache)
    raise ValueError(f"unknown cost {cost!r}")


def _crlb_swap_costs(p2: FloatArray, A: IntArray, Fa: IntArray, P: IntArray, B: IntArray,
                     cache: dict) -> FloatArray:
    """tdoa-crlb: new cost of every swap (a in ``Fa`` out, b in ``B`` in), shape (|Fa|, |B|).

    For listener l the Fisher sums over the anchors are ``S_l(A) - t(l, a) + t(l, b)``: a part
    that depends on the outgoing node only plus one that depends on the incoming node only, so a
    swap's cost is an (a, b, l) broadcast of two small tables. It is evaluated one outgoing node
    at a time over the listeners of A (arrays of |B| x |P|, which stay in cache) and then
    corrected by the two listeners that change: b stops listening, a starts (its own anchors
    A - a + b; its unit vector to itself is zero). ``B`` must be a subset of ``P``.
    """
    u = cache.get("uxy")
    if u is None:
        every = np.arange(p2.shape[0])
        u = cache["uxy"] = unit_xy(p2, every[:, None], every[None, :])
    k = len(A)
    ux, uy = u  # (listener, anchor)
    uxA, uyA = ux[:, A], uy[:, A]
    sums = np.stack([(uxA * uxA).sum(1), (uxA * uyA).sum(1), (uyA * uyA).sum(1), uxA.sum(1), uyA.sum(1)])  # (5, n)

    def terms(lis: IntArray, anc: IntArray) -> FloatArray:  # (5, |anc|, |lis|): t(l, i) for l in lis, i in anc
        x, y = ux[np.ix_(lis, anc)].T, uy[np.ix_(lis, anc)].T
        return np.stack([x * x, x * y, y * y, x, y])

    inv_k = 1.0 / k
    out_t = terms(P, Fa)  # (5, r, |P|)
    in_t = terms(P, B)  # (5, c, |P|)
    rest = sums[:, P][:, None, :] - out_t  # (5, r, |P|): sums without the outgoing node
    rest[0] += CRLB_EPS
    rest[2] += CRLB_EPS
    bx, bxy, by, bmx, bmy = in_t
    col_b = np.searchsorted(P, B)  # P is sorted; B is a subset of P
    rows_c = np.arange(len(B))
    res = np.empty((len(Fa), len(B)))
    for r in range(len(Fa)):
        mx = bmx + rest[3, r]
        my = bmy + rest[4, r]
        jxx = bx + rest[0, r]
        jxx -= mx * mx * inv_k
        jyy = by + rest[2, r]
        jyy -= my * my * inv_k
        jxy = bxy + rest[1, r]
        mx *= my
        mx *= inv_k
        jxy -= mx
        den = jxx * jyy
        jxy *= jxy
        den -= jxy
        jxx += jyy
        jxx /= den
        res[r] = jxx.sum(axis=1) - jxx[rows_c, col_b]  # listener b is active after the swap
    # listener a after the swap: anchors A - a + b
    ta = np.stack([ux[Fa[:, None], B] ** 2, ux[Fa[:, None], B] * uy[Fa[:, None], B], uy[Fa[:, None], B] ** 2,
                   ux[Fa[:, None], B], uy[Fa[:, None], B]])  # (5, r, c)
    sa = sums[:, Fa][:, :, None] + ta
    res += crlb_from_sums(sa[0], sa[1], sa[2], sa[3], sa[4], k)
    return res


def _initial(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> list[int]:
    """Deterministic spread-out start: always-active nodes, then farthest-point insertion."""
    chosen = list(always_active)
    c = p2.mean(axis=0)
    if not chosen:
        d0 = ((p2 - c) ** 2).sum(1)
        chosen.append(int(np.argmax(d0)))
    dmin = np.min(((p2[:, None, :] - p2[chosen][None, :, :]) ** 2).sum(-1), axis=1)
    # prefer outer nodes: weight by distance from the centroid as well
    outer = np.sqrt(((p2 - c) ** 2).sum(1))
    while len(chosen) < k:
        score = np.sqrt(dmin) + outer
        score[chosen] = -np.inf
        j = int(np.argmax(score))
        chosen.append(j)
        dmin = np.minimum(dmin, ((p2 - p2[j]) ** 2).sum(1))
    return sorted(chosen)


def _cluster_point(p2: FloatArray, k: int, always_active: tuple[int, ...], iters: int) -> FloatArray:
    """Where the free active nodes of a tiers-triangles set want to be, if they all sat at one point y.

    With all k - m free active nodes at y, a triangle with fixed nodes J (|J| <= 2) has its
    centroid at ``(sum_J p + (3 - |J|) y) / 3``, and the cost (listeners: all nodes, an
    approximation) is ``sum_J C(k - m, 3 - |J|) F(alpha_J y + beta_J)`` with the Weber function
    ``F(c) = sum_p |p - c|``: a weighted Weber problem in y over the points ``(p - beta_J)/alpha_J``,
    minimised by a fixed number of Weiszfeld steps (deterministic). Metres, the frame of ``p2``.
    """
    m = len(always_active)
    kf = k - m
    fixed = p2[list(always_active)]
    pts, wts = [], []
    for j in range(min(2, m) + 1):
        w = comb(kf, 3 - j)
        if not w:
            continue
        alpha = (3 - j) / 3.0
        for sub in combinations(range(m), j):
            beta = fixed[list(sub)].sum(axis=0) / 3.0
            pts.append((p2 - beta) / alpha)
            wts.append(np.full(p2.shape[0], w * alpha))
    q = np.concatenate(pts)
    wt = np.concatenate(wts)
    y = (wt @ q) / wt.sum()
    for _ in range(iters):
        d = _hyp(q[:, 0] - y[0], q[:, 1] - y[1])
        np.maximum(d, 1e-12, out=d)  # at a data point: any finite weight keeps the step defined
        wd = wt / d
        y = (wd @ q) / wd.sum()
    return y


#: cluster start: the seeds are this many free nodes nearest to the cluster point, and the
#: Weiszfeld steps that find it (on the swarm layouts 12 steps leave it ~1e-4 of the node
#: spacing from the converged point; 5 steps already gave the same start on 45 layouts)
CLUSTER_SEEDS = 16
CLUSTER_WEISZFELD_STEPS = 12


def _initial_cluster(p2: FloatArray, k: int, always_active: tuple[int, ...], grid: TangentGrid) -> list[int]:
    """tiers-triangles start for large n: a tight cluster of free active nodes.

    Swap-optimal sets of this cost are (to within a node or two) the always-active nodes plus
    the k - m free nodes nearest to some point (the free nodes cluster so that the triangle
    centroids sit near the listeners' median). Candidates: for each of the
    :data:`CLUSTER_SEEDS` free nodes nearest to :func:`_cluster_point`, the set made of it and
    its k - m - 1 nearest free nodes; each is scored by a surrogate of its cost (the grid's
    tangent-plane value of the Weber sum over all nodes at every triangle centroid, minus the
    active nodes' own distances), and the best (ties: the first) is the start. The local search
    that follows is exact. ``p2`` must be centred.
    """
    n = p2.shape[0]
    aa = list(always_active)
    kf = k - len(aa)
    is_free = np.ones(n, dtype=bool)
    is_free[aa] = False
    free = np.flatnonzero(is_free)
    if kf <= 0:
        return sorted(aa)
    y = _cluster_point(p2, k, always_active, CLUSTER_WEISZFELD_STEPS)
    fx, fy = p2[free, 0], p2[free, 1]
    seeds = np.argsort(_hyp(fx - y[0], fy - y[1]), kind="stable")[:CLUSTER_SEEDS]
    near = np.argsort(_hyp(fx[seeds, None] - fx, fy[seeds, None] - fy), axis=1, kind="stable")[:, :kf]
    sets = np.unique(np.sort(np.concatenate(
        [np.broadcast_to(np.asarray(aa, dtype=np.intp), (len(seeds), len(aa))), free[near]], axis=1), axis=1), axis=0)
    tri = sets[:, np.asarray(list(combinations(range(k), 3)), dtype=np.intp)]  # (S, t, 3)
    cx = p2[tri, 0].sum(axis=-1) / 3.0
    cy = p2[tri, 1].sum(axis=-1) / 3.0
    lbw = grid.lower_bounds(cx.ravel(), cy.ravel(), np.zeros(0, dtype=np.intp)).reshape(cx.shape)
    own = _hyp(cx[:, :, None] - p2[sets, 0][:, None, :], cy[:, :, None] - p2[sets, 1][:, None, :]).sum(axis=-1)
    return sets[int(np.argmin((lbw - own).sum(axis=1)))].tolist()


def _initial_outer(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> list[int]:
    """Second start: always-active nodes plus the nodes farthest from the centroid of all."""
    d = ((p2 - p2.mean(axis=0)) ** 2).sum(1)
    d[list(always_active)] = np.inf
    order = np.argsort(-d, kind="stable")
    return sorted(int(i) for i in order[:k])


def heuristic_solve(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                    warm_start: tuple[int, ...] | None = None) -> tuple[tuple[int, ...], float, int]:
    """Swap local search from deterministic starts; the cheapest result (ties: lexicographic).

    Up to :data:`TWO_STARTS_MAX_N` nodes two starts (:func:`_initial`, :func:`_initial_outer`);
    beyond, one (tiers-triangles: :func:`_initial_cluster`). With ``warm_start`` (e.g. the
    previous tick's active set, which must contain the always-active nodes) the search runs
    from that set only: between 5 Hz ticks the positions move little, so it converges in one
    or two neighbourhood scans. The result is swap-optimal either way. ``p2``: (n, 2) metres.
    """
    if warm_start is not None:
        return local_search(p2, k, always_active, cost, start=list(warm_start))
    a1, c1, i1 = local_search(p2, k, always_active, cost)
    if p2.shape[0] > TWO_STARTS_MAX_N:
        return a1, c1, i1
    s2 = _initial_outer(p2, k, always_active)
    if list(a1) == s2 or s2 == _initial(p2 - p2.mean(axis=0), k, always_active):
        return a1, c1, i1
    a2, c2, i2 = local_search(p2, k, always_active, cost, start=s2)
    if c2 < c1 - tie_tol(c1) or (abs(c2 - c1) <= tie_tol(c1) and a2 < a1):
        return a2, c2, i1 + i2
    return a1, c1, i1 + i2


def _exact(p2: FloatArray, active: list[int], cost: str) -> float:
    return float(batch_cost(p2, np.asarray([active], dtype=np.intp), cost)[0])


def _bound_margin(p2: FloatArray, k: int) -> float:
    """Absolute pruning margin for tiers-triangles bounds (see :data:`BOUND_MARGIN_PER_TERM`)."""
    n = p2.shape[0]
    diam = 2.0 * float(np.sqrt((p2 * p2).sum(axis=1).max()))  # p2 centred
    return BOUND_MARGIN_PER_TERM * (comb(k, 3) + 1) * n * max(diam, 1e-300)


def local_search(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                 start: list[int] | None = None, candidates: int | None = None,
                 max_iter: int = 10_000) -> tuple[tuple[int, ...], float, int]:
    """Swap local search to a swap-optimal set. Returns (active, cost, iterations).

    ``p2``: (n, 2) positions in metres (any Cartesian frame; centred here). ``start``: the
    start set (default: the cluster start for tiers-triangles beyond :data:`TWO_STARTS_MAX_N`
    nodes, else the spread-out start). For tiers-triangles the running cost is the accepted
    swap's incremental float64 value (its error, ~1e-15 relative, is far below the tie
    tolerance); the other costs are
    re-evaluated exactly after every swap (the CRLB's incremental form is ill-conditioned
    near degenerate geometries). The returned cost is always a fresh exact evaluation.
    ``candidates``: size of the restricted candidate list (centroid-squared, tdoa-crlb only).
    """
    n = p2.shape[0]
    p2 = p2 - p2.mean(axis=0)  # centred: better conditioned sums
    aa = set(always_active)
    tri = cost == "tiers-triangles"
    grid = None  # the screening grid of the scans (tiers-triangles, large problems)
    margin = 0.0
    if tri and k >= 3 and (n - k + 1) ** 2 * comb(k, 2) >= GRID_MIN_DISTANCES:
        grid = TangentGrid(p2)
        margin = _bound_margin(p2, k)
    if tri and k < 3:
        # no triangles: every set costs 0, so the lexicographically smallest admissible set
        # (as the exhaustive solver and the released code return)
        rest = [i for i in range(n) if i not in aa]
        return tuple(sorted(aa | set(rest[:k - len(aa)]))), 0.0, 0
    if start is not None:
        active = sorted(start)
    elif tri and n > TWO_STARTS_MAX_N:
        active = _initial_cluster(p2, k, always_active, grid if grid is not None else TangentGrid(p2))
    else:
        active = _initial(p2, k, always_active)
    if k == n or len(aa) == k:  # nothing to swap
        return tuple(active), _exact(p2, active, cost), 0
    cache: dict = {"xy": (np.ascontiguousarray(p2[:, 0]), np.ascontiguousarray(p2[:, 1]))}

    def exact_cost(act: list[int]) -> float:
        """Fresh float64 cost of ``act`` (for tiers-triangles from the per-set tables it shares)."""
        if not tri:
            return _exact(p2, act, cost)
        in_act = set(act)
        return _tri_tables(p2, act, [a for a in act if a not in aa],
                           np.asarray([p for p in range(n) if p not in in_act], dtype=np.intp), cache)[6]

    cur = exact_cost(active)
    n_cand = candidates if candidates is not None else max(2 * k, 16)
    cand_list: list[int] = []  # promising incoming nodes, ranked by the last full scan
    full = True
    it = 0
    while it < max_iter:
        it += 1
        in_a = set(active)
        free_act = [a for a in active if a not in aa]
        passive = [p for p in range(n) if p not in in_a]
        cand = passive if full else sorted(b for b in cand_list if b not in in_a)
        if not cand:
            cand, full = passive, True
        if tri:
            # every scan is a full, screened one (cheap enough; pure best improvement)
            best, ia, ib, _ = _tri_best_swap(p2, active, free_act, passive, cand, cur, cache, grid, margin)
        else:
            sc = _swap_costs(p2, active, free_act, passive, cand, cost, cache)
            ia, ib = divmod(int(np.argmin(sc)), sc.shape[1])
            best = float(sc[ia, ib])
            if full and n_cand < len(passive):
                # rank incoming nodes by their best swap; the top ones form the restricted list
                cand_list = [cand[i] for i in np.argsort(sc.min(axis=0), kind="stable")[:n_cand]]
        if best < cur - tie_tol(cur):
            out_node = free_act[ia]
            active = sorted(in_a - {out_node} | {cand[ib]})
            cur = best if tri else exact_cost(active)
            if out_node not in cand_list:
                cand_list.append(out_node)
            full = tri or n_cand >= n - k
            continue
        if full:
            break  # proven over the whole neighbourhood: no swap improves
        full = True  # verify over the whole neighbourhood before stopping
    return tuple(active), exact_cost(active), it
