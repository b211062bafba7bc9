"""Straight Python port of the released TIERS node-selection loop (for tests and benchmarks).

Same algorithm as ``scripts/node_select`` of TIERS/active-passive-uwb-ros,
written anew: for every k-combination of node indices (itertools order), the
passive nodes are the rest; for every 3-combination of the active nodes the
2-D centroid is formed and the Euclidean distances of all passive nodes to it
are accumulated one by one; the list of (active, passive, error) is sorted
stably by error and the first entry wins (so exact ties go to the
lexicographically smallest set). The one addition: combinations that do not
contain every node of ``always_active`` are skipped (the released code has no
such option; uwbledger's frame nodes use it).

Positions are metres (x, y used; z ignored), 0-based node indices.
"""

from __future__ import annotations

import itertools
from operator import itemgetter
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike


def baseline_allocate(positions: ArrayLike, k: int, always_active: Sequence[int] = ()
                      ) -> tuple[tuple[int, ...], tuple[int, ...], float]:
    """Return ``(active, passive, error)`` like the released code (tiers-triangles cost only)."""
    pos = np.asarray(positions, dtype=float)
    node_ids = list(range(pos.shape[0]))
    xy = [np.array([pos[i, 0], pos[i, 1]]) for i in node_ids]
    must = set(always_active)
    results = []
    for anchors in itertools.combinations(node_ids, k):
        anchors = list(anchors)
        if not must.issubset(anchors):
            continue
        tdoa_nodes = list(set(node_ids) - set(anchors))
        error = 0
        for triangle in itertools.combinations(anchors, 3):
            x1, x2, x3 = xy[triangle[0]][0], xy[triangle[1]][0], xy[triangle[2]][0]
            y1, y2, y3 = xy[triangle[0]][1], xy[triangle[1]][1], xy[triangle[2]][1]
            centroid = [(x1 + x2 + x3) / 3, (y1 + y2 + y3) / 3]
            for node in tdoa_nodes:
                err = np.linalg.norm(np.array(centroid) - np.array(xy[node]))
                error = err + error
        results.append([anchors, tdoa_nodes, error])
    results = sorted(results, key=itemgetter(2), reverse=False)
    best = results[0]
    return tuple(best[0]), tuple(sorted(best[1])), float(best[2])
