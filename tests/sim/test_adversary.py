"""The simulator's liars: schedule, offset, replay, range inflation (served, on the air, recorded); the [adversary] scenario table."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.scenario import AdversarySpec, ScenarioError, load_scenario, parse_scenario, scenario_dir
from uwbledger.sim.adversary import Adversary
from uwbledger.radio.measurements import TickMeasurements

IDS = (1, 2, 3, 4)


def meas(t0: float) -> TickMeasurements:
    e = np.zeros(0)
    return TickMeasurements(tick=0, t=t0 + 0.2, active_ids=IDS, passive_ids=(), tof_t=np.array([t0, t0 + 0.1, t0]),
                            tof_i=np.array([1, 1, 2]), tof_j=np.array([2, 3, 3]), tof_range=np.array([3.0, 4.0, 5.0]),
                            tdoa_t=e, tdoa_l=e.astype(int), tdoa_i=e.astype(int), tdoa_j=e.astype(int), tdoa_diff=e)


def test_offset_follows_the_schedule_and_moves_only_the_liars():
    adv = Adversary(AdversarySpec((3,), "offset", ((10.0, 0.5), (20.0, 1.0)), (0.6, 0.8)), IDS, 5.0)
    est = np.arange(12, dtype=float).reshape(4, 3)
    assert adv.magnitude(9.99) == 0 and not adv.lying(9.99)
    assert np.array_equal(adv.apply(9.99, est), est)
    out = adv.apply(10.0, est)
    assert np.allclose(out[2] - est[2], [0.3, 0.4, 0.0]) and np.array_equal(np.delete(out, 2, 0), np.delete(est, 2, 0))
    assert np.allclose(adv.apply(25.0, est)[2] - est[2], [0.6, 0.8, 0.0])


def test_replay_records_the_estimate_of_lag_seconds_ago():
    adv = Adversary(AdversarySpec((2,), "replay", ((1.0, 0.4),)), IDS, 5.0)  # lag 2 ticks
    for tick in range(8):
        est = np.full((4, 3), float(tick))
        out = adv.apply(tick * 0.2, est)
        adv.remember(est)
        if tick * 0.2 >= 1.0:
            assert out[1, 0] == tick - 2 and out[0, 0] == tick
        else:
            assert out[1, 0] == tick


def test_ranges_inflate_every_exchange_of_a_liar_from_its_start():
    adv = Adversary(AdversarySpec((3,), "ranges", ((1.0, 0.5),)), IDS, 5.0)
    assert np.array_equal(adv.measurements(meas(0.0)).tof_range, [3.0, 4.0, 5.0])
    assert np.allclose(adv.measurements(meas(1.0)).tof_range, [3.0, 4.5, 5.5])
    assert np.array_equal(adv.apply(2.0, np.ones((4, 3))), np.ones((4, 3)))  # positions recorded as estimated


def test_recorded_ranges_inflate_only_the_liars_records():
    adv = Adversary(AdversarySpec((3,), "recorded-ranges", ((1.0, 0.5),)), IDS, 5.0)
    rows = [(3, 1, 4.0), (1, 3, 4.0), (1, 2, 3.0)]
    assert adv.evidence(0.5, rows) == rows
    assert adv.evidence(1.0, rows) == [(3, 1, 4.5), (1, 3, 4.0), (1, 2, 3.0)]
    assert adv.measurements(meas(1.0)).tof_range.tolist() == [3.0, 4.0, 5.0]  # the radio is honest
    assert np.array_equal(adv.apply(2.0, np.ones((4, 3))), np.ones((4, 3)))


@settings(max_examples=60, deadline=None)
@given(t=st.floats(0, 100), steps=st.lists(st.floats(0, 50), min_size=1, max_size=4, unique=True))
def test_magnitude_is_the_last_step_started(t, steps):
    sched = tuple((float(s), float(i + 1)) for i, s in enumerate(sorted(steps)))
    adv = Adversary(AdversarySpec((1,), "offset", sched), IDS, 5.0)
    started = [m for s, m in sched if t >= s]
    assert adv.magnitude(t) == (started[-1] if started else 0.0)


def _paper() -> dict:
    return tomllib.loads((scenario_dir() / "paper.toml").read_text())


@pytest.mark.parametrize("table, msg", [
    ({"kind": "offset", "schedule": [[1, 0.5]]}, "nodes"),
    ({"nodes": [99], "kind": "offset", "schedule": [[1, 0.5]]}, "node 99 is not a node of the scenario"),
    ({"nodes": [3], "kind": "lie", "schedule": [[1, 0.5]]}, "must be one of 'offset'"),
    ({"nodes": [3], "kind": "offset", "schedule": []}, "schedule"),
    ({"nodes": [3], "kind": "offset", "schedule": [[5, 0.5], [1, 1.0]]}, "ascending"),
    ({"nodes": [3], "kind": "offset", "schedule": [[1, -0.5]]}, "outside"),
    ({"nodes": [3], "kind": "offset", "schedule": [[1, 0.5]], "direction": [0, 0]}, "must not be zero"),
    ({"nodes": [3], "kind": "offset", "schedule": [[1, 0.5]], "liar": 1}, "liar"),
    ({"nodes": [3], "kind": "offset", "schedule": [[1, float("nan")]]}, "finite"),
])
def test_bad_adversary_table_is_one_clear_error(table, msg):
    data = _paper()
    data["adversary"] = table
    with pytest.raises(ScenarioError, match=msg):
        parse_scenario(data)


def test_shipped_byzantine_scenarios_are_the_paper_with_a_liar():
    paper = load_scenario("paper")
    assert paper.adversary is None
    kinds = {}
    for name in ("offset", "ranges", "replay", "collude"):
        sc = load_scenario(f"byzantine-{name}")
        assert sc.nodes == paper.nodes and sc.orgs == paper.orgs and sc.k == paper.k
        kinds[name] = (sc.adversary.kind, sc.adversary.nodes, sc.adversary.start_s)
    assert kinds == {"offset": ("offset", (6,), 30.0), "ranges": ("ranges", (6,), 30.0),
                     "replay": ("replay", (6,), 30.0), "collude": ("offset", (5, 6), 30.0)}
    owners = {load_scenario("byzantine-collude").owner_of(n).name for n in (5, 6)}
    assert owners == {"Org3", "Org4"}
    assert replace(paper, adversary=None) == paper


def test_uwbledger_run_without_a_ledger_simulates_the_liar_undefended(tmp_path):
    from uwbledger.session.simulated import run_experiment

    o = run_experiment(load_scenario("byzantine-offset"), tmp_path / "out", ledger="none", duration_s=1.0,
                       variants=("improved",), calibration_s=0)
    assert o.summary["trust"]["defence"] is False and o.summary["trust"]["adversaries"] == {"6": 30.0}


def tdoa_meas(t0: float) -> TickMeasurements:
    m = meas(t0)
    return replace(m, tdoa_t=np.array([t0, t0, t0]), tdoa_l=np.array([4, 4, 4]), tdoa_i=np.array([1, 3, 1]),
                   tdoa_j=np.array([3, 2, 2]), tdoa_diff=np.array([0.1, 0.2, 0.3]))


def test_served_ranges_reach_the_localization_and_only_the_liars_records():
    adv = Adversary(AdversarySpec((3,), "ranges", ((1.0, 0.5),)), IDS, 5.0)
    got = adv.measurements(tdoa_meas(1.0))
    assert np.allclose(got.tof_range, [3.0, 4.5, 5.5])
    assert got.tdoa_diff.tolist() == [0.1, 0.2, 0.3]  # the air is honest
    rows = [(3, 1, 4.5), (1, 3, 4.5), (1, 2, 3.0)]  # the tick's ranges as served
    assert adv.evidence(0.5, rows) == rows
    assert adv.evidence(1.0, rows) == [(3, 1, 4.5), (1, 3, 4.0), (1, 2, 3.0)]  # node 1 records what it measured


def test_delay_lengthens_both_ends_and_shifts_the_listeners_tdoa():
    adv = Adversary(AdversarySpec((3,), "delay", ((1.0, 0.5),)), IDS, 5.0)
    assert adv.measurements(tdoa_meas(0.0)).tdoa_diff.tolist() == [0.1, 0.2, 0.3]
    got = adv.measurements(tdoa_meas(1.0))
    assert np.allclose(got.tof_range, [3.0, 4.5, 5.5])
    # liar as responder (1 -> 3): +0.5; as initiator (3 -> 2): -0.5; not in the pair: unchanged
    assert np.allclose(got.tdoa_diff, [0.6, -0.3, 0.3])
    rows = [(3, 1, 4.5), (1, 3, 4.5)]
    assert adv.evidence(1.0, rows) == rows  # both ends measured the long range
