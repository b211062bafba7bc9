"""Exact branch and bound over include/exclude decisions, with admissible bounds per cost.

Nodes are decided in index order (include first), always-active nodes are
included from the start. A subproblem is (In, Out, U): active so far, passive
so far, undecided; r = k - |In| nodes of U still join A. Admissible lower
bounds on the cost of every completion:

* ``tiers-triangles`` (all terms are >= 0): the (triangle in In, p in Out)
  terms are certain; an undecided node u ends either passive, adding at least
  ``g(u) = sum_{T in In} d(T, u)``, or active, adding at least
  ``h(u) = sum_{i<j in In} sum_{p in Out} d({u,i,j}, p)``; the bound takes the
  exact minimum of that linear part (sum of g plus the r smallest h - g).
* ``centroid-squared``: ``sum_{p in Out} |p - mu|^2`` minimised over every
  centroid mu the completions can reach (a box per axis from the r smallest
  / largest coordinates of U).
* ``tdoa-crlb``: the Fisher information of a listener only grows with more
  anchors (it is the scatter matrix of the unit vectors), so each listener in
  Out costs at least its bound with anchors In + U, and each undecided node
  that ends passive at least its bound with anchors In + U - {u}.

The search is limited by a deterministic work budget (:data:`work units <WORK_TERMS>`),
never by wall-clock time, so every endorsing peer stops at the same point.
When the budget runs out the best set found and a proven global lower bound
(the smallest bound over the unexplored subproblems) are returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from math import comb

import numpy as np
from numpy.typing import NDArray

from .costs import CRLB_EPS, batch_cost, crlb_from_sums, unit_vectors
from .heuristic import tie_tol

FloatArray = NDArray[np.float64]


#: subproblems with at most this many completions are evaluated in one vectorised batch
LEAF_BATCH = 400
#: one work unit = one expanded subproblem, or this many cost terms evaluated in leaf batches
#: (about 3 ms on the reference machine either way; see docs/roles.md)
WORK_TERMS = 100_000


@dataclass(frozen=True)
class BnbResult:
    active: tuple[int, ...]
    cost: float
    finished: bool  #: True when the optimum is proven
    lower_bound: float  #: proven lower bound on the optimum (== cost when finished)
    expanded: int  #: subproblems expanded
    work: float  #: work units spent (see :data:`WORK_TERMS`)


class _Tri:
    """Triangle distances, computed lazily per triangle and cached."""

    def __init__(self, p2: FloatArray):
        self.p2 = p2
        self.cache: dict[tuple[int, int, int], FloatArray] = {}

    def row(self, t: tuple[int, int, int]) -> FloatArray:
        r = self.cache.get(t)
        if r is None:
            c = (self.p2[t[0]] + self.p2[t[1]] + self.p2[t[2]]) / 3.0
            d = self.p2 - c
            r = np.sqrt((d * d).sum(axis=1))
            self.cache[t] = r
        return r

    def rows_with(self, u_idx: np.ndarray, i: int, j: int) -> FloatArray:
        """Distance rows of triangles {u, i, j} for every u in u_idx: (len(u), n)."""
        c = (self.p2[u_idx] + self.p2[i] + self.p2[j]) / 3.0
        d = self.p2[None, :, :] - c[:, None, :]
        return np.sqrt((d * d).sum(axis=-1))


def _lb_triangles(tri: _Tri, In: list[int], Out: list[int], U: np.ndarray, r: int) -> float:
    n_in = len(In)
    lb = 0.0
    g = np.zeros(len(U))
    if n_in >= 3:
        rows = np.asarray([tri.row((In[a], In[b], In[c]))
                           for a in range(n_in) for b in range(a + 1, n_in) for c in range(b + 1, n_in)])
        if Out:
            lb += float(rows[:, Out].sum())
        g = rows[:, U].sum(axis=0)
    if r == 0:
        return lb + float(g.sum())
    h = np.zeros(len(U))
    if n_in >= 2 and Out:
        out = np.asarray(Out)
        for a in range(n_in):
            for b in range(a + 1, n_in):
                h += tri.rows_with(U, In[a], In[b])[:, out].sum(axis=1)
    diff = np.sort(h - g)[:r]
    return lb + float(g.sum()) + float(diff.sum())


def _lb_centroid(p2: FloatArray, In: list[int], Out: list[int], U: np.ndarray, r: int, k: int) -> float:
    if not Out:
        return 0.0
    po = p2[Out]
    mo = po.mean(axis=0)
    spread = float(((po - mo) ** 2).sum())
    base = p2[In].sum(axis=0) if In else np.zeros(2)
    if r > 0:
        su = np.sort(p2[U], axis=0)
        lo = (base + su[:r].sum(axis=0)) / k
        hi = (base + su[-r:].sum(axis=0)) / k
    else:
        lo = hi = base / k
    mu = np.clip(mo, lo, hi)
    return spread + len(Out) * float(((mu - mo) ** 2).sum())


def _lb_crlb(u: FloatArray, In: list[int], Out: list[int], U: np.ndarray, r: int) -> float:
    anchors = np.asarray(list(In) + [int(x) for x in U], dtype=np.intp)
    ka = len(anchors)
    lb = 0.0
    if Out and ka > 0:
        ua = u[np.asarray(Out)][:, anchors]  # (o, ka, 2)
        ux, uy = ua[..., 0], ua[..., 1]
        lb += float(crlb_from_sums((ux * ux).sum(1), (ux * uy).sum(1), (uy * uy).sum(1),
                                   ux.sum(1), uy.sum(1), ka).sum())
    elif Out:
        lb += len(Out) * 2.0 / CRLB_EPS
    m_pass = len(U) - r
    if m_pass > 0:
        if ka - 1 > 0:
            ua = u[U][:, anchors]  # a node's vector to itself is 0: the sums exclude it
            ux, uy = ua[..., 0], ua[..., 1]
            vals = crlb_from_sums((ux * ux).sum(1), (ux * uy).sum(1), (uy * uy).sum(1),
                                  ux.sum(1), uy.sum(1), ka - 1)
        else:
            vals = np.full(len(U), 2.0 / CRLB_EPS)
        lb += float(np.sort(vals)[:m_pass].sum())
    return lb


def _dist_to(p2: FloatArray, cent: FloatArray, cols) -> FloatArray:
    """Distances from centroids (..., 2) to the nodes ``cols``: shape (..., len(cols))."""
    d = cent[..., None, :] - p2[cols]
    return np.sqrt((d * d).sum(axis=-1))


def _tri_bnb(p2: FloatArray, k: int, aa: tuple[int, ...], free: list[int], offer, offer_many, best_ref,
             max_work: float, work: list[float]):
    """Branch and bound for tiers-triangles with incrementally updated bound terms.

    Per subproblem: ``lb0 = sum_{T in In, p in Out} d(T, p)``, ``g[u] = sum_{T in In} d(T, u)``,
    ``h[u] = sum_{pairs in In} sum_{p in Out} d({u} + pair, p)`` for every node u; moving one
    node into In or Out updates them with O(n |In| |Out|) distances.
    """
    n = p2.shape[0]
    all_nodes = np.arange(n)
    n_tri = comb(k, 3)

    def weber_lb(Out: list[int], c: FloatArray) -> tuple[float, FloatArray]:
        """Lower bound on min_c sum_{p in Out} |p - c| (Weiszfeld steps, then a convexity bound)."""
        po = p2[Out]
        for _ in range(4):
            d = np.sqrt(((po - c) ** 2).sum(axis=1))
            w = 1.0 / np.maximum(d, 1e-12)
            c = (po * w[:, None]).sum(axis=0) / w.sum()
        diff = c - po
        d = np.sqrt((diff * diff).sum(axis=1))
        nz = d > 1e-12
        grad = (diff[nz] / d[nz, None]).sum(axis=0)  # a subgradient (0 for a coinciding point)
        lb = float(d.sum()) - float(np.sqrt(grad @ grad)) * float(d.max())
        return max(lb, 0.0), c

    def include(state, x):
        In, Out, lb0, g, h, wl, c = state
        lb0 = lb0 + h[x]
        if len(In) >= 2:
            pairs = [(In[a], In[b]) for a in range(len(In)) for b in range(a + 1, len(In))]
            pi = np.asarray(pairs)
            cent = (p2[x] + p2[pi[:, 0]] + p2[pi[:, 1]]) / 3.0  # (q, 2)
            g = g + _dist_to(p2, cent, all_nodes).sum(axis=0)
        if In and Out:
            ii = np.asarray(In)
            cent = (p2[:, None, :] + p2[x] + p2[ii][None, :, :]) / 3.0  # (n, |In|, 2)
            h = h + _dist_to(p2, cent, Out).sum(axis=(1, 2))
        return (In + [x], Out, lb0, g, h, wl, c)

    def exclude(state, y):
        In, Out, lb0, g, h, wl, c = state
        lb0 = lb0 + g[y]
        if len(In) >= 2:
            pairs = np.asarray([(In[a], In[b]) for a in range(len(In)) for b in range(a + 1, len(In))])
            cent = (p2[:, None, :] + p2[pairs[:, 0]][None] + p2[pairs[:, 1]][None]) / 3.0  # (n, q, 2)
            dy = cent - p2[y]
            h = h + np.sqrt((dy * dy).sum(axis=-1)).sum(axis=1)
        Out = Out + [y]
        wl, c = weber_lb(Out, p2[y] if len(Out) == 1 else c)
        return (In, Out, lb0, g, h, wl, c)

    state = (list(), list(), 0.0, np.zeros(n), np.zeros(n), 0.0, p2.mean(axis=0))
    for x in aa:
        state = include(state, x)
    stack = [(0, state, 0.0)]
    expanded = 0
    while stack:
        if expanded + work[0] >= max_work:
            return False, min(e[2] for e in stack), expanded
        pos, st, parent_lb = stack.pop()
        best = best_ref()
        if parent_lb > best + tie_tol(best):
            continue
        In, Out, lb0, g, h, wl, _ = st
        r = k - len(In)
        rest = free[pos:]
        if r == 0 or len(rest) == r:
            act = tuple(sorted(In + (rest if r else [])))
            offer(act)
            continue
        expanded += 1
        U = np.asarray(rest, dtype=np.intp)
        if comb(len(rest), r) <= LEAF_BATCH:
            # few completions left: evaluate them all at once (vectorised) instead of branching
            offer_many(In, rest, r)
            continue
        gu = g[U]
        # every completion: lb0 + (g over the nodes of U that end passive) + (the new
        # triangles' distances to Out), the latter >= both sum of h over the new actives
        # and (number of new triangles) x (Weber minimum of Out)
        a1 = float(gu.sum()) + float(np.sort(h[U] - gu)[:r].sum())
        a2 = float(np.sort(gu)[:len(rest) - r].sum()) + (n_tri - comb(len(In), 3)) * wl
        lb = lb0 + max(a1, a2)
        if lb > best + tie_tol(best):
            continue
        x = rest[0]
        # free nodes come outermost first: explore "active" first (the likely optimum)
        if len(rest) - 1 >= r:
            stack.append((pos + 1, exclude(st, x), lb))
        stack.append((pos + 1, include(st, x), lb))
    return True, best_ref(), expanded


def branch_and_bound(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                     incumbent: tuple[int, ...] | None = None, max_work: float = 100_000) -> BnbResult:
    """Exact minimum (ties: lexicographically smallest) or, past the budget, best + lower bound."""
    n = p2.shape[0]
    aa = tuple(sorted(always_active))
    free = [i for i in range(n) if i not in set(aa)]
    tri = _Tri(p2) if cost == "tiers-triangles" else None
    u = unit_vectors(p2) if cost == "tdoa-crlb" else None

    def exact(active: tuple[int, ...]) -> float:
        return float(batch_cost(p2, np.asarray([active], dtype=np.intp), cost)[0])

    def bound(In: list[int], Out: list[int], U: np.ndarray, r: int) -> float:
        if cost == "tiers-triangles":
            return _lb_triangles(tri, In, Out, U, r)
        if cost == "centroid-squared":
            return _lb_centroid(p2, In, Out, U, r, k)
        return _lb_crlb(u, In, Out, U, r)

    best = np.inf
    ties: list[tuple[tuple[int, ...], float]] = []

    def offer(active: tuple[int, ...], c: float) -> None:
        nonlocal best, ties
        if c < best:
            best = c
        ties = [(s, v) for (s, v) in ties if v <= best + tie_tol(best)]
        if c <= best + tie_tol(best):
            ties.append((active, c))

    work = [0.0]
    terms = (comb(k, 3) if cost == "tiers-triangles" else k) * (n - k)

    def offer_many(In: list[int], rest: list[int], r: int) -> None:
        """Offer the best of all completions In + (r of rest), evaluated in one batch."""
        combos = np.asarray(list(combinations(rest, r)), dtype=np.intp).reshape(-1, r)
        sets = np.sort(np.hstack([np.broadcast_to(np.asarray(In, dtype=np.intp), (len(combos), len(In))),
                                  combos]), axis=1)
        costs = batch_cost(p2, sets, cost)
        work[0] += len(sets) * terms / WORK_TERMS
        cmin = float(costs.min())
        for i in np.flatnonzero(costs <= cmin + tie_tol(cmin)):
            offer(tuple(int(v) for v in sets[i]), float(costs[i]))

    if incumbent is not None:
        offer(tuple(sorted(incumbent)), exact(tuple(sorted(incumbent))))
    if cost == "tiers-triangles":
        # decide outer nodes first (deterministic order: distance from the centroid, then index)
        d = ((p2[free] - p2.mean(axis=0)) ** 2).sum(axis=1)
        order = [free[i] for i in np.lexsort((np.asarray(free), -d))]
        finished, lb, expanded = _tri_bnb(p2, k, aa, order, lambda a: offer(a, exact(a)), offer_many,
                                          lambda: best, max_work, work)
        act, c = min(ties, key=lambda t: t[0]) if ties else ((), np.inf)
        if not finished:
            return BnbResult(tuple(act), float(c), False, float(min(lb, best)), expanded, expanded + work[0])
        return BnbResult(tuple(act), float(c), True, float(best), expanded, expanded + work[0])
    # stack entries: (position in free, In, Out, parent bound)
    stack: list[tuple[int, list[int], list[int], float]] = [(0, list(aa), [], 0.0)]
    expanded = 0
    while stack:
        if expanded + work[0] >= max_work:
            lb = min(best, min(e[3] for e in stack))
            act, c = min(ties, key=lambda t: t[0]) if ties else ((), np.inf)
            return BnbResult(tuple(act), float(c), False, float(lb), expanded, expanded + work[0])
        pos, In, Out, parent_lb = stack.pop()
        if parent_lb > best + tie_tol(best):
            continue
        r = k - len(In)
        rest = free[pos:]
        if r == 0 or len(rest) == r:
            act = tuple(sorted(In + (rest if r else [])))
            offer(act, exact(act))
            continue
        expanded += 1
        if comb(len(rest), r) <= LEAF_BATCH:
            offer_many(In, rest, r)
            continue
        U = np.asarray(rest, dtype=np.intp)
        lb = bound(In, Out, U, r)
        if lb > best + tie_tol(best):
            continue
        x = rest[0]
        # exclude pushed first so that include (lexicographically smaller sets) is explored first
        if len(rest) - 1 >= r:
            stack.append((pos + 1, In, Out + [x], lb))
        stack.append((pos + 1, In + [x], Out, lb))
    act, c = min(ties, key=lambda t: t[0])
    return BnbResult(tuple(act), float(c), True, float(best), expanded, expanded + work[0])


# ----------------------------------------------------------------------------------------------
# Proven global lower bounds on the tiers-triangles optimum (any n; the benchmark's `gap`)
