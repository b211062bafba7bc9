"""The self-contained HTML report of a run (``report.html``).

Opens offline in any browser: inline CSS and inline SVG charts
(:mod:`uwbledger.report.svg`), no scripts, fonts or images fetched from
anywhere. What a researcher reads, top to bottom: role agreement and accuracy
(the paper's Table I analogue), estimated vs reference paths per robot, a role
timeline per robot (reference vs UWB, disagreements marked), ledger and
allocation latency (Fig. 4 analogue), RMSE over time, scalability, the
range-offset calibration. Callers add sections of their own as data
(:class:`ReportSection`, placed right after the heading).
Past :data:`MAX_PANELS` robots the per-robot figures show a stated subset (the
robots with the largest position error) next to aggregates over all robots.
Positions are metres in the run's frame (relative UWB frame for a simulated
run, motion-capture frame for a replay).
"""

from __future__ import annotations

from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from uwbledger.report.summary import PAPER_LATENCY_MEDIAN_MS, PAPER_OVERLAP_PCT, ChainData, RunData
from uwbledger.report.svg import Axes, nice_ticks, zero_based_ticks

REF_PATH = "#b4b4b4"  #: reference (ground truth / motion capture) path
REF_ACTIVE, REF_PASSIVE = "#555555", "#dddddd"  #: reference roles in the timeline
CHAIN_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd"]
CHAIN_PASSIVE = ["#c6dbef", "#fdd0a2", "#c7e9c0", "#dadaeb"]
DISAGREE = "#d62728"
#: per-robot overlap at or above this counts as agreeing (green), below as not (red)
OVERLAP_GOOD = 0.90
#: at most this many robots get a panel / table row / timeline row each; past it a stated subset
MAX_PANELS = 12
#: at most this many vertices per drawn path (longer series are strided)
MAX_POINTS = 900

CSS = """
body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222;overflow-wrap:anywhere}
svg{max-width:100%;height:auto}
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:6px}.legend span{display:inline-block;margin-right:1.2em}
.sw{display:inline-block;width:14px;height:10px;margin-right:4px;vertical-align:middle}
.ln{display:inline-block;width:22px;height:0;border-top:2px solid;margin-right:4px;vertical-align:middle}
code{background:#f5f5f5;padding:0 3px}.bad{color:#b00}.good{color:#070}
"""


@dataclass(frozen=True)
class ReportSection:
    """An extra section a caller adds to the report, placed right after the heading.

    ``body_html`` is an HTML fragment the caller built (data in it escaped with
    :func:`html.escape`); the title is escaped here.
    """

    title: str
    body_html: str


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f}"


def _m(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def _sw(color: str, text: str, line: bool = False) -> str:
    cls = "ln" if line else "sw"
    style = f"border-color:{color}" if line else f"background:{color}"
    return f"<span><i class={cls} style='{style}'></i>{escape(text)}</span>"


def _robot_subset(run: RunData) -> tuple[list[int], str]:
    """Column indices of the robots that get their own panel, and a sentence saying which they are.

    Past :data:`MAX_PANELS` robots: half the panels for the robots whose roles agree least with the
    reference (lowest overlap of any chain), the rest for the largest position RMSE of the primary chain.
    """
    rob = np.flatnonzero(run.robot_mask)
    if len(rob) <= MAX_PANELS:
        return [int(i) for i in rob], f"all {len(rob)} robots"
    ch = run.primary
    err = np.sqrt(np.mean(np.sum((ch.est[:, rob, :2] - run.truth[:, rob, :2]) ** 2, axis=-1), axis=0))
    overlap = np.min([(c.alloc[:, rob] == run.reference_alloc[:, rob]).mean(axis=0) for c in run.chains], axis=0)
    half = MAX_PANELS // 2
    by_overlap = [int(j) for j in np.lexsort((-err, overlap))[:half]]
    by_err = [int(j) for j in np.argsort(-err, kind="stable") if int(j) not in by_overlap][:MAX_PANELS - half]
    chosen = sorted(int(rob[j]) for j in by_overlap + by_err)
    return chosen, (f"{MAX_PANELS} of {len(rob)} robots: the {half} whose roles agree least with the reference "
                    f"(lowest overlap of any chain) and the {MAX_PANELS - half} others with the largest "
                    f"position RMSE (chain “{ch.name}”); aggregates over all robots alongside")


def _overlap_cell(ov: float | None) -> str:
    if ov is None:
        return "<td>–</td>"
    return f"<td class={'good' if ov >= OVERLAP_GOOD else 'bad'}>{_pct(ov)}</td>"


def _node_table(run: RunData, summary: dict[str, Any], rows: list[int]) -> str:
    chains = [c.name for c in run.chains]
    head = ["<tr><th rowspan=2>Node</th><th rowspan=2>Reference active [%]</th>"]
    head += [f"<th colspan=3>UWB – {escape(c)}</th>" for c in chains]
    head.append("<th rowspan=2>Paper overlap [%]</th></tr><tr>")
    head += ["<th>active [%]</th><th>overlap [%]</th><th>RMSE [m]</th>" for _ in chains]
    head.append("</tr>")
    body = []
    for i in rows:
        nid = run.node_ids[i]
        var = summary["variants"]
        cells = [f"<td>Node {nid}</td><td>{_pct(var[chains[0]]['nodes'][str(nid)]['active_share_reference'])}</td>"]
        for c in chains:
            nd = var[c]["nodes"][str(nid)]
            cells.append(f"<td>{_pct(nd['active_share_uwb'])}</td>{_overlap_cell(nd['overlap'])}"
                         f"<td>{_m(nd['rmse_m'])}</td>")
        paper = PAPER_OVERLAP_PCT.get(nid)
        cells.append(f"<td>{'–' if paper is None else f'{paper:.2f}'}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return "<table>" + "".join(head) + "".join(body) + "</table>"


def _aggregate_table(run: RunData, summary: dict[str, Any]) -> str:
    """Over all robots: overlap and per-robot RMSE distribution, per chain."""
    rob = [str(run.node_ids[i]) for i in np.flatnonzero(run.robot_mask)]
    out = [f"<table><tr><th>over all {len(rob)} robots</th><th>overlap min [%]</th><th>median [%]</th>"
           f"<th>max [%]</th><th>robots below {100 * OVERLAP_GOOD:g} %</th><th>robot RMSE median [m]</th>"
           "<th>max [m]</th></tr>"]
    for c in run.chains:
        nodes = summary["variants"][c.name]["nodes"]
        ov = np.array([nodes[k]["overlap"] for k in rob], float)
        rm = np.array([np.nan if nodes[k]["rmse_m"] is None else nodes[k]["rmse_m"] for k in rob], float)
        out.append(f"<tr><td>{escape(c.name)}</td><td>{_pct(ov.min())}</td><td>{_pct(float(np.median(ov)))}</td>"
                   f"<td>{_pct(ov.max())}</td><td>{int((ov < OVERLAP_GOOD).sum())}</td>"
                   f"<td>{_m(float(np.nanmedian(rm)))}</td><td>{_m(float(np.nanmax(rm)))}</td></tr>")
    return "".join(out) + "</table>"


def _accuracy_table(run: RunData, summary: dict[str, Any]) -> str:
    chains = [c.name for c in run.chains]
    acc = ["<table><tr><th>metric</th>" + "".join(f"<th>{escape(c)}</th>" for c in chains) + "<th>reference</th></tr>"]

    def row(label: str, key: str, fmt, ref: str = "–") -> None:
        vals = [summary["variants"][c].get(key) for c in chains]
        acc.append(f"<tr><td>{escape(label)}</td>" + "".join(f"<td>{fmt(v)}</td>" for v in vals) + f"<td>{ref}</td></tr>")

    row("RMSE active robots [m]", "rmse_active_m", _m)
    row("RMSE passive robots [m]", "rmse_passive_m", _m)
    row("passive outside hull of actives [%]", "passive_outside_hull", _pct,
        _pct(summary.get("passive_outside_hull_reference")))
    row("min overlap over robots [%]", "overlap_min_robot", _pct)
    row("mean overlap over robots [%]", "overlap_mean_robot", _pct)
    acc.append("</table>")
    desc = "".join(f"<li><b>{escape(c.name)}</b>: {escape(c.description)}</li>" for c in run.chains)
    return "".join(acc) + f"<ul>{desc}</ul>"


def _table_one(run: RunData, summary: dict[str, Any], subset: list[int], which: str) -> str:
    n_rob = int(run.robot_mask.sum())
    parts = ["<p>Share of ticks each node is active when roles are allocated from the reference positions "
             "(the authors' algorithm exactly) and from UWB estimates, and the share of ticks with the same "
             "role (overlap). The paper measured 64–95 % overlap per robot. "
             f"Overlap <span class=good>green: ≥ {100 * OVERLAP_GOOD:g} %</span>, "
             f"<span class=bad>red: below {100 * OVERLAP_GOOD:g} %</span>. RMSE: planar (x, y) position error "
             f"of the node's estimate over all ticks. Rows: {escape(which)}.</p>"]
    if n_rob > MAX_PANELS:
        parts.append(_aggregate_table(run, summary))
        rows = subset
    else:
        rows = list(range(len(run.node_ids)))
    parts.append(_node_table(run, summary, rows))
    parts.append(_accuracy_table(run, summary))
    return "".join(parts)


def _time_ticks(t0: float, t1: float) -> list[tuple[float, str]]:
    """About ten round time ticks over ``[t0, t1]`` seconds."""
    return [(v, f"{v:g}") for v in nice_ticks(t0, t1, 10)]


def _t_start(run: RunData) -> float:
    """Time axes start at 0 when the run's first tick is its first period (a simulated run)."""
    t0 = float(run.t[0]) if run.ticks else 0.0
    return 0.0 if 0.0 <= t0 <= 1.0 / run.rate_hz + 1e-9 else t0


def _stride(T: int) -> slice:
    return slice(None, None, max(1, -(-T // MAX_POINTS)))


def _panel_limits(run: RunData, i: int) -> tuple[np.ndarray, np.ndarray]:
    """x/y limits of robot column ``i``'s panel: its reference path and its primary-chain estimate (1-99 %)."""
    ref = run.truth[:, i, :2]
    est = run.primary.est[:, i, :2]
    ref, est = ref[np.isfinite(ref).all(axis=1)], est[np.isfinite(est).all(axis=1)]
    pts = [ref] + ([np.percentile(est, [1, 99], axis=0)] if len(est) else [])
    allp = np.concatenate(pts) if any(len(p) for p in pts) else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = np.maximum(0.15 * (hi - lo).max(), 0.5)  # at least 1 m of view around a robot that barely moves
    return lo - pad, hi + pad


def _paths(run: RunData, planned: dict[int, list[tuple[float, float]]] | None, subset: list[int], which: str) -> str:
    """Per robot: the reference path (grey) and every chain's estimated path."""
    xy = run.truth[:, :, :2]
    st = _stride(run.ticks)
    fixed = [j for j in range(len(run.node_ids)) if not run.robot_mask[j] and np.isfinite(run.truth[0, j, :2]).all()]
    out = ["<div class=grid>"]
    for i in subset:
        nid = run.node_ids[i]
        lo, hi = _panel_limits(run, i)
        ax = Axes((lo[0], hi[0]), (lo[1], hi[1]), width=330, height=300, equal=True, clip=True,
                  title=f"robot {nid}", xlabel="x [m]", ylabel="y [m]", margin=(20, 10, 35, 45))
        if planned and planned.get(nid):
            wp = np.array(planned[nid] + planned[nid][:1])
            ax.polyline(wp[:, 0], wp[:, 1], "#bbbbbb", width=1.0, dash="3,2")
        ax.polyline(xy[st, i, 0], xy[st, i, 1], REF_PATH, width=4.0)
        for c in reversed(range(len(run.chains))):  # the primary chain drawn last, on top
            ch = run.chains[c]
            ax.polyline(ch.est[st, i, 0], ch.est[st, i, 1], CHAIN_COLORS[c % len(CHAIN_COLORS)], width=1.0,
                        opacity=0.85)
        ax.marks(run.truth[0, fixed, 0], run.truth[0, fixed, 1], "#000", r=3)
        out.append(ax.svg())
    out.append("</div>")
    legend = ([_sw(REF_PATH, "reference path (ground truth / motion capture)", line=True)]
              + [_sw(CHAIN_COLORS[c % len(CHAIN_COLORS)], f"estimated path, UWB chain “{ch.name}”", line=True)
                 for c, ch in enumerate(run.chains)]
              + ["<span>black dots: fixed nodes</span>"]
              + (["<span>dashed light grey: planned waypoints</span>"] if planned else []))
    note = (f"<p>Panels: {escape(which)}. Each panel is zoomed to the robot's reference path and the bulk "
            f"(1st–99th percentile) of its “{escape(run.primary.name)}” estimates; lines leaving a panel are cut "
            "at its edge. " + (f"Paths drawn every {st.step} ticks. " if (st.step or 1) > 1 else "") + "</p>")
    return f"<p class=legend>{''.join(legend)}</p>" + note + "".join(out)


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _strip(ax: Axes, t_edges: np.ndarray, active: np.ndarray, y: float, h: float, on: str, off: str) -> None:
    for mask, col in ((active, on), (~active, off)):
        a, b = _runs(mask)
        ax.spans(t_edges[a], t_edges[b], y - h / 2, y + h / 2, col)


def _timeline(run: RunData, subset: list[int], which: str) -> str:
    """Per robot one row: the reference roles, then each chain's roles, red where a chain disagrees."""
    T = run.ticks
    dt = 1.0 / run.rate_hz
    t_edges = np.append(run.t - dt / 2, run.t[-1] + dt / 2) if T else np.zeros(1)
    nc = len(run.chains)
    per_row = nc + 2  # reference, chains, disagreement marks
    rows = len(subset)
    ax = Axes((min(_t_start(run), float(t_edges[0])), float(t_edges[-1])), (rows - 0.5, -0.5), width=1000,
              height=40 + 45 + rows * (8 * per_row + 6), title="Roles over time (allocation computed at each tick)",
              xlabel="t [s]", ylabel="robot", margin=(25, 15, 45, 75))
    h = 0.8 / per_row
    for r, i in enumerate(subset):
        y0 = r - 0.4 + h / 2
        _strip(ax, t_edges, run.reference_alloc[:, i], y0, h * 0.85, REF_ACTIVE, REF_PASSIVE)
        bad = np.zeros(T, bool)
        for c, ch in enumerate(run.chains):
            _strip(ax, t_edges, ch.alloc[:, i], y0 + (c + 1) * h, h * 0.85, CHAIN_COLORS[c % len(CHAIN_COLORS)],
                   CHAIN_PASSIVE[c % len(CHAIN_PASSIVE)])
            bad |= ch.alloc[:, i] != run.reference_alloc[:, i]
        a, b = _runs(bad)
        ax.spans(t_edges[a], t_edges[b], y0 + (nc + 1) * h - h * 0.4, y0 + (nc + 1) * h + h * 0.4, DISAGREE)
    yt = [(float(r), f"robot {run.node_ids[i]}") for r, i in enumerate(subset)]
    legend = ([_sw(REF_ACTIVE, "reference: active"), _sw(REF_PASSIVE, "reference: passive")]
              + [s for c, ch in enumerate(run.chains)
                 for s in (_sw(CHAIN_COLORS[c % len(CHAIN_COLORS)], f"“{ch.name}”: active"),
                           _sw(CHAIN_PASSIVE[c % len(CHAIN_PASSIVE)], f"“{ch.name}”: passive"))]
              + [_sw(DISAGREE, "some UWB chain's role differs from the reference")])
    order = ", ".join(["reference"] + [f"“{c.name}”" for c in run.chains] + ["disagreement"])
    return (f"<p class=legend>{''.join(legend)}</p><p>Rows: {escape(which)}; within a row, top to bottom: "
            f"{escape(order)}.</p>" + ax.svg(xticks=_time_ticks(*ax.xlim), yticks=yt) + _disagreement_count(run))


def _disagreement_count(run: RunData) -> str:
    """Aggregate over all robots: how many robots' UWB role differs from the reference at each tick."""
    rob = run.robot_mask
    n_rob = int(rob.sum())
    if run.ticks < 2 or n_rob == 0:
        return ""
    st = _stride(run.ticks)
    series = [(ch.name, (ch.alloc[:, rob] != run.reference_alloc[:, rob]).sum(axis=1)) for ch in run.chains]
    top = max(1.0, max(float(s.max()) for _, s in series))
    ticks = zero_based_ticks(top)
    ticks = [v for v in ticks if abs(v - round(v)) < 1e-9] or [0.0, top]  # counts: whole robots only
    ax = Axes((_t_start(run), float(run.t[-1])), (0.0, ticks[-1]), width=1000, height=230,
              title=f"Robots whose UWB role differs from the reference (of {n_rob})", xlabel="t [s]",
              ylabel="robots", margin=(25, 15, 45, 75))
    for c, (name, s) in enumerate(series):
        # the most disagreeing tick of each stride window, so no spike is hidden by striding
        step = st.step or 1
        pad = (-len(s)) % step
        mx = np.concatenate([s, np.zeros(pad, s.dtype)]).reshape(-1, step).max(axis=1)
        ax.polyline(run.t[st][:len(mx)], mx, CHAIN_COLORS[c % len(CHAIN_COLORS)], width=1.2)
    leg = "".join(_sw(CHAIN_COLORS[c % len(CHAIN_COLORS)], f"“{name}”", line=True) for c, (name, _) in enumerate(series))
    note = f" Maximum over each window of {st.step} ticks." if (st.step or 1) > 1 else ""
    return ax.svg(xticks=_time_ticks(*ax.xlim), yticks=ticks) + f"<p class=legend>{leg}</p><p>Over all {n_rob} robots.{note}</p>"


def _latency_groups(run: RunData) -> list[tuple[str, np.ndarray]]:
    groups: list[tuple[str, np.ndarray]] = []
    for ch in run.chains:
        if ch.alloc_latency_s:
            groups.append((f"allocate() in-process, chain “{ch.name}”", np.asarray(ch.alloc_latency_s) * 1e3))
    for label, s in run.latency_s.items():
        if s:
            groups.append((label, np.asarray(s) * 1e3))
    return groups


def _latency(run: RunData) -> str:
    groups = _latency_groups(run)
    if not groups:
        return "<p class=bad>No latency samples were collected.</p>"
    allv = np.concatenate([g[1] for g in groups] + [np.array(list(PAPER_LATENCY_MEDIAN_MS.values()))])
    allv = allv[allv > 0]
    ylo = 10 ** np.floor(np.log10(max(allv.min(), 1e-4)))
    yhi = 10 ** np.ceil(np.log10(allv.max()))
    # paper medians are labelled in the right margin, outside the boxes
    ax = Axes((0.4, len(groups) + 0.6), (ylo, yhi), width=min(1000, 260 + 110 * len(groups)), height=380,
              logy=True, title="Latency per tick (log axis)", xlabel="call (numbered as in the list below)",
              ylabel="time [ms]", margin=(25, 190, 45, 60))
    x_right = ax.width - ax.margin[1]
    for name, med in PAPER_LATENCY_MEDIAN_MS.items():
        ax.hline(med, "#888")
        ax.text(x_right + 4, float(ax.py(med)) + 3, f"paper {name} median {med:g} ms", anchor="start", size=10,
                color="#555", pixel=True)
    for x, (_, s) in enumerate(groups, start=1):
        ax.box(x, np.maximum(s, ylo), 0.5, CHAIN_COLORS[(x - 1) % len(CHAIN_COLORS)] + "99")
    svg = ax.svg(xticks=[(x, str(x)) for x in range(1, len(groups) + 1)])
    items = "".join(f"<li>{escape(lab)}: median {np.median(s):.3g} ms, p99 {np.percentile(s, 99):.3g} ms, "
                    f"max {s.max():.3g} ms, n = {len(s)}</li>" for lab, s in groups)
    return (svg + f"<ol>{items}</ol><p>Boxes: quartiles; thick line: median; whiskers: 1st–99th percentile. "
            "Dashed lines: the paper's medians (Fig. 4: ROS 1 Python node, ROS 2 Go node, Fabric smart contract "
            f"in Go). Loop period {1000.0 / run.rate_hz:g} ms.</p>")


def _rmse_over_time(run: RunData, window_s: float = 2.0) -> str:
    T = len(run.t)
    # a run shorter than the window: the window shrinks to the run (np.convolve "same" returns
    # max(T, w) samples, which would not match t)
    w = max(1, min(int(round(window_s * run.rate_hz)), T))
    rob = run.robot_mask
    ymax = 0.0
    series = []
    for c, ch in enumerate(run.chains):
        e2 = np.sum((ch.est[:, rob, :2] - run.truth[:, rob, :2]) ** 2, axis=-1).mean(axis=1)  # (T,)
        # moving mean over the samples actually inside the window (edges: fewer samples, not zeros)
        kern = np.ones(w)
        cnt = np.convolve(np.ones(T), kern, mode="same")
        sm = np.sqrt(np.convolve(e2, kern, mode="same") / cnt)
        series.append((ch.name, sm, CHAIN_COLORS[c % len(CHAIN_COLORS)]))
        ymax = max(ymax, float(np.percentile(sm, 99.5)))
    t0, t1 = _t_start(run), float(run.t[-1])
    if t1 <= t0:  # a single tick: give the axis a width of one tick
        t0, t1 = t0 - 1.0 / run.rate_hz, t0
    yt = zero_based_ticks(max(ymax * 1.1, 0.05))
    top = yt[-1]
    ax = Axes((t0, t1), (0.0, top), width=1000, height=280,
              title=f"RMSE over the robots, {window_s:g} s moving window", xlabel="t [s]", ylabel="RMSE [m]")
    clipped = False
    for name, sm, col in series:
        clipped |= bool((sm > top).any())
        ax.polyline(run.t, np.minimum(sm, top), col, width=1.2)
        if T < 2:  # a polyline needs two points: mark the single sample
            ax.marks(run.t, np.minimum(sm, top), col, r=3.0)
    leg = "".join(_sw(col, f"UWB chain “{name}”", line=True) for name, _, col in series)
    note = f" Values above {top:g} m are drawn at the top edge." if clipped else ""
    return ax.svg(xticks=_time_ticks(t0, t1), yticks=yt) + f"<p class=legend>{leg}</p><p>Planar (x, y) error of all robots.{note}</p>"


def _scaling(run: RunData, s: dict[str, Any], n_min: int = 4, n_max: int = 500) -> str:
    """Localization rate of every node vs n: role allocation vs all nodes ranging.

    Rates come from the air-time schedule model (:func:`uwbledger.roles.scaling.scaling_rows`,
    ``f_uwb_max_hz`` exchanges per second, k active nodes); the measured allocation latency is in
    the latency section.
    """
    from uwbledger.roles.scaling import scaling_rows

    k = int(run.k)
    n_run = len(run.node_ids)
    # the exchange rate the run was simulated with: all-active rate x pairs (the radio section may
    # hold the radio model's default when the scenario sets only rates.f_uwb_max_hz)
    all_hz = run.localization_rate_hz.get("all_active")
    f_uwb = (float(all_hz) * n_run * (n_run - 1) / 2 if all_hz else
             float((s.get("radio") or {}).get("f_uwb_max_hz", 0.0)))
    if not (f_uwb > 0 and k >= 2):
        return "<p class=bad>Scalability: the run records no UWB exchange rate; nothing to plot.</p>"
    # f_loc_min such that floor(f_uwb / f_loc_min) is the run's k (rounding kept on the safe side)
    f_loc = f_uwb / (k + 0.5)
    n_max = max(n_max, n_run)
    ns = np.unique(np.round(np.geomspace(n_min, n_max, 120)).astype(int))
    ns = np.unique(np.append(ns, n_run))
    rows = scaling_rows([int(v) for v in ns], f_uwb, f_loc)
    alloc = np.array([r["min_rate_allocated_hz"] for r in rows])
    allact = np.array([r["all_active_hz"] for r in rows])
    lx = np.log10(ns.astype(float))
    ylo = 10 ** np.floor(np.log10(allact.min()))
    yhi = 10 ** np.ceil(np.log10(alloc.max()))
    ax = Axes((float(lx[0]), float(lx[-1])), (ylo, yhi), width=760, height=340, logy=True,
              title=f"Localization rate of every node vs n (f_UWB,max = {f_uwb:g} Hz, k = {k})",
              xlabel="number of nodes n (log axis)", ylabel="rate of the slowest node [Hz]", margin=(25, 20, 45, 60))
    ax.polyline(lx, alloc, "#2ca02c", width=2.0)
    ax.polyline(lx, allact, "#d62728", width=2.0, dash="5,3")
    row = rows[int(np.flatnonzero(ns == n_run)[0])]
    x_run = float(np.log10(n_run))
    ax.segment(x_run, ylo, x_run, yhi, color="#888")
    ax.marks([x_run, x_run], [row["min_rate_allocated_hz"], row["all_active_hz"]], "#000", r=3.5)
    right = (x_run - lx[0]) / (lx[-1] - lx[0]) > 0.7  # near the right edge: label to the left of the line
    ax.text(x_run + (-0.015 if right else 0.015), yhi / 2.0, f"this run: n = {n_run}",
            anchor="end" if right else "start", size=10)
    ticks = [(float(np.log10(v)), str(v)) for v in (4, 8, 10, 20, 50, 100, 200, 500, 1000) if n_min <= v <= n_max]
    leg = ("<p class=legend>" + _sw("#2ca02c", "role allocation (k active, the rest listen: min of active and "
                                    "passive rate)", line=True)
           + _sw("#d62728", "all n nodes ranging actively (n (n - 1) / 2 exchanges per round)", line=True)
           + "<span>black dots: this run's n</span></p>")
    meas = s.get("localization_rate_hz") or {}
    pub = ""
    if meas.get("published_active") is not None:
        pas = meas.get("published_passive")
        pub = (f" Measured in this run (fresh fixes per node per second, primary chain): active "
               f"{meas['published_active']:g} Hz, passive {'–' if pas is None else f'{pas:g}'} Hz "
               f"(bounded by the {run.rate_hz:g} Hz loop).")
    return (ax.svg(xticks=ticks) + leg +
            f"<p>At n = {n_run}: every node localizes at {row['min_rate_allocated_hz']:.3g} Hz with role allocation "
            f"vs {row['all_active_hz']:.3g} Hz with all nodes active ({row['rate_gain']:.3g}x), on the schedule "
            f"model: {f_uwb:g} two-way exchanges per second, the active nodes range pairwise round after round, "
            f"passive listeners take one TDoA fix per round; one round of the k = {k} active nodes takes "
            f"{1000 * k * (k - 1) / 2 / f_uwb:.3g} ms of air time.{pub}</p>")


def _calibration(s: dict[str, Any]) -> str:
    cal = s.get("calibration") or {}
    prior = s.get("initial_prior")
    pr = f"<p>Initial prior of every chain: {escape(str(prior))}.</p>" if prior else ""
    if "offsets_m" not in cal:
        what = escape(str(cal.get("method", "not recorded")))
        return f"<p class=bad>No calibration session: {what}.</p>" + pr
    rule = f", {escape(str(cal['session_rule']))}" if cal.get("session_rule") else ""
    rounds = (f"; {cal['pairs']} pairs, {cal['rounds']:g} rounds" if "pairs" in cal and "rounds" in cal else "")
    offs = list(cal["offsets_m"].items())
    shown = offs if len(offs) <= MAX_PANELS else offs[:MAX_PANELS]
    true = cal.get("true_offsets_m", {})
    rows = "".join(f"<tr><td>Node {k}</td><td>{v:.4f}</td><td>{_m4(true.get(k))}</td>"
                   f"<td>{_mm(v, true.get(k))}</td></tr>" for k, v in shown)
    errs = [1000 * (v - true[k]) for k, v in offs if true.get(k) is not None]
    agg = (f"<p>Over all {len(offs)} nodes: |error| median {np.median(np.abs(errs)):.1f} mm, max "
           f"{np.max(np.abs(errs)):.1f} mm; the first {len(shown)} nodes listed.</p>"
           if errs and len(shown) < len(offs) else "")
    return (f"{pr}<p>Static all-pairs session of {cal['session_s']:g} s{rule} "
            f"({cal['exchanges']} two-way ranges{rounds}) at the start layout, before the run; the improved chains "
            "subtract c_i + c_j from every range. True offsets: half the radio's SS-TWR bias plus the node's "
            "simulated antenna-delay bias (known only to the simulator, shown for validation).</p>" + agg +
            "<table><tr><th>node</th><th>calibrated c_i [m]</th><th>true [m]</th><th>error [mm]</th></tr>"
            f"{rows}</table>")


def _m4(v: float | None) -> str:
    return "–" if v is None else f"{v:.4f}"


def _mm(v: float, true: float | None) -> str:
    return "–" if true is None else f"{1000 * (v - true):+.1f}"


def report_title(summary: dict[str, Any]) -> str:
    """``uwbledger — SCENARIO, seed N, LEDGER ledger`` (a replay: ``replay of RECORDING`` for the seed)."""
    rp = summary.get("replay")
    what = (f"replay of {Path(str(rp['bag'])).name}" if isinstance(rp, dict) and rp.get("bag")
            else f"seed {summary['seed']}")
    return f"uwbledger — {summary['scenario']}, {what}, {summary['ledger']} ledger"


def _header(s: dict[str, Any], command: str, duration_label: str) -> str:
    return (f"<h1>{escape(report_title(s))}</h1>"
            f"<p>{s['ticks']} ticks at {s['rate_hz']:g} Hz ({s['simulated_s']:g} s {escape(duration_label)}), "
            f"k = {s['k']} active nodes, wall time {s['wall_s']:.1f} s. "
            f"Primary UWB chain (top-level fields of summary.json, roles.csv, positions.csv, the ledger): "
            f"<b>{escape(str(s['primary_variant']))}</b>. Every figure is in "
            "<a href=\"summary.json\">summary.json</a> beside this page, with "
            "<a href=\"positions.csv\">positions.csv</a> and <a href=\"roles.csv\">roles.csv</a>."
            + (" <b class=bad>The run stopped early: "
               f"{escape(str(s.get('stopped_reason') or 'stopped'))}.</b>" if s.get("stopped_early") else "")
            + "</p>" + (f"<p>Command: <code>{escape(command)}</code></p>" if command else ""))


def render_report(run: RunData, summary: dict[str, Any], *, planned: dict[int, list[tuple[float, float]]] | None = None,
                  command: str = "", sections: Sequence[ReportSection] = (),
                  duration_label: str = "simulated") -> str:
    """The whole report as one HTML string (no external resources).

    ``sections``: extra sections after the heading; ``duration_label``: what the
    run's seconds were (``"simulated"``, ``"of recording replayed"``).
    """
    s = summary
    subset, which = _robot_subset(run)
    body = [_header(s, command, duration_label)]
    for sec in sections:
        body += [f"<h2>{escape(sec.title)}</h2>", sec.body_html]
    body += [
        "<h2>Role agreement and accuracy (Table I analogue)</h2>", _table_one(run, s, subset, which),
        "<h2>Estimated vs reference paths</h2>", _paths(run, planned, subset, which),
        "<h2>Role timeline (Fig. 3 analogue)</h2>", _timeline(run, subset, which),
        "<h2>Latency (Fig. 4 analogue)</h2>", _latency(run),
        "<h2>RMSE over time</h2>", _rmse_over_time(run),
        "<h2>Scalability: localization rate vs n</h2>", _scaling(run, s),
        "<h2>Range-offset calibration</h2>", _calibration(s),
    ]
    return (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{escape(report_title(s))}</title>"
            "<meta name=viewport content=\"width=device-width, initial-scale=1\">"
            f"<style>{CSS}</style></head><body>" + "".join(body) + "</body></html>")


__all__ = ["ChainData", "RunData", "ReportSection", "render_report", "report_title"]
