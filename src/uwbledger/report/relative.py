"""The report's section of relative (frame-free) errors: one row per chain and node, then per role.

``rel`` is summary.json's ``relative`` (:func:`uwbledger.evaluation.summary.relative_summary`); metres.
"""

from __future__ import annotations

import html
from typing import Any

from uwbledger.report.html import ReportSection


def relative_section(rel: dict[str, Any]) -> ReportSection:
    """The report section: one row per chain and node."""
    rows = []
    for name, c in rel.get("chains", {}).items():
        for k, v in c["per_node_m"].items():
            rows.append(f"<tr><td>{html.escape(name)}</td><td>{html.escape(k)}</td>"
                        f"<td>{'' if v is None else f'{v:.3f}'}</td></tr>")
        for k, v in c["per_role_m"].items():
            rows.append(f"<tr><td>{html.escape(name)}</td><td>{html.escape(k)}</td>"
                        f"<td>{'' if v is None else f'{v:.3f}'}</td></tr>")
    base = rel.get("baseline_mds") or {}
    for k, v in base.get("per_node_m", {}).items():
        rows.append(f"<tr><td>baseline: classical MDS</td><td>{html.escape(k)}</td>"
                    f"<td>{'' if v is None else f'{v:.3f}'}</td></tr>")
    note = (f"<p>Baseline (classical MDS): {html.escape(base['measures'])}. Ranges: "
            f"{html.escape(base.get('ranges', ''))}; bias subtracted: {html.escape(base.get('bias', ''))}.</p>"
            if base else "")
    body = (f"<p>{html.escape(rel.get('measures', ''))}. Mobile nodes only.</p>" + note
            + "<table><tr><th>chain</th><th>node / role</th><th>relative RMSE (m)</th></tr>" + "".join(rows)
            + "</table>")
    return ReportSection("Relative (frame-free) errors", body)
