"""One-screen text summaries of a run (``summary.json``) for the console, readable for any team size.

Up to :data:`MAX_LISTED` robots every robot's overlap is listed; past it the
line gives the distribution over all robots (min / median / max, how many are
below :data:`uwbledger.report.html.OVERLAP_GOOD`) and the few robots that agree
least, so a 200-node run prints lines of the same length as an 8-node one.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from uwbledger.report.html import OVERLAP_GOOD

#: at most this many robots are listed one by one
MAX_LISTED = 12
#: past MAX_LISTED, this many of the least-agreeing robots are named
WORST_NAMED = 3


def _m(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.2f}"


def overlap_text(nodes: dict[str, Any], robots: Sequence[str]) -> str:
    """Per-robot overlap of one chain: listed (few robots) or aggregated (many)."""
    ov = {r: nodes[r]["overlap"] for r in robots if nodes.get(r, {}).get("overlap") is not None}
    if not ov:
        return "overlap –"
    if len(ov) <= MAX_LISTED:
        return "overlap % per node " + " ".join(f"{r}:{100 * v:.1f}" for r, v in ov.items())
    vals = np.array(list(ov.values()))
    worst = sorted(ov, key=lambda r: (ov[r], int(r) if r.isdigit() else r))[:WORST_NAMED]
    below = int((vals < OVERLAP_GOOD).sum())
    return (f"overlap % over {len(ov)} robots min {100 * vals.min():.1f} median {100 * np.median(vals):.1f} "
            f"max {100 * vals.max():.1f}, {below} below {100 * OVERLAP_GOOD:g} %, least: "
            + " ".join(f"{r}:{100 * ov[r]:.1f}" for r in worst))


def chain_lines(summary: dict[str, Any], robots: Sequence[str]) -> list[str]:
    """One line per UWB chain: role overlap, passive nodes outside the hull, RMSE of active/passive robots."""
    width = max((len(n) for n in summary.get("variants", {})), default=0)
    out = []
    for name, v in summary.get("variants", {}).items():
        out.append(f"  {name:{width}s}  {overlap_text(v['nodes'], robots)} | outside hull "
                   f"{_pct(v.get('passive_outside_hull'))} % | RMSE active {_m(v.get('rmse_active_m'))} m "
                   f"passive {_m(v.get('rmse_passive_m'))} m")
    return out


def relative_lines(rel: dict[str, Any]) -> list[str]:
    """Console lines: per chain, relative RMSE (per-tick rigid fit, metres) per node and per role;
    past :data:`MAX_LISTED` robots the distribution and the :data:`WORST_NAMED` largest."""
    lines = []
    for name, c in rel.get("chains", {}).items():
        per_node = {k: v for k, v in c["per_node_m"].items() if v is not None}
        if len(per_node) <= MAX_LISTED:
            per = "per node " + " ".join(f"{k}:{v:.3f}" for k, v in per_node.items())
        else:
            vals = np.array(list(per_node.values()))
            worst = sorted(per_node, key=lambda k: -per_node[k])[:WORST_NAMED]
            per = (f"over {len(per_node)} robots min {vals.min():.3f} median {np.median(vals):.3f} "
                   f"max {vals.max():.3f}, largest: " + " ".join(f"{k}:{per_node[k]:.3f}" for k in worst))
        role = " ".join(f"{k} {v:.3f}" for k, v in c["per_role_m"].items() if v is not None)
        lines.append(f"  {name:9s} relative RMSE (per-tick rigid fit, m) {per} | {role}"
                     f"{' | mirrored' if c['mirrored'] else ''}")
    return lines
