"""Air-time schedule of two-way ranging among the active nodes.

Model (after the paper): the UWB channel carries at most
``f_uwb_max_hz`` two-way-ranging exchanges per second, one at a time, so each
exchange occupies the channel for ``1 / f_uwb_max_hz`` seconds. A ranging
round among ``k`` active nodes ranges every unordered pair once:
``k (k - 1) / 2`` exchanges, lasting ``k (k - 1) / (2 f_uwb_max_hz)`` seconds.

* an active node gets a fresh position (all its ranges) once per round:
  ``f_active = 2 f_uwb_max / (k (k - 1))`` Hz;
* a passive listener overhears every exchange of the round, so it gets the
  complete set of TDoA measurements once per round too:
  ``f_passive = f_active``, and adding listeners costs no air time;
* with every one of the ``n`` nodes active (pure ToF):
  ``f_all_active = 2 f_uwb_max / (n (n - 1))`` Hz.

The paper sizes the active set as ``k = floor(f_uwb_max / f_loc_min)``
(:func:`k_for_rates`). That rule corresponds to a schedule in which each
active node owns one slot per round (k slots, ranging to all others in its
slot), i.e. a per-node rate of ``f_uwb_max / k``; under the pairwise model
above the rate it guarantees is ``2 f_uwb_max / (k (k-1))``, which for k >= 4 is
lower than ``f_loc_min``. :func:`k_max_pairwise` gives the largest k for which
the pairwise model still meets ``f_loc_min``. Both are exposed so the choice is
explicit; the scenario's ``k`` is what the pipeline uses.
"""

from __future__ import annotations

import itertools
import math
import numbers
from dataclasses import dataclass
from typing import Iterator, NamedTuple, Sequence


def _check_rate(name: str, v: float) -> None:
    if not (isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite frequency in Hz, got {v!r}")


def k_for_rates(f_uwb_max_hz: float, f_loc_min_hz: float) -> int:
    """The paper's number of active nodes, ``k = floor(f_uwb_max_hz / f_loc_min_hz)``."""
    _check_rate("f_uwb_max_hz", f_uwb_max_hz)
    _check_rate("f_loc_min_hz", f_loc_min_hz)
    return int(math.floor(f_uwb_max_hz / f_loc_min_hz))


def exchanges_per_round(k: int) -> int:
    """Two-way-ranging exchanges in one round among ``k`` active nodes: k (k - 1) / 2."""
    if not isinstance(k, numbers.Integral) or isinstance(k, bool) or k < 0:
        raise ValueError(f"k must be a non-negative integer number of active nodes, got {k!r}")
    k = int(k)
    return k * (k - 1) // 2


def round_duration_s(k: int, f_uwb_max_hz: float) -> float:
    """Duration of one ranging round among ``k`` active nodes, seconds."""
    _check_rate("f_uwb_max_hz", f_uwb_max_hz)
    return exchanges_per_round(k) / f_uwb_max_hz


def k_max_pairwise(f_uwb_max_hz: float, f_loc_min_hz: float) -> int:
    """Largest k with ``2 f_uwb_max / (k (k-1)) >= f_loc_min`` (pairwise-exchange model)."""
    _check_rate("f_uwb_max_hz", f_uwb_max_hz)
    _check_rate("f_loc_min_hz", f_loc_min_hz)
    budget = f_uwb_max_hz / f_loc_min_hz  # exchanges available per localization period
    k = 2
    while (k + 1) * k / 2 <= budget + 1e-12:
        k += 1
    return k if budget >= 1 else 1


class LocalizationRates(NamedTuple):
    """Localization rates in Hz (positions per second per node)."""

    active_hz: float  #: each active node, k active
    passive_hz: float  #: each passive listener (overhears the whole round)
    all_active_hz: float  #: each node when all n nodes are active (pure ToF)


def localization_rates(n: int, k: int, f_uwb_max_hz: float) -> LocalizationRates:
    """Rates of active and passive nodes for ``n`` nodes of which ``k`` are active (Hz).

    Needs ``2 <= k <= n``; with ``k == n`` there are no listeners and
    ``passive_hz`` is still reported as the rate a listener would get.
    """
    if not (isinstance(n, numbers.Integral) and isinstance(k, numbers.Integral)) or not (2 <= k <= n):
        raise ValueError(f"need integers 2 <= k <= n, got n={n!r}, k={k!r}")
    n, k = int(n), int(k)
    _check_rate("f_uwb_max_hz", f_uwb_max_hz)
    active = f_uwb_max_hz / exchanges_per_round(k)
    return LocalizationRates(active, active, f_uwb_max_hz / exchanges_per_round(n))


class Exchange(NamedTuple):
    """One two-way-ranging exchange on the air: starts at ``t_s`` (seconds), lasts ``duration_s``."""

    t_s: float
    initiator: int  #: node id
    responder: int  #: node id
    duration_s: float


def round_pairs(active_ids: Sequence[int]) -> list[tuple[int, int]]:
    """The k (k-1)/2 pairs of one round, in the order they go on the air.

    Order: round-robin (circle method), so consecutive exchanges involve
    different nodes where possible and every node's ranges are spread across
    the round instead of bunched at its start.
    """
    ids = [int(i) for i in active_ids]
    if len(set(ids)) != len(ids):
        raise ValueError(f"active_ids must be distinct, got {ids}")
    k = len(ids)
    if k < 2:
        return []
    ring = ids + ([None] if k % 2 else [])  # type: ignore[list-item]
    m = len(ring)
    out: list[tuple[int, int]] = []
    for _ in range(m - 1):
        for a in range(m // 2):
            x, y = ring[a], ring[m - 1 - a]
            if x is not None and y is not None:
                out.append((min(x, y), max(x, y)))
        ring = [ring[0], ring[-1], *ring[1:-1]]
    assert len(out) == k * (k - 1) // 2 and len(set(out)) == len(out)
    return out


@dataclass(frozen=True)
class Schedule:
    """TWR schedule among a set of active nodes at ``f_uwb_max_hz`` exchanges per second."""

    active_ids: tuple[int, ...]
    f_uwb_max_hz: float = 200.0

    def __post_init__(self) -> None:
        _check_rate("f_uwb_max_hz", self.f_uwb_max_hz)
        if len(set(self.active_ids)) != len(self.active_ids) or len(self.active_ids) < 2:
            raise ValueError(f"a schedule needs at least 2 distinct active nodes, got {self.active_ids}")

    @property
    def k(self) -> int:
        return len(self.active_ids)

    @property
    def slot_s(self) -> float:
        """Air time of one exchange, seconds."""
        return 1.0 / self.f_uwb_max_hz

    @property
    def round_s(self) -> float:
        """Duration of one round, seconds."""
        return round_duration_s(self.k, self.f_uwb_max_hz)

    def round(self, t0_s: float = 0.0) -> list[Exchange]:
        """The exchanges of one round starting at ``t0_s`` (seconds)."""
        slot = self.slot_s
        return [Exchange(t0_s + n * slot, i, j, slot) for n, (i, j) in enumerate(round_pairs(self.active_ids))]

    def exchanges(self, t0_s: float, t1_s: float) -> Iterator[Exchange]:
        """All exchanges starting in ``[t0_s, t1_s)``, rounds back to back from ``t0_s``."""
        pairs = round_pairs(self.active_ids)
        slot = self.slot_s
        for n in itertools.count():
            t = t0_s + n * slot
            if t >= t1_s:
                return
            i, j = pairs[n % len(pairs)]
            yield Exchange(t, i, j, slot)
