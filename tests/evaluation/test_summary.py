from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from uwbledger.evaluation.summary import relative_summary
from uwbledger.report.console import relative_lines
from uwbledger.report.relative import relative_section


def test_relative_summary_scores_mobile_nodes_per_chain_and_role() -> None:
    rng = np.random.default_rng(0)
    T, ids = 20, (1, 2, 3, 4, 5)
    truth = rng.uniform(0, 4, (T, 5, 3))
    est = truth.copy()
    est[:, 4, :2] += 0.3  # node 5 off by 0.3 m, every tick
    ch = SimpleNamespace(name="improved", est=est, est_ok=np.ones((T, 5), bool),
                         used=np.tile([True, True, True, False, False], (T, 1)))
    run = SimpleNamespace(robot_mask=np.array([False, True, True, True, True]), node_ids=ids, truth=truth,
                          chains=[ch])
    rel = relative_summary(run)
    c = rel["chains"]["improved"]
    assert rel["scored_nodes"] == [2, 3, 4, 5] and set(c["per_node_m"]) == {"2", "3", "4", "5"}
    assert c["per_node_m"]["5"] > c["per_node_m"]["2"] > 0 and "rigid" in rel["measures"]
    assert set(c["per_role_m"]) == {"active", "passive"}
    assert "relative RMSE" in relative_lines(rel)[0]
    sec = relative_section(rel)
    assert "frame-free" in sec.title and "<table>" in sec.body_html
