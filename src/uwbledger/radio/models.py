"""Measurement models of a DWM1001-class UWB node: SS-TWR ranges (ToF) and passive TDoA.

All positions are metres in one common Cartesian frame (in uwbledger the
relative UWB frame: node 1 at the origin, node 2 on +x, z up); ranges and range
differences are metres. The functions are pure: randomness comes only from the
``numpy.random.Generator`` passed in, so a seed reproduces a run exactly.

Error model of one two-way range between nodes i and j at true distance d::

    r = d + tof_bias_m + b_i + b_j + e,   e ~ N(0, tof_sigma_m^2)
        + NLOS:    with probability nlos_prob, + Exp(mean nlos_bias_mean_m)   (always >= 0)
        + outlier: with probability outlier_prob, + N(0, outlier_scale_m^2)  (gross error)
    r is clipped at 0 (the module never reports a negative range).

``b_i`` is an optional per-node bias (antenna-delay miscalibration, metres,
half of it attributed to each end of the link); see :func:`draw_node_biases`.

Passive TDoA: a listener l that overhears the exchange between active nodes i
and j measures::

    d_l,ij = |p_l - p_j| - |p_l - p_i| + e,   e ~ N(0, tdoa_sigma_m^2)
        + NLOS on either path with probability tdoa_nlos_prob (excess length
          Exp(tdoa_nlos_bias_mean_m), + if on the path to j, - if to i)
        + outlier with probability tdoa_outlier_prob, N(0, outlier_scale_m^2).

The defaults are fitted to the TIERS lab recording (see
``benchmarks/fit_radio_to_tiers.py`` and docs/radio.md for method and numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uwbledger.errors import UwbledgerError

FloatArray = NDArray[np.float64]


class RadioParamsError(UwbledgerError, ValueError):
    """A radio parameter is out of its valid range; the message names it."""


@dataclass(frozen=True)
class RadioParams:
    """Parameters of the UWB measurement models (metres, Hz, probabilities).

    Defaults: fitted to the real DWM1001 recording ``tiers-shortbag`` (TIERS
    lab, 2022-11-28) by ``benchmarks/fit_radio_to_tiers.py`` -- UWB range minus
    motion-capture distance on the pairs whose both ends carry a mocap body.
    See docs/radio.md for the method and the per-pair numbers.
    """

    # ToF defaults: fitted by benchmarks/fit_radio_to_tiers.py on tiers-shortbag
    # (6 mocap-tracked pairs, 868 ranges; numbers and method in docs/radio.md).
    #: constant SS-TWR range bias (raw range minus true distance), metres.
    #: Fitted: median of the six per-pair median errors (+0.20 ... +0.42 m).
    tof_bias_m: float = 0.377
    #: Gaussian SS-TWR range noise, metres. Fitted: pooled robust sigma
    #: (1.4826 MAD) about each pair's bias, samples with a robot moving
    #: (static: 0.030 m). See :meth:`conservative` for the 0.15 m the authors report.
    tof_sigma_m: float = 0.057
    #: spread of a per-node constant bias (antenna delay), metres; 0 disables.
    #: Used by :func:`draw_node_biases`. Fitted: std of the pair biases / sqrt(2).
    node_bias_sigma_m: float = 0.054
    #: probability that a range carries an extra positive delay (NLOS / body
    #: shadowing). Fitted to the one-sided positive tail of the moving samples
    #: (6 % beyond 3 sigma above, < 1 % below): 0.148.
    nlos_prob: float = 0.148
    #: mean of the exponential excess length of such a range, metres. Fitted: 0.197.
    nlos_bias_mean_m: float = 0.197
    #: probability of a gross outlier on a range. None seen in the recording
    #: (95 % upper bound 3/868 = 0.0035); 0.001 keeps the rare outlier in play.
    outlier_prob: float = 0.001
    #: standard deviation of a gross outlier, metres.
    outlier_scale_m: float = 2.0
    #: Gaussian noise of one LOS passive TDoA measurement, metres. Not in the
    #: recording (ranges only): the authors' figure of about 5 cm.
    tdoa_sigma_m: float = 0.05
    #: probability that one path of a TDoA measurement is NLOS.
    tdoa_nlos_prob: float = 0.0
    #: mean excess length of an NLOS TDoA path, metres.
    tdoa_nlos_bias_mean_m: float = 0.5
    #: probability of a gross outlier on a TDoA measurement.
    tdoa_outlier_prob: float = 0.0
    #: maximum number of two-way-ranging exchanges per second the channel carries, Hz.
    f_uwb_max_hz: float = 200.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
                raise RadioParamsError(f"RadioParams.{f.name} must be a finite number, got {v!r}")
        for name in ("tof_sigma_m", "node_bias_sigma_m", "nlos_bias_mean_m", "outlier_scale_m",
                     "tdoa_sigma_m", "tdoa_nlos_bias_mean_m"):
            if getattr(self, name) < 0:
                raise RadioParamsError(f"RadioParams.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("nlos_prob", "outlier_prob", "tdoa_nlos_prob", "tdoa_outlier_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RadioParamsError(f"RadioParams.{name} must be a probability in [0, 1], got {getattr(self, name)!r}")
        if self.f_uwb_max_hz <= 0:
            raise RadioParamsError(f"RadioParams.f_uwb_max_hz must be > 0, got {self.f_uwb_max_hz!r}")

    @classmethod
    def from_mapping(cls, overrides: Mapping[str, Any] | None = None, **kw: Any) -> "RadioParams":
        """Defaults updated by a mapping (e.g. the ``[radio]`` table of a scenario).

        Unknown keys raise :class:`RadioParamsError` naming them.
        """
        data = dict(overrides or {})
        data.update(kw)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RadioParamsError(f"unknown radio parameter(s) {unknown}; known: {sorted(known)}")
        clean: dict[str, float] = {}
        for k, v in data.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise RadioParamsError(f"radio parameter {k!r} must be a number, got {v!r}")
            clean[k] = float(v)
        return cls(**clean)

    def with_(self, **kw: Any) -> "RadioParams":
        """A copy with some fields replaced (validated)."""
        return replace(self, **kw)

    @classmethod
    def conservative(cls) -> "RadioParams":
        """The authors' coarser figures for their lab: +0.3 m bias, sigma 0.15 m.

        Use it to stress the pipeline; the default is the fit to the recording.
        """
        return cls(tof_bias_m=0.30, tof_sigma_m=0.15)

    @classmethod
    def noise_free(cls) -> "RadioParams":
        """All errors off (bias, noise, NLOS, outliers): measurements equal the geometry."""
        return cls(tof_bias_m=0.0, tof_sigma_m=0.0, node_bias_sigma_m=0.0, nlos_prob=0.0,
                   outlier_prob=0.0, tdoa_sigma_m=0.0, tdoa_nlos_prob=0.0, tdoa_outlier_prob=0.0)


class MeasurementFlags(NamedTuple):
    """Which error mode hit each measurement (boolean arrays, same shape as the values)."""

    nlos: NDArray[np.bool_]
    outlier: NDArray[np.bool_]


def _points(p: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(p, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name}: positions must have a trailing dimension of 3 (x, y, z in metres), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: positions must be finite")
    return a


def draw_node_biases(node_ids: Sequence[int], rng: np.random.Generator,
                     params: RadioParams = RadioParams()) -> dict[int, float]:
    """Draw one constant per-node range bias b_i ~ N(0, node_bias_sigma_m^2) (metres).

    A range between i and j then carries ``tof_bias_m + b_i + b_j``; pass
    ``pair_bias(i, j, biases)`` as ``extra_bias_m`` to :func:`simulate_tof`.
    """
    return {int(i): float(b) for i, b in zip(node_ids, rng.normal(0.0, params.node_bias_sigma_m, len(node_ids)))}


def pair_bias(i: ArrayLike, j: ArrayLike, biases: Mapping[int, float]) -> FloatArray:
    """Per-pair extra bias b_i + b_j (metres) for node-id arrays ``i``, ``j``."""
    ii = np.atleast_1d(np.asarray(i, dtype=np.int64))
    jj = np.atleast_1d(np.asarray(j, dtype=np.int64))
    return np.array([biases.get(int(a), 0.0) + biases.get(int(b), 0.0) for a, b in zip(ii, jj)], dtype=np.float64)


def simulate_tof(p_i: ArrayLike, p_j: ArrayLike, rng: np.random.Generator,
                 params: RadioParams = RadioParams(), *, extra_bias_m: ArrayLike = 0.0,
                 return_flags: bool = False) -> FloatArray | tuple[FloatArray, MeasurementFlags]:
    """SS-TWR ranges between positions ``p_i`` and ``p_j`` (broadcast, shape (..., 3), metres).

    Returns the measured ranges (shape ``(...)``, metres, >= 0) and, with
    ``return_flags``, which ones were NLOS / gross outliers.
    """
    a = _points(p_i, "p_i")
    b = _points(p_j, "p_j")
    d = np.linalg.norm(a - b, axis=-1)
    shape = d.shape
    r = d + params.tof_bias_m + np.asarray(extra_bias_m, dtype=np.float64)
    if params.tof_sigma_m > 0:
        r = r + rng.normal(0.0, params.tof_sigma_m, shape)
    nlos = rng.random(shape) < params.nlos_prob if params.nlos_prob > 0 else np.zeros(shape, bool)
    if nlos.any():
        r = r + np.where(nlos, rng.exponential(max(params.nlos_bias_mean_m, 1e-12), shape), 0.0)
    out = rng.random(shape) < params.outlier_prob if params.outlier_prob > 0 else np.zeros(shape, bool)
    if out.any():
        r = r + np.where(out, rng.normal(0.0, params.outlier_scale_m, shape), 0.0)
    r = np.maximum(r, 0.0)
    if return_flags:
        return r, MeasurementFlags(nlos, out)
    return r


def simulate_tdoa(p_listener: ArrayLike, p_i: ArrayLike, p_j: ArrayLike, rng: np.random.Generator,
                  params: RadioParams = RadioParams(), *,
                  return_flags: bool = False) -> FloatArray | tuple[FloatArray, MeasurementFlags]:
    """Passive TDoA range differences ``|p_l - p_j| - |p_l - p_i|`` + noise (metres).

    ``p_listener``, ``p_i`` (first transmitter / initiator) and ``p_j``
    (responder) broadcast against each other, shape (..., 3), metres.
    """
    pl = _points(p_listener, "p_listener")
    a = _points(p_i, "p_i")
    b = _points(p_j, "p_j")
    v = np.linalg.norm(pl - b, axis=-1) - np.linalg.norm(pl - a, axis=-1)
    shape = v.shape
    if params.tdoa_sigma_m > 0:
        v = v + rng.normal(0.0, params.tdoa_sigma_m, shape)
    if params.tdoa_nlos_prob > 0:
        nl_j = rng.random(shape) < params.tdoa_nlos_prob
        nl_i = rng.random(shape) < params.tdoa_nlos_prob
        mean = max(params.tdoa_nlos_bias_mean_m, 1e-12)
        v = v + np.where(nl_j, rng.exponential(mean, shape), 0.0) - np.where(nl_i, rng.exponential(mean, shape), 0.0)
        nlos = nl_i | nl_j
    else:
        nlos = np.zeros(shape, bool)
    out = rng.random(shape) < params.tdoa_outlier_prob if params.tdoa_outlier_prob > 0 else np.zeros(shape, bool)
    if out.any():
        v = v + np.where(out, rng.normal(0.0, params.outlier_scale_m, shape), 0.0)
    if return_flags:
        return v, MeasurementFlags(nlos, out)
    return v


def correct_range_bias(ranges: ArrayLike, bias_m: float) -> FloatArray:
    """Subtract a constant calibrated range bias (metres); NaN (missing) stays NaN.

    Results are clipped at 0: a corrected range is still a distance.
    """
    r = np.asarray(ranges, dtype=np.float64)
    if not np.isfinite(bias_m):
        raise ValueError(f"bias_m must be finite, got {bias_m!r}")
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(r), np.nan, np.maximum(r - bias_m, 0.0))
