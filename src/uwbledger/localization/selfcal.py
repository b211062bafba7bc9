"""Range-bias calibration from UWB ranges alone (no motion capture, no surveyed layout).

Model of a range between nodes a and b in snapshot t (metres)::

    r_ab(t) = |p_a(t) - p_b(t)| + beta_ab + noise,   beta = M c

with the per-snapshot positions p(t) unknown (planar, known heights) and the
offsets c shared by every snapshot. ``model`` picks M:

* ``"common"`` -- one bias per range (c has 1 entry, beta_ab = c);
* ``"node"``   -- per-node offsets (beta_ab = c_a + c_b, antenna delays);
* ``"pair"``   -- one bias per pair (beta_ab = c_ab).

Everything is solved jointly by ``scipy.optimize.least_squares`` over the
ranges among all nodes over time. The offsets are observable only through the
redundancy of the ranges (n (n - 1) / 2 ranges fix 2 n - 3 shape parameters per
snapshot), and only if the team's shape changes where that redundancy is
small (n = 4: one spare range per snapshot): the estimator reports each
offset's standard error from the Jacobian (the Schur complement of the
positions, residual variance from the fit) and the condition number, and
calls the model *identified* only when every standard error is at most
``se_max_m``. :func:`calibrate` tries node, then common offsets, and falls
back to a prior (the radio's constant bias) when neither is identified,
saying which it used and why.

Gauge per snapshot: node 0 of the snapshot at the origin, node 1 on +x (the
offsets do not depend on it). Started from classical MDS of the
prior-corrected ranges. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from uwbledger.errors import UwbledgerError
from uwbledger.localization.mds import classical_mds

MODELS = ("common", "node", "pair")
#: an offset counts as identified when its standard error is at most this (m)
SE_MAX_M = 0.03
#: reduced normal matrix condition number above which the model is not identified
COND_MAX = 1e8
#: consecutive snapshots whose ranges change by at most this (median over pairs, m) are one still period
POOL_TOL_M = 0.1


class SelfCalibrationError(UwbledgerError, ValueError):
    """The snapshots cannot be used at all (shape, too few nodes or complete snapshots)."""


@dataclass(frozen=True)
class SelfCalibration:
    """What the calibration found (metres) and what a run should apply.

    ``offsets``: per model entry -- ``{"all": b}`` (common), ``{id: c_i}``
    (node) or ``{(i, j): c_ij}`` (pair); ``se`` the same keys, standard errors.
    ``identified``: every se <= se_max_m and the problem well conditioned.
    ``used``: the model a run applies (``"node"``, ``"common"`` or ``"prior"``),
    ``reason`` one sentence why.
    """

    model: str
    offsets: dict[Any, float]
    se: dict[Any, float]
    sigma_m: float  #: residual standard deviation of the fit
    cond: float
    identified: bool
    used: str
    reason: str
    snapshots_used: int
    snapshots_total: int
    node_ids: tuple[int, ...]
    prior_bias_m: float

    def pair_bias(self, i: int, j: int) -> float:
        """The bias (m) to subtract from a range between nodes i and j under ``used``."""
        if self.used == "prior":
            return self.prior_bias_m
        if self.model == "common":
            return self.offsets["all"]
        if self.model == "node":
            return self.offsets[i] + self.offsets[j]
        return self.offsets[(min(i, j), max(i, j))]

    def node_offsets(self) -> dict[int, float]:
        """Per-node offsets c_i (m) with c_i + c_j the pair bias (common/prior: half of it each)."""
        if self.used == "node":
            return {int(k): float(v) for k, v in self.offsets.items()}
        b = self.prior_bias_m if self.used == "prior" else self.offsets.get("all", self.prior_bias_m)
        if self.used != "prior" and self.model != "common":
            raise ValueError("per-pair offsets have no per-node form")
        return {nid: 0.5 * float(b) for nid in self.node_ids}

    def as_dict(self) -> dict[str, Any]:
        key = (lambda k: k if isinstance(k, str) else (str(k) if isinstance(k, int) else f"{k[0]}-{k[1]}"))
        return {"model": self.model, "used": self.used, "reason": self.reason, "identified": self.identified,
                "offsets_m": {key(k): round(v, 6) for k, v in self.offsets.items()},
                "se_m": {key(k): (round(v, 6) if np.isfinite(v) else None) for k, v in self.se.items()},
                "residual_sigma_m": round(self.sigma_m, 6), "cond": float(f"{self.cond:.3g}"),
                "snapshots_used": self.snapshots_used, "snapshots_total": self.snapshots_total,
                "prior_bias_m": self.prior_bias_m}


def _design(n: int, model: str) -> tuple[np.ndarray, list[Any]]:
    """M (E, q) mapping offsets to the upper-triangle pairs (a < b, row-major) and the offset keys (indices)."""
    a, b = np.triu_indices(n, 1)
    E = len(a)
    if model == "common":
        return np.ones((E, 1)), ["all"]
    if model == "node":
        M = np.zeros((E, n))
        M[np.arange(E), a] = 1.0
        M[np.arange(E), b] = 1.0
        return M, list(range(n))
    if model == "pair":
        return np.eye(E), [(int(x), int(y)) for x, y in zip(a, b)]
    raise ValueError(f"model must be one of {MODELS}, got {model!r}")


def _complete(snapshots: ArrayLike, n_ids: int) -> tuple[np.ndarray, int]:
    S = np.asarray(snapshots, float)
    if S.ndim != 3 or S.shape[1:] != (n_ids, n_ids):
        raise SelfCalibrationError(f"snapshots must be (T, n, n) with n = {n_ids}, got {S.shape}")
    a, b = np.triu_indices(n_ids, 1)
    r = S[:, a, b]
    keep = np.isfinite(r).all(axis=1) & (r > 0).all(axis=1)
    return r[keep], len(S)


def pool_static(r: np.ndarray, tol_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Merge runs of consecutive snapshots whose ranges stay close to the run's first one.

    Close: the median over the pairs of the range change is at most ``tol_m`` and the largest at
    most 3 ``tol_m`` (the median ignores the noise of single pairs, the largest one moving node).

    While the team stands still, separate positions per snapshot are nuisance parameters that grow
    with the data and bias the offsets (the incidental-parameter problem of a nonlinear fit); one
    position set per still period does not. Returns (per-run medians (G, E), run sizes (G,), the
    spread of one snapshot's range about its run's median (1.4826 MAD, m; NaN if no run has two)).
    """
    starts = [0]
    for t in range(1, len(r)):
        dr = np.abs(r[t] - r[starts[-1]])
        if np.median(dr) > tol_m or np.max(dr) > 3 * tol_m:
            starts.append(t)
    bounds = starts + [len(r)]
    med = np.array([np.median(r[s:e], axis=0) for s, e in zip(bounds[:-1], bounds[1:])])
    cnt = np.diff(bounds).astype(float)
    dev = np.concatenate([(r[s:e] - med[g]).reshape(-1) for g, (s, e) in enumerate(zip(bounds[:-1], bounds[1:]))
                          if e - s > 1] or [np.zeros(0)])
    spread = float(1.4826 * np.median(np.abs(dev))) if len(dev) else float("nan")
    return med, cnt, spread


def _init_positions(r: np.ndarray, n: int, prior: float, z: np.ndarray) -> np.ndarray:
    """Per-snapshot gauge parameters (T, 2n - 3) from classical MDS of prior-corrected ranges."""
    a, b = np.triu_indices(n, 1)
    out = np.zeros((len(r), 2 * n - 3))
    for t in range(len(r)):
        R = np.zeros((n, n))
        R[a, b] = R[b, a] = np.maximum(r[t] - prior, 1e-3)
        m = classical_mds(R, z)
        xy = m.xy - m.xy[0]
        ang = np.arctan2(xy[1, 1], xy[1, 0])
        c, s = np.cos(-ang), np.sin(-ang)
        xy = xy @ np.array([[c, -s], [s, c]]).T
        if not m.ok:
            xy = np.column_stack([np.cos(np.arange(n)), np.sin(np.arange(n))]) * np.maximum(r[t].mean(), 0.5)
            xy -= xy[0]
        out[t] = np.concatenate([[xy[1, 0]], xy[2:].reshape(-1)])
    return out


def _positions(theta: np.ndarray, T: int, n: int) -> np.ndarray:
    P = np.zeros((T, n, 2))
    g = theta.reshape(T, 2 * n - 3)
    P[:, 1, 0] = g[:, 0]
    P[:, 2:] = g[:, 1:].reshape(T, n - 2, 2)
    return P


def _fit(r: np.ndarray, w: np.ndarray, n: int, z: np.ndarray, model: str, prior: float, spread: float,
         node_sigma_m: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Weighted least-squares offsets, their covariance, the noise sigma and the condition number.

    r (T, E) ranges of T (pooled) snapshots, w (T,) how many snapshots each pools; the noise of one
    snapshot's range is the larger of the fit's residual estimate and ``spread`` (within pools).
    ``node_sigma_m``: spread of per-node biases the model does not carry (common model), added to
    the covariance as an error shared by every snapshot.
    """
    T = len(r)
    sw = np.sqrt(w)
    a, b = np.triu_indices(n, 1)
    E = len(a)
    M, _ = _design(n, model)
    q = M.shape[1]
    g = 2 * n - 3
    dz2 = (z[a] - z[b]) ** 2
    c0 = np.full(q, prior if model != "node" else prior / 2.0)
    x0 = np.concatenate([_init_positions(r, n, prior, z).reshape(-1), c0])
    # position columns of every range: Jp[t, e, col_of[end, k]] = +-u_k(t, e) (end a: +, end b: -)
    col_of = -np.ones((n, 2), int)
    col_of[1, 0] = 0
    col_of[2:] = np.arange(1, g).reshape(n - 2, 2)
    ent = [(e, end, k, sign) for e in range(E) for end, sign in ((a[e], 1.0), (b[e], -1.0))
           for k in range(2) if col_of[end, k] >= 0]
    er = np.array([x[0] for x in ent]); ec = np.array([col_of[x[1], x[2]] for x in ent])
    ek = np.array([x[2] for x in ent]); es = np.array([x[3] for x in ent])
    R_all = (np.arange(T)[:, None] * E + er[None]).reshape(-1)
    C_all = (np.arange(T)[:, None] * g + ec[None]).reshape(-1)
    mr, mc = np.nonzero(M)
    R_off = (np.arange(T)[:, None] * E + mr[None]).reshape(-1)
    C_off = np.tile(T * g + mc, T)
    V_off = np.tile(M[mr, mc], T)
    rows = np.concatenate([R_all, R_off])
    cols = np.concatenate([C_all, C_off])

    def unit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = _positions(x[:T * g], T, n)
        v = P[:, a] - P[:, b]
        d = np.sqrt((v ** 2).sum(-1) + dz2)
        return d, v / np.maximum(d, 1e-9)[..., None]

    def fun(x: np.ndarray) -> np.ndarray:
        d, _ = unit(x)
        return ((d + (M @ x[T * g:])[None] - r) * sw[:, None]).reshape(-1)

    def jac(x: np.ndarray) -> csr_matrix:
        _, u = unit(x)
        vals = (u[:, er, ek] * es[None] * sw[:, None]).reshape(-1)
        return csr_matrix((np.concatenate([vals, V_off * np.repeat(sw, len(mr))]), (rows, cols)),
                          shape=(T * E, T * g + q))

    sol = least_squares(fun, x0, jac=jac, method="trf", x_scale="jac", xtol=1e-10, ftol=1e-12,
                        tr_solver="lsmr", max_nfev=200)
    res = sol.fun
    dof = T * E - (T * g + q)
    sigma = float(np.sqrt(res @ res / dof)) if dof > 0 else float("nan")
    sigma = float(np.nanmax([sigma, spread])) if np.isfinite([sigma, spread]).any() else float("inf")
    # Schur complement of the per-snapshot position blocks: S = sum_t M'M - M' Jp (Jp' Jp)^-1 Jp' M
    _, u = unit(sol.x)
    Jp = np.zeros((T, E, g))
    Jp[:, er, ec] = u[:, er, ek] * es[None]
    # linearised estimator: dc = S^-1 K dr with K = sum_t w_t M' Q_t, Q_t the projector off snapshot
    # t's position columns; S = K M. Noise: sigma^2 S^-1. A constant error e of the pairs (unmodelled
    # per-node biases b: e = Mn b) moves the offsets by S^-1 K e in every snapshot alike.
    A = np.einsum("tei,tej->tij", Jp, Jp)
    X = np.linalg.pinv(A, rcond=1e-12, hermitian=True) @ np.einsum("tei,ej->tij", Jp, M)
    K = np.einsum("t,tej->je", w, M[None] - Jp @ X)
    S = K @ M
    w_ = np.linalg.eigvalsh(S)
    cond = float(w_[-1] / w_[0]) if w_[0] > 0 else float("inf")
    if not np.isfinite(cond) or cond > 1e15:
        return sol.x[T * g:], np.full((q, q), np.inf), sigma, cond
    Si = np.linalg.inv(S)
    cov = sigma ** 2 * Si
    if node_sigma_m > 0:
        Mn, _ = _design(n, "node")
        GM = Si @ K @ Mn
        cov = cov + node_sigma_m ** 2 * GM @ GM.T
    return sol.x[T * g:], cov, sigma, cond


def fit_offsets(snapshots: ArrayLike, node_ids: Sequence[int], z: ArrayLike | float = 0.0, *,
                model: str = "node", prior_bias_m: float = 0.0, se_max_m: float = SE_MAX_M,
                pool_tol_m: float = POOL_TOL_M, node_sigma_m: float = 0.0) -> SelfCalibration:
    """Fit one offset ``model`` to ``snapshots`` (T, n, n) of raw ranges (m, NaN = missing).

    Only complete snapshots (every pair ranged) are used; still periods are
    pooled (:func:`pool_static`, ``pool_tol_m``; 0 = never). ``used`` is the
    model if identified, else ``"prior"`` (``prior_bias_m`` per range).
    ``node_sigma_m``: expected spread of per-node biases (m; the radio's
    ``node_bias_sigma_m``); the common model's standard error includes what
    such unmodelled biases would do to it.
    """
    ids = tuple(int(i) for i in node_ids)
    n = len(ids)
    if n < 3:
        raise SelfCalibrationError(f"need >= 3 nodes, got {n}")
    r, total = _complete(snapshots, n)
    zz = np.broadcast_to(np.asarray(z, float), (n,)).copy()
    _, keys = _design(n, model)
    need = 1 if n > 3 else 2
    if len(r) < need:
        raise SelfCalibrationError(f"need >= {need} snapshot(s) with every pair ranged, got {len(r)} of {total}")
    if pool_tol_m > 0:
        rp, w, spread = pool_static(r, pool_tol_m)
    else:
        rp, w, spread = r, np.ones(len(r)), float("nan")
    c, cov, sigma, cond = _fit(rp, w, n, zz, model, prior_bias_m, spread,
                               node_sigma_m if model == "common" else 0.0)
    se = np.sqrt(np.clip(np.diag(cov), 0, None)) if np.all(np.isfinite(cov)) else np.full(len(c), np.inf)
    ok = bool(np.all(np.isfinite(se)) and se.max() <= se_max_m and cond <= COND_MAX)
    if model == "node":
        name = {k: ids[k] for k in keys}
    elif model == "pair":
        name = {k: (ids[k[0]], ids[k[1]]) for k in keys}
    else:
        name = {"all": "all"}
    offs = {name[k]: float(v) for k, v in zip(keys, c)}
    ses = {name[k]: float(v) for k, v in zip(keys, se)}
    worst = float(np.max(se)) if len(se) else float("inf")
    reason = (f"{model} offsets identified (largest standard error {worst:.3f} m <= {se_max_m:g} m, "
              f"condition {cond:.2g}, {len(r)} snapshots in {len(rp)} still periods)" if ok else
              f"{model} offsets not identified by these data (largest standard error "
              f"{worst:.3g} m > {se_max_m:g} m or condition {cond:.2g} > {COND_MAX:g}); "
              f"prior bias {prior_bias_m:.3f} m per range used")
    return SelfCalibration(model, offs, ses, sigma, cond, ok, model if ok else "prior", reason, len(r), total,
                           ids, float(prior_bias_m))


def calibrate(snapshots: ArrayLike, node_ids: Sequence[int], z: ArrayLike | float = 0.0, *,
              prior_bias_m: float, node_sigma_m: float, se_max_m: float = SE_MAX_M, pool_tol_m: float = POOL_TOL_M,
              order: Sequence[str] = ("node", "common")) -> SelfCalibration:
    """The first identified model of ``order`` (default per-node, then common), else the prior.

    The result's ``reason`` names every model tried and why it was or was not used.
    """
    tried: list[str] = []
    last: SelfCalibration | None = None
    for model in order:
        last = fit_offsets(snapshots, node_ids, z, model=model, prior_bias_m=prior_bias_m, se_max_m=se_max_m,
                           pool_tol_m=pool_tol_m, node_sigma_m=node_sigma_m)
        if last.identified:
            if tried:
                return _with_reason(last, "; ".join(tried + [last.reason]))
            return last
        tried.append(last.reason.split(";")[0])
    assert last is not None
    return _with_reason(last, "; ".join(tried) + f"; prior bias {prior_bias_m:.3f} m per range used")


def _with_reason(c: SelfCalibration, reason: str) -> SelfCalibration:
    from dataclasses import replace
    return replace(c, reason=reason)


def snapshots_from_ranges(ranges: Mapping[tuple[int, int], tuple[np.ndarray, np.ndarray]], node_ids: Sequence[int],
                          times: np.ndarray, max_age_s: float) -> np.ndarray:
    """(T, n, n) snapshots for :func:`calibrate`: at each time (s), the newest range of every pair
    (``ranges[(i, j)] = (t (m,) s sorted, r (m,) m)``) at most ``max_age_s`` old, NaN otherwise."""
    ids = [int(i) for i in node_ids]
    tt = np.asarray(times, float)
    out = np.full((len(tt), len(ids), len(ids)), np.nan)
    for (i, j), (t, r) in ranges.items():
        if i not in ids or j not in ids or len(t) == 0:
            continue
        a, b = ids.index(i), ids.index(j)
        k = np.searchsorted(t, tt, side="right") - 1
        ok = (k >= 0) & (tt - np.asarray(t)[np.maximum(k, 0)] <= max_age_s)
        out[ok, a, b] = out[ok, b, a] = np.asarray(r)[k[ok]]
    return out
