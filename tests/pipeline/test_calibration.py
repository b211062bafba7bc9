import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.pipeline.calibration import CalibrationError, calibrate_node_offsets
from uwbledger.radio import RadioParams
from uwbledger.scenario import load_scenario
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.robots import simulate_trajectories


@pytest.fixture(scope="module")
def setup():
    sc = load_scenario("paper")
    tr = simulate_trajectories(sc, 1.0, 0.02)
    layout = {nid: tuple(tr.pos[0, a]) for a, nid in enumerate(sc.node_ids)}
    return sc, tr, layout


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-0.1, 0.1), min_size=8, max_size=8), st.floats(0.0, 0.5))
def test_noise_free_offsets_recovered_exactly(setup, b, common):
    sc, tr, layout = setup
    rp = RadioParams.noise_free().with_(tof_bias_m=common)
    biases = dict(zip(sc.node_ids, b))
    m = MeasurementSimulator(tr, rp, np.random.default_rng(0), 200.0, biases).measure(-1, -1.0, 0.0, sc.node_ids)
    c = calibrate_node_offsets(m, layout)
    for nid in sc.node_ids:
        assert c[nid] == pytest.approx(common / 2 + biases[nid], abs=1e-9)


def test_realistic_session_within_centimetres(setup):
    sc, tr, layout = setup
    rp = RadioParams()
    rng = np.random.default_rng(3)
    from uwbledger.radio import draw_node_biases

    biases = draw_node_biases(sc.node_ids, rng, rp)
    m = MeasurementSimulator(tr, rp, rng, 200.0, biases).measure(-1, -2.0, 0.0, sc.node_ids)
    c = calibrate_node_offsets(m, layout)
    err = [abs(c[n] - (rp.tof_bias_m / 2 + biases[n])) for n in sc.node_ids]
    assert max(err) < 0.04


def test_missing_pair_is_refused(setup):
    sc, tr, layout = setup
    m = MeasurementSimulator(tr, RadioParams.noise_free(), np.random.default_rng(0), 200.0, {}).measure(
        -1, -1.0, 0.0, [1, 2, 3, 4])
    with pytest.raises(CalibrationError, match="lacks ranges"):
        calibrate_node_offsets(m, layout)


def test_default_session_scales_with_n():
    from uwbledger.pipeline.calibration import all_pairs_round_s, default_calibration_s

    assert default_calibration_s(8, 200.0) == 2.0  # 28 pairs: 14 rounds in the 2 s floor
    assert all_pairs_round_s(50, 200.0) == pytest.approx(6.125)
    assert default_calibration_s(50, 200.0) == pytest.approx(18.375)
    assert default_calibration_s(200, 200.0) == pytest.approx(298.5)
    with pytest.raises(CalibrationError):
        all_pairs_round_s(1, 200.0)


def test_too_short_session_is_a_clear_error():
    from uwbledger.pipeline.calibration import check_calibration_s

    check_calibration_s(2.0, 8, 200.0)
    check_calibration_s(0.0, 200, 200.0)  # no session: nothing to check
    with pytest.raises(CalibrationError, match="cannot range all 1225 pairs of 50 nodes"):
        check_calibration_s(2.0, 50, 200.0)


def test_chunked_session_covers_every_pair_and_recovers_offsets():
    # swarm-50: 1225 pairs, a 3-round session measured in chunks of whole rounds
    from uwbledger.pipeline.calibration import default_calibration_s, measure_session
    from uwbledger.radio import draw_node_biases

    sc = load_scenario("swarm-50")
    tr = simulate_trajectories(sc, 0.5, 0.02)
    layout = {nid: tuple(tr.pos[0, a]) for a, nid in enumerate(sc.node_ids)}
    rp = RadioParams()
    rng = np.random.default_rng(5)
    biases = draw_node_biases(sc.node_ids, rng, rp)
    sim = MeasurementSimulator(tr, rp, rng, sc.f_uwb_max_hz, biases)
    calls = []

    def measure(tick, t0, t1, ids):
        calls.append((t0, t1))
        return sim.measure(tick, t0, t1, ids)

    s = default_calibration_s(sc.n, sc.f_uwb_max_hz)
    m = measure_session(measure, sc.node_ids, s, sc.f_uwb_max_hz, max_exchanges_per_call=1300)
    assert len(calls) == 3  # one round (1225 exchanges) per call
    assert len(m.tof_t) == pytest.approx(3 * 1225, abs=3)
    pairs = {tuple(sorted((int(i), int(j)))) for i, j in zip(m.tof_i, m.tof_j)}
    assert len(pairs) == 1225
    c = calibrate_node_offsets(m, layout)
    err = max(abs(c[nid] - (rp.tof_bias_m / 2 + biases[nid])) for nid in sc.node_ids)
    assert err < 0.05  # offsets are ~0.1-0.3 m; 3 samples per pair, 49 pairs per node


def test_calibration_session_bounds():
    import math

    import pytest

    from uwbledger.pipeline.calibration import CALIBRATION_MAX_S, CalibrationError, check_calibration_s

    check_calibration_s(0.0, 8, 200.0)
    check_calibration_s(CALIBRATION_MAX_S, 8, 200.0)
    for bad in (1e12, math.inf, math.nan, -1.0, True):
        with pytest.raises(CalibrationError, match=r"number of seconds in \[0, 3600\]"):
            check_calibration_s(bad, 8, 200.0)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(3, 14), rounds=st.integers(1, 4), seed=st.integers(0, 10**6), outliers=st.booleans())
def test_closed_form_equals_the_dense_least_squares(n, rounds, seed, outliers):
    """Large teams take the closed form of the same least-squares problem; it equals the dense solve."""
    from uwbledger.pipeline import calibration as cal
    from uwbledger.radio.measurements import TickMeasurements

    rng = np.random.default_rng(seed)
    ids = [int(x) for x in rng.choice(np.arange(1, 3 * n + 1), n, replace=False)]
    P = rng.uniform(0, 10, (n, 3))
    layout = {nid: tuple(P[a]) for a, nid in enumerate(ids)}
    c_true = rng.normal(0, 0.05, n)
    a_idx, b_idx = np.triu_indices(n, 1)
    a_idx, b_idx = np.tile(a_idx, rounds), np.tile(b_idx, rounds)
    flip = rng.random(len(a_idx)) < 0.5  # either end may be the initiator
    a_idx, b_idx = np.where(flip, b_idx, a_idx), np.where(flip, a_idx, b_idx)
    r = np.linalg.norm(P[a_idx] - P[b_idx], axis=1) + c_true[a_idx] + c_true[b_idx] + rng.normal(0, 0.02, len(a_idx))
    if outliers:
        r[rng.random(len(r)) < 0.1] += 3.0
    r[rng.random(len(r)) < 0.02] = np.nan  # lost exchanges are skipped
    ids_arr = np.asarray(ids)
    m = TickMeasurements(tick=-1, t=0.0, active_ids=tuple(sorted(ids)), passive_ids=(), tof_t=np.zeros(len(r)),
                         tof_i=ids_arr[a_idx], tof_j=ids_arr[b_idx], tof_range=r, tdoa_t=np.zeros(0),
                         tdoa_l=np.zeros(0, int), tdoa_i=np.zeros(0, int), tdoa_j=np.zeros(0, int),
                         tdoa_diff=np.zeros(0))
    try:
        dense = calibrate_node_offsets(m, layout)
    except CalibrationError as exc:
        with pytest.raises(CalibrationError, match="lacks ranges"):
            cal._offsets_closed_form(m, sorted(ids), np.array([layout[i] for i in sorted(ids)]))
        assert "lacks ranges" in str(exc)
        return
    closed = cal._offsets_closed_form(m, sorted(ids), np.array([layout[i] for i in sorted(ids)]))
    assert closed.keys() == dense.keys()
    for nid in ids:
        assert closed[nid] == pytest.approx(dense[nid], abs=1e-9)
