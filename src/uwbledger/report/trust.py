"""The trust part of a run's outputs: summary.json ``trust`` and the report's trust section.

From what the ledger's trust contract holds after a session (its suspect log
and flags, :func:`uwbledger.session.outputs.read_trust_ledger`), the primary
chain's estimates and roles, and the ground truth. Times are the tick's time
stamp ``(tick + 1) / loop_hz`` seconds; errors are frame-free relative RMSE
(m, :func:`uwbledger.evaluation.relative.relative_errors`) over the honest nodes.
"""

from __future__ import annotations

from html import escape
from typing import Any, Mapping, Sequence

import numpy as np

from uwbledger.evaluation.relative import relative_errors
from uwbledger.report.html import ReportSection
from uwbledger.scenario import Scenario


def trust_summary(scenario: Scenario, defence: bool, ledger_doc: Mapping[str, Any] | None, est: np.ndarray,
                  truth: np.ndarray, used: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    """summary.json ``trust``: ``est``/``truth`` (T, n, 3) m, ``used``/``reference`` (T, n) bool (active
    while measuring / the reference's active set); ``ledger_doc`` None when the defence was off."""
    dt = 1.0 / scenario.loop_hz
    ids = list(scenario.node_ids)
    adv = scenario.adversary
    liars = set(adv.nodes) if adv is not None else set()
    honest = [a for a, n in enumerate(ids) if n not in liars]
    since: dict[str, float] = {}
    flags: dict[str, list[int]] = {}
    if ledger_doc is not None:
        for entry in ledger_doc["log"]:
            for e in entry["value"]["events"]:
                if e["event"] == "suspect" and str(e["node"]) not in since:
                    since[str(e["node"])] = round((int(e["tick"]) + 1) * dt, 3)
        flags = {str(n): list(t) for n, t in ledger_doc["flags"].items() if t}
    rel = relative_errors(est[:, honest], truth[:, honest], [ids[a] for a in honest])
    agree = float(np.mean(used[:, honest] == reference[:, honest]))
    start = {str(n): float(adv.start_s) for n in sorted(liars)} if adv is not None else {}
    owner = {nd.id: nd.owner for nd in scenario.nodes}
    witnesses = {str(n): len({o for o in owner.values() if o != owner[n]}) for n in ids}
    return {
        "defence": bool(defence),
        "adversaries": start,
        "adversary_kind": None if adv is None else adv.kind,
        "suspect_since_s": dict(sorted(since.items(), key=lambda kv: int(kv[0]))),
        "time_to_suspect_s": {n: (round(since[n] - s0, 3) if n in since else None) for n, s0 in start.items()},
        "flagged_ticks": {n: len(t) for n, t in sorted(flags.items(), key=lambda kv: int(kv[0]))},
        "honest_flagged": sorted((n for n in flags if int(n) not in liars), key=int),
        "honest_suspect": sorted((n for n in since if int(n) not in liars), key=int),
        "honest_relative_rmse_m": round(float(rel.overall), 4),
        "honest_role_agreement": round(agree, 4),
        # other organisations owning nodes, per node: a flag needs two of them contradicting it
        "witness_organisations": witnesses,
    }


def trust_outputs(scenario: Scenario, defence: bool, ledger_doc: Mapping[str, Any] | None, est: np.ndarray,
                  truth: np.ndarray, used: np.ndarray, reference: np.ndarray,
                  duration_s: float) -> tuple[dict[str, Any], ReportSection]:
    """summary.json ``trust`` (:func:`trust_summary`) and the report's section of it (:func:`trust_section`)."""
    t = trust_summary(scenario, defence, ledger_doc, est, truth, used, reference)
    return t, trust_section(scenario, t, {} if ledger_doc is None else ledger_doc["flags"], duration_s)


def trust_line(t: Mapping[str, Any]) -> str:
    """The console's one line about trust."""
    liars = ", ".join(f"{n} from {s:g} s" for n, s in t["adversaries"].items()) or "none"
    sus = ", ".join(f"{n} at {s:g} s" for n, s in t["suspect_since_s"].items()) or "none"
    return (f"  trust: defence {'on' if t['defence'] else 'off'}; liars {liars}; suspect {sus}; honest nodes "
            f"flagged {', '.join(t['honest_flagged']) or 'none'}; honest relative RMSE "
            f"{t['honest_relative_rmse_m']:.3f} m, role agreement {100 * t['honest_role_agreement']:.1f} %"
            + ("" if max(t.get("witness_organisations", {}).values(), default=2) >= 2 else
               "; no node has two other organisations to test it, so the check cannot flag any (give the "
               "nodes their owners: [[orgs]], owner)"))


def _spans(ticks: Sequence[int]) -> list[tuple[int, int]]:
    """Consecutive runs of sorted tick numbers as (first, last)."""
    out: list[tuple[int, int]] = []
    for k in sorted(ticks):
        if out and k == out[-1][1] + 1:
            out[-1] = (out[-1][0], k)
        else:
            out.append((k, k))
    return out


def trust_section(scenario: Scenario, t: Mapping[str, Any], flags: Mapping[str, Sequence[int]],
                  duration_s: float) -> ReportSection:
    """Per node: flagged ticks over time (a strip: red = flagged, black bar = suspect from), time to
    detection, false flags."""
    dt = 1.0 / scenario.loop_hz
    w, h = 600, 14
    rows = []
    for n in scenario.node_ids:
        key = str(n)
        liar = key in t["adversaries"]
        svg = [f'<svg width="{w}" height="{h}"><rect width="{w}" height="{h}" fill="#eee"/>']
        if liar:
            x = w * t["adversaries"][key] / duration_s
            svg.append(f'<rect x="{x:.1f}" y="{h - 3}" width="{w - x:.1f}" height="3" fill="#e90"/>')
        for a, b in _spans(flags.get(key, ())):
            x0, x1 = w * a * dt / duration_s, w * (b + 1) * dt / duration_s
            svg.append(f'<rect x="{x0:.1f}" y="0" width="{max(x1 - x0, 1):.1f}" height="{h - 3}" fill="#c00"/>')
        if key in t["suspect_since_s"]:
            x = w * t["suspect_since_s"][key] / duration_s
            svg.append(f'<rect x="{x:.1f}" y="0" width="2" height="{h}" fill="#000"/>')
        svg.append("</svg>")
        ttd = t["time_to_suspect_s"].get(key) if liar else None
        verdict = ("liar, " + ("detected" if ttd is not None else "not detected")) if liar else \
            ("honest, FALSELY flagged" if key in t["honest_flagged"] else "honest")
        cls = "bad" if (liar and ttd is None) or (not liar and key in t["honest_flagged"]) else "good"
        rows.append(f"<tr><td>{n}</td><td class={cls}>{escape(verdict)}</td>"
                    f"<td>{t['flagged_ticks'].get(key, 0)}</td>"
                    f"<td>{t['suspect_since_s'].get(key, '–')}</td><td>{'–' if ttd is None else ttd}</td>"
                    f"<td>{''.join(svg)}</td></tr>")
    head = (f"<p>Defence {'on' if t['defence'] else 'off'}"
            + (f"; adversary kind <code>{escape(str(t['adversary_kind']))}</code>" if t["adversary_kind"] else "")
            + f". Honest nodes: relative RMSE {t['honest_relative_rmse_m']:.3f} m, role agreement with the "
            f"reference {100 * t['honest_role_agreement']:.1f} %. Strip: 0 to {duration_s:g} s; red = flagged "
            f"tick, black = suspect from, orange = lying.</p>")
    table = ("<table><tr><th>Node</th><th>Verdict</th><th>Flagged ticks</th><th>Suspect since [s]</th>"
             "<th>Time to detection [s]</th><th>Flags over time</th></tr>" + "".join(rows) + "</table>")
    return ReportSection("Trust between owners", head + table)
