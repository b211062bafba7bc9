"""``roles.frame_nodes`` of a mapping: any two distinct nodes, also always active; bad input is one line."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.io.mapping import MappingError, parse_mapping

EXAMPLE = tomllib.loads((Path(__file__).resolve().parents[2] / "examples" / "team-4-moving.toml").read_text())


def _with_ids(ids: list[int]) -> dict:
    data = copy.deepcopy(EXAMPLE)
    data["nodes"] = [{"id": i, "owner": "OrgA", "body": f"n_{i}", "fixed": False} for i in ids]
    data["roles"].pop("always_active")
    data["roles"].pop("frame_nodes")
    data["roles"]["k"] = min(4, len(ids))
    return data


@settings(max_examples=60, deadline=None)
@given(ids=st.lists(st.integers(1, 10**6), min_size=3, max_size=8, unique=True), data=st.data())
def test_any_two_distinct_nodes_can_be_the_frame(ids: list[int], data: st.DataObject) -> None:
    origin, axis = data.draw(st.permutations(ids))[:2]
    d = _with_ids(ids)
    d["roles"]["frame_nodes"] = [origin, axis]
    mp = parse_mapping(d)
    assert mp.frame_nodes == (origin, axis)
    assert mp.always_active == (origin, axis)  # default: the frame nodes range at every tick


@settings(max_examples=60, deadline=None)
@given(ids=st.lists(st.integers(1, 1000), min_size=3, max_size=6, unique=True),
       frame=st.one_of(st.lists(st.integers(-5, 2000), min_size=0, max_size=4), st.integers(), st.text(max_size=5),
                       st.lists(st.booleans(), min_size=2, max_size=2), st.lists(st.floats(), min_size=2, max_size=2)))
def test_bad_frame_nodes_are_one_line(ids: list[int], frame: object) -> None:
    d = _with_ids(ids)
    d["roles"]["frame_nodes"] = frame
    try:
        mp = parse_mapping(d)
    except MappingError as exc:
        msg = str(exc)
        assert "\n" not in msg and "frame_nodes" in msg, msg
        return
    # accepted only when it is two distinct nodes of the mapping
    assert isinstance(frame, list) and len(frame) == 2 and frame[0] != frame[1] and set(frame) <= set(ids)
    assert mp.frame_nodes == tuple(frame)


@pytest.mark.parametrize("roles, message", [
    ({"frame_nodes": [5, 5]}, r"two different nodes"),
    ({"frame_nodes": [5, 7]}, r"roles\.frame_nodes: node\(s\) \[7\] are not in nodes"),
    ({"frame_nodes": [5, 6], "always_active": [5, 2]}, r"node\(s\) \[6\] must also be in roles\.always_active"),
    ({"frame_nodes": [5]}, r"roles\.frame_nodes: must have 2 entries"),
    ({"frame_nodes": "5,6"}, r"roles\.frame_nodes: must be a list"),
    ({"frame_nodes": [5, 6.0]}, r"roles\.frame_nodes\[1\]: must be an integer"),
])
def test_frame_node_errors_name_the_field(roles: dict, message: str) -> None:
    d = copy.deepcopy(EXAMPLE)
    d["roles"].pop("always_active")
    d["roles"].update(roles)
    with pytest.raises(MappingError, match=message) as exc:
        parse_mapping(d)
    assert "\n" not in str(exc.value)
