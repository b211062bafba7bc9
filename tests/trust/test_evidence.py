"""A tick's ranges as evidence, and the check's parameters for a radio model."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.radio import RadioParams
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.trust import check_config, tick_ranges


def meas(i, j, r) -> TickMeasurements:
    e = np.zeros(0)
    n = len(i)
    return TickMeasurements(tick=3, t=0.8, active_ids=(1, 2, 3), passive_ids=(), tof_t=np.linspace(0.6, 0.79, n),
                            tof_i=np.array(i), tof_j=np.array(j), tof_range=np.array(r, float), tdoa_t=e,
                            tdoa_l=e.astype(int), tdoa_i=e.astype(int), tdoa_j=e.astype(int), tdoa_diff=e)


def test_median_per_pair_both_directions():
    got = tick_ranges(meas([1, 1, 2, 1, 1], [2, 3, 3, 2, 2], [3.0, 4.0, 5.0, 3.2, 9.0]))
    assert got == [(1, 2, 3.2), (2, 1, 3.2), (1, 3, 4.0), (3, 1, 4.0), (2, 3, 5.0), (3, 2, 5.0)]
    assert tick_ranges(meas([], [], [])) == []
    assert tick_ranges(meas([1, 2], [2, 1], [np.nan, 2.0])) == [(1, 2, 2.0), (2, 1, 2.0)]


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 6), st.integers(1, 6), st.floats(0, 50)), min_size=1, max_size=40))
def test_tick_ranges_equal_a_plain_median(rows):
    rows = [(a, b, r) for a, b, r in rows if a != b]
    got = tick_ranges(meas([a for a, _, _ in rows], [b for _, b, _ in rows], [r for *_, r in rows]))
    want = {}
    for a, b, r in rows:
        want.setdefault((min(a, b), max(a, b)), []).append(r)
    expect = []
    for (a, b), v in sorted(want.items()):
        expect += [(a, b, float(np.median(v))), (b, a, float(np.median(v)))]
    assert got == expect


def test_check_config_follows_the_radio():
    assert check_config(RadioParams()) == {"bias_mm": 377, "pos_tol_mm": 150, "tdoa_tol_mm": 75}
    assert check_config(RadioParams.conservative()) == {"bias_mm": 300, "pos_tol_mm": 300, "tdoa_tol_mm": 150}
    assert check_config(RadioParams(), {2: 0.2004, 1: -0.0126}) == {
        "bias_mm": 377, "pos_tol_mm": 150, "tdoa_tol_mm": 75, "offsets_mm": {"1": -13, "2": 200}}
    assert check_config(RadioParams(), None, (2, 1))["frame_nodes"] == [1, 2]


def test_listeners_take_the_recorded_anchors():
    """localize_tick's anchors_of: the TDoA fixes use what it returns for the active nodes."""
    from uwbledger.localization import localize_tick
    from uwbledger.pipeline.loop import improved_estimator
    from uwbledger.session.simulated import SIM_DT_S
    from uwbledger.radio import draw_node_biases
    from uwbledger.scenario import load_scenario
    from uwbledger.sim.measurements import MeasurementSimulator
    from uwbledger.sim.robots import RobotLimits, simulate_trajectories

    sc = load_scenario("paper")
    radio = RadioParams.noise_free()
    traj = simulate_trajectories(sc, 1.0, SIM_DT_S, RobotLimits.from_scenario(sc))
    ids = list(sc.node_ids)
    cfg = improved_estimator(sc, radio)
    heights = np.zeros(len(ids))

    def run(anchors_of):
        sim = MeasurementSimulator(traj, radio, np.random.default_rng(1), sc.f_uwb_max_hz,
                                   draw_node_biases(ids, np.random.default_rng(2), radio))
        m = sim.measure(0, 0.0, 0.2, (1, 2, 3, 4))
        return localize_tick(m, ids, heights, traj.pos[0].copy(), cfg, anchors_of=anchors_of)[0]

    plain = run(None)
    assert np.array_equal(run(lambda e: e), plain)

    def shifted(e):
        e[ids.index(4), 1] += 1.0
        return e

    moved = run(shifted)
    passive = [ids.index(n) for n in (5, 6, 7, 8)]
    active = [ids.index(n) for n in (1, 2, 3, 4)]
    assert np.array_equal(moved[active], plain[active])  # the active solve is the radio's
    assert np.abs(moved[passive] - plain[passive]).max() > 0.2  # the listeners follow the false anchor
