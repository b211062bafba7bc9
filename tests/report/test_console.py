"""Console summaries stay one readable line per chain for any number of nodes."""

from __future__ import annotations

import re

from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.report.console import MAX_LISTED, WORST_NAMED, chain_lines, overlap_text, relative_lines


def _summary(overlaps: list[float]) -> dict:
    nodes = {str(i + 3): {"overlap": o} for i, o in enumerate(overlaps)}
    return {"variants": {"improved": {"nodes": nodes, "passive_outside_hull": 0.15, "rmse_active_m": 0.05,
                                      "rmse_passive_m": None}}}


def test_few_robots_are_listed_one_by_one():
    s = _summary([0.99, 0.5, 1.0])
    (line,) = chain_lines(s, ["3", "4", "5"])
    assert "overlap % per node 3:99.0 4:50.0 5:100.0" in line
    assert "RMSE active 0.050 m passive – m" in line and "outside hull 15.00 %" in line


def test_many_robots_are_aggregated_and_the_least_agreeing_named():
    ov = [1.0] * 197 + [0.42]
    ov[10] = 0.8
    s = _summary(ov)
    text = overlap_text(s["variants"]["improved"]["nodes"], list(s["variants"]["improved"]["nodes"]))
    assert text.startswith("overlap % over 198 robots min 42.0 median 100.0 max 100.0, 2 below 90 %")
    assert text.endswith("least: 200:42.0 13:80.0 3:100.0")


@settings(max_examples=60)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=600))
def test_the_line_length_does_not_grow_with_the_team(overlaps):
    s = _summary(overlaps)
    (line,) = chain_lines(s, list(s["variants"]["improved"]["nodes"]))
    listed = min(len(overlaps), MAX_LISTED) if len(overlaps) <= MAX_LISTED else WORST_NAMED
    assert len(line) <= 160 + 12 * listed
    assert len(re.findall(r"\b\d+:\d", line)) == (len(overlaps) if len(overlaps) <= MAX_LISTED else WORST_NAMED)


def test_relative_lines_list_few_robots_and_aggregate_many() -> None:
    def rel(n: int) -> dict:
        per = {str(i): 0.01 * i for i in range(3, 3 + n)}
        return {"chains": {"improved": {"per_node_m": per, "per_role_m": {"active": 0.03, "passive": 0.02},
                                        "mirrored": False}}}

    few = relative_lines(rel(6))[0]
    assert "per node 3:0.030" in few and "8:0.080" in few and "active 0.030" in few
    many = relative_lines(rel(200))[0]
    # 200 robots: the distribution and the three largest, not 200 entries
    assert "over 200 robots min 0.030" in many and "largest: 202:2.020 201:2.010 200:2.000" in many
    assert len(many) < 200 and many.count(":") == 4  # "largest:" and three entries
