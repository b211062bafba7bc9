"""The self-contained HTML report of a run (``report.html``).

Opens offline in any browser: inline CSS and inline SVG charts
(:mod:`uwbledger.report.svg`), no scripts, fonts or images fetched from
anywhere. Sections: the paper's Table I analogue, per-robot trajectories with
roles (Fig. 3), ledger and allocation latency box plot on a log axis (Fig. 4),
and RMSE over time. Positions are metres in the relative UWB frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from html import escape
from typing import Any, Sequence

import numpy as np

from uwbledger.report.summary import PAPER_LATENCY_MEDIAN_MS, PAPER_OVERLAP_PCT, RunData
from uwbledger.report.svg import Axes

REF_ACTIVE, REF_PASSIVE = "#d62728", "#1f77b4"  # red / blue (paper: MOCAP roles)
UWB_ACTIVE, UWB_PASSIVE = "#9467bd", "#17becf"  # purple / cyan (paper: UWB roles)
CHAIN_COLORS = ["#2ca02c", "#ff7f0e", "#8c564b", "#e377c2"]



@dataclass(frozen=True)
class ReportSection:
    """An extra section a caller adds to the report, placed before the role-agreement table.

    ``body_html`` is an HTML fragment the caller built (data in it escaped with
    :func:`html.escape`); the title is escaped here.
    """

    title: str
    body_html: str


CSS = """
body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:6px}.legend span{display:inline-block;margin-right:1em}
.sw{display:inline-block;width:10px;height:10px;border-radius:5px;margin-right:3px}
code{background:#f5f5f5;padding:0 3px}.bad{color:#b00}.good{color:#070}
"""


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f}"


def _table_one(run: RunData, summary: dict[str, Any]) -> str:
    chains = [c.name for c in run.chains]
    head = ["<tr><th rowspan=2>Node</th><th colspan=2>Reference (mocap) [%]</th>"]
    for c in chains:
        head.append(f"<th colspan=3>UWB – {escape(c)} [%]</th>")
    head.append("<th rowspan=2>Paper overlap [%]</th></tr><tr><th>Active</th><th>Passive</th>")
    for _ in chains:
        head.append("<th>Active</th><th>Passive</th><th>Overlap</th>")
    head.append("</tr>")
    rows = []
    for nid in run.node_ids:
        key = str(nid)
        ref = summary["variants"][chains[0]]["nodes"][key]["active_share_reference"]
        cells = [f"<td>Node {nid}</td><td>{_pct(ref)}</td><td>{_pct(1 - ref)}</td>"]
        for c in chains:
            nd = summary["variants"][c]["nodes"][key]
            ov = nd["overlap"]
            cls = "good" if ov >= 0.9 else "bad"
            cells.append(f"<td>{_pct(nd['active_share_uwb'])}</td><td>{_pct(1 - nd['active_share_uwb'])}</td>"
                         f"<td class={cls}>{_pct(ov)}</td>")
        paper = PAPER_OVERLAP_PCT.get(nid)
        cells.append(f"<td>{'–' if paper is None else f'{paper:.2f}'}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    t1 = "<table>" + "".join(head) + "".join(rows) + "</table>"
    # accuracy / geometry table, side by side per chain
    acc = ["<table><tr><th>metric</th>" + "".join(f"<th>{escape(c)}</th>" for c in chains) + "<th>reference</th></tr>"]

    def row(label: str, key: str, fmt, ref: str = "") -> None:
        vals = [summary["variants"][c].get(key) for c in chains]
        acc.append(f"<tr><td>{escape(label)}</td>" + "".join(f"<td>{fmt(v)}</td>" for v in vals) + f"<td>{ref}</td></tr>")

    m = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    row("RMSE active robots [m]", "rmse_active_m", m)
    row("RMSE passive robots [m]", "rmse_passive_m", m)
    row("passive outside hull of actives [%]", "passive_outside_hull", _pct,
        _pct(summary.get("passive_outside_hull_reference")))
    row("min overlap over robots [%]", "overlap_min_robot", _pct)
    row("mean overlap over robots [%]", "overlap_mean_robot", _pct)
    acc.append("</table>")
    desc = "".join(f"<li><b>{escape(c.name)}</b>: {escape(c.description)}</li>" for c in run.chains)
    return t1 + "".join(acc) + f"<ul>{desc}</ul>"


def _trajectories(run: RunData, planned: dict[int, list[tuple[float, float]]] | None, every: int) -> str:
    xy = run.truth[:, :, :2]
    rob = np.flatnonzero(run.robot_mask)
    lo = xy.reshape(-1, 2).min(axis=0) - 0.3  # all nodes, fixed ones included
    hi = xy.reshape(-1, 2).max(axis=0) + 0.3
    sel = np.arange(0, run.ticks, max(every, 1))
    out = []
    for ch in run.chains:
        out.append(f"<h3>UWB chain “{escape(ch.name)}” vs reference</h3><div class=grid>")
        for i in rob:
            nid = run.node_ids[i]
            ax = Axes((lo[0], hi[0]), (lo[1], hi[1]), width=330, height=300, equal=True,
                      title=f"UWB node {nid}", xlabel="x [m]", ylabel="y [m]", margin=(20, 10, 35, 45))
            if planned and nid in planned and planned[nid]:
                wp = np.array(planned[nid] + planned[nid][:1])
                ax.polyline(wp[:, 0], wp[:, 1], "#ff9f40", width=1.0, dash="3,2")
            ax.polyline(xy[:, i, 0], xy[:, i, 1], "#999", width=1.0)
            p = xy[sel, i]
            ra, ua = run.reference_alloc[sel, i], ch.alloc[sel, i]
            # reference marks (bigger) under UWB marks (smaller) on the same true position
            ax.marks(p[ra, 0], p[ra, 1], REF_ACTIVE, r=3.2)
            ax.marks(p[~ra, 0], p[~ra, 1], REF_PASSIVE, r=3.2)
            ax.marks(p[ua, 0], p[ua, 1], UWB_ACTIVE, r=1.5)
            ax.marks(p[~ua, 0], p[~ua, 1], UWB_PASSIVE, r=1.5)
            for j in range(len(run.node_ids)):
                if not run.robot_mask[j]:
                    ax.marks([run.truth[0, j, 0]], [run.truth[0, j, 1]], "#000", r=3)
            out.append(ax.svg())
        out.append("</div>")
    legend = (f"<p class=legend><span><i class=sw style='background:{REF_ACTIVE}'></i>reference active</span>"
              f"<span><i class=sw style='background:{REF_PASSIVE}'></i>reference passive</span>"
              f"<span><i class=sw style='background:{UWB_ACTIVE}'></i>UWB active</span>"
              f"<span><i class=sw style='background:{UWB_PASSIVE}'></i>UWB passive</span>"
              "<span>grey: true path; dashed orange: planned waypoints; black: fixed nodes 1, 2. "
              f"Marks every {every} ticks, on the true position.</span></p>")
    return legend + "".join(out)


def _latency(run: RunData) -> str:
    groups: list[tuple[str, np.ndarray]] = []
    short: list[str] = []
    for ch in run.chains:
        if ch.alloc_latency_s:
            groups.append((f"allocate() in-process ({ch.name})", np.asarray(ch.alloc_latency_s) * 1e3))
            short.append(f"in-process {ch.name}")
    for label, s in run.latency_s.items():
        if s:
            groups.append((label, np.asarray(s) * 1e3))
            short.append(label.replace("ledger: ", "").split(" (")[0])
    if not groups:
        return "<p class=bad>No latency samples were collected.</p>"
    allv = np.concatenate([g[1] for g in groups] + [np.array(list(PAPER_LATENCY_MEDIAN_MS.values()))])
    allv = allv[allv > 0]
    ylo = 10 ** np.floor(np.log10(max(allv.min(), 1e-4)))
    yhi = 10 ** np.ceil(np.log10(allv.max()))
    ax = Axes((0.4, len(groups) + 0.6), (ylo, yhi), width=max(520, 150 * len(groups)), height=380, logy=True,
              title="Latency per tick (log axis)", ylabel="time [ms]", margin=(25, 120, 70, 60))
    for name, med in PAPER_LATENCY_MEDIAN_MS.items():
        ax.hline(med, "#888", label=f"paper {name} median {med:g} ms")
    for x, (label, s) in enumerate(groups, start=1):
        ax.box(x, np.maximum(s, ylo), 0.5, CHAIN_COLORS[(x - 1) % len(CHAIN_COLORS)] + "99")
    ticks = [(x, f"{x}: {short[x - 1][:22]}") for x in range(1, len(groups) + 1)]
    svg = ax.svg(xticks=ticks)
    # multi-line labels under the boxes
    labels = "".join(f"<li>{x}: {escape(lab)} — median {np.median(s):.3g} ms, p99 {np.percentile(s, 99):.3g} ms, "
                     f"n={len(s)}</li>" for x, (lab, s) in enumerate(groups, start=1))
    return (svg + f"<ol>{labels}</ol><p>Boxes: quartiles, thick line: median, whiskers: 1st–99th percentile. "
            "Dashed lines: the paper's medians (Fig. 4: ROS 1 Python node, ROS 2 Go node, Fabric smart contract in Go).</p>")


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
    t0, t1 = float(run.t[0]), float(run.t[-1])
    if t1 <= t0:  # a single tick: give the axis a width of one tick
        t0, t1 = t0 - 1.0 / run.rate_hz, t0
    ax = Axes((t0, t1), (0.0, max(ymax * 1.1, 0.05)), width=900, height=280,
              title=f"RMSE over the robots, {window_s:g} s moving window", xlabel="t [s]", ylabel="RMSE [m]")
    for name, sm, col in series:
        ax.polyline(run.t, np.minimum(sm, ymax * 1.1), col, width=1.2)
        if T < 2:  # a polyline needs two points: mark the single sample
            ax.marks(run.t, np.minimum(sm, ymax * 1.1), col, r=3.0)
    leg = "".join(f"<span><i class=sw style='background:{col}'></i>{escape(name)}</span>" for name, _, col in series)
    return ax.svg() + f"<p class=legend>{leg}</p>"


def _scaling(run: RunData, s: dict[str, Any], n_min: int = 4, n_max: int = 500) -> str:
    """Issue 6: localization rate of every node vs n, role allocation vs all nodes ranging, and allocation latency.

    Rates come from the air-time schedule model (:func:`uwbledger.roles.scaling.scaling_rows`,
    ``f_uwb_max_hz`` exchanges per second, k active nodes); the latency is this run's measured
    ``allocate()`` time per tick.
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
    ns = np.unique(np.round(np.geomspace(n_min, n_max, 120)).astype(int))
    ns = np.unique(np.append(ns, n_run))
    rows = scaling_rows([int(v) for v in ns], f_uwb, f_loc)
    alloc = np.array([r["min_rate_allocated_hz"] for r in rows])
    allact = np.array([r["all_active_hz"] for r in rows])
    lx = np.log10(ns.astype(float))
    ylo = 10 ** np.floor(np.log10(allact.min()))
    yhi = 10 ** np.ceil(np.log10(alloc.max()))
    ax = Axes((float(lx[0]), float(lx[-1])), (ylo, yhi), width=700, height=340, logy=True,
              title=f"Localization rate of every node vs n (f_UWB,max = {f_uwb:g} Hz, k = {k})",
              xlabel="number of nodes n (log axis)", ylabel="rate of the slowest node [Hz]", margin=(25, 20, 45, 60))
    ax.polyline(lx, alloc, "#2ca02c", width=2.0)
    ax.polyline(lx, allact, "#d62728", width=2.0, dash="5,3")
    row = rows[int(np.flatnonzero(ns == n_run)[0])]
    x_run = float(np.log10(n_run))
    ax.segment(x_run, ylo, x_run, yhi, color="#888")
    ax.marks([x_run, x_run], [row["min_rate_allocated_hz"], row["all_active_hz"]], "#000", r=3.5)
    ax.text(x_run + 0.01, yhi / 2.0, f"this run: n = {n_run}", anchor="start", size=10)
    ticks = [(float(np.log10(v)), str(v)) for v in (4, 8, 10, 20, 50, 100, 200, 500) if n_min <= v <= n_max]
    svg = ax.svg(xticks=ticks)
    leg = ("<p class=legend><span><i class=sw style='background:#2ca02c'></i>role allocation (k active, the rest "
           "listen: min of active and passive rate)</span><span><i class=sw style='background:#d62728'></i>all n "
           "nodes ranging actively (n (n - 1) / 2 exchanges per round)</span></p>")
    lat = []
    for ch in run.chains:
        if ch.alloc_latency_s:
            v = np.asarray(ch.alloc_latency_s) * 1e3
            lat.append(f"<tr><td>allocate() in-process, {escape(ch.name)}</td><td>{len(v)}</td>"
                       f"<td>{np.median(v):.3g}</td><td>{np.percentile(v, 99):.3g}</td><td>{v.max():.3g}</td></tr>")
    for label, samples in run.latency_s.items():
        if samples and "alloc" in label.lower():
            v = np.asarray(samples) * 1e3
            lat.append(f"<tr><td>{escape(label)}</td><td>{len(v)}</td><td>{np.median(v):.3g}</td>"
                       f"<td>{np.percentile(v, 99):.3g}</td><td>{v.max():.3g}</td></tr>")
    tick_ms = 1000.0 / run.rate_hz
    lat_html = ("<table><tr><th>allocation latency (measured, this run)</th><th>n</th><th>p50 [ms]</th>"
                f"<th>p99 [ms]</th><th>max [ms]</th></tr>{''.join(lat)}</table>"
                f"<p>Loop period {tick_ms:g} ms; one round of the k = {k} active nodes takes "
                f"{1000 * k * (k - 1) / 2 / f_uwb:.3g} ms of air time.</p>") if lat else \
        "<p class=bad>No allocation latency samples were collected.</p>"
    meas = s.get("localization_rate_hz") or {}
    pub = ""
    if "published_active" in meas:
        pas = meas.get("published_passive")
        pub = (f" Measured in this run (fresh fixes per node per second, primary chain): active "
               f"{meas['published_active']:g} Hz, passive "
               f"{'none (every node active)' if pas is None else f'{pas:g} Hz'} (bounded by the {run.rate_hz:g} Hz loop).")
    return (svg + leg +
            f"<p>At n = {n_run}: every node localizes at {row['min_rate_allocated_hz']:.3g} Hz with role allocation "
            f"vs {row['all_active_hz']:.3g} Hz with all nodes active ({row['rate_gain']:.3g}x), on the schedule "
            f"model: {f_uwb:g} two-way exchanges per second, the active nodes range pairwise round after round, "
            f"passive listeners take one TDoA fix per round.{pub}</p>" + lat_html)


def _calibration(s: dict[str, Any]) -> str:
    cal = s.get("calibration") or {}
    prior = s.get("initial_prior")
    pr = f"<p>Initial prior of every chain: {escape(str(prior))}.</p>" if prior else ""
    if "offsets_m" not in cal:
        what = escape(str(cal.get("method", "not recorded")))
        return (f"<h2>Range-offset calibration</h2><p class=bad>No calibration session: {what}.</p>" + pr)
    rule = f", {escape(str(cal['session_rule']))}" if cal.get("session_rule") else ""
    rounds = (f"; {cal['pairs']} pairs, {cal['rounds']:g} rounds" if "pairs" in cal and "rounds" in cal else "")
    rows = "".join(f"<tr><td>Node {k}</td><td>{v:.4f}</td><td>{cal['true_offsets_m'].get(k, float('nan')):.4f}</td>"
                   f"<td>{1000 * (v - cal['true_offsets_m'].get(k, float('nan'))):+.1f}</td></tr>"
                   for k, v in cal["offsets_m"].items())
    return (f"<h2>Range-offset calibration</h2>{pr}<p>Static all-pairs session of {cal['session_s']:g} s{rule} "
            f"({cal['exchanges']} two-way ranges{rounds}) at the start layout, before the run; the improved chains subtract "
            "c_i + c_j from every range. True offsets: half the radio's SS-TWR bias plus the node's simulated "
            "antenna-delay bias (known only to the simulator, shown for validation).</p>"
            "<table><tr><th>node</th><th>calibrated c_i [m]</th><th>true [m]</th><th>error [mm]</th></tr>"
            f"{rows}</table>")


def render_report(run: RunData, summary: dict[str, Any], *, planned: dict[int, list[tuple[float, float]]] | None = None,
                  mark_every: int = 5, command: str = "", sections: Sequence[ReportSection] = (),
                  duration_label: str = "simulated") -> str:
    """The whole report as one HTML string (no external resources).

    ``sections``: extra sections after the heading; ``duration_label``: what the
    run's seconds were (``"simulated"``, ``"of recording replayed"``).
    """
    s = summary
    lat_rows = "".join(
        f"<tr><td>{escape(k)}</td><td>{v.get('n')}</td><td>{v.get('p50')}</td><td>{v.get('p99')}</td></tr>"
        for k, v in s["latency_ms"].items())
    head = (f"<h1>uwbledger run — {escape(str(s['scenario']))}</h1>"
            f"<p>seed {s['seed']}, {s['ticks']} ticks at {s['rate_hz']:g} Hz ({s['simulated_s']:g} s {escape(duration_label)}), "
            f"k = {s['k']}, ledger: <b>{escape(str(s['ledger']))}</b>, wall time {s['wall_s']:.1f} s. "
            f"Primary UWB chain (top-level fields of summary.json, roles.csv, positions.csv, the ledger): "
            f"<b>{escape(str(s['primary_variant']))}</b>.</p>"
            + (f"<p>Command: <code>{escape(command)}</code></p>" if command else ""))
    body = [
        head,
        *(f"<h2>{escape(x.title)}</h2>{x.body_html}" for x in sections),
        "<h2>Role agreement and accuracy (Table I analogue)</h2>",
        "<p>Share of ticks each node is active/passive when roles are allocated from ground truth (reference, "
        "the authors' algorithm exactly) and from UWB estimates, and the share of ticks with the same role "
        "(overlap). The paper measured 64–95 % overlap per robot.</p>",
        _table_one(run, s),
        "<h2>Trajectories with roles (Fig. 3 analogue)</h2>",
        _trajectories(run, planned, mark_every),
        "<h2>Latency (Fig. 4 analogue)</h2>",
        _latency(run),
        f"<table><tr><th>call</th><th>n</th><th>p50 [ms]</th><th>p99 [ms]</th></tr>{lat_rows}</table>",
        "<h2>RMSE over time</h2>",
        _rmse_over_time(run),
        "<h2>Scalability: localization rate vs n</h2>",
        _scaling(run, s),
        _calibration(s),
        "<h2>summary.json</h2>",
        f"<pre>{escape(json.dumps(s, indent=1)[:20000])}</pre>",
    ]
    return ("<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>uwbledger report</title>"
            f"<style>{CSS}</style></head><body>" + "".join(body) + "</body></html>")
