"""uwbledger.localization -- positions from UWB measurements.

* :func:`solve_active_frame` -- all active nodes jointly in the relative UWB
  frame (node 1 at the origin, node 2 on +x) from the ranges among them;
* :func:`multilaterate` -- one node from ranges to known anchors;
* :func:`tdoa_locate` -- a passive listener from TDoA range differences
  (closed form + Gauss-Newton / LM); :func:`tdoa_grid_search` -- the authors'
  5 cm grid-search baseline;
* :class:`Estimate` -- position (never NaN), covariance, DOP, ok-flag, reason;
* :func:`localize_tick` -- every node of one tick (active jointly, listeners by
  TDoA), warm-started fast path first: the strategy the UWB chains run per tick.
"""

from uwbledger.localization.estimate import Estimate
from uwbledger.localization.multilateration import multilaterate, solve_active_frame, symmetrize_ranges
from uwbledger.localization.tdoa import inside_hull, tdoa_grid_search, tdoa_locate
from uwbledger.localization.tick import LocalizationError, SolveStats, localize_tick
from uwbledger.radio.models import correct_range_bias

__all__ = ["Estimate", "LocalizationError", "SolveStats", "correct_range_bias", "inside_hull", "localize_tick",
           "multilaterate", "solve_active_frame", "symmetrize_ranges", "tdoa_grid_search", "tdoa_locate"]
