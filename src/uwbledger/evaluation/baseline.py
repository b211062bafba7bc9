"""The same-run baseline any user tries first: classical MDS of each snapshot of all ranges, scored frame-free.

Per snapshot (one per tick), classical MDS (:func:`uwbledger.localization.mds.mds_series`) of the
bias-corrected ranges among *all* nodes -- every pair, as if every node were active -- one
handedness for the run chosen from the snapshots themselves (no reference data), then scored
exactly like the chains (:func:`uwbledger.evaluation.relative.relative_errors`: per tick, best
rigid 2-D fit onto the reference, mirror once per run) over the same mobile nodes.

Metres; pure numpy, no I/O.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.evaluation.relative import relative_errors
from uwbledger.localization.mds import mds_series


def pair_bias_matrix(node_ids: Sequence[int], pair_bias: Any) -> np.ndarray:
    """(n, n) metres to subtract from each pair's range: ``pair_bias(i, j)`` for ids i != j, 0 on the diagonal."""
    ids = [int(i) for i in node_ids]
    n = len(ids)
    B = np.zeros((n, n))
    for a in range(n):
        for b in range(a + 1, n):
            B[a, b] = B[b, a] = float(pair_bias(ids[a], ids[b]))
    return B


def mds_baseline(snapshots: ArrayLike, bias: ArrayLike, z: ArrayLike, truth: ArrayLike, node_ids: Sequence[int],
                 scored: ArrayLike, *, ranges: str, bias_note: str) -> dict[str, Any]:
    """The baseline's figures for ``summary.json`` (``relative.baseline_mds``).

    snapshots (T, n, n) raw ranges, m (NaN = none young enough); bias (n, n) m subtracted from them;
    z (n,) antenna heights, m; truth (T, n, 3) reference, m; scored (n,) bool: the nodes scored
    (the run's mobile nodes). ``ranges`` / ``bias_note``: where the ranges and the bias came from
    (stated in the result).
    """
    S = np.asarray(snapshots, float) - np.asarray(bias, float)[None]
    xy, ok = mds_series(np.where(np.isfinite(S), np.maximum(S, 0.0), np.nan), z)
    T, n = ok.shape[0], len(node_ids)
    est = np.concatenate([xy, np.zeros((T, n, 1))], axis=-1)
    mask = np.asarray(scored, bool)
    valid = ok[:, None] & mask[None, :]
    err = relative_errors(est, truth, node_ids, valid=valid).as_dict()
    err["per_node_m"] = {k: v for k, v in err["per_node_m"].items() if mask[[int(i) for i in node_ids].index(int(k))]}
    err.pop("per_role_m", None)
    err.pop("samples_per_role", None)
    return {"measures": ("same-run baseline: classical MDS per tick of the bias-corrected ranges among all nodes "
                         "(every pair, as if every node were active), one handedness per run from the snapshots "
                         "alone; then scored as the chains: " + err.pop("measures")),
            "ranges": ranges, "bias": bias_note, "snapshots_solved": int(ok.sum()), "snapshots_total": int(T),
            **err}
