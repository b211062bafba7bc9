"""roles.config.role_config_problem accepts exactly what allocate() accepts."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.roles import COSTS, SOLVERS, AllocationError, allocate
from uwbledger.roles.config import role_config_problem

_ODD = st.none() | st.booleans() | st.text(max_size=3) | st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 6),
       k=st.integers(-1, 8) | _ODD,
       always=st.lists(st.integers(0, 8) | _ODD, max_size=4) | _ODD,
       cost=st.sampled_from(COSTS) | st.text(max_size=5) | _ODD,
       solver=st.sampled_from(SOLVERS) | st.text(max_size=5) | _ODD,
       hysteresis=st.floats(-0.5, 1.5) | st.integers(-1, 2) | _ODD)
def test_the_rule_is_what_allocate_accepts(n, k, always, cost, solver, hysteresis):
    ids = list(range(1, n + 1))
    problem = role_config_problem(k, always, cost, solver, hysteresis, ids)
    positions = np.column_stack([np.arange(n, dtype=float), np.arange(n, dtype=float) ** 2 % 5])
    try:
        # ids 1..n are indices 0..n-1; anything else stays out of range or of the wrong type
        idx = [a - 1 if isinstance(a, int) and not isinstance(a, bool) and a >= 1 else -1 for a in always] \
            if isinstance(always, (list, tuple)) else always
        allocate(positions, k, cost=cost, always_active=idx, solver=solver, hysteresis=hysteresis)
        accepted = True
    except (AllocationError, TypeError):
        accepted = False
    assert (problem is None) == accepted, problem
