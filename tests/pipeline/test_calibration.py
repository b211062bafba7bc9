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
