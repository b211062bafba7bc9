"""The rules for a role configuration, in one place: what :func:`uwbledger.roles.allocate` accepts.

Used by the scenario and mapping schemas (before anything is created) and by the
``roleallocation`` contract's ``SetConfig`` (so a configuration that commits is one
that every later ``AllocateRoles`` accepts). Node ids here are the 1-based ids of a
scenario, not array indices.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from uwbledger.roles.api import SOLVERS
from uwbledger.roles.costs import COSTS

#: hysteresis is a relative cost margin: allocate() accepts [0, HYSTERESIS_MAX)
HYSTERESIS_MAX = 1.0


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def role_config_problem(k: Any, always_active: Any, cost: Any, solver: Any, hysteresis: Any,
                        node_ids: Sequence[int]) -> str | None:
    """The first rule a configuration breaks, as ``"field: reason"``, or None if allocate accepts it.

    ``k``: number of active nodes, an integer in [max(1, len(always_active)), n];
    ``always_active``: a list of distinct node ids among ``node_ids``; ``cost`` / ``solver``:
    names from :data:`COSTS` / :data:`SOLVERS`; ``hysteresis``: a finite number in [0, 1).
    """
    n = len(node_ids)
    if not isinstance(always_active, (list, tuple)):
        return f"always_active: must be a list of node ids, got {always_active!r}"
    known = set(node_ids)
    seen: set[int] = set()
    for a in always_active:
        if not _is_int(a):
            return f"always_active: {a!r} is not an integer node id"
        if a not in known:
            return f"always_active: node {a} is not a node of the team (nodes {sorted(known)[:12]}...)" \
                if n > 12 else f"always_active: node {a} is not one of the nodes {sorted(known)}"
        if a in seen:
            return f"always_active: node {a} is listed twice"
        seen.add(a)
    if not _is_int(k):
        return f"k: must be an integer, got {k!r}"
    if not (1 <= k <= n):
        return f"k: {k} must be between 1 and the number of nodes n = {n}"
    if k < len(seen):
        return f"k: {k} is smaller than the {len(seen)} always-active nodes"
    if not isinstance(cost, str) or cost not in COSTS:
        return f"cost: unknown cost {cost!r} (known: {', '.join(COSTS)})"
    if not isinstance(solver, str) or solver not in SOLVERS:
        return f"solver: unknown solver {solver!r} (known: {', '.join(SOLVERS)})"
    if isinstance(hysteresis, bool) or not isinstance(hysteresis, (int, float)) \
            or not math.isfinite(hysteresis) or not 0.0 <= hysteresis < HYSTERESIS_MAX:
        return f"hysteresis: {hysteresis!r} must be a finite relative margin in [0, {HYSTERESIS_MAX:g})"
    return None
