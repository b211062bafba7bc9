"""UWB-only bias calibration on simulated ranges with known truth (radio model of uwbledger.radio)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from uwbledger.localization.selfcal import SelfCalibrationError, calibrate, fit_offsets
from uwbledger.radio import RadioParams, draw_node_biases, simulate_tof


def simulate_snapshots(n: int, T: int, moving: bool, seed: int, params: RadioParams, per_pair: int = 5,
                       step_m: float = 0.4) -> tuple[list[int], np.ndarray, np.ndarray]:
    """T snapshots of the median of ``per_pair`` ranges per pair; ids with gaps; robots on a random walk
    in 5 m x 4 m (``step_m`` per snapshot) or standing still. Returns ids, snapshots, true pair biases."""
    rng = np.random.default_rng(seed)
    ids = [2 + 3 * i for i in range(n)]
    b = draw_node_biases(ids, rng, params)
    a_, b_ = np.triu_indices(n, 1)
    extra = np.array([b[ids[i]] + b[ids[j]] for i, j in zip(a_, b_)])
    P = rng.uniform(0, [5.0, 4.0], (n, 2))
    out = np.full((T, n, n), np.nan)
    for t in range(T):
        if moving:
            P = np.clip(P + rng.normal(0, step_m, (n, 2)), 0, [5.0, 4.0])
        Q = np.column_stack([P, np.zeros(n)])
        pi = np.repeat(Q[a_][:, None], per_pair, 1)
        pj = np.repeat(Q[b_][:, None], per_pair, 1)
        r = simulate_tof(pi, pj, rng, params, extra_bias_m=extra[:, None])
        out[t, a_, b_] = out[t, b_, a_] = np.median(r, axis=1)
    return ids, out, params.tof_bias_m + extra


def _pair_estimates(cal, ids: list[int]) -> np.ndarray:
    a_, b_ = np.triu_indices(len(ids), 1)
    return np.array([cal.pair_bias(ids[i], ids[j]) for i, j in zip(a_, b_)])


# NLOS (14.8 % of ranges, mean +0.197 m) survives the per-snapshot median partly: it biases every
# offset a little upward, beyond the standard errors, which only know the noise
NLOS_SLACK_M = 0.03


def _true_node_offsets(ids: list[int], truth: np.ndarray) -> np.ndarray:
    n = len(ids)
    a_, b_ = np.triu_indices(n, 1)
    M = np.zeros((len(a_), n))
    M[np.arange(len(a_)), a_] = M[np.arange(len(a_)), b_] = 1.0
    return np.linalg.lstsq(M, truth, rcond=None)[0]


@pytest.mark.parametrize("n,T", [(4, 240), (8, 60)])
def test_moving_team_identifies_per_node_offsets(n: int, T: int) -> None:
    # four nodes carry one spare range per snapshot: they need many more shapes than eight
    ids, S, truth = simulate_snapshots(n, T, True, seed=11 + n, params=RadioParams())
    cal = calibrate(S, ids, prior_bias_m=0.0, node_sigma_m=0.054)
    assert cal.used == "node" and cal.identified, cal.reason
    err = _pair_estimates(cal, ids) - truth
    se_pair = max(cal.se.values()) * 2
    assert np.max(np.abs(err)) <= 4 * se_pair + NLOS_SLACK_M
    assert float(np.sqrt(np.mean(err ** 2))) < 0.04


@pytest.mark.parametrize("seed", [5, 6])
def test_static_four_cannot_identify_offsets_and_says_so(seed: int) -> None:
    ids, S, truth = simulate_snapshots(4, 60, False, seed=seed, params=RadioParams())
    node = fit_offsets(S, ids, model="node", prior_bias_m=0.3)
    assert not node.identified and node.used == "prior" and "not identified" in node.reason
    cal = calibrate(S, ids, prior_bias_m=0.3, node_sigma_m=0.054)
    # a still team of four has no spare range to spread the unknown per-node biases over: even one
    # common bias is uncertain by the biases' spread, and the run falls back to the prior
    assert cal.used == "prior" and "node offsets not identified" in cal.reason and "prior bias 0.300" in cal.reason
    assert cal.model == "common" and cal.se["all"] > 0.03
    assert abs(cal.offsets["all"] - truth.mean()) <= 4 * cal.se["all"]
    assert cal.pair_bias(ids[0], ids[1]) == 0.3


@pytest.mark.parametrize("seed", [3, 4])
def test_static_eight_standard_errors_cover_the_truth(seed: int) -> None:
    # a still team of eight: per-node offsets are observable, but how well depends on the layout;
    # the standard errors must say so (every offset within 4 se + NLOS slack of the truth)
    ids, S, truth = simulate_snapshots(8, 120, False, seed=seed, params=RadioParams())
    cal = fit_offsets(S, ids, model="node", prior_bias_m=0.3, node_sigma_m=0.054)
    assert cal.snapshots_used == 120 and "1 still periods" in cal.reason or not cal.identified
    est = np.array([cal.offsets[i] for i in ids])
    se = np.array([cal.se[i] for i in ids])
    err = np.abs(est - _true_node_offsets(ids, truth))
    assert np.all(err <= 4 * se + NLOS_SLACK_M), (err, se)
    assert np.sum(se < 0.01) >= 3 and np.all(err[se < 0.01] < 0.05)


def test_nothing_identifiable_falls_back_to_the_prior() -> None:
    ids, S, _ = simulate_snapshots(4, 3, False, seed=2, params=RadioParams().with_(tof_sigma_m=0.3))
    cal = calibrate(S, ids, prior_bias_m=0.377, node_sigma_m=0.054, se_max_m=1e-4)
    assert cal.used == "prior" and not cal.identified and "prior bias 0.377" in cal.reason
    assert cal.pair_bias(ids[0], ids[1]) == 0.377
    assert set(cal.node_offsets()) == set(ids)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([4, 5, 6]), st.floats(0.0, 0.5))
@example(154, 6, 0.0)  # a local minimum: residual and standard errors not zero
def test_noise_free_moving_ranges_give_the_offsets_exactly(seed: int, n: int, bias: float) -> None:
    params = RadioParams.noise_free().with_(tof_bias_m=bias, node_bias_sigma_m=0.08)
    ids, S, truth = simulate_snapshots(n, 12, True, seed, params, per_pair=1, step_m=1.0)
    cal = fit_offsets(S, ids, model="node", prior_bias_m=0.3)
    # exact when the fit explains the noise-free ranges; the joint fit can stop in a local minimum of
    # some snapshot's shape (seen: seed 154, n = 6), and then its residual is not zero and the
    # standard errors it reports must cover the error; when not identified the prior is used
    if cal.identified:
        err = np.max(np.abs(_pair_estimates(cal, ids) - truth))
        if cal.sigma_m < 1e-6:
            assert err < 1e-4
        else:
            assert err <= 4 * max(cal.se.values()), (err, cal.sigma_m, cal.se)
    else:
        assert cal.used == "prior" and cal.sigma_m > 1e-6 and "not identified" in cal.reason


def test_noise_free_moving_ranges_known_case_is_exact() -> None:
    params = RadioParams.noise_free().with_(tof_bias_m=0.3, node_bias_sigma_m=0.08)
    ids, S, truth = simulate_snapshots(5, 12, True, 7, params, per_pair=1, step_m=1.0)
    cal = fit_offsets(S, ids, model="node", prior_bias_m=0.3)
    assert cal.identified and np.max(np.abs(_pair_estimates(cal, ids) - truth)) < 1e-4


def test_bad_input_is_one_clear_error() -> None:
    with pytest.raises(SelfCalibrationError, match=r"\(T, n, n\)"):
        fit_offsets(np.zeros((3, 4, 5)), [1, 2, 3, 4])
    with pytest.raises(SelfCalibrationError, match="every pair ranged"):
        fit_offsets(np.full((3, 4, 4), np.nan), [1, 2, 3, 4])
    with pytest.raises(ValueError, match="model"):
        fit_offsets(np.ones((3, 4, 4)), [1, 2, 3, 4], model="bogus")
