"""Bounds of every numeric command-line option, in one table (documented in README, "Exit codes").

The command line checks each parsed option with :func:`option_problem` before anything runs:
a number outside its range, NaN or an infinity is one line naming the option, its value and
the range (``--duration must be in (0, 86400] seconds, got 1e+09``), exit code 2. A numeric
option missing from :data:`BOUNDS` is refused too (tests/test_bounds.py walks every parser),
so a new option cannot slip in unbounded.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from uwbledger.scenario import DURATION_MAX_S, SEED_MAX


class Bound(NamedTuple):
    lo: float
    hi: float
    lo_open: bool = False  #: ``lo`` itself excluded
    unit: str = ""
    hi_open: bool = False  #: ``hi`` itself excluded

    def text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}{unit}"


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


#: (command words, option dest) -> bound; ``"*"`` as command: every command with that dest
BOUNDS: dict[tuple[str, str], Bound] = {
    ("*", "seed"): Bound(0, SEED_MAX),
    ("run", "duration"): Bound(0, DURATION_MAX_S, True, "seconds"),
    ("bench pipeline", "duration"): Bound(0, DURATION_MAX_S, True, "seconds"),
    ("bench pipeline", "scale_duration"): Bound(0, DURATION_MAX_S, True, "seconds"),
    ("ros2 live", "duration"): Bound(0, 10**7, False, "wall seconds (0 = until interrupted)"),
    ("*", "calibration_s"): Bound(0, 3600, False, "seconds"),
    ("*", "hysteresis"): Bound(0, 1, False, "(relative margin)", hi_open=True),
    ("*", "motion_prior"): Bound(0, 100, False, "metres"),
    ("*", "live_speed"): Bound(0, 1000, True, "x real time"),
    ("*", "live"): Bound(0, 65535, False, "(TCP port; 0 = a free port)"),
    ("*", "foxglove"): Bound(0, 65535, False, "(TCP port; 0 = a free port)"),
    ("*", "port_base"): Bound(1024, 65000, False, "(TCP port)"),
    ("*", "ros2"): Bound(0, 232, False, "(DDS domain id)"),
    ("*", "domain"): Bound(0, 232, False, "(DDS domain id)"),
    ("*", "blocks"): Bound(0, 10**6),
    ("*", "count"): Bound(0, 10**9, False, "reports (0 = until interrupted)"),
    ("*", "baud"): Bound(300, 4_000_000, False, "baud"),
    ("*", "timeout"): Bound(0, 3600, True, "seconds"),
    ("*", "rate"): Bound(0, 1000, True, "Hz"),
    ("*", "ros2_wait"): Bound(0, 3600, False, "seconds"),
    ("*", "tag_id"): Bound(1, 10**6),
    ("*", "range_bias"): Bound(-10, 10, False, "metres"),
    ("*", "ticks"): Bound(0, 10**9),
    ("*", "hz"): Bound(0, 1000, True, "Hz"),
    ("*", "grid_step"): Bound(0.001, 10, False, "metres"),
    ("*", "n"): Bound(1, 100_000),
    ("*", "max_n"): Bound(1, 100_000),
    ("*", "max_message_count"): Bound(1, 10_000),
}


def bound_of(command: str, dest: str) -> Bound | None:
    """The bound of option ``dest`` of ``command`` (e.g. ``"run"``, ``"ledger show"``), or None."""
    return BOUNDS.get((command, dest)) or BOUNDS.get(("*", dest))


def option_problem(command: str, dest: str, flag: str, value: object) -> str | None:
    """One line if ``value`` of ``--flag`` breaks its bound (or has none), else None."""
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    b = bound_of(command, dest)
    if b is None:
        return f"{flag} has no documented range (a bug: add it to uwbledger.bounds.BOUNDS)"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{flag} must be a finite number in {b.text()}, got {value}"
    if not ((b.lo < value) if b.lo_open else (b.lo <= value)) or not ((value < b.hi) if b.hi_open else (value <= b.hi)):
        return f"{flag} must be in {b.text()}, got {_num(value)}"
    return None
