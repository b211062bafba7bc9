"""Relative (frame-free) errors of a run's chains for ``summary.json`` and the console.

Computed from the run's arrays (:class:`uwbledger.report.summary.RunData`):
per chain, :func:`~uwbledger.evaluation.relative.relative_errors` over the
mobile nodes (``robot_mask``) at every tick -- the published positions, held
ones included (what a user of the positions gets) -- roles as while measuring;
``fresh_share`` says how many of them were fresh fixes, ``max_published_error`` the largest
error of a fix published as good, per node.
The report's section of them is :func:`uwbledger.report.relative.relative_section`, their
console lines :func:`uwbledger.report.console.relative_lines`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uwbledger.evaluation.relative import max_published_error, relative_errors


def relative_summary(run: Any) -> dict[str, Any]:
    """``{"measures": ..., "chains": {name: RelativeErrors.as_dict()}}`` for a RunData-like ``run``."""
    robots = np.asarray(run.robot_mask, bool)
    out: dict[str, Any] = {"scored_nodes": [int(i) for i, r in zip(run.node_ids, robots) if r], "chains": {}}
    for ch in run.chains:
        valid = np.broadcast_to(robots[None, :], np.asarray(ch.est_ok).shape)
        err = relative_errors(ch.est, run.truth, run.node_ids, valid=valid, roles=ch.used).as_dict()
        ok = np.asarray(ch.est_ok, bool)[:, robots]
        err["fresh_share"] = round(float(ok.mean()), 4) if ok.size else None
        err["per_node_m"] = {k: v for k, v in err["per_node_m"].items() if int(k) in out["scored_nodes"]}
        worst = max_published_error(ch.est, run.truth, run.node_ids, ch.est_ok, valid=valid, mirror=err["mirrored"])
        err["max_published_error"] = {
            "measures": ("per node, the largest relative error (same per-tick rigid fit and mirror) of a fix "
                         "published as good (a fresh fix, not flagged); metres, null if none was"),
            "per_node_m": {str(k): (round(v, 6) if np.isfinite(v) else None) for k, v in worst.items()
                           if k in out["scored_nodes"]}}
        out["measures"] = err.pop("measures")
        out["chains"][ch.name] = err
    return out

