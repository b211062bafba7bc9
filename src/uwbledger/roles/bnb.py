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

The search is limited by a deterministic work budget (subproblems expanded),
never by wall-clock time, so every endorsing peer stops at the same point.
When the budget runs out the best set found and a proven global lower bound
(the smallest bound over the unexplored subproblems) are returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .costs import CRLB_EPS, batch_cost, crlb_from_sums, unit_vectors
from .heuristic import tie_tol

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BnbResult:
    active: tuple[int, ...]
    cost: float
    finished: bool  #: True when the optimum is proven
    lower_bound: float  #: proven lower bound on the optimum (== cost when finished)
    expanded: int  #: subproblems expanded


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


def branch_and_bound(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                     incumbent: tuple[int, ...] | None = None, max_expanded: int = 100_000) -> BnbResult:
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

    if incumbent is not None:
        offer(tuple(sorted(incumbent)), exact(tuple(sorted(incumbent))))
    # stack entries: (position in free, In, Out, parent bound)
    stack: list[tuple[int, list[int], list[int], float]] = [(0, list(aa), [], 0.0)]
    expanded = 0
    while stack:
        if expanded >= max_expanded:
            lb = min(best, min(e[3] for e in stack))
            act, c = min(ties, key=lambda t: t[0]) if ties else ((), np.inf)
            return BnbResult(tuple(act), float(c), False, float(lb), expanded)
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
    return BnbResult(tuple(act), float(c), True, float(best), expanded)
