"""The scenario schema: every hostile case names its field in one line; a fuzz of the parser."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from uwbledger.errors import UwbledgerError
from uwbledger.scenario import ScenarioError, load_scenario, parse_scenario, scenario_dir

from tests._fuzz import edits, hostile_values, mutate, paths

PAPER = tomllib.loads((scenario_dir() / "paper.toml").read_text())


def _with(**changes) -> dict:
    data = copy.deepcopy(PAPER)
    for path, value in changes.items():
        *head, last = path.split("__")
        target = data
        for part in head:
            target = target[int(part)] if part.isdigit() else target[part]
        if value is _DELETE:
            del target[last]
        else:
            target[int(last) if last.isdigit() else last] = value
    return data


_DELETE = object()


@pytest.mark.parametrize("changes, message", [
    ({"roles__cost": "nope"}, r"roles\.cost: unknown cost 'nope'"),
    ({"roles__solver": "magic"}, r"roles\.solver: unknown solver 'magic'"),
    ({"roles__always_active": [1, 1, 2]}, r"roles\.always_active: node 1 is listed twice"),
    ({"roles__hysteresis": 5.0}, r"roles\.hysteresis: 5\.0 is outside \[0, 1\]"),
    ({"roles__hysteresis": 1.0}, r"roles\.hysteresis: 1\.0 must be a finite relative margin in \[0, 1\)"),
    ({"roles__k": 0, "roles__always_active": []}, r"roles\.k: 0 must be between 1"),
    ({"orgs__1__msp_id": "Org1MSP"}, r"orgs: msp_id 'Org1MSP' is used by two organisations"),
    ({"nodes__3__id": "four"}, r"nodes\[3\]\.id: must be an integer, got 'four'"),
    ({"nodes": 5}, r"nodes: must be a list, got 5"),
    ({"duration_s": math.nan}, r"duration_s: must be a finite number, got nan"),
    ({"duration_s": math.inf}, r"duration_s: must be a finite number, got inf"),
    ({"duration_s": "long"}, r"duration_s: must be a finite number, got 'long'"),
    ({"duration_s": 1e9}, r"duration_s: 1000000000.0 is outside \(0, 86400\]"),
    ({"roles__k": "four"}, r"roles\.k: must be an integer, got 'four'"),
    ({"roles__k": 3.7}, r"roles\.k: must be an integer, got 3\.7"),
    ({"roles__k": True}, r"roles\.k: must be an integer, got True"),
    ({"roles__always_active": "12"}, r"roles\.always_active: must be a list, got '12'"),
    ({"roles__k": 2, "roles__always_active": []}, r"roles\.k: 2 active nodes cannot localize"),
    ({"nodes__1__position": [0.0, 0.0, 0.0]}, r"node 2 starts 0\.000 m from node 1"),
    ({"orgs__0__name": "/some/dir"}, r"orgs\[0\]\.name: '/some/dir' is not a safe name"),
    ({"orgs__0__name": "../../x"}, r"orgs\[0\]\.name: '\.\./\.\./x' is not a safe name"),
    ({"name": "../x"}, r"name: '\.\./x' is not a safe name"),
    ({"seed": 2**32}, r"seed: 4294967296 is outside \[0, 4294967295\]"),
    ({"seed": -1}, r"seed: -1 is outside"),
    ({"nodes__0__fixed": "yes"}, r"nodes\[0\]\.fixed: must be true or false"),
    ({"nodes__2__start": [1.0, 2.0]}, r"nodes\[2\]\.start: must have 3 entries, got 2"),
    ({"nodes__2__position": [1.0, 2.0, 0.0]}, r"nodes\[2\]\.position: not a field of this node"),
    ({"nodes__2__start": _DELETE}, r"nodes\[2\]\.start: missing"),
    ({"nodes__2__id": 1}, r"nodes\[2\]\.id: node id 1 is used twice"),
    ({"rates__loop_hz": 0}, r"rates\.loop_hz: 0 is outside \(0, 1000\]"),
    ({"radio": {"tof_sigma_m": -1.0}}, r"radio: .*tof_sigma_m must be >= 0"),
    ({"radio": {"tof_sigmaa_m": 0.1}}, r"radio\.tof_sigmaa_m: unknown key; did you mean 'tof_sigma_m'\?"),
    ({"robot__max_speed": 1.0}, r"robot\.max_speed: unknown key; did you mean 'max_speed_mps'\?"),
    ({"orgs": []}, r"orgs: must have 1 to 64 entries, got 0"),
])
def test_each_hostile_case_is_one_line_naming_its_field(changes, message):
    with pytest.raises(ScenarioError, match=message) as exc:
        parse_scenario(_with(**changes))
    assert "\n" not in str(exc.value) and isinstance(exc.value, UwbledgerError)


def test_a_misspelt_key_is_refused_with_the_nearest_known_one():
    data = _with()
    data["duraton_s"] = data.pop("duration_s")
    with pytest.raises(ScenarioError, match=r"duraton_s: unknown key; did you mean 'duration_s'\?"):
        parse_scenario(data)
    with pytest.raises(ScenarioError, match=r"roles\.kk: unknown key; did you mean 'k'\?"):
        parse_scenario(_with(roles__kk=4))


@pytest.mark.parametrize("content, message", [
    (b"\x00\x01\xff\xfe binary", "not a text \\(UTF-8\\) file"),
    (b"k = [", "not valid TOML"),
    (b"", "orgs: missing"),
])
def test_bad_files_are_one_line(tmp_path, content, message):
    f = tmp_path / "s.toml"
    f.write_bytes(content)
    with pytest.raises(ScenarioError, match=message) as exc:
        load_scenario(f)
    assert "\n" not in str(exc.value)


def test_a_folder_or_an_unknown_name_is_one_line(tmp_path):
    with pytest.raises(ScenarioError, match="is a folder, not a scenario file"):
        load_scenario(tmp_path)
    for name in ("no-such", "../../no-such-dir/x", "/nonexistent/x"):
        with pytest.raises(ScenarioError, match="no scenario file or shipped scenario"):
            load_scenario(name)


def test_shipped_scenarios_pass():
    for name in ("paper", "swarm-50", "swarm-200"):
        assert load_scenario(name).name == name


# -- fuzz: any mutation of the paper scenario parses or is a ScenarioError -------------

ALL_PATHS = [p for p in paths(PAPER) if p]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(changes=edits(ALL_PATHS, hostile_values("Org1", "tiers-triangles", "auto", "uwb")))
def test_fuzz_scenario_mutations_parse_or_raise_scenario_error(changes):
    try:
        sc = parse_scenario(mutate(PAPER, changes))
    except ScenarioError as exc:
        assert "\n" not in str(exc)
        return
    assert all(math.isfinite(v) for nd in sc.nodes for v in (nd.position or nd.start))
    assert 1 <= sc.k <= sc.n and 0 <= sc.seed < 2**32 and 0 < sc.duration_s <= 86400


@settings(max_examples=200, deadline=None)
@given(raw=st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_fuzz_scenario_files_load_or_raise_scenario_error(tmp_path_factory, raw):
    f = tmp_path_factory.mktemp("fuzz") / "s.toml"
    f.write_bytes(raw)
    try:
        load_scenario(f)
    except ScenarioError as exc:
        assert "\n" not in str(exc)
