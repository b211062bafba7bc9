"""Classical multidimensional scaling (MDS) of one snapshot of ranges: the baseline any user tries first.

Given the (bias-corrected) ranges among all nodes of one snapshot, classical
(Torgerson) MDS double-centres the squared distances and takes the two
leading eigenvectors: planar coordinates determined up to a rigid motion and
a mirror -- so it is scored frame-free (:mod:`uwbledger.evaluation`). Known
antenna heights are removed first (horizontal distance
``sqrt(r^2 - dz^2)``). Missing pairs are filled with the shortest path through
measured ones (an upper bound, as in Isomap) when the graph is connected.

Metres in, metres out; pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.sparse.csgraph import shortest_path


@dataclass(frozen=True)
class MdsResult:
    xy: np.ndarray  #: (n, 2) planar coordinates, metres, arbitrary rigid frame; finite
    ok: bool  #: False: too few nodes / disconnected ranges / degenerate (xy is then zeros)
    reason: str
    stress_m: float  #: RMS of (fitted distance - input distance) over the measured pairs, metres
    filled_pairs: int  #: missing pairs filled by shortest paths


def horizontal_ranges(R: ArrayLike, z: ArrayLike | float = 0.0) -> np.ndarray:
    """(n, n) horizontal distances from 3-D ranges R (m, NaN = missing) and heights z (m)."""
    Rm = np.asarray(R, float)
    zz = np.broadcast_to(np.asarray(z, float), (Rm.shape[0],))
    dz2 = (zz[:, None] - zz[None, :]) ** 2
    return np.sqrt(np.maximum(Rm * Rm - dz2, 0.0))


def classical_mds(R: ArrayLike, z: ArrayLike | float = 0.0) -> MdsResult:
    """Planar classical MDS of one snapshot: R (n, n) symmetric ranges, metres, NaN = missing."""
    D = horizontal_ranges(R, z)
    n = D.shape[0]
    if D.shape != (n, n) or n < 3:
        return MdsResult(np.zeros((max(n, 0), 2)), False, f"need >= 3 nodes with a square range matrix, got {D.shape}",
                         float("inf"), 0)
    D = 0.5 * (np.where(np.isfinite(D), D, np.nan) + np.where(np.isfinite(D.T), D.T, np.nan))
    D = np.where(np.isnan(D), np.where(np.isfinite(D.T), D.T, np.nan), D)
    meas = np.isfinite(D)
    np.fill_diagonal(meas, False)
    missing = int((~meas[np.triu_indices(n, 1)]).sum())
    if missing:
        G = np.where(meas, D, 0.0)  # csgraph: 0 = no edge
        G[meas & (G == 0)] = 1e-9
        full = shortest_path(G, method="D", directed=False)
        if not np.all(np.isfinite(full)):
            return MdsResult(np.zeros((n, 2)), False, "ranges do not connect every node", float("inf"), missing)
        D = np.where(meas, D, full)
    np.fill_diagonal(D, 0.0)
    J = np.eye(n) - 1.0 / n
    B = -0.5 * J @ (D * D) @ J
    w, V = np.linalg.eigh(B)
    lead = w[-2:][::-1]
    if not (lead[1] > 1e-9 * max(lead[0], 1e-300)):
        return MdsResult(np.zeros((n, 2)), False, "ranges are (nearly) collinear: no planar configuration",
                         float("inf"), missing)
    xy = V[:, -2:][:, ::-1] * np.sqrt(lead)
    fit = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    iu = np.triu_indices(n, 1)
    m = meas[iu]
    stress = float(np.sqrt(np.mean((fit[iu][m] - D[iu][m]) ** 2))) if m.any() else float("inf")
    return MdsResult(xy, True, "ok", stress, missing)


def mds_series(snapshots: ArrayLike, z: ArrayLike | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Classical MDS of every snapshot (T, n, n), each oriented like the previous good one.

    MDS fixes each snapshot only up to a rigid motion *and a mirror*; a
    sequence scored with one mirror per run needs consistent handedness, so
    each snapshot is reflected when its mirror image fits the previous
    snapshot's configuration better (no reference data used). Returns (xy
    (T, n, 2) metres, ok (T,)).
    """
    from uwbledger.localization.rigid import rigid_fit_2d

    S = np.asarray(snapshots, float)
    T, n = S.shape[0], S.shape[1]
    out = np.zeros((T, n, 2))
    ok = np.zeros(T, bool)
    last: np.ndarray | None = None
    zz = np.broadcast_to(np.asarray(z, float), (n,))
    for s in range(T):
        m = classical_mds(S[s], zz)
        if not m.ok:
            continue
        xy = m.xy
        if last is not None:
            fits = []
            for cand in (xy, xy * np.array([1.0, -1.0])):
                Rm, t = rigid_fit_2d(cand, last)
                fits.append((float(((cand @ Rm.T + t - last) ** 2).sum()), cand, Rm, t))
            _, xy, Rm, t = min(fits, key=lambda f: f[0])
            xy = xy @ Rm.T + t
        out[s], ok[s], last = xy, True, xy
    return out, ok
