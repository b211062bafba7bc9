"""Exhaustive solver: every admissible active set, costs evaluated with numpy.

The admissible sets (size k, containing ``always_active``) are enumerated once
per ``(n, k, always_active)`` and cached together with gather tables, so one
call costs only a handful of numpy operations: all triangle centroids by one
matrix product, all triangle-to-node distances in one broadcast, and one
gather + row sum per cost. Rows are generated in lexicographic order, so the
first row within the tie tolerance of the minimum is the lexicographically
smallest optimal set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

from .costs import batch_cost

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: largest number of candidate sets the exhaustive solver accepts.
EXHAUSTIVE_MAX_SETS = 2_000_000
#: gather-table entries per chunk (bounds memory, ~ 8 bytes each).
_CHUNK_ENTRIES = 2_000_000
#: cached gather tables up to this many entries (x 8 bytes; at most 16 tables are cached)
_GATHER_MAX = 2_000_000
#: dense small-problem matrices up to this many entries
_SMALL_DENSE = 400_000


def n_candidate_sets(n: int, k: int, n_always: int) -> int:
    """Number of admissible active sets: C(n - m, k - m) with m = len(always_active)."""
    return math.comb(n - n_always, k - n_always)


@dataclass(frozen=True)
class SetTable:
    """Cached enumeration of the admissible active sets for (n, k, always_active)."""

    n: int
    k: int
    sets: IntArray  #: (S, k), each row sorted, rows in lexicographic order
    tri_mix: FloatArray | None  #: (T, n) centroid matrix of all node triangles (1/3 entries)
    tri_flat: IntArray | None  #: (S, t*m) flat indices into the (T, n) distance matrix
    index: dict[tuple[int, ...], int]  #: set -> row
    rows: list[tuple[int, ...]]  #: the sets as Python tuples
    passives: list[tuple[int, ...]]  #: their complements
    #: small problems: (L, n) map from node coordinates to the L needed centroid-minus-node
    #: differences, and the (S, L) 0/1 matrix summing each set's terms (one matvec)
    diff_map: FloatArray | None = None
    term_sum: FloatArray | None = None


@lru_cache(maxsize=16)
def set_table(n: int, k: int, always_active: tuple[int, ...]) -> SetTable:
    """Enumerate (and cache) the admissible sets; see :class:`SetTable`."""
    count = n_candidate_sets(n, k, len(always_active))
    if count > EXHAUSTIVE_MAX_SETS:
        raise ValueError(
            f"exhaustive solver: C({n - len(always_active)}, {k - len(always_active)}) = {count} "
            f"candidate sets exceeds the limit {EXHAUSTIVE_MAX_SETS}; use solver='branch-and-bound', "
            "'heuristic' or 'auto'")
    aa = set(always_active)
    free = [i for i in range(n) if i not in aa]
    rows = [tuple(sorted(aa.union(c))) for c in combinations(free, k - len(always_active))]
    sets = np.asarray(rows, dtype=np.intp).reshape(len(rows), k)
    tri_mix = tri_flat = None
    m = n - k
    if k >= 3 and m > 0 and count * math.comb(k, 3) * m <= _GATHER_MAX:
        tris = list(combinations(range(n), 3))
        tri_id = {t: i for i, t in enumerate(tris)}
        tri_mix = np.zeros((len(tris), n))
        for i, t in enumerate(tris):
            tri_mix[i, list(t)] = 1.0 / 3.0
        mask = np.ones((len(rows), n), dtype=bool)
        mask[np.arange(len(rows))[:, None], sets] = False
        passive = np.nonzero(mask)[1].reshape(len(rows), m)
        local = list(combinations(range(k), 3))
        tid = np.asarray([[tri_id[(r[a], r[b], r[c])] for (a, b, c) in local] for r in rows], dtype=np.intp)
        tri_flat = (tid[:, :, None] * n + passive[:, None, :]).reshape(len(rows), -1)
    index = {r: i for i, r in enumerate(rows)}
    passives = [tuple(i for i in range(n) if i not in set(r)) for r in rows]
    diff_map = term_sum = None
    if tri_flat is not None:
        used = np.unique(tri_flat)  # the (triangle, passive node) terms some set needs
        if used.size * (n + len(rows)) <= _SMALL_DENSE:
            tri_of, node_of = np.divmod(used, n)
            # row u: centroid(triangle) - node, as a linear map of the node coordinates
            diff_map = tri_mix[tri_of] - np.eye(n)[node_of]
            term_sum = np.zeros((len(rows), used.size))
            np.put_along_axis(term_sum, np.searchsorted(used, tri_flat), 1.0, axis=1)
    return SetTable(n, k, sets, tri_mix, tri_flat, index, rows, passives, diff_map, term_sum)


def exhaustive_costs(p2: FloatArray, table: SetTable, cost: str) -> FloatArray:
    """Costs of every row of ``table`` (shape (S,)), in row order."""
    if cost == "tiers-triangles" and table.term_sum is not None:
        # every needed centroid-minus-node vector by one product; its (x, y) rows are
        # reinterpreted as complex numbers so that one np.abs gives all distances
        # (np.dot rather than @: ~0.7 us less call overhead each, measurable at this size)
        dv = np.dot(table.diff_map, p2)
        return np.dot(table.term_sum, np.abs(dv.view(np.complex128).ravel()))
    if cost == "tiers-triangles" and table.tri_flat is not None:
        # all triangle centroids (T, 2) and their distances to every node (T, n)
        cent = table.tri_mix @ p2
        dx = np.subtract.outer(cent[:, 0], p2[:, 0])
        dy = np.subtract.outer(cent[:, 1], p2[:, 1])
        d = np.sqrt(dx * dx + dy * dy)
        return d.take(table.tri_flat).sum(axis=1)
    sets = table.sets
    s = sets.shape[0]
    per = max(1, math.comb(table.k, 3) * (table.n - table.k) if cost == "tiers-triangles"
              else table.k * (table.n - table.k))
    chunk = max(1, _CHUNK_ENTRIES // per)
    if s <= chunk:
        return batch_cost(p2, sets, cost)
    return np.concatenate([batch_cost(p2, sets[i:i + chunk], cost) for i in range(0, s, chunk)])
