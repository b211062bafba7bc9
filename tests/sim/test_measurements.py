import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.radio import RadioParams
from uwbledger.scenario import load_scenario
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.robots import simulate_trajectories


@pytest.fixture(scope="module")
def traj():
    return simulate_trajectories(load_scenario("paper"), 4.0, 0.02)


def test_noise_free_measurements_equal_geometry_on_the_schedule(traj):
    sim = MeasurementSimulator(traj, RadioParams.noise_free(), np.random.default_rng(0), 200.0, node_biases={})
    m = sim.measure(3, 0.6, 0.8, [1, 2, 5, 8])
    assert m.active_ids == (1, 2, 5, 8) and m.passive_ids == (3, 4, 6, 7)
    assert len(m.tof_t) == 40  # 0.2 s at 200 exchanges/s
    assert np.all((m.tof_t >= 0.6) & (m.tof_t < 0.8))
    assert set(zip(m.tof_i, m.tof_j)) == {(1, 2), (1, 5), (1, 8), (2, 5), (2, 8), (5, 8)}
    idx = {nid: a for a, nid in enumerate(traj.node_ids)}
    P = traj.at(m.tof_t)
    e = np.arange(len(m.tof_t))
    d = np.linalg.norm(P[e, [idx[i] for i in m.tof_i]] - P[e, [idx[j] for j in m.tof_j]], axis=-1)
    assert np.allclose(m.tof_range, d)
    assert len(m.tdoa_t) == 40 * 4 and set(m.tdoa_l) == {3, 4, 6, 7}
    Pt = traj.at(m.tdoa_t)
    e = np.arange(len(m.tdoa_t))
    pl = Pt[e, [idx[x] for x in m.tdoa_l]]
    pi = Pt[e, [idx[x] for x in m.tdoa_i]]
    pj = Pt[e, [idx[x] for x in m.tdoa_j]]
    assert np.allclose(m.tdoa_diff, np.linalg.norm(pl - pj, axis=-1) - np.linalg.norm(pl - pi, axis=-1))


def test_default_radio_bias_and_noise_visible(traj):
    rp = RadioParams()
    sim = MeasurementSimulator(traj, rp, np.random.default_rng(1), 200.0, node_biases={})
    errs = []
    for s in range(10):
        m = sim.measure(s, 0.2 * s, 0.2 * s + 0.2, [1, 2, 3, 4])
        idx = {nid: a for a, nid in enumerate(traj.node_ids)}
        P = traj.at(m.tof_t)
        e = np.arange(len(m.tof_t))
        d = np.linalg.norm(P[e, [idx[i] for i in m.tof_i]] - P[e, [idx[j] for j in m.tof_j]], axis=-1)
        errs.append(m.tof_range - d)
    err = np.concatenate(errs)
    assert abs(np.median(err) - rp.tof_bias_m) < 0.03
    assert 0.5 * rp.tof_sigma_m < np.std(err[np.abs(err - rp.tof_bias_m) < 5 * rp.tof_sigma_m]) < 1.5 * rp.tof_sigma_m


def test_same_rng_same_measurements_and_bad_ids(traj):
    a = MeasurementSimulator(traj, RadioParams(), np.random.default_rng(5), 200.0).measure(0, 0, 0.2, [1, 2, 3])
    b = MeasurementSimulator(traj, RadioParams(), np.random.default_rng(5), 200.0).measure(0, 0, 0.2, [1, 2, 3])
    assert np.array_equal(a.tof_range, b.tof_range) and np.array_equal(a.tdoa_diff, b.tdoa_diff)
    with pytest.raises(ValueError, match="99"):
        MeasurementSimulator(traj, RadioParams(), np.random.default_rng(5), 200.0).measure(0, 0, 0.2, [1, 2, 99])


def test_exchanges_follow_the_radio_schedule_exactly(traj):
    from uwbledger.radio import Schedule

    sim = MeasurementSimulator(traj, RadioParams(), np.random.default_rng(0), 200.0)
    for active, (t0, t1) in [((1, 2, 3, 4), (0.0, 0.2)), ((1, 2, 5, 7, 8), (1.4, 1.6)), (tuple(range(1, 9)), (-2.0, 0.0))]:
        m = sim.measure(0, t0, t1, active)
        ex = list(Schedule(active, 200.0).exchanges(t0, t1))
        assert list(m.tof_t) == [e.t_s for e in ex]
        assert list(zip(m.tof_i.tolist(), m.tof_j.tolist())) == [(e.initiator, e.responder) for e in ex]


@settings(max_examples=60, deadline=None)
@given(st.floats(-5.0, 3.5), st.floats(0.001, 0.5), st.sampled_from([50.0, 150.0, 200.0, 333.0, 1000.0]),
       st.sampled_from([(1, 2, 3), (1, 2, 4, 8), tuple(range(1, 9))]))
def test_exchange_count_equals_the_schedule_for_any_window(traj, t0, width, f_hz, active):
    # the simulator counts a window's exchanges arithmetically; the schedule's generator is the oracle
    from uwbledger.radio import Schedule

    t1 = t0 + width
    ex = list(Schedule(active, f_hz).exchanges(t0, t1))
    sim = MeasurementSimulator(traj, RadioParams.noise_free(), np.random.default_rng(0), f_hz, node_biases={})
    if not ex:
        with pytest.raises(ValueError, match="shorter than one exchange slot"):
            sim.measure(0, t0, t1, active)
        return
    m = sim.measure(0, t0, t1, active)
    assert list(m.tof_t) == [e.t_s for e in ex]


def test_bad_active_sets_rejected_on_every_call_not_only_the_first(traj):
    sim = MeasurementSimulator(traj, RadioParams(), np.random.default_rng(5), 200.0)
    for _ in range(2):  # per-active-set caches must not remember a failed validation as valid
        with pytest.raises(ValueError, match="99"):
            sim.measure(0, 0, 0.2, [1, 2, 99])
        with pytest.raises(ValueError):
            sim.measure(0, 0, 0.2, [3])  # a schedule needs two active nodes
    with pytest.raises(ValueError, match="shorter than one exchange slot"):
        sim.measure(0, 0.2, 0.2, [1, 2, 3])
    with pytest.raises(ValueError, match="too long"):
        sim.measure(0, 0.0, 1e9, [1, 2, 3])


def test_windows_shorter_than_a_round_continue_the_round() -> None:
    """Ranges slower than the loop (20 exchanges/s, 6 pairs, 5 Hz ticks): every pair gets its turn."""
    import numpy as _np

    from uwbledger.radio import RadioParams as _RP
    from uwbledger.scenario import load_scenario as _load
    from uwbledger.sim.measurements import MeasurementSimulator as _MS
    from uwbledger.sim.robots import simulate_trajectories as _traj

    sc = _load("team-4-moving")
    sim = _MS(_traj(sc, 5.0, 0.02), _RP.noise_free(), _np.random.default_rng(0), 20.0)
    seen = []
    for s in range(3):
        m = sim.measure(s, s * 0.2, (s + 1) * 0.2, sc.node_ids)
        seen += [tuple(sorted(p)) for p in zip(m.tof_i.tolist(), m.tof_j.tolist())]
    assert len(seen) == 12 and len(set(seen)) == 6  # two full rounds over three ticks
    # a window of at least one round starts at the round's first pair, as before
    sim2 = _MS(_traj(sc, 5.0, 0.02), _RP.noise_free(), _np.random.default_rng(0), 200.0)
    a = sim2.measure(0, 0.0, 0.2, sc.node_ids)
    b = sim2.measure(1, 0.2, 0.4, sc.node_ids)
    assert (a.tof_i[0], a.tof_j[0]) == (b.tof_i[0], b.tof_j[0])
