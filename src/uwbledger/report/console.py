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
    """One line per UWB chain: role overlap, passive nodes outside the hull, RMSE of active/passive robots.

    With a moving frame (summary ``frame.moving``) the chains' frame is not the reference's, so an
    error without alignment measures the frame's motion: the line then omits it (the relative RMSE
    lines give the frame-free figure)."""
    width = max((len(n) for n in summary.get("variants", {})), default=0)
    moving = bool((summary.get("frame") or {}).get("moving"))
    out = []
    for name, v in summary.get("variants", {}).items():
        rmse = ("RMSE in the reference frame: not meaningful with a moving frame (see relative RMSE)" if moving
                else f"RMSE active {_m(v.get('rmse_active_m'))} m passive {_m(v.get('rmse_passive_m'))} m")
        out.append(f"  {name:{width}s}  {overlap_text(v['nodes'], robots)} | outside hull "
                   f"{_pct(v.get('passive_outside_hull'))} % | {rmse}")
    return out


def _per_node_text(per_node_m: dict[str, float | None]) -> str:
    per_node = {k: v for k, v in per_node_m.items() if v is not None}
    if len(per_node) <= MAX_LISTED:
        return "per node " + " ".join(f"{k}:{v:.3f}" for k, v in per_node.items())
    vals = np.array(list(per_node.values()))
    worst = sorted(per_node, key=lambda k: -per_node[k])[:WORST_NAMED]
    return (f"over {len(per_node)} robots min {vals.min():.3f} median {np.median(vals):.3f} "
            f"max {vals.max():.3f}, largest: " + " ".join(f"{k}:{per_node[k]:.3f}" for k in worst))


def relative_lines(rel: dict[str, Any]) -> list[str]:
    """Console lines: per chain, relative RMSE (per-tick rigid fit, metres) per node and per role;
    past :data:`MAX_LISTED` robots the distribution and the :data:`WORST_NAMED` largest. Then the
    same-run MDS baseline (``baseline_mds``), labelled as such, when the summary has it."""
    lines = []
    for name, c in rel.get("chains", {}).items():
        role = " ".join(f"{k} {v:.3f}" for k, v in c["per_role_m"].items() if v is not None)
        lines.append(f"  {name:9s} relative RMSE (per-tick rigid fit, m) {_per_node_text(c['per_node_m'])} | {role}"
                     f"{' | mirrored' if c['mirrored'] else ''}")
    base = rel.get("baseline_mds")
    if base and "per_node_m" in base:
        lines.append(f"  baseline  relative RMSE of classical MDS per tick of all pairs' bias-corrected ranges (as if "
                     f"every node were active; m) {_per_node_text(base['per_node_m'])} | all {_m(base['overall_m'])}"
                     f"{' | mirrored' if base['mirrored'] else ''}")
    elif base:
        lines.append(f"  baseline  MDS: {base['measures']}")
    return lines


def calibration_line(cal: dict[str, Any], used: str | float) -> str:
    """One line of the UWB-only range-bias calibration's findings (``summary.json`` ``uwb_calibration``):
    the model fitted, its offsets with standard errors (m), identified or not, and what the run used."""
    if "offsets_m" not in cal:
        return f"  UWB-only calibration: {cal.get('error', 'not run')}; used: {used}"
    offs = " ".join(f"{k}:{v:.3f}±{_m(cal['se_m'].get(k))}" for k, v in cal["offsets_m"].items())
    used_s = f"{used:.3f} m per range" if isinstance(used, float) else used
    verdict = "identified" if cal["identified"] else "NOT identified"
    result = (f"the {cal['used']} model" if cal["used"] != "prior"
              else f"the prior {cal['prior_bias_m']:.3f} m per range")
    return (f"  UWB-only calibration (no mocap): {cal['model']} offsets {offs} m (± standard error), {verdict}, "
            f"so its result is {result}; used: {used_s}")
