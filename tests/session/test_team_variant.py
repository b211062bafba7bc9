"""``run --variants team``: the moving-team localizer as a chain of the session loop."""

from __future__ import annotations

from pathlib import Path

from uwbledger.scenario import load_scenario
from uwbledger.session.simulated import run_experiment


def test_team_chain_on_team_4_moving(tmp_path: Path) -> None:
    out = run_experiment(load_scenario("team-4-moving"), tmp_path / "o", ledger="none", duration_s=30.0,
                         variants=("team", "improved"))
    rel = out.summary["relative"]["chains"]
    assert set(rel) == {"team", "improved"}
    team = rel["team"]["per_node_m"]
    assert set(team) == {"2", "5", "6", "9"}
    # frame-free: the team chain's shape error stays well below a metre in the first 30 s; the
    # laboratory chain (frame = two smallest active ids, fixed-width prior) is not better
    assert max(team.values()) < 0.5, team
    assert rel["team"]["overall_m"] <= rel["improved"]["overall_m"]
