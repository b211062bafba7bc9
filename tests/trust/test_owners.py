"""What the owners record: a liar's lie, the evidence with the defence only, suspects' records not anchors."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.report.trust import _spans
from uwbledger.scenario import AdversarySpec, load_scenario
from uwbledger.sim.adversary import Adversary
from uwbledger.trust.owners import Owners

IDS = (1, 2, 3, 4, 5, 6, 7, 8)


def _liar() -> Adversary:
    spec = load_scenario("byzantine-offset").adversary
    assert isinstance(spec, AdversarySpec) and spec.nodes == (6,)
    return Adversary(spec, IDS, 5.0)


def test_honest_owners_without_defence_change_nothing() -> None:
    o = Owners(IDS, None, False)
    est = np.arange(24, dtype=float).reshape(8, 3)
    assert o.anchors_of(10.0) is None
    assert o.recorded(10.0, est) is est
    assert o.evidence(10.0, None) is None  # type: ignore[arg-type]  # defence off: the measurements are not read


@given(st.lists(st.sampled_from(IDS), max_size=4, unique=True),
       st.lists(st.floats(-50, 50, allow_nan=False), min_size=24, max_size=24))
@settings(max_examples=50, deadline=None)
def test_suspects_records_are_not_anchors(suspects: list[int], xs: list[float]) -> None:
    o = Owners(IDS, _liar(), True)
    o.end_tick(np.zeros((8, 3)), suspects)
    est = np.array(xs).reshape(8, 3)
    t = 60.0  # the liar lies
    anchors = o.anchors_of(t)
    assert anchors is not None
    got = anchors(est)
    rec = o.recorded(t, est)
    for a, n in enumerate(IDS):
        assert np.array_equal(got[a], est[a] if n in suspects else rec[a])
    assert not np.array_equal(rec[IDS.index(6)], est[IDS.index(6)])  # node 6 records a lie at 60 s
    assert np.array_equal(np.delete(rec, IDS.index(6), 0), np.delete(est, IDS.index(6), 0))


@given(st.lists(st.integers(0, 200), max_size=40, unique=True))
def test_spans_cover_exactly_the_ticks(ticks: list[int]) -> None:
    spans = _spans(ticks)
    covered = [k for a, b in spans for k in range(a, b + 1)]
    assert covered == sorted(ticks)
    assert all(b2[0] > b1[1] + 1 for b1, b2 in zip(spans, spans[1:]))
