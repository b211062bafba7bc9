"""Is a passive (TDoA) fix geometrically supported? Flag + reason per listener.

A TDoA fix is only as good as the geometry of the active nodes it hears:
outside their convex hull the hyperbolae meet at shallow angles (the fix runs
off along the poorly determined direction), with three anchors two exact
solutions can exist, and a badly conditioned solve can report a confident
covariance in the wrong basin. :func:`check_passive_fixes` flags a fix when

* it lies more than ``max_outside_m`` outside the active nodes' convex hull
  (Euclidean distance to the hull polygon, metres);
* the geometry at the fix is ill-conditioned: the dilution of precision of
  the TDoA pairs, ``sqrt(trace((J^T J)^-1))`` with J the rows
  ``u_j - u_i`` of unit vectors from the anchors (horizontal part), exceeds
  ``max_gdop``, or J^T J is singular;
* it is inconsistent with the node's own recent track: farther from the
  predicted position than ``track_gate`` combined standard deviations and
  than ``min_track_dev_m``.

A flagged fix is not to be published as a good position nor used as-is by
role allocation; the reasons say which tests failed. Metres, the relative
frame of the anchors. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.localization.estimate import geometry_rank

#: defaults (see the module docstring); GDOP measured in the tests on a 4 m x 3.5 m square of anchors
MAX_OUTSIDE_M = 1.0
MAX_GDOP = 8.0
TRACK_GATE = 4.0
MIN_TRACK_DEV_M = 0.5


@dataclass(frozen=True)
class FixValidity:
    ok: np.ndarray  #: (L,) bool, the fix is geometrically supported
    reason: tuple[str, ...]  #: per listener: "ok" or the failed tests joined by "; "
    outside_m: np.ndarray  #: (L,) distance outside the active hull (0 inside), metres
    gdop: np.ndarray  #: (L,) TDoA dilution of precision at the fix (inf if singular)
    track_dev_m: np.ndarray  #: (L,) distance to the predicted position (NaN if no prediction), metres


def hull_outside_distance(anchors_xy: ArrayLike, points_xy: ArrayLike) -> np.ndarray:
    """(L,) Euclidean distance (m) of each point outside the convex hull of the anchors (0 inside).

    Fewer than 3 anchors or collinear ones: the distance to their segment hull (so never 0 off it).
    """
    A = np.asarray(anchors_xy, float)[:, :2]
    X = np.asarray(points_xy, float).reshape(-1, 2)
    if len(A) >= 3 and geometry_rank(A) >= 2:
        from scipy.spatial import ConvexHull

        h = ConvexHull(A)
        ring = A[h.vertices]
        inside = np.all(X @ h.equations[:, :2].T + h.equations[:, 2] <= 1e-9, axis=1)
    else:
        order = np.argsort(A[:, 0] + 1e-6 * A[:, 1])
        ring = A[order[[0, -1]]] if len(A) > 1 else A
        inside = np.zeros(len(X), bool)
    a, b = ring, np.roll(ring, -1, axis=0)
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(1), 1e-300)
    t = np.clip(((X[:, None] - a[None]) * ab[None]).sum(-1) / L2, 0, 1)
    d = np.linalg.norm(X[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)
    return np.where(inside, 0.0, d)


def tdoa_gdop(anchors: ArrayLike, pairs: ArrayLike, points: ArrayLike) -> np.ndarray:
    """(L,) horizontal TDoA DOP at each point for the anchor ``pairs`` (P, 2); inf where singular.

    anchors (k, 3) and points (L, 3) metres (heights used for the unit vectors).
    """
    A = np.asarray(anchors, float)
    X = np.asarray(points, float).reshape(-1, 3)
    pr = np.asarray(pairs, int).reshape(-1, 2)
    v = X[:, None, :] - A[None]  # (L, k, 3)
    u = v / np.maximum(np.linalg.norm(v, axis=-1), 1e-9)[..., None]
    J = u[:, pr[:, 1], :2] - u[:, pr[:, 0], :2]  # (L, P, 2)
    H = np.einsum("lpi,lpj->lij", J, J)
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    tr = H[:, 0, 0] + H[:, 1, 1]
    good = det > 1e-10 * np.maximum(tr, 1e-300) ** 2
    return np.where(good, np.sqrt(np.where(good, tr / np.where(good, det, 1.0), 0.0)), np.inf)


def check_passive_fixes(fixes: ArrayLike, anchors: ArrayLike, pairs: ArrayLike, *,
                        predicted_xy: ArrayLike | None = None, predicted_sigma_m: ArrayLike | None = None,
                        fix_sigma_m: ArrayLike | None = None, max_outside_m: float = MAX_OUTSIDE_M,
                        max_gdop: float = MAX_GDOP, track_gate: float = TRACK_GATE,
                        min_track_dev_m: float = MIN_TRACK_DEV_M) -> FixValidity:
    """Flag geometrically unsupported passive fixes; see the module docstring.

    fixes (L, 3) m; anchors (k, 3) m (active nodes' positions this tick);
    pairs (P, 2) anchor indices heard; predicted_xy (L, 2) m and
    predicted_sigma_m (L,) from the node's track (NaN/inf = none);
    fix_sigma_m (L,) the fix's own planar standard deviation (default 0).
    """
    X = np.asarray(fixes, float).reshape(-1, 3)
    L = len(X)
    out = hull_outside_distance(np.asarray(anchors, float)[:, :2], X[:, :2])
    gd = tdoa_gdop(anchors, pairs, X) if len(np.asarray(pairs).reshape(-1, 2)) else np.full(L, np.inf)
    dev = np.full(L, np.nan)
    bad_track = np.zeros(L, bool)
    if predicted_xy is not None:
        P = np.asarray(predicted_xy, float).reshape(L, 2)
        sp = np.full(L, np.inf) if predicted_sigma_m is None else np.broadcast_to(
            np.asarray(predicted_sigma_m, float), (L,))
        sf = np.zeros(L) if fix_sigma_m is None else np.broadcast_to(np.asarray(fix_sigma_m, float), (L,))
        have = np.isfinite(P).all(1) & np.isfinite(sp)
        dev = np.where(have, np.hypot(*(X[:, :2] - np.where(have[:, None], P, 0.0)).T), np.nan)
        gate = np.maximum(track_gate * np.sqrt(np.where(have, sp, 0.0) ** 2 + np.nan_to_num(sf, posinf=0.0) ** 2),
                          min_track_dev_m)
        bad_track = have & (dev > gate)
    bad_out = out > max_outside_m
    bad_gd = ~(gd <= max_gdop)
    reasons = []
    for q in range(L):
        r = []
        if bad_out[q]:
            r.append(f"{out[q]:.2f} m outside the active hull (> {max_outside_m:g} m)")
        if bad_gd[q]:
            r.append(f"ill-conditioned: TDoA DOP {gd[q]:.3g} > {max_gdop:g}")
        if bad_track[q]:
            r.append(f"inconsistent with its track: {dev[q]:.2f} m from the predicted position")
        reasons.append("; ".join(r) if r else "ok")
    ok = ~(bad_out | bad_gd | bad_track)
    return FixValidity(ok, tuple(reasons), out, gd, dev)
