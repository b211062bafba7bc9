from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.localization.frames import FrameError, check_declared_fixed, frame_order, resolve_frame


def test_named_frame_of_a_moving_team_with_gapped_ids() -> None:
    fr = resolve_frame([2, 5, 6, 9], [5, 9], {}, frame_nodes=[9, 5])
    assert (fr.origin, fr.axis, fr.rule, fr.moving) == (9, 5, "named", True)
    assert frame_order([2, 5, 9], fr) == [9, 5, 2]
    assert "node 9 at the origin" in fr.statement() and "moves" in fr.statement()


def test_rule_and_fixed_frame() -> None:
    fr = resolve_frame([1, 2, 3, 4], [2, 1], {1: True, 2: True})
    assert (fr.origin, fr.axis, fr.moving) == (1, 2, False) and "room" in fr.statement()


@pytest.mark.parametrize("always,frame_nodes,match", [
    ([5], None, "at least two"), ([5, 6], [5, 7], "not nodes"), ([5, 6], [5, 9], "always_active"),
    ([5, 6], [5, 5], "two different")])
def test_bad_frames_are_one_clear_error(always: list[int], frame_nodes: list[int] | None, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        resolve_frame([2, 5, 6, 9], always, {}, frame_nodes=frame_nodes)


def test_frame_node_not_active_is_an_error() -> None:
    fr = resolve_frame([2, 5, 6, 9], [5, 6], {})
    with pytest.raises(FrameError, match="not active"):
        frame_order([2, 5, 9], fr)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(1, 10_000), min_size=3, max_size=12, unique=True), st.randoms())
def test_frame_order_any_ids(ids: list[int], rnd) -> None:
    always = rnd.sample(ids, 2)
    fr = resolve_frame(ids, always, {}, frame_nodes=always)
    order = frame_order(ids, fr)
    assert order[:2] == always and sorted(order) == sorted(ids) and order[2:] == sorted(order[2:])


def test_a_node_declared_fixed_that_moves_is_an_error() -> None:
    T = 50
    X = np.zeros((T, 3, 2))
    X[:, 1] = [3.0, 0.0]
    X[:, 2, 0] = np.linspace(0, 2, T)  # node 7 drives 2 m
    check_declared_fixed([1, 4, 7], [1, 4], X)
    with pytest.raises(FrameError, match=r"7 \(1\.00 m\)"):
        check_declared_fixed([1, 4, 7], [1, 7], X)
