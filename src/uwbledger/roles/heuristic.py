"""Heuristic solver: deterministic greedy construction + best-improvement swap local search.

The result is swap-optimal: no single exchange of a (non-fixed) active node
with a passive node lowers the cost by more than the tie tolerance. Every
iteration evaluates the *whole* swap neighbourhood (k_free x (n - k) moves) at
once with incremental cost formulas, so one iteration is a few vectorised
numpy operations instead of k (n - k) full cost evaluations:

* ``tiers-triangles``: for a swap (a out, b in) the triangles of A - a are
  re-weighted by the passive change (+a, -b); the new triangles {b, i, j} with
  i, j in A - a need ``sum_p |p - (b + i + j)/3|`` over the passive nodes,
  computed for all (b, pair) by one matrix product of squared distances.
* ``centroid-squared``: closed form in ``sum_A p`` and ``sum_A |p|^2``.
* ``tdoa-crlb``: per-listener sums of u u^T and u updated by one anchor.

Iterations first scan a restricted candidate list of incoming nodes and the
full neighbourhood is scanned before stopping, so the final set is verified
swap-optimal over all moves.
"""

from __future__ import annotations

from itertools import combinations
from math import comb

import numpy as np
from numpy.typing import NDArray

from .costs import batch_cost, crlb_from_sums, unit_vectors

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

TIE_RTOL = 1e-9
#: full neighbourhood scans (tiers-triangles, many candidates) first screen in float32 and
#: re-evaluate in float64 every swap whose screened cost is below cost + margin. Margin: a
#: float32 distance from |c|^2 - 2 c.p + |p|^2 (|c|, |p| <= R after centring) is off by at most
#: sqrt(8 eps32 (2R)^2) ~ 1.4e-3 R; a swap cost has C(k-1, 2) (n - k + 1) such terms, plus the
#: float32 summation error (< SCREEN_RTOL relative). So no improving swap is screened out.
SCREEN_RTOL = 1e-4
SCREEN_TERM_R = 1.5e-3
TIE_ATOL = 1e-12


def tie_tol(c: float) -> float:
    """Costs within this of each other count as ties (lexicographic order decides)."""
    return TIE_RTOL * abs(c) + TIE_ATOL


def _swap_costs(p2: FloatArray, active: list[int], free_act: list[int], passive: list[int],
                cand: list[int], cost: str, cache: dict, dtype: type = np.float64) -> FloatArray:
    """New cost for every swap (a in free_act) -> (b in cand); shape (len(free_act), len(cand)).

    ``dtype=np.float32`` (tiers-triangles only) computes the new-triangle distances in single
    precision, for screening: see :data:`SCREEN_RTOL`.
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
        u = cache.get("u")
        if u is None:
            u = cache["u"] = unit_vectors(p2)
        ux, uy = u[..., 0], u[..., 1]  # (listener, anchor)
        sxx = (ux[:, A] ** 2).sum(1)
        syy = (uy[:, A] ** 2).sum(1)
        sxy = (ux[:, A] * uy[:, A]).sum(1)
        mx = ux[:, A].sum(1)
        my = uy[:, A].sum(1)
        # listener l, out-going a, in-coming b: sums - t(l, a) + t(l, b)
        def upd(s: FloatArray, f) -> FloatArray:
            return s[None, None, :] - f(Fa)[:, None, :] + f(B)[None, :, :]
        val = crlb_from_sums(
            upd(sxx, lambda idx: (ux[:, idx] ** 2).T), upd(sxy, lambda idx: (ux[:, idx] * uy[:, idx]).T),
            upd(syy, lambda idx: (uy[:, idx] ** 2).T), upd(mx, lambda idx: ux[:, idx].T),
            upd(my, lambda idx: uy[:, idx].T), k)  # (r, c, n)
        is_p = np.zeros(n, dtype=bool)
        is_p[P] = True
        mask = np.broadcast_to(is_p, val.shape).copy()
        mask[np.arange(len(Fa)), :, Fa] = True
        mask[:, np.arange(len(B)), B] = False
        return np.where(mask, val, 0.0).sum(axis=-1)
    if cost == "tiers-triangles":
        if k < 3:
            return np.zeros((len(Fa), len(B)))
        key = ("tri", k, tuple(active), tuple(free_act))
        per_set = cache.get(key)
        if per_set is None:  # depends on the active set only: shared by full and restricted scans
            loc = cache.get(("loc", k))
            if loc is None:
                loc = cache[("loc", k)] = (np.asarray(list(combinations(range(k), 3)), dtype=np.intp),
                                           np.asarray(list(combinations(range(k), 2)), dtype=np.intp))
            tri_local, pairs_local = loc
            tri = A[tri_local]  # (t, 3)
            cent = p2[tri].sum(axis=1) / 3.0
            dt = np.abs((cent[:, 0] + 1j * cent[:, 1])[:, None] - (p2[:, 0] + 1j * p2[:, 1])[None, :])  # (t, n)
            G = dt[:, P].sum(axis=1)  # (t,)
            fa_local = np.searchsorted(A, Fa)  # active is sorted
            mt = (~(tri_local[None, :, :] == fa_local[:, None, None]).any(-1)).astype(float)  # (r, t)
            mp = (~(pairs_local[None, :, :] == fa_local[:, None, None]).any(-1)).astype(float)  # (r, q)
            base = (mt @ G)[:, None] + (mt * dt[:, Fa].T).sum(axis=1)[:, None]
            pairs = A[pairs_local]
            psum = p2[pairs].sum(axis=1)
            per_set = cache[key] = (dt, mt, mp, base, pairs, psum)
            if len(cache) > 64:
                cache.clear()
                cache[key] = per_set
        dt, mt, mp, base, pairs, psum = per_set
        term1 = base - mt @ dt[:, B]
        # centroids of {b} + pair for every b in cand, pair in A: (c, q, 2)
        c2 = (p2[B][:, None, :] + psum[None, :, :]) / 3.0
        cflat = c2.reshape(-1, 2)
        q = pairs.shape[0]
        # distances from every new centroid to the current passive nodes and to the
        # out-going nodes, |c|^2 - 2 c.p + |p|^2 by one matrix product (coordinates are
        # centred by the caller); done in cache-sized blocks of rows, ~3x faster than
        # materialising the whole (c q, n) matrix
        cols = np.concatenate([P, Fa])
        npas = len(P)
        pm = np.ascontiguousarray(-2.0 * p2[cols].T, dtype=dtype)
        sqp = (p2[cols] ** 2).sum(axis=1).astype(dtype)
        cc = (cflat * cflat).sum(axis=1).astype(dtype)
        cflat = cflat.astype(dtype)
        b_pos = {x: i for i, x in enumerate(passive)}
        b_col = np.repeat(np.asarray([b_pos.get(int(b), -1) for b in B]), q)  # column of b itself
        rows = cflat.shape[0]
        h_flat = np.empty(rows)  # sum over the passive nodes except b itself
        add_flat = np.empty((rows, len(Fa)))
        block = max(1, 65536 // max(len(cols), 1))
        buf = np.empty((min(block, rows), len(cols)), dtype=dtype)
        for i in range(0, rows, block):
            j = min(i + block, rows)
            b = buf[:j - i]
            np.matmul(cflat[i:j], pm, out=b)
            b += cc[i:j, None]
            b += sqp
            np.maximum(b, 0.0, out=b)
            np.sqrt(b, out=b)
            own = b_col[i:j]
            self_d = np.where(own >= 0, b[np.arange(j - i), np.maximum(own, 0)], 0.0)
            h_flat[i:j] = b[:, :npas].sum(axis=1) - self_d
            add_flat[i:j] = b[:, npas:]
        H = h_flat.reshape(len(B), q)
        add_a = add_flat.reshape(len(B), q, len(Fa))  # (c, q, r)
        term2 = mp @ H.T + np.einsum("cqr,rq->rc", add_a, mp)
        return term1 + term2
    raise ValueError(f"unknown cost {cost!r}")


def _initial(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> list[int]:
    """Deterministic spread-out start: always-active nodes, then farthest-point insertion."""
    n = p2.shape[0]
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


#: up to this many nodes the heuristic runs from two starts (beyond: one, for speed)
TWO_STARTS_MAX_N = 64


def _distance_sums(p2: FloatArray, cent: FloatArray, cols: IntArray, dtype: type = np.float64) -> FloatArray:
    """``sum_{p in cols} |p - c|`` for every row c of ``cent`` (M, 2), by cache-blocked products."""
    pm = np.ascontiguousarray(-2.0 * p2[cols].T, dtype=dtype)
    sqp = (p2[cols] ** 2).sum(axis=1).astype(dtype)
    cc = (cent * cent).sum(axis=1).astype(dtype)
    cf = cent.astype(dtype)
    rows = cent.shape[0]
    out = np.empty(rows)
    block = max(1, 65536 // max(len(cols), 1))
    buf = np.empty((min(block, rows), len(cols)), dtype=dtype)
    for i in range(0, rows, block):
        j = min(i + block, rows)
        b = buf[:j - i]
        np.matmul(cf[i:j], pm, out=b)
        b += cc[i:j, None]
        b += sqp
        np.maximum(b, 0.0, out=b)
        np.sqrt(b, out=b)
        out[i:j] = b.sum(axis=1)
    return out


def _initial_greedy(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> list[int]:
    """tiers-triangles start: grow A one node at a time, each time adding the node that gives
    the cheapest set so far (passive = all others). ``p2`` must be centred."""
    n = p2.shape[0]
    chosen = list(always_active)
    if len(chosen) < 2:  # no triangles yet: farthest-point seeds
        chosen = _initial(p2, min(2, k), always_active)
    while len(chosen) < k:
        A = sorted(chosen)
        rest = np.asarray([i for i in range(n) if i not in set(A)], dtype=np.intp)
        tris = np.asarray(list(combinations(A, 3)), dtype=np.intp).reshape(-1, 3)
        pairs = np.asarray(list(combinations(A, 2)), dtype=np.intp)
        total = np.zeros(len(rest))
        if len(tris):
            cent = p2[tris].sum(axis=1) / 3.0
            dt = np.sqrt(((cent[:, None, :] - p2[rest][None, :, :]) ** 2).sum(-1))  # (t, |rest|)
            total += dt.sum() - dt.sum(axis=0)  # old triangles, x leaves the passive set
        psum = p2[pairs].sum(axis=1)  # (q, 2)
        c2 = (p2[rest][:, None, :] + psum[None, :, :]) / 3.0  # (|rest|, q, 2)
        # float32 is enough to choose a start (the local search that follows is exact)
        w = _distance_sums(p2, c2.reshape(-1, 2), rest, np.float32).reshape(len(rest), len(pairs))
        own = np.sqrt(((2.0 * p2[rest][:, None, :] - psum[None, :, :]) ** 2).sum(-1)) / 3.0  # |x - c|
        total += (w - own).sum(axis=1)
        chosen.append(int(rest[int(np.argmin(total))]))
    return sorted(chosen)


def _initial_outer(p2: FloatArray, k: int, always_active: tuple[int, ...]) -> list[int]:
    """Second start: always-active nodes plus the nodes farthest from the centroid of all."""
    d = ((p2 - p2.mean(axis=0)) ** 2).sum(1)
    d[list(always_active)] = np.inf
    order = np.argsort(-d, kind="stable")
    return sorted(int(i) for i in order[:k])


def heuristic_solve(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                    warm_start: tuple[int, ...] | None = None) -> tuple[tuple[int, ...], float, int]:
    """Swap local search from two deterministic starts; the cheaper result (ties: lexicographic).

    With ``warm_start`` (e.g. the previous tick's active set, which must contain the
    always-active nodes) the search runs from that set only: between 5 Hz ticks the
    positions move little, so it converges in one or two neighbourhood scans. The
    result is swap-optimal either way.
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


def local_search(p2: FloatArray, k: int, always_active: tuple[int, ...], cost: str,
                 start: list[int] | None = None, candidates: int | None = None,
                 max_iter: int = 10_000) -> tuple[tuple[int, ...], float, int]:
    """Swap local search to a swap-optimal set. Returns (active, cost, iterations).

    For tiers-triangles the running cost is the accepted swap's incremental float64 value
    (its error, ~1e-15 relative, is far below the tie tolerance); the other costs are
    re-evaluated exactly after every swap (the CRLB's incremental form is ill-conditioned
    near degenerate geometries). The returned cost is always a fresh exact evaluation.
    """
    n = p2.shape[0]
    p2 = p2 - p2.mean(axis=0)  # centred: better conditioned squared-distance products
    aa = set(always_active)
    greedy = start is None and cost == "tiers-triangles" and n > TWO_STARTS_MAX_N
    if start is not None:
        active = sorted(start)
    elif greedy:
        active = _initial_greedy(p2, k, always_active)
    else:
        active = _initial(p2, k, always_active)
    cur = float(batch_cost(p2, np.asarray([active], dtype=np.intp), cost)[0])
    if k == n or len(aa) == k:
        return tuple(active), cur, 0
    cache: dict = {}
    n_cand = candidates if candidates is not None else max(2 * k, 16)
    it = 0
    cand_list: list[int] = []  # promising incoming nodes, ranked by the last full scan
    full = True
    screen = start is not None or greedy  # a good start: few survivors of the screen
    while it < max_iter:
        it += 1
        in_a = set(active)
        free_act = [a for a in active if a not in aa]
        passive = [p for p in range(n) if p not in in_a]
        cand = passive if full else sorted(b for b in cand_list if b not in in_a)
        if not cand:
            cand, full = passive, True
        # screening pays near a local optimum (few survivors): not on a cold start's first scan
        if full and screen and cost == "tiers-triangles" and len(cand) > 2 * n_cand:
            sc32 = _swap_costs(p2, active, free_act, passive, cand, cost, cache, dtype=np.float32)
            col_best = sc32.min(axis=0)
            if n_cand < len(passive):
                order = np.argsort(col_best, kind="stable")[:n_cand]
                cand_list = [cand[i] for i in order]
            radius = float(np.sqrt((p2 * p2).sum(axis=1).max()))
            margin = (SCREEN_TERM_R * radius * comb(len(active) - 1, 2) * (n - len(active) + 1)
                      + SCREEN_RTOL * abs(cur))
            keep = [cand[j] for j in np.flatnonzero(col_best < cur + margin)]
            if not keep:
                break  # no swap can improve: swap-optimal
            cand = keep
            sc = _swap_costs(p2, active, free_act, passive, cand, cost, cache)
            flat = int(np.argmin(sc))
            best = float(sc.flat[flat])
            if best < cur - tie_tol(cur):
                ia, ib = divmod(flat, sc.shape[1])
                out_node = free_act[ia]
                active = sorted(set(active) - {out_node} | {cand[ib]})
                cur = best if cost == "tiers-triangles" else _exact(p2, active, cost)
                if out_node not in cand_list:
                    cand_list.append(out_node)
                full = n_cand >= n - k
                continue
            break
        sc = _swap_costs(p2, active, free_act, passive, cand, cost, cache)
        flat = int(np.argmin(sc))
        best = float(sc.flat[flat])
        if full:
            screen = True
        if full and n_cand < len(passive):
            # rank incoming nodes by their best swap; the top ones form the restricted list
            best_b = sc.min(axis=0)
            order = np.argsort(best_b, kind="stable")[:n_cand]
            cand_list = [cand[i] for i in order]
        if best < cur - tie_tol(cur):
            ia, ib = divmod(flat, sc.shape[1])
            out_node = free_act[ia]
            active = sorted(set(active) - {out_node} | {cand[ib]})
            cur = best if cost == "tiers-triangles" else _exact(p2, active, cost)
            if out_node not in cand_list:
                cand_list.append(out_node)
            full = n_cand >= n - k
            continue
        if full:
            break
        full = True  # verify over the whole neighbourhood before stopping
    cur = float(batch_cost(p2, np.asarray([active], dtype=np.intp), cost)[0])
    return tuple(active), cur, it
