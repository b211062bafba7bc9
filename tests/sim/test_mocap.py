import numpy as np

from uwbledger.scenario import load_scenario
from uwbledger.sim.mocap import sample_mocap
from uwbledger.sim.robots import simulate_trajectories


def test_mocap_rate_and_millimetre_noise():
    sc = load_scenario("paper")
    tr = simulate_trajectories(sc, 10.0, 1.0 / 120)
    m = sample_mocap(tr, 120.0, np.random.default_rng(1), noise_std_m=0.001)
    assert m.rate_hz >= 100
    assert np.allclose(np.diff(m.t), 1 / 120)
    err = m.pos - tr.at(m.t)
    std = err.std()
    assert 0.0008 < std < 0.0012
    assert np.abs(err).max() < 0.01
    # the fixed node 1 stays at the origin up to the noise
    assert np.abs(m.pos[:, 0]).max() < 0.01
    # nearest() returns the latest sample at or before the time
    assert np.array_equal(m.nearest(1.0), m.pos[120])
    assert np.array_equal(m.nearest(1.0 + 0.5 / 120), m.pos[120])
