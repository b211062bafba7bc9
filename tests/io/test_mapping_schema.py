"""The replay mapping schema: hostile cases are one MappingError line; a fuzz of the parser."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from uwbledger.io.mapping import MappingError, load_mapping, parse_mapping

from tests._fuzz import edits, hostile_values, mutate, paths

EXAMPLE = tomllib.loads((Path(__file__).resolve().parents[2] / "examples" / "tiers-shortbag.toml").read_text())


def test_the_example_parses():
    assert parse_mapping(copy.deepcopy(EXAMPLE)).k == 4


@pytest.mark.parametrize("section, key, value, message", [
    (None, "nodez", [], r"nodez: unknown key; did you mean 'nodes'\?"),
    ("recording", "max_range_age", 0.3, r"recording\.max_range_age: unknown key; did you mean 'max_range_age_s'\?"),
    ("roles", "k", 3.7, r"roles\.k: must be an integer, got 3\.7"),
    ("roles", "always_active", "12", r"roles\.always_active: must be a list"),
    ("roles", "always_active", [1, 1], r"roles\.always_active: node 1 is listed twice"),
    ("roles", "hysteresis", 5.0, r"roles\.hysteresis: 5\.0 is outside"),
    ("roles", "cost", "nope", r"roles\.cost: unknown cost 'nope'"),
    ("recording", "mocap_lag_s", "soon", r"recording\.mocap_lag_s: must be a finite number"),
    ("rates", "loop_hz", float("nan"), r"rates\.loop_hz: must be a finite number, got nan"),
    (None, "name", "../../x", r"name: '\.\./\.\./x' is not a safe name"),
])
def test_hostile_mapping_values_are_one_line(section, key, value, message):
    data = copy.deepcopy(EXAMPLE)
    (data if section is None else data[section])[key] = value
    with pytest.raises(MappingError, match=message) as exc:
        parse_mapping(data)
    assert "\n" not in str(exc.value)


def test_a_bad_organisation_name_is_refused():
    data = copy.deepcopy(EXAMPLE)
    data["orgs"][0]["name"] = "/some/dir"
    with pytest.raises(MappingError, match=r"orgs\[0\]\.name: '/some/dir' is not a safe name"):
        parse_mapping(data)


def test_binary_and_folder_mapping_files(tmp_path):
    f = tmp_path / "m.toml"
    f.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(MappingError, match="not a text"):
        load_mapping(f)
    with pytest.raises(MappingError, match="no such mapping file"):
        load_mapping(tmp_path)


PATHS = [p for p in paths(EXAMPLE) if p]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(changes=edits(PATHS, hostile_values("TIERS", "estimate", "mocap", "header")))
def test_fuzz_mapping_mutations_parse_or_raise_mapping_error(changes):
    try:
        parse_mapping(mutate(EXAMPLE, changes))
    except MappingError as exc:
        assert "\n" not in str(exc)
