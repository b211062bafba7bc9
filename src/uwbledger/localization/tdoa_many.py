"""Many passive TDoA listeners at once when their warm-started solve was rejected.

:func:`uwbledger.localization.warmstart.tdoa_batch` solves every listener of a tick from its
previous position and rejects a fix whose residual is implausible (e.g. a chain without range
bias calibration, whose anchors are a few centimetres off) or that did not converge. The
scalar fallback, :func:`uwbledger.localization.tdoa_locate`, costs a few milliseconds per
listener (Python and scipy per call), which at a few hundred listeners is most of a tick.
:func:`tdoa_locate_many` applies the scalar solver's decision rule to all of them at once,
with the same vectorised damped Gauss-Newton (IRLS for robust losses) as ``tdoa_batch``:

* two starts per listener: its prior and the centroid of the anchors it hears;
* each run to convergence without the residual plausibility test (``tdoa_locate`` has none);
* per listener the lower-cost converged solution; if the other start found a distinct
  solution (> 5 cm away) fitting within ``sigma_m^2`` of it, the one nearer the prior (the
  hyperbolae cross twice; ``tdoa_locate`` with a prior chooses so too);
* a solution farther than 5 x the anchors' span from their centroid has run off along an
  asymptote: not a fix; an ill-conditioned normal matrix: not a fix.

Listeners it does not fix are left to the scalar solver by the caller. Frame: the relative
UWB frame, metres; planar, each listener's height known.
"""

from __future__ import annotations

import numpy as np

from uwbledger.localization.warmstart import BatchResult, tdoa_batch

#: the solution of the second start is a different one if it lies farther than this (m)
DISTINCT_M = 0.05
#: a fix farther than this many anchor spans from the anchors' centroid has run off
RUN_OFF_SPANS = 5.0


def tdoa_locate_many(anchors: np.ndarray, pairs: np.ndarray, diffs: np.ndarray, x0: np.ndarray, z: np.ndarray, *,
                     loss: str = "linear", f_scale: float = 0.1, sigma_m: float = 0.05,
                     iters: int = 40) -> BatchResult:
    """TDoA fixes of L listeners from two starts each (see the module docstring).

    anchors (k, 3) m; pairs (P, 2) anchor indices (i, j); diffs (L, P) measured
    ``|x - a_j| - |x - a_i|`` (m), NaN = missing; x0 (L, 2) priors, m; z (L,) heights, m.
    Returns positions (L, 3) (the prior where ``ok`` is False), covariances, ok, residual RMS.
    """
    A = np.asarray(anchors, float)
    pr = np.asarray(pairs, int)
    D = np.asarray(diffs, float)
    L = D.shape[0]
    prior = np.asarray(x0, float).reshape(L, 2)
    heard = np.zeros((L, len(A)))
    fin = np.isfinite(D)
    np.add.at(heard.T, pr[:, 0], fin.T)
    np.add.at(heard.T, pr[:, 1], fin.T)
    heard = heard > 0
    cnt = np.maximum(heard.sum(axis=1), 1)
    centroid = (heard.astype(float) @ A[:, :2]) / cnt[:, None]
    kw = dict(loss=loss, f_scale=f_scale, sigma_m=sigma_m, iters=iters, max_rms_sigma=np.inf)
    one = tdoa_batch(A, pr, D, prior, z, **kw)
    two = tdoa_batch(A, pr, D, centroid, z, **kw)
    cost1 = np.where(one.ok, one.rms ** 2, np.inf)
    cost2 = np.where(two.ok, two.rms ** 2, np.inf)
    n_used = np.maximum(fin.sum(axis=1), 1)
    take2 = cost2 < cost1
    best = np.where(take2, cost2, cost1)
    other = np.where(take2, cost1, cost2)
    d12 = np.hypot(one.pos[:, 0] - two.pos[:, 0], one.pos[:, 1] - two.pos[:, 1])
    # chi^2 difference below 1 (costs here are mean squares: sum = mean x count)
    both = np.isfinite(other)  # both starts converged (then best is finite too)
    gap = np.where(both, other, 0.0) - np.where(both, best, 0.0)
    tie = both & (d12 > DISTINCT_M) & (gap * n_used <= max(sigma_m ** 2, 1e-12))
    near2 = (np.hypot(two.pos[:, 0] - prior[:, 0], two.pos[:, 1] - prior[:, 1])
             < np.hypot(one.pos[:, 0] - prior[:, 0], one.pos[:, 1] - prior[:, 1]))
    take2 = np.where(tie, near2, take2)
    pos = np.where(take2[:, None], two.pos, one.pos)
    cov = np.where(take2[:, None, None], two.cov_xy, one.cov_xy)
    rms = np.where(take2, two.rms, one.rms)
    ok = np.where(take2, two.ok, one.ok)
    span = float(np.max(np.hypot(A[:, None, 0] - A[None, :, 0], A[:, None, 1] - A[None, :, 1]))) if len(A) else 0.0
    off = np.hypot(pos[:, 0] - centroid[:, 0], pos[:, 1] - centroid[:, 1])
    ok &= (off <= RUN_OFF_SPANS * span) & np.isfinite(cov[:, 0, 0]) & np.isfinite(cov[:, 1, 1])
    pos = pos.copy()
    pos[~ok, :2] = prior[~ok]
    pos[:, 2] = z
    return BatchResult(pos=pos, cov_xy=cov, ok=ok, rms=rms)
