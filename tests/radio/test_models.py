"""uwbledger.radio.models: measurement models and parameter validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.radio import (
    RadioParams,
    RadioParamsError,
    correct_range_bias,
    draw_node_biases,
    pair_bias,
    simulate_tdoa,
    simulate_tof,
)

coord = st.floats(-20, 20, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord)


@settings(max_examples=50, deadline=None)
@given(point, point, point)
def test_noise_free_measurements_equal_geometry(a, b, c):
    rng = np.random.default_rng(0)
    p0 = RadioParams.noise_free()
    r = simulate_tof(a, b, rng, p0)
    assert r == pytest.approx(np.linalg.norm(np.subtract(a, b)), abs=1e-12)
    d = simulate_tdoa(c, a, b, rng, p0)
    expect = np.linalg.norm(np.subtract(c, b)) - np.linalg.norm(np.subtract(c, a))
    assert d == pytest.approx(expect, abs=1e-12)


def test_tof_statistics_match_parameters():
    rng = np.random.default_rng(1)
    n = 40_000
    p = RadioParams(tof_bias_m=0.3, tof_sigma_m=0.1, outlier_prob=0.0, nlos_prob=0.0)
    a = np.zeros((n, 3))
    b = np.tile([5.0, 0.0, 0.0], (n, 1))
    e = simulate_tof(a, b, rng, p) - 5.0
    assert abs(e.mean() - 0.3) < 4 * 0.1 / np.sqrt(n)
    assert abs(e.std() - 0.1) < 0.003


def test_nlos_and_outliers_flags_and_rates():
    rng = np.random.default_rng(2)
    n = 50_000
    p = RadioParams(tof_bias_m=0.0, tof_sigma_m=0.0, nlos_prob=0.2, nlos_bias_mean_m=0.5,
                    outlier_prob=0.01, outlier_scale_m=2.0)
    r, flags = simulate_tof(np.zeros((n, 3)), np.tile([10.0, 0, 0], (n, 1)), rng, p, return_flags=True)
    assert abs(flags.nlos.mean() - 0.2) < 0.01
    assert abs(flags.outlier.mean() - 0.01) < 0.003
    clean = ~flags.nlos & ~flags.outlier
    assert np.allclose(r[clean], 10.0)
    nl = flags.nlos & ~flags.outlier
    assert np.all(r[nl] >= 10.0)  # NLOS only ever lengthens a range
    assert abs((r[nl] - 10.0).mean() - 0.5) < 0.03
    assert np.all(r >= 0)


def test_ranges_never_negative_and_broadcast():
    rng = np.random.default_rng(3)
    p = RadioParams(tof_bias_m=-1.0, tof_sigma_m=0.5)
    r = simulate_tof(np.zeros((4, 1, 3)), np.zeros((1, 5, 3)) + 0.1, rng, p)
    assert r.shape == (4, 5) and np.all(r >= 0)
    d = simulate_tdoa(np.zeros((7, 3)), np.ones(3), -np.ones(3), rng)
    assert d.shape == (7,)


def test_tdoa_noise_level():
    rng = np.random.default_rng(4)
    n = 20_000
    d = simulate_tdoa(np.zeros((n, 3)), np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 3.0, 0], (n, 1)), rng)
    assert abs(np.mean(d) - 2.0) < 0.002
    assert abs(np.std(d) - RadioParams().tdoa_sigma_m) < 0.002


def test_same_seed_same_measurements():
    a, b = np.random.default_rng(9).normal(size=(2, 30, 3))
    r1 = simulate_tof(a, b, np.random.default_rng(5))
    r2 = simulate_tof(a, b, np.random.default_rng(5))
    assert np.array_equal(r1, r2)


def test_node_biases():
    rng = np.random.default_rng(6)
    ids = list(range(1, 2001))
    b = draw_node_biases(ids, rng, RadioParams(node_bias_sigma_m=0.05))
    v = np.array(list(b.values()))
    assert abs(v.std() - 0.05) < 0.004
    pb = pair_bias([1, 2], [3, 4], b)
    assert pb == pytest.approx([b[1] + b[3], b[2] + b[4]])
    r = simulate_tof(np.zeros((2, 3)), np.ones((2, 3)), rng, RadioParams.noise_free(), extra_bias_m=pb)
    assert r == pytest.approx(np.sqrt(3) + pb)


def test_defaults_are_the_fitted_values():
    p = RadioParams()
    # fitted by benchmarks/fit_radio_to_tiers.py (see tests/radio/test_fit_tiers.py for the re-fit)
    assert (p.tof_bias_m, p.tof_sigma_m, p.node_bias_sigma_m) == (0.377, 0.057, 0.054)
    assert (p.nlos_prob, p.nlos_bias_mean_m) == (0.148, 0.197)


def test_default_model_reproduces_the_recorded_moving_error_tail():
    # recorded (benchmarks/fit_radio_to_tiers.py, moving samples about each pair's bias):
    # std 0.116 m, 6.2 % above +3 robust sigma (0.171 m), 0.9 % below -0.171 m
    rng = np.random.default_rng(8)
    p = RadioParams().with_(outlier_prob=0.0, tof_bias_m=0.0)
    n = 100_000
    e = simulate_tof(np.zeros((n, 3)), np.tile([4.0, 0, 0], (n, 1)), rng, p) - 4.0
    e = e - np.median(e)
    assert 0.10 < np.std(e) < 0.13
    assert 0.04 < np.mean(e > 0.171) < 0.08
    assert np.mean(e < -0.171) < 0.02
    assert p.tdoa_sigma_m == 0.05


@pytest.mark.parametrize("kw", [dict(tof_sigma_m=-0.1), dict(nlos_prob=1.5), dict(outlier_prob=-0.01),
                                dict(f_uwb_max_hz=0.0), dict(tof_bias_m=float("nan")), dict(tdoa_sigma_m=float("inf"))])
def test_bad_parameters_rejected(kw):
    with pytest.raises(RadioParamsError, match=next(iter(kw))):
        RadioParams(**kw)


def test_from_mapping():
    p = RadioParams.from_mapping({"tof_sigma_m": 0.2}, nlos_prob=0.1)
    assert p.tof_sigma_m == 0.2 and p.nlos_prob == 0.1 and p.tof_bias_m == RadioParams().tof_bias_m
    with pytest.raises(RadioParamsError, match="tof_sigmaa"):
        RadioParams.from_mapping({"tof_sigmaa": 0.2})
    with pytest.raises(RadioParamsError, match="tof_bias_m"):
        RadioParams.from_mapping({"tof_bias_m": "big"})


def test_bad_positions_rejected():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="trailing dimension of 3"):
        simulate_tof(np.zeros(2), np.zeros(2), rng)
    with pytest.raises(ValueError, match="finite"):
        simulate_tdoa([np.nan, 0, 0], np.zeros(3), np.ones(3), rng)


def test_correct_range_bias():
    r = correct_range_bias([1.0, np.nan, 0.1], 0.3)
    assert r[0] == pytest.approx(0.7) and np.isnan(r[1]) and r[2] == 0.0
    with pytest.raises(ValueError):
        correct_range_bias([1.0], float("nan"))


@given(st.dictionaries(st.sampled_from(["tof_bias_m", "tof_sigma_m", "nlos_prob", "outlier_prob", "tdoa_sigma_m",
                                        "f_uwb_max_hz", "node_bias_sigma_m"]),
                       st.floats(allow_nan=True, allow_infinity=True), max_size=4))
def test_radio_params_validation_property(overrides):
    """Any overrides either build valid parameters or raise RadioParamsError naming a field."""
    try:
        p = RadioParams.from_mapping(overrides)
    except RadioParamsError as exc:
        assert any(k in str(exc) for k in overrides)
        return
    for k, v in overrides.items():
        assert getattr(p, k) == v and np.isfinite(v)
    assert p.tof_sigma_m >= 0 and 0 <= p.nlos_prob <= 1 and 0 <= p.outlier_prob <= 1 and p.f_uwb_max_hz > 0
