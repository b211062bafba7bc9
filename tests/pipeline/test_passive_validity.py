"""The laboratory chain's passive-fix validity: an unsupported TDoA fix is held, not fresh, sigma inf."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.pipeline.loop import EstimatorConfig, UwbChain
from uwbledger.scenario import load_scenario


def _chain() -> UwbChain:
    sc = dataclasses.replace(load_scenario("team-4-moving"), k=3)
    chain = UwbChain(sc, EstimatorConfig("improved", "test", passive_validity=True))
    chain.prev = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [2.0, 3.0, 0.0]])
    return chain


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(-20, 20))
def test_a_fix_far_outside_the_active_hull_is_held(x: float, y: float) -> None:
    chain = _chain()  # ids 2, 5, 6, 9: 5, 6, 9 active at (0, 0), (4, 0), (2, 3); 2 listens
    est = chain.prev.copy()
    est[0, :2] = x, y
    ok, sig = np.ones(4, bool), np.full(4, 0.05)
    meas = SimpleNamespace(active_ids=(5, 6, 9))
    e2, ok2, s2 = chain._validate_passive(meas, est, ok, sig)
    from uwbledger.localization.validity import check_passive_fixes

    pairs = np.array([(0, 1), (0, 2), (1, 2)])
    supported = bool(check_passive_fixes(est[:1], est[1:], pairs).ok[0])
    assert bool(ok2[0]) == supported
    if supported:
        assert np.array_equal(e2, est) and s2[0] == 0.05
    else:
        assert np.array_equal(e2[0], chain.prev[0]) and s2[0] == np.inf and chain.stats.passive_flagged == 1
    assert np.array_equal(e2[1:], est[1:]) and ok2[1:].all()  # the active nodes are untouched
    if abs(x - 2) > 12 or abs(y - 1.5) > 12:
        assert not ok2[0]  # > 1 m outside the hull for sure


def test_off_by_default_and_in_the_paper_chain() -> None:
    assert EstimatorConfig("x", "y").passive_validity is False
