"""Cost functions of an active set A (the nodes that range actively, ToF).

All costs are computed in the plane: only the x, y columns (metres) of the
positions are used, in whatever Cartesian frame they are given (in uwbledger
the relative UWB frame: node 1 at the origin, node 2 on +x). Lower is better.
Every cost is invariant under rotation about z and translation of all nodes.

``tiers-triangles``
    Exactly the released TIERS code: for every 3-node subset T of A and every
    passive node p, add ``|p - centroid(T)|``. Metres. With fewer than three
    active nodes there are no triangles and every set costs 0 (so the
    lexicographically smallest admissible set wins, as in the released code).

``centroid-squared``
    The paper's wording: ``sum_{p not in A} |p - centroid(A)|^2``. Square metres.

``tdoa-crlb``
    Physically grounded: the sum over passive nodes of the Cramer-Rao bound on
    the 2-D mean squared position error of a passive TDoA fix from the active
    nodes, per unit range noise (i.e. the squared position dilution of
    precision, PDOP^2, dimensionless). For listener p with unit vectors
    ``u_i = (p - a_i)/|p - a_i|`` towards it from the active nodes a_i, the
    Fisher information of the range differences (unknown common emission
    offset eliminated) is ``J = sum u_i u_i^T - (1/k) (sum u_i)(sum u_i)^T``
    and the cost is ``trace(J^-1)``. J is regularised by ``CRLB_EPS * I``
    so that geometries without a fix (k < 3, collinear anchors) get a large
    finite cost (about ``2 / CRLB_EPS``) instead of infinity. Adding an
    active node never increases the bound, which branch and bound uses.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

COSTS: tuple[str, ...] = ("tiers-triangles", "centroid-squared", "tdoa-crlb")

#: Tikhonov regularisation of the TDoA Fisher information (per unit range noise).
CRLB_EPS = 1e-6


def unit_vectors(p2: FloatArray) -> FloatArray:
    """``U[l, i]`` = unit vector from node i to node l (zero where they coincide), shape (n, n, 2)."""
    every = np.arange(p2.shape[0])
    return np.stack(unit_xy(p2, every[:, None], every[None, :]), axis=-1)


def unit_xy(p2: FloatArray, listeners: IntArray, anchors: IntArray) -> tuple[FloatArray, FloatArray]:
    """x and y components of the unit vectors from node ``anchors`` to node ``listeners`` (zero
    where they coincide); the index arrays broadcast as in ``u[listeners, anchors]`` of
    :func:`unit_vectors` (same values). Separate contiguous x / y arrays: several times faster
    than a trailing axis of 2."""
    x, y = p2[:, 0], p2[:, 1]
    dx = x[listeners] - x[anchors]
    dy = y[listeners] - y[anchors]
    norm = np.sqrt(dx * dx + dy * dy)
    far = norm > 1e-12
    if not far.all():
        np.copyto(norm, 1.0, where=~far)
        dx[~far] = 0.0
        dy[~far] = 0.0
    dx /= norm
    dy /= norm
    return dx, dy


def crlb_from_sums(sxx: FloatArray, sxy: FloatArray, syy: FloatArray,
                   mx: FloatArray, my: FloatArray, k: int) -> FloatArray:
    """trace(J^-1) of the regularised TDoA Fisher information from the sums over anchors.

    ``sxx, sxy, syy`` are sums of u u^T entries, ``mx, my`` the sums of u; k anchors.
    """
    inv_k = 1.0 / k
    jxx = sxx - mx * mx * inv_k + CRLB_EPS
    jyy = syy - my * my * inv_k + CRLB_EPS
    jxy = sxy - mx * my * inv_k
    det = jxx * jyy - jxy * jxy
    return (jxx + jyy) / det


def set_cost(p2: FloatArray, active: tuple[int, ...], cost: str) -> float:
    """Cost of one active set (reference implementation, loops over triangles in lexicographic order)."""
    return float(batch_cost(p2, np.asarray([active], dtype=np.intp), cost)[0])


def _passive_table(n: int, sets: IntArray) -> IntArray:
    mask = np.ones((sets.shape[0], n), dtype=bool)
    mask[np.arange(sets.shape[0])[:, None], sets] = False
    return np.nonzero(mask)[1].reshape(sets.shape[0], n - sets.shape[1])


def batch_cost(p2: FloatArray, sets: IntArray, cost: str) -> FloatArray:
    """Costs of many active sets at once. ``sets`` is (S, k), rows sorted; returns (S,)."""
    n = p2.shape[0]
    s, k = sets.shape
    if k == n:
        return np.zeros(s)
    passive = _passive_table(n, sets)
    if cost == "tiers-triangles":
        if k < 3:
            return np.zeros(s)
        from itertools import combinations

        tri_local = np.asarray(list(combinations(range(k), 3)), dtype=np.intp)  # (t, 3)
        tris = sets[:, tri_local]  # (S, t, 3)
        cent = p2[tris].sum(axis=2) / 3.0  # (S, t, 2)
        diff = cent[:, :, None, :] - p2[passive][:, None, :, :]  # (S, t, m, 2)
        d = np.sqrt((diff * diff).sum(axis=-1))
        return d.reshape(s, -1).sum(axis=1)
    if cost == "centroid-squared":
        cen = p2[sets].sum(axis=1) / k  # (S, 2)
        diff = p2[passive] - cen[:, None, :]
        return (diff * diff).sum(axis=-1).sum(axis=1)
    if cost == "tdoa-crlb":
        ux, uy = unit_xy(p2, passive[:, :, None], sets[:, None, :])  # (S, m, k): from anchor to listener
        val = crlb_from_sums((ux * ux).sum(-1), (ux * uy).sum(-1), (uy * uy).sum(-1),
                             ux.sum(-1), uy.sum(-1), k)
        return val.sum(axis=1)
    raise ValueError(f"unknown cost {cost!r}; choose one of {COSTS}")
