"""uwbledger.evaluation -- frame-free errors of a relative localization against a reference.

* :func:`relative_errors` -- per tick, the best rigid 2-D fit (rotation +
  translation, no scale) of the estimated team onto the reference, the mirror
  decided once per run; per-node and per-role "relative RMSE".
* :func:`max_published_error` -- per node, the largest such error of a fix
  published as good.
* :func:`minority_mirror_share` -- the share of ticks on which the estimate is
  the mirror image of what it is for most of the run.
* :func:`rigid_fit_2d` -- the fit of one tick (closed-form 2-D Kabsch/Umeyama).
"""

from uwbledger.evaluation.relative import (RelativeErrors, align_per_tick, max_published_error,
                                          minority_mirror_share, relative_errors, rigid_fit_2d)

__all__ = ["RelativeErrors", "align_per_tick", "max_published_error", "minority_mirror_share", "relative_errors",
           "rigid_fit_2d"]
