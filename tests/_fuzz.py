"""Hypothesis helpers shared by the parser fuzz tests: hostile values and mutations of a TOML tree."""

from __future__ import annotations

import copy
from typing import Any, Iterator, Sequence

from hypothesis import strategies as st


def hostile_values(*words: str) -> st.SearchStrategy[Any]:
    """TOML-like values: None, bools, huge ints, NaN/inf floats, text, ``words``, nested lists and tables."""
    leaves = (st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats(allow_nan=True, allow_infinity=True)
              | st.text(max_size=12) | st.sampled_from(["../x", "/abs", *words]))
    return st.recursive(leaves, lambda inner: st.lists(inner, max_size=4)
                        | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=8)


def paths(obj: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """Every path (keys and list indices) into ``obj``, the empty path first."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from paths(v, prefix + (i,))


def mutate(data: Any, edits: Sequence[tuple[tuple, str, Any, str]]) -> Any:
    """A deep copy of ``data`` with each edit ``(path, "set"|"delete"|"add", value, new key)`` applied
    where the path still exists."""
    out = copy.deepcopy(data)
    for path, op, value, key in edits:
        parent = out
        try:
            for part in path[:-1]:
                parent = parent[part]
            if op == "set":
                parent[path[-1]] = value
            elif op == "delete":
                del parent[path[-1]]
            elif isinstance(parent, dict):
                parent[key] = value
        except (KeyError, IndexError, TypeError):
            continue
    return out


def edits(all_paths: Sequence[tuple], values: st.SearchStrategy[Any]) -> st.SearchStrategy[list]:
    """One to three edits for :func:`mutate`."""
    return st.lists(st.tuples(st.sampled_from(list(all_paths)), st.sampled_from(["set", "delete", "add"]), values,
                              st.text(min_size=1, max_size=10)), min_size=1, max_size=3)
