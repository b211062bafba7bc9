"""Which active nodes a tick's ranges can determine at all (graph coverage, before any solve).

A free node of the relative frame needs at least three ranges to nodes that are themselves
determined (fewer leave a flip or a circle of solutions); the frame's origin and axis nodes
(rows 0 and 1) are kept regardless, they define the frame. When every node has enough ranges
(the usual 5 Hz tick: k active nodes and every pair ranged) nothing is dropped. When the
active set is large and the tick's exchanges cover few pairs -- Algorithm 1's first tick at
large n, all n nodes active with f_uwb / loop_hz exchanges over n (n - 1) / 2 pairs -- most
nodes have no range at all, and a joint solve over all of them only costs time.
"""

from __future__ import annotations

import numpy as np


def rigid_core(R: np.ndarray, min_ranges: int = 3) -> np.ndarray | None:
    """Rows of the (k, k) range matrix ``R`` (m, NaN = missing) worth solving, or None for all.

    Repeatedly drops every row other than 0 and 1 with fewer than ``min_ranges`` finite
    ranges to the rows still kept (the (min_ranges)-core of the range graph, frame rows kept).
    Returns a boolean mask, or None when no row is dropped (the common case, one check).
    """
    have = np.isfinite(R)
    np.fill_diagonal(have, False)
    deg = have.sum(axis=1)
    if deg.min(initial=min_ranges) >= min_ranges:
        return None
    keep = np.ones(len(R), bool)
    while True:
        drop = keep & (deg < min_ranges)
        drop[:2] = False
        if not drop.any():
            break
        keep &= ~drop
        deg -= have[:, drop].sum(axis=1)
    return keep
