"""uwbledger.radio.schedule: air-time formulas and the exchange generator."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwbledger.radio import (
    Schedule,
    exchanges_per_round,
    k_for_rates,
    k_max_pairwise,
    localization_rates,
    round_duration_s,
    round_pairs,
)


def test_numpy_integers_accepted():
    import numpy as np

    assert localization_rates(np.int64(8), np.int32(4), 200.0) == localization_rates(8, 4, 200.0)
    assert exchanges_per_round(np.int64(5)) == 10


def test_paper_numbers():
    assert k_for_rates(200.0, 50.0) == 4
    assert exchanges_per_round(4) == 6
    assert round_duration_s(4, 200.0) == pytest.approx(0.03)
    r = localization_rates(8, 4, 200.0)
    assert r.active_hz == pytest.approx(200 / 6)
    assert r.passive_hz == pytest.approx(200 / 6)
    assert r.all_active_hz == pytest.approx(200 / 28)  # ~7.1 Hz: the TIERS recording's ~7.3 Hz per pair


@given(st.integers(2, 40), st.integers(2, 40), st.floats(1.0, 5000.0))
def test_rate_formulas(n, k, f):
    if k > n:
        n, k = k, n
    r = localization_rates(n, k, f)
    assert r.active_hz == pytest.approx(2 * f / (k * (k - 1)))
    assert r.all_active_hz == pytest.approx(2 * f / (n * (n - 1)))
    assert r.active_hz >= r.all_active_hz
    assert round_duration_s(k, f) * r.active_hz == pytest.approx(1.0)


@given(st.floats(1.0, 1000.0), st.floats(0.5, 500.0))
def test_k_rules(f_uwb, f_loc):
    k = k_for_rates(f_uwb, f_loc)
    assert k <= f_uwb / f_loc < k + 1
    kp = k_max_pairwise(f_uwb, f_loc)
    if f_uwb / f_loc >= 1:
        assert kp * (kp - 1) / 2 <= f_uwb / f_loc + 1e-9
        assert (kp + 1) * kp / 2 > f_uwb / f_loc


@given(st.integers(0, 14))
def test_round_pairs_cover_every_pair_once(k):
    ids = list(range(10, 10 + k))
    pairs = round_pairs(ids)
    assert len(pairs) == exchanges_per_round(k)
    assert set(pairs) == set(itertools.combinations(ids, 2))


def test_schedule_exchange_times():
    s = Schedule((1, 2, 5, 7), 200.0)
    assert s.round_s == pytest.approx(0.03)
    ex = list(s.exchanges(1.0, 1.1))
    assert len(ex) == 20
    assert all(b.t_s - a.t_s == pytest.approx(0.005) for a, b in zip(ex, ex[1:]))
    assert [(e.initiator, e.responder) for e in ex[:6]] == round_pairs((1, 2, 5, 7))
    assert [(e.initiator, e.responder) for e in ex[6:12]] == round_pairs((1, 2, 5, 7))
    one = s.round(2.0)
    assert len(one) == 6 and one[0].t_s == 2.0 and one[-1].t_s == pytest.approx(2.025)


@pytest.mark.parametrize("call", [
    lambda: localization_rates(3, 4, 200.0),
    lambda: localization_rates(5, 1, 200.0),
    lambda: round_duration_s(3, 0.0),
    lambda: k_for_rates(200.0, -1.0),
    lambda: Schedule((1,), 200.0),
    lambda: Schedule((1, 1), 200.0),
    lambda: round_pairs([1, 2, 2]),
    lambda: exchanges_per_round(-1),
])
def test_bad_input_rejected(call):
    with pytest.raises(ValueError):
        call()
