"""The searching solvers' results are shared between byte-equal calls, and only between those."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.roles import allocate
from uwbledger.roles import api
from uwbledger.roles.swarm import swarm_positions


def _fresh(*args, **kw):
    api.clear_memo()
    try:
        return allocate(*args, **kw)
    finally:
        api.clear_memo()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), cost=st.sampled_from(["tiers-triangles", "tdoa-crlb", "centroid-squared"]),
       ulp=st.booleans(), warm=st.booleans())
def test_memo_returns_what_a_new_search_returns(seed, cost, ulp, warm):
    p = swarm_positions(80, seed=seed % 1000)
    first = allocate(p, 8, cost=cost, always_active=(0, 1), solver="auto")
    prev = first.active if warm else None
    q = p.copy()
    if ulp:  # one coordinate one ulp away: a different input, a different key
        q[17, 0] = np.nextafter(q[17, 0], np.inf)
    a = allocate(q, 8, cost=cost, always_active=(0, 1), solver="auto", previous=prev)
    b = allocate(q.tolist(), 8, cost=cost, always_active=[1, 0], solver="auto", previous=prev)  # same input
    assert a == b == _fresh(q, 8, cost=cost, always_active=(0, 1), solver="auto", previous=prev)


def test_memo_is_bounded_and_keyed_by_every_argument():
    api.clear_memo()
    p = swarm_positions(80, seed=3)
    base = allocate(p, 8, always_active=(0, 1), solver="heuristic")
    other_k = allocate(p, 7, always_active=(0, 1), solver="heuristic")
    other_cost = allocate(p, 8, cost="tdoa-crlb", always_active=(0, 1), solver="heuristic")
    assert len(other_k.active) == 7 and other_cost.cost != base.cost
    for s in range(3 * api.MEMO_SIZE):
        allocate(swarm_positions(80, seed=100 + s), 8, always_active=(0, 1), solver="heuristic")
    assert len(api._MEMO) == api.MEMO_SIZE
    api.clear_memo()
    assert not api._MEMO
