"""Active/passive UWB role allocation: cost functions and solvers.

``allocate(positions, k, *, cost, always_active, solver, previous, hysteresis) -> Allocation``
(0-based node indices, positions in metres, relative UWB frame, x/y used).
See docs/roles.md.
"""

from .api import (AUTO_BNB_BUDGET, AUTO_BNB_MAX_SETS, SOLVERS, Allocation, AllocationError, allocate,
                       validate)
from .baseline import baseline_allocate
from .costs import COSTS, batch_cost, set_cost

__all__ = ["allocate", "Allocation", "AllocationError", "validate", "baseline_allocate", "COSTS", "SOLVERS",
           "batch_cost", "set_cost", "AUTO_BNB_BUDGET", "AUTO_BNB_MAX_SETS"]
