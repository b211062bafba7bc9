"""The result type of every estimator, and shared numeric helpers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Loss = Literal["linear", "huber", "soft_l1", "cauchy"]
LOSSES: tuple[str, ...] = ("linear", "huber", "soft_l1", "cauchy")

#: relative threshold on singular values below which geometry is degenerate
DEGENERATE_RTOL = 1e-3
#: JtJ condition number above which a solution is reported as ill-conditioned
MAX_COND = 1e10


@dataclass(frozen=True)
class Estimate:
    """One position estimate.

    ``position`` is (x, y, z) in metres in the frame of the inputs (for the
    pipeline: the relative UWB frame, node 1 at the origin, node 2 on +x).
    It is **always finite**: when a solve fails, ``ok`` is False, ``reason``
    says why, and ``position`` is the finite prior / initial guess / anchor
    centroid named in ``reason``.

    ``covariance`` is 3x3 (m^2): ``sigma_m^2 (J^T J)^-1`` of the linearised
    problem at the solution, with the z row/column zero when z is known
    (2-D solves). It is ``inf`` on the diagonal when the geometry does not
    determine the position. ``dop`` is the dilution of precision
    ``sqrt(trace((J^T J)^-1))`` (unitless; multiply by the measurement sigma
    for metres); ``inf`` when undetermined.
    """

    position: FloatArray
    covariance: FloatArray
    dop: float
    ok: bool
    reason: str
    residual_rms_m: float
    n_measurements: int

    def __post_init__(self) -> None:
        if self.position.shape != (3,) or not np.all(np.isfinite(self.position)):
            raise AssertionError(f"Estimate.position must be finite (3,), got {self.position!r}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "position": [float(v) for v in self.position],
            "covariance": [[float(v) for v in row] for row in self.covariance],
            "dop": float(self.dop), "ok": bool(self.ok), "reason": self.reason,
            "residual_rms_m": float(self.residual_rms_m), "n_measurements": int(self.n_measurements),
        }


def failed(position: ArrayLike, reason: str, n: int = 0, residual_rms_m: float = float("inf")) -> Estimate:
    """An ``ok=False`` estimate at a finite placeholder position."""
    p = np.asarray(position, dtype=np.float64).reshape(3).copy()
    if not np.all(np.isfinite(p)):
        p = np.zeros(3)
        reason += "; placeholder (0, 0, 0) because no finite fallback exists"
    cov = np.diag([np.inf, np.inf, np.inf])
    if not np.isfinite(residual_rms_m):
        residual_rms_m = float("inf")
    return Estimate(p, cov, float("inf"), False, reason, float(residual_rms_m), int(n))


def check_loss(loss: str) -> None:
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


def check_dim(dim: int) -> None:
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 (planar, z known) or 3, got {dim!r}")


def as_anchors(anchors: ArrayLike) -> FloatArray:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"anchors must have shape (m, 3) (x, y, z in metres), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("anchors must be finite positions")
    return a


def as_prior(x0: ArrayLike | None, name: str = "x0") -> FloatArray | None:
    """A finite (3,) prior or None; a non-finite prior is rejected loudly."""
    if x0 is None:
        return None
    if hasattr(x0, "position"):
        x0 = x0.position  # an Estimate
    p = np.asarray(x0, dtype=np.float64)
    if p.shape != (3,):
        raise ValueError(f"{name} must be a position (x, y, z) in metres, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite, got {p!r}")
    return p


def geometry_rank(points: FloatArray, rtol: float = DEGENERATE_RTOL, atol: float = 1e-6) -> int:
    """Affine rank of a point set (0 = one point, 1 = collinear, 2 = planar, ...)."""
    if len(points) < 2:
        return 0
    c = points - points.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] <= atol:
        return 0
    return int(np.sum(s > max(atol, rtol * s[0])))


def cov_from_jacobian(J: FloatArray, sigma_m: float) -> tuple[FloatArray, float, bool]:
    """(sigma^2 (J^T J)^-1, dop, well_conditioned) for a full-column-rank J."""
    JtJ = J.T @ J
    n = JtJ.shape[0]
    w = np.linalg.eigvalsh(JtJ) if n else np.zeros(0)
    if n == 0:
        return np.zeros((0, 0)), 0.0, True
    if w[0] <= 0 or w[-1] / max(w[0], 1e-300) > MAX_COND:
        return np.full((n, n), np.inf), float("inf"), False
    inv = np.linalg.inv(JtJ)
    return sigma_m ** 2 * inv, float(np.sqrt(max(np.trace(inv), 0.0))), True


def embed_cov(cov_xy: FloatArray, dim: int) -> FloatArray:
    """Put a dim x dim covariance into the 3x3 layout (z row/col zero for dim 2)."""
    out = np.zeros((3, 3))
    out[:dim, :dim] = cov_xy
    return out


def z_array(z: float | Mapping[int, float] | ArrayLike, ids: list[int]) -> FloatArray:
    """Per-node known heights (metres) from a scalar, a mapping id -> z or an array."""
    if isinstance(z, Mapping):
        missing = [i for i in ids if i not in z]
        if missing:
            raise ValueError(f"z: no height given for node(s) {missing}")
        out = np.array([float(z[i]) for i in ids])
    else:
        a = np.asarray(z, dtype=np.float64)
        if a.ndim == 0:
            out = np.full(len(ids), float(a))
        elif a.shape == (len(ids),):
            out = a.copy()
        else:
            raise ValueError(f"z must be a number, a mapping id -> z, or shape ({len(ids)},), got shape {a.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("z: heights must be finite")
    return out


def levenberg_marquardt(fun_jac, x0: FloatArray, *, max_iter: int = 100,
                        xtol: float = 1e-10, ftol: float = 1e-14) -> tuple[FloatArray, bool, str]:
    """Small dense Levenberg-Marquardt for the plain (linear-loss) least-squares solves.

    Written by hand on purpose: ``scipy.optimize.least_squares`` spends
    about a millisecond of fixed overhead per call on these 2-15 unknown
    problems, and the 5 Hz loop makes many such calls per tick. The robust
    losses still go through scipy. ``fun_jac(x) -> (residuals, jacobian)``.
    Stops when a step is below ``xtol`` (relative to |x|, i.e. ~1e-10 m) or an
    accepted step gains less than ``ftol`` of the cost. Returns (x, converged, message).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    r, J = fun_jac(x)
    cost = float(r @ r)
    lam = 1e-4
    n = len(x)
    eye = np.eye(n)
    for _ in range(max_iter):
        if cost < 1e-30:
            return x, True, "converged (zero residual)"
        g = J.T @ r
        H = J.T @ J
        d = np.diag(H).copy()
        d[d <= 0] = 1.0
        try:
            step = np.linalg.solve(H + lam * np.diag(d) + 1e-15 * eye, -g)
        except np.linalg.LinAlgError:
            lam *= 10.0
            continue
        if float(np.linalg.norm(step)) <= xtol * (1.0 + float(np.linalg.norm(x))):
            return x, True, "converged (step below xtol)"
        xn = x + step
        rn, Jn = fun_jac(xn)
        cn = float(rn @ rn)
        if np.isfinite(cn) and cn <= cost:
            gain = cost - cn
            x, r, J, cost = xn, rn, Jn, cn
            lam = max(lam * 0.1, 1e-12)
            if gain <= ftol * max(cost, 1e-300):
                return x, True, "converged (cost gain below ftol)"
        else:
            lam *= 10.0
            if lam > 1e10:
                return x, True, "converged (no further decrease)"
    return x, False, f"no convergence in {max_iter} iterations"


def robust_cost(resid: FloatArray, loss: str, f_scale: float) -> float:
    """The cost scipy's ``least_squares`` minimises for ``loss`` (0.5 * f^2 * sum rho((r/f)^2))."""
    zz = (resid / f_scale) ** 2
    if loss == "linear":
        rho = zz
    elif loss == "huber":
        rho = np.where(zz <= 1, zz, 2 * np.sqrt(zz) - 1)
    elif loss == "soft_l1":
        rho = 2 * (np.sqrt(1 + zz) - 1)
    elif loss == "cauchy":
        rho = np.log1p(zz)
    else:  # pragma: no cover - validated by check_loss
        raise ValueError(loss)
    return float(0.5 * f_scale ** 2 * np.sum(rho))
