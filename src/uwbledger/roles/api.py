"""Public API: ``allocate(positions, k, ...) -> Allocation``.

Positions are metres in one Cartesian frame (the relative UWB frame: node 1 =
index 0 at the origin, node 2 = index 1 on +x); only x and y are used. Node
indices are 0-based. Deterministic: the same input gives the same bytes on
every peer (fixed evaluation order, ties within ``TIE_RTOL`` relative go to
the lexicographically smallest set, and ``auto`` uses a work budget counted in
subproblems, not wall-clock time).
"""

from __future__ import annotations

import math
import operator
import threading
from collections import OrderedDict
from typing import Iterable, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.errors import UwbledgerError
from .bnb import branch_and_bound
from .costs import COSTS, batch_cost
from .exhaustive import EXHAUSTIVE_MAX_SETS, exhaustive_costs, n_candidate_sets, set_table
from .heuristic import TIE_ATOL, TIE_RTOL, heuristic_solve, tie_tol

SOLVERS: tuple[str, ...] = ("exhaustive", "branch-and-bound", "heuristic", "auto")

#: ``auto`` runs the exhaustive solver when it evaluates at most this many gathered terms
#: (sets x terms per set; about 10 ms on the reference machine, see docs/roles.md).
AUTO_EXHAUSTIVE_TERMS = 1_500_000
#: ``auto`` tries branch and bound (after the heuristic) only up to this many candidate sets,
#: per cost (beyond, it did not finish within the budget on the swarm layouts; docs/roles.md) ...
AUTO_BNB_MAX_SETS: dict[str, int] = {"tiers-triangles": 5_000, "centroid-squared": 20_000, "tdoa-crlb": 100_000}
#: ... and with this work budget (``bnb.WORK_TERMS`` units), about 200 ms (one 5 Hz tick) on the
#: reference machine. A work count, not a clock: every endorsing peer stops at the same point.
AUTO_BNB_BUDGET = 60.0
#: default work budget of ``solver="branch-and-bound"`` (it raises if not proven within it).
BNB_BUDGET = 200_000.0


class AllocationError(UwbledgerError, ValueError):
    """Invalid input to :func:`allocate`; the message names the problem."""


class Allocation(NamedTuple):
    """Result of a role allocation (0-based node indices); immutable.

    (A named tuple rather than a frozen dataclass: building it is ~2 us cheaper,
    which matters on the 30 us budget of the n = 8 allocation.)
    """

    active: tuple[int, ...]  #: sorted indices of the active (two-way ranging) nodes
    passive: tuple[int, ...]  #: sorted indices of the passive (TDoA listening) nodes
    cost: float  #: cost of ``active`` under the chosen cost function
    solver_used: str  #: "exhaustive", "branch-and-bound" or "heuristic"
    optimal: bool  #: True when ``active`` is a proven optimum (before hysteresis)
    lower_bound: float | None  #: proven lower bound on the optimum, None if not known
    kept_previous: bool = False  #: hysteresis kept ``previous`` instead of the best set found
    best_cost: float | None = None  #: cost of the best set found (differs from cost if kept)


def _check_indices(values: Iterable[int], n: int, what: str) -> tuple[int, ...]:
    try:
        out = tuple(sorted(operator.index(v) for v in values))
    except TypeError:
        raise AllocationError(f"{what}: {list(values)!r} must be integer node indices") from None
    if out and not (0 <= out[0] and out[-1] < n):
        bad = out[0] if out[0] < 0 else out[-1]
        raise AllocationError(f"{what}: node index {bad} out of range 0..{n - 1}")
    if len(set(out)) != len(out):
        dup = sorted({x for x in out if out.count(x) > 1})
        raise AllocationError(f"{what}: duplicate node indices {dup}")
    return out


def validate(positions: ArrayLike, k: int, always_active: Sequence[int], cost: str, solver: str,
             previous: Sequence[int] | None, hysteresis: float
             ) -> tuple[np.ndarray, int, tuple[int, ...], tuple[int, ...] | None]:
    """Check every argument; return (xy positions (n, 2), k, always_active, previous)."""
    try:
        pos = np.asarray(positions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise AllocationError(f"positions: not a numeric array ({exc})") from None
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or pos.shape[0] < 1:
        raise AllocationError(f"positions: expected shape (n, 2) or (n, 3) with n >= 1, got {pos.shape}")
    flat = pos.ravel()
    if flat.size <= 64:
        # Python floats: NaN/inf (and overflow of the squares, to inf) propagate without
        # numpy's overflow RuntimeWarning; as fast as one np.dot at this size
        xs = flat.tolist()
        sq = sum(map(operator.mul, xs, xs))
    else:
        with np.errstate(over="ignore"):  # overflow -> inf, reported below as an error
            sq = float(np.dot(flat, flat))
    if not math.isfinite(sq):  # one reduction; NaN/inf (or overflow) propagate
        finite = np.isfinite(pos).all(axis=1)
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            raise AllocationError(f"positions: node index {bad} has a non-finite coordinate {pos[bad].tolist()}")
        raise AllocationError("positions: coordinates too large (their squares overflow)")
    n = pos.shape[0]
    if k.__class__ is not int:
        try:
            if isinstance(k, bool):
                raise TypeError
            k = operator.index(k)
        except TypeError:
            raise AllocationError(f"k: {k!r} is not an integer") from None
    if cost not in COSTS:
        raise AllocationError(f"cost: unknown cost {cost!r}; choose one of {COSTS}")
    if solver not in SOLVERS:
        raise AllocationError(f"solver: unknown solver {solver!r}; choose one of {SOLVERS}")
    aa = () if always_active.__class__ is tuple and not always_active else \
        _check_indices(always_active, n, "always_active")
    if not (1 <= k <= n):
        raise AllocationError(f"k = {k} must satisfy 1 <= k <= n = {n}")
    if len(aa) > k:
        raise AllocationError(f"always_active has {len(aa)} nodes, more than k = {k}")
    if hysteresis.__class__ is float and 0.0 <= hysteresis < 1.0:
        pass  # the common case, checked first (NaN fails the comparisons)
    elif not (isinstance(hysteresis, (int, float)) and not isinstance(hysteresis, bool)
              and math.isfinite(hysteresis) and 0.0 <= hysteresis < 1.0):
        raise AllocationError(f"hysteresis: {hysteresis!r} must be a finite relative margin in [0, 1)")
    prev = None
    if previous is not None:
        prev = _check_indices(previous, n, "previous")
        if len(prev) != k:
            raise AllocationError(f"previous: has {len(prev)} nodes, expected k = {k}")
        missing = set(aa) - set(prev)
        if missing:
            raise AllocationError(f"previous: lacks always-active nodes {sorted(missing)}")
    xy = pos[:, :2] if pos.shape[1] == 3 else pos
    return xy, k, aa, prev


def _terms_per_set(n: int, k: int, cost: str) -> int:
    return max(1, (math.comb(k, 3) if cost == "tiers-triangles" else k) * (n - k))


def allocate(positions: ArrayLike, k: int, *, cost: str = "tiers-triangles",
             always_active: Sequence[int] = (), solver: str = "exhaustive",
             previous: Sequence[int] | None = None, hysteresis: float = 0.0) -> Allocation:
    """Choose the k active nodes minimising ``cost`` (see :mod:`uwbledger.roles.costs`).

    ``positions``: (n, 2) or (n, 3) array, metres, relative UWB frame (x, y used).
    ``always_active``: indices that are always in the active set (e.g. frame nodes).
    ``solver``: ``"exhaustive"`` (all C(n, k) sets), ``"branch-and-bound"`` (exact,
    raises if not proven within :data:`BNB_BUDGET` subproblems), ``"heuristic"``
    (swap-optimal local search) or ``"auto"`` (exact when it fits one 5 Hz tick,
    heuristic beyond; ``solver_used`` says which).
    ``previous`` also warm-starts the heuristic (the one of ``auto`` too), so with
    the heuristic the set found may depend on it; it is still swap-optimal.
    ``previous`` / ``hysteresis``: keep ``previous`` unless the best set found is
    cheaper by more than the relative margin ``hysteresis``
    (switch iff ``best < cost(previous) * (1 - hysteresis)`` beyond the tie tolerance).
    Raises :class:`AllocationError` (a ``ValueError``) naming the bad argument.
    """
    xy, k, aa, prev = validate(positions, k, always_active, cost, solver, previous, hysteresis)
    n = xy.shape[0]
    if solver == "auto":
        count = n_candidate_sets(n, k, len(aa))
        if count <= EXHAUSTIVE_MAX_SETS and count * _terms_per_set(n, k, cost) <= AUTO_EXHAUSTIVE_TERMS:
            solver = "exhaustive"
    if solver != "exhaustive":
        key = (np.ascontiguousarray(xy).tobytes(), n, k, cost, aa, solver, prev, float(hysteresis))
        with _MEMO_LOCK:
            hit = _MEMO.get(key)
            if hit is not None:
                _MEMO.move_to_end(key)
                return hit
        got = _allocate_solved(xy, k, cost, aa, solver, prev, hysteresis)
        with _MEMO_LOCK:
            _MEMO[key] = got
            while len(_MEMO) > MEMO_SIZE:
                _MEMO.popitem(last=False)
        return got
    return _allocate_solved(xy, k, cost, aa, solver, prev, hysteresis)


#: Results of the searching solvers (heuristic, branch and bound, auto beyond exhaustive) for
#: the last few distinct inputs. Sound because :func:`allocate` is a pure function: its result
#: depends on its arguments only (module docstring: fixed evaluation order, work budgets counted
#: in subproblems, never the clock) and is an immutable tuple, so for byte-equal arguments the
#: stored result is exactly what a new search would return. It shares one search between the
#: callers that allocate the same positions in one tick: the UWB chain's in-process allocation
#: and every endorsing peer of the embedded ledger executing ``roleallocation:AllocateRoles``
#: on the same committed state (7 searches -> 1 with 6 endorsers). Each peer still executes
#: the contract itself -- access control, its own state reads, the read-write set -- and the
#: ledger still compares their responses byte for byte; only re-running this deterministic
#: computation is saved (whose repetition could reveal nothing the determinism tests do not).
#: The exhaustive solver is not memoised: it is cheaper than the key at its sizes.
MEMO_SIZE = 16
_MEMO: "OrderedDict[tuple, Allocation]" = OrderedDict()
_MEMO_LOCK = threading.Lock()


def clear_memo() -> None:
    """Forget the stored search results (tests, benchmarks of cold searches)."""
    with _MEMO_LOCK:
        _MEMO.clear()


def _allocate_solved(xy: np.ndarray, k: int, cost: str, aa: tuple[int, ...], solver: str,
                     prev: tuple[int, ...] | None, hysteresis: float) -> Allocation:
    """:func:`allocate` after validation and the choice of ``auto`` between exhaustive and search."""
    n = xy.shape[0]
    lower_bound: float | None
    if solver == "exhaustive":
        table = set_table(n, k, aa)
        costs = exhaustive_costs(xy, table, cost)
        row = int(costs.argmin())
        cmin = float(costs[row])
        if row:  # the first (lexicographically smallest) set within the tie tolerance wins
            row = int((costs <= cmin + (TIE_RTOL * abs(cmin) + TIE_ATOL)).argmax())
        active = table.rows[row]
        best = float(costs[row])
        if prev is None:  # the hot path of the 5 Hz loop, kept short
            return Allocation(active, table.passives[row], best, "exhaustive", True, cmin, False, best)
        used, optimal, lower_bound = "exhaustive", True, cmin
        prev_cost = float(costs[table.index[prev]])
    else:
        if solver == "branch-and-bound":
            res = branch_and_bound(xy, k, aa, cost, max_work=BNB_BUDGET)
            if not res.finished:
                raise AllocationError(
                    f"branch-and-bound: optimum not proven within {BNB_BUDGET} subproblems "
                    f"(n = {n}, k = {k}); best {res.cost:.6g}, lower bound {res.lower_bound:.6g}; "
                    "use solver='heuristic' or 'auto'")
            active, used, optimal, lower_bound = res.active, "branch-and-bound", True, res.cost
        else:
            h_active, _, _ = heuristic_solve(xy, k, aa, cost, warm_start=prev)
            active, used, optimal, lower_bound = h_active, "heuristic", False, None
            if solver == "auto" and n_candidate_sets(n, k, len(aa)) <= AUTO_BNB_MAX_SETS[cost]:
                res = branch_and_bound(xy, k, aa, cost, incumbent=h_active, max_work=AUTO_BNB_BUDGET)
                if res.finished:
                    active, used, optimal, lower_bound = res.active, "branch-and-bound", True, res.cost
                else:
                    lower_bound = res.lower_bound
        best = float(batch_cost(xy, np.asarray([active], dtype=np.intp), cost)[0])
        if optimal:
            lower_bound = best
        prev_cost = (float(batch_cost(xy, np.asarray([prev], dtype=np.intp), cost)[0])
                     if prev is not None else None)
    kept = False
    final, final_cost = active, best
    if prev is not None and prev != active:
        if not best < prev_cost * (1.0 - hysteresis) - tie_tol(prev_cost):
            kept, final, final_cost = True, prev, prev_cost
    if solver == "exhaustive":
        passive = table.passives[table.index[final]]
    else:
        in_final = set(final)
        passive = tuple(i for i in range(n) if i not in in_final)
    return Allocation(active=final, passive=passive, cost=final_cost, solver_used=used, optimal=optimal,
                      lower_bound=lower_bound, kept_previous=kept, best_cost=best)
