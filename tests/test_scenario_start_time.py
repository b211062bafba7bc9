"""A scenario's ``start_time``: parsed from TOML date-times and ISO 8601 strings, default fixed, bad input one error."""

from __future__ import annotations

import tomllib
from datetime import datetime, timedelta, timezone

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwbledger.scenario import DEFAULT_START_TIME, ScenarioError, load_scenario, parse_start_time, scenario_dir


def test_default_start_time_is_fixed_and_documented():
    assert DEFAULT_START_TIME == "2026-01-01T00:00:00Z"
    assert load_scenario("paper").start_time_unix_s == 1767225600.0


@given(st.datetimes(min_value=datetime(1971, 1, 1), max_value=datetime(2100, 1, 1),
                    timezones=st.sampled_from([timezone.utc, timezone(timedelta(hours=3)),
                                               timezone(timedelta(hours=-9, minutes=-30))])))
def test_toml_and_iso_forms_agree(dt):
    want = dt.timestamp()
    assert parse_start_time(dt.isoformat()) == want
    toml = tomllib.loads(f"start_time = {dt.isoformat()}")["start_time"]  # a TOML offset date-time
    assert parse_start_time(toml) == pytest.approx(want, abs=1e-6)


@given(st.one_of(st.text(max_size=30), st.integers(), st.floats(), st.none(), st.lists(st.integers(), max_size=2)))
def test_anything_else_is_one_clear_error(value):
    try:
        ts = parse_start_time(value)
    except ScenarioError as exc:
        assert str(exc).startswith("start_time: ")
    else:  # only a string that is an ISO date-time with an offset gets through
        assert isinstance(value, str) and 0 <= ts < 2 ** 32


@pytest.mark.parametrize("bad", ["2026-01-01T00:00:00", "yesterday", "1969-12-31T00:00:00Z", "2200-01-01T00:00:00Z"])
def test_naive_unparsable_or_out_of_range_times_are_refused(bad):
    with pytest.raises(ScenarioError, match="start_time"):
        parse_start_time(bad)


def test_a_scenario_file_sets_its_start_time(tmp_path):
    text = (scenario_dir() / "paper.toml").read_text()
    for line, want in (("start_time = 2025-06-01T09:30:00+02:00", 1748763000.0),
                       ('start_time = "2025-06-01T07:30:00Z"', 1748763000.0)):
        p = tmp_path / "s.toml"
        p.write_text(line + "\n" + text)
        assert load_scenario(p).start_time_unix_s == want
    p.write_text("start_time = 2025-06-01T09:30:00\n" + text)  # a local date-time: no offset
    with pytest.raises(ScenarioError, match="start_time: .* has no UTC offset"):
        load_scenario(p)
