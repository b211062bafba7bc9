"""TickClock figures on a fake clock; RealtimePacer's lateness."""

from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.session.sinks import RealtimePacer
from uwbledger.session.ticks import TickClock


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 0.5).filter(lambda d: abs(d - 0.2) > 1e-6), min_size=1, max_size=60))
def test_figures_and_overruns(durations):
    # (durations within 1 us of the 200 ms period are left out: the fake clock's float sums round)
    now = [100.0]
    tc = TickClock(0.2, clock=lambda: now[0], cpu=lambda: now[0] / 2)
    for d in durations:
        tc.start()
        now[0] += d
        tc.stop()
    s = tc.summary()
    assert s["ticks"] == len(durations) and s["period_ms"] == 200.0
    assert s["over_period"] == sum(d * 1e3 > 200.0 for d in durations)
    assert s["wall_p50_ms"] <= s["wall_p99_ms"] <= s["wall_max_ms"] + 1e-9
    assert s["wall_max_ms"] == pytest.approx(1e3 * max(durations), abs=1e-3)
    assert s["cpu_p50_ms"] == pytest.approx(s["wall_p50_ms"] / 2, abs=1e-3)
    assert s["wall_total_s"] == pytest.approx(sum(durations), abs=1e-3)


def test_bad_period_is_refused():
    with pytest.raises(ValueError, match="positive"):
        TickClock(0.0)


class _Tick:
    def __init__(self, tick: int, t: float):
        self.tick, self.t = tick, t


def test_pacer_says_once_when_the_loop_cannot_keep_up(monkeypatch):
    import uwbledger.session.sinks as sinks

    now = [0.0]
    monkeypatch.setattr(sinks.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(sinks.time, "sleep", lambda dt: now.__setitem__(0, now[0] + dt))
    lines: list[str] = []
    pace = RealtimePacer(1.0, warn=lines.append)
    for s, work in enumerate([0.05, 0.05, 0.6, 0.6, 0.05, 0.05]):  # two ticks of 0.6 s in a 0.2 s loop
        now[0] += work
        pace.on_tick(_Tick(s, 0.2 * (s + 1)))
    got = pace.summary()
    assert not got["kept_up"] and got["late_ticks"] >= 2 and got["max_lag_ms"] > 200
    assert len(lines) == 1 and "cannot keep up" in lines[0]


def test_pacer_keeps_up_when_the_ticks_are_fast(monkeypatch):
    import uwbledger.session.sinks as sinks

    now = [0.0]
    monkeypatch.setattr(sinks.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(sinks.time, "sleep", lambda dt: now.__setitem__(0, now[0] + dt))
    pace = RealtimePacer(1.0, warn=lambda line: pytest.fail(line))
    for s in range(10):
        now[0] += 0.03
        pace.on_tick(_Tick(s, 0.2 * (s + 1)))
    assert pace.summary()["kept_up"] and now[0] == pytest.approx(0.2 * 9 + 0.03)
