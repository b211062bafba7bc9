"""Best rigid 2-D fit (rotation + translation, no scale, no reflection) of point sets.

The closed form of the 2-D Kabsch/Umeyama problem: with centred point sets e
and r (weights w), the rotation angle is ``atan2(sum w e x r, sum w e . r)``.
Written out (a few vectorised lines over many point sets at once) rather than
one SVD call per set. Metres in, metres out; pure numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def rigid_fit_2d(est: ArrayLike, ref: ArrayLike, weights: ArrayLike | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (2, 2) and translation t (2,) minimising sum w |R e + t - r|^2 (no reflection, no scale).

    est, ref: (m, 2) metres (extra columns ignored); weights (m,) >= 0, default 1.
    """
    e = np.asarray(est, float)[:, :2]
    r = np.asarray(ref, float)[:, :2]
    w = np.ones(len(e)) if weights is None else np.asarray(weights, float)
    R, t = batched_rigid_fit_2d(e[None], r[None], w[None])
    return R[0], t[0]


def batched_rigid_fit_2d(e: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched :func:`rigid_fit_2d`: e, r (T, m, 2), w (T, m) -> R (T, 2, 2), t (T, 2)."""
    sw = np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    ce = (w[..., None] * e).sum(axis=1) / sw
    cr = (w[..., None] * r).sum(axis=1) / sw
    e0, r0 = e - ce[:, None], r - cr[:, None]
    dot = (w * (e0 * r0).sum(-1)).sum(axis=1)
    crs = (w * (e0[..., 0] * r0[..., 1] - e0[..., 1] * r0[..., 0])).sum(axis=1)
    th = np.arctan2(crs, dot)
    c, s = np.cos(th), np.sin(th)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    t = cr - np.einsum("tij,tj->ti", R, ce)
    return R, t
