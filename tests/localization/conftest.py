from __future__ import annotations

import numpy as np


def dist_matrix(P: np.ndarray) -> np.ndarray:
    return np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)


def min_sep(P: np.ndarray) -> float:
    D = dist_matrix(P[:, :2])
    return float(D[np.triu_indices(len(P), 1)].min()) if len(P) > 1 else np.inf


def planar_spread(P: np.ndarray) -> float:
    """Smallest singular value of the centred planar point set (m): 0 for collinear points."""
    c = P[:, :2] - P[:, :2].mean(axis=0)
    return float(np.linalg.svd(c, compute_uv=False)[-1])
