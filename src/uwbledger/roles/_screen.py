"""Rigorous, cheap lower bounds of Weber sums ``F(c) = sum_p |p - c|`` (private to the heuristic).

The heuristic's ``tiers-triangles`` scans need ``F`` over the passive nodes at
every new triangle centroid, ``(n - k) C(k - 1, 2)``-ish points of ``n`` terms
each (10^6 distances at n = 200, 7 * 10^6 at n = 500). Most swaps are far from
improving, so a lower bound that is cheap and tight enough excludes them and
only the few remaining columns are evaluated exactly.

The bound: ``F`` is convex, so every tangent plane lies below it:
``F(c) >= F(g) + grad F(g) . (c - g)`` for *any* point ``g`` (term by term this
is Cauchy-Schwarz, ``|p - c| >= u . (p - c)`` with ``u = (p - g)/|p - g|``; a
node at ``g`` itself contributes the valid subgradient 0). ``F`` and its
gradient are evaluated exactly (float64, direct differences) at the points of
a regular grid, lazily (only at grid points nearest to some query) and cached
for the whole solve; a query takes the tangent plane at its nearest grid
point, whose error is second order in the distance (at most half a cell
diagonal). The grid is only a device for choosing ``g`` near ``c``: the
inequality holds for any ``g``, so look-up rounding or clipping cannot make a
bound invalid, only looser. (Measured on the swarm layouts: the largest of the
four corner planes is tighter, but costs more per query than it saves.)

Excluding a few nodes E (the active set) from the sum is exact arithmetic on
the grid values: ``F_{P \\ E}(g) = F_P(g) - sum_{e in E} |e - g|`` (same for the
gradient), so one grid over all n nodes serves every active set.

Why by hand: no library offers rigorous bounds of a sum of Euclidean
distances; scipy's KD-trees answer nearest-neighbour and radius queries, not
distance sums with a proof.

Float rounding: every value is a float64 sum of at most ~n terms of magnitude
<= the layout's diameter D, so its absolute error is below ``n * 4 eps * D``
(eps = 2^-53), about ``1e-13 D`` at n = 500, and each incremental exclusion
update adds one node's plane with an error of a few eps D; callers add a
margin many orders of magnitude larger (see ``heuristic.BOUND_MARGIN_PER_TERM``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: grid spacing as a multiple of the mean node spacing sqrt(area / n) (bounding box):
#: 0.6 gives ~0.9 m on the swarm layouts (2.5 m^2 per node); the bound's error grows as the
#: square of the spacing, the number of exactly evaluated grid points as its inverse square.
GRID_SPACING_FACTOR = 0.6
#: distances per block when evaluating grid points / exact sums (fits in cache)
_BLOCK = 65536


def weber_sums(px: FloatArray, py: FloatArray, cx: FloatArray, cy: FloatArray) -> FloatArray:
    """Exact ``sum_i |(px_i, py_i) - c|`` (metres) for every point c = (cx[j], cy[j]), float64.

    ``px``, ``py``: the listeners' coordinates (1-D, contiguous); ``cx``, ``cy``: 1-D. Direct
    differences (no ``|c|^2 - 2 c.p + |p|^2`` expansion, so no cancellation), evaluated in
    cache-sized blocks; each point's sum runs over the listeners in the given order, so it does
    not depend on which other points are evaluated with it.
    """
    m = cx.shape[0]
    out = np.empty(m)
    if len(px) == 0:
        out[:] = 0.0
        return out
    block = max(1, _BLOCK // len(px))
    for i in range(0, m, block):
        j = min(i + block, m)
        dx = cx[i:j, None] - px
        dy = cy[i:j, None] - py
        dx *= dx
        dy *= dy
        dx += dy
        np.sqrt(dx, out=dx)
        dx.sum(axis=1, out=out[i:j])
    return out


class TangentGrid:
    """Lazy grid of exact ``F_all(g) = sum_{all nodes} |p - g|`` and its gradient; tangent-plane bounds.

    ``p2``: (n, 2) node positions in metres (any frame; the heuristic passes them centred).
    The grid covers the nodes' bounding box (every triangle centroid lies in it).
    """

    def __init__(self, p2: FloatArray) -> None:
        self.p2 = p2
        n = p2.shape[0]
        lo = p2.min(axis=0)
        ext = p2.max(axis=0) - lo
        h = GRID_SPACING_FACTOR * max(math.sqrt(float(ext[0] * ext[1]) / n), float(ext.max()) / n)
        if not (h > 0.0 and math.isfinite(h)):
            h = 1.0  # all nodes coincide: any spacing is as good
        h = max(h, 1e-280)  # keeps 1 / h finite (sub-femtometre layouts get a coarser grid)
        self.h = h
        self.origin = lo
        # at most ~ (1/0.6)^2 n + O(sqrt(n) + n) cells by the choice of h
        self.nx = int(ext[0] // h) + 2
        self.ny = int(ext[1] // h) + 2
        size = self.nx * self.ny
        # tangent planes a0 + ax x + ay y, rows (a0, ax, ay), of F over all nodes (``full``) and
        # over all nodes but the current exclusion set (``planes``), valid where ``have``
        self.full = np.zeros((3, size))
        self.planes = np.zeros((3, size))
        self.have = np.zeros(size, dtype=bool)
        ii, jj = np.divmod(np.arange(size), self.ny)
        self.gpx = lo[0] + ii * h
        self.gpy = lo[1] + jj * h
        self.excl: frozenset[int] = frozenset()
        self.excl_sum = np.zeros((3, size))  # sum of the excluded nodes' own planes
        self._node_planes: dict[int, FloatArray] = {}
        self._all = np.arange(size)
        self.evaluated = 0  # grid points evaluated exactly so far (a work count)

    def _term_planes(self, nodes: IntArray, g: IntArray) -> FloatArray:
        """(3, len(g)): the summed tangent planes of ``|p - x|`` for p in ``nodes`` at grid points g.

        The plane of one term at g is ``r + u . (x - g)`` with ``r = |g - p|`` and its gradient
        ``u = (g - p)/r``; summed: ``(F - U . g) + U . x`` with ``F = sum r``, ``U = sum u``.
        A node exactly at g contributes the subgradient 0 (r = 0 there, so dx = dy = 0 / 1).
        """
        gx = self.gpx[g]
        gy = self.gpy[g]
        dx = gx[:, None] - self.p2[nodes, 0]
        dy = gy[:, None] - self.p2[nodes, 1]
        r = dx * dx
        r += dy * dy
        np.sqrt(r, out=r)
        out = np.empty((3, len(g)))
        r.sum(axis=1, out=out[0])
        np.add(r, r == 0.0, out=r)
        dx /= r
        dy /= r
        dx.sum(axis=1, out=out[1])
        dy.sum(axis=1, out=out[2])
        out[0] -= out[1] * gx
        out[0] -= out[2] * gy
        return out

    def _ensure(self, miss: IntArray) -> None:
        """Evaluate F over all nodes (and its tangent plane) exactly at the grid points ``miss``."""
        u = np.unique(miss)
        every = np.arange(self.p2.shape[0])
        block = max(1, (_BLOCK // 4) // len(every))
        for i in range(0, len(u), block):
            g = u[i:i + block]
            self.full[:, g] = self._term_planes(every, g)
        self.planes[:, u] = self.full[:, u] - self.excl_sum[:, u]
        self.have[u] = True
        self.evaluated += len(u)

    def _node_plane(self, e: int) -> FloatArray:
        """(3, size): the tangent planes of ``|p_e - x|`` at every grid point (cached per node)."""
        pl = self._node_planes.get(e)
        if pl is None:
            pl = self._node_planes[e] = self._term_planes(np.asarray([e], dtype=np.intp), self._all)
        return pl

    def _set_exclusion(self, exclude: IntArray) -> None:
        new = frozenset(exclude.tolist())
        if new == self.excl:
            return
        add, rem = new - self.excl, self.excl - new
        if len(add) + len(rem) < len(new):  # a swap or two: update by the changed nodes
            for e in sorted(add):
                self.excl_sum += self._node_plane(e)
            for e in sorted(rem):
                self.excl_sum -= self._node_plane(e)
        else:  # from scratch (also bounds the rounding drift of the updates)
            self.excl_sum[:] = 0.0
            for e in sorted(new):
                self.excl_sum += self._node_plane(e)
        np.subtract(self.full, self.excl_sum, out=self.planes)  # garbage where not ``have``: unread
        self.excl = new

    def lower_bounds(self, cx: FloatArray, cy: FloatArray, exclude: IntArray) -> FloatArray:
        """Proven lower bounds of ``sum_{p not in exclude} |p - c|`` for every point c = (cx, cy).

        ``cx``, ``cy``: 1-D coordinate arrays (metres). Up to float rounding (see the module
        docstring), each returned value is <= the exact sum.
        """
        self._set_exclusion(exclude)
        inv_h = 1.0 / self.h
        ny = self.ny
        # nearest grid point, clipped to the grid (centroids lie in the nodes' bounding box up to
        # rounding, and any grid point would give a valid bound anyway)
        fi = (cx - self.origin[0]) * inv_h
        np.rint(fi, out=fi)
        np.clip(fi, 0, self.nx - 1, out=fi)
        fj = (cy - self.origin[1]) * inv_h
        np.rint(fj, out=fj)
        np.clip(fj, 0, ny - 1, out=fj)
        g = fi.astype(np.intp)
        g *= ny
        g += fj.astype(np.intp)
        miss = g[~self.have.take(g)]
        if miss.size:
            self._ensure(miss)
        val = self.planes[0].take(g)
        val += self.planes[1].take(g) * cx
        val += self.planes[2].take(g) * cy
        return val
