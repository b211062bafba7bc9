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


def test_team_without_fixed_node_runs_the_team_chain_by_default(tmp_path: Path) -> None:
    from uwbledger.session.simulated import default_variants

    sc = load_scenario("team-4-moving")
    assert default_variants(sc) == ("team", "improved")
    assert default_variants(load_scenario("paper")) == ("improved", "paper")  # the laboratory keeps its chains
    out = run_experiment(sc, tmp_path / "o", ledger="none", duration_s=10.0)
    s = out.summary
    assert s["primary_variant"] == "team" and list(s["variants"]) == ["team", "improved"]
    assert s["frame"]["origin"] == 5 and s["frame"]["axis"] == 6 and s["frame"]["moving"] is True
    assert "moves with them" in s["frame"]["statement"]
    base = s["relative"]["baseline_mds"]
    assert set(base["per_node_m"]) == {"2", "5", "6", "9"} and base["snapshots_solved"] > 0
    assert all(0 < v < 2 for v in base["per_node_m"].values())
    cal = s["uwb_calibration"]
    assert cal["used_by_chains"].startswith("static all-pairs session") and "identified" in cal
    assert set(cal["true_node_offsets_m"]) == {"2", "5", "6", "9"}
    html = (tmp_path / "o" / "report.html").read_text()
    assert "classical MDS" in html


def test_the_summary_counts_the_passages_the_team_chain_decided(tmp_path: Path) -> None:
    out = run_experiment(load_scenario("team-4-moving"), tmp_path / "o", ledger="none", duration_s=105.0)
    st = out.summary["solver_stats"]
    assert st["team"]["passages_decided"] >= 1  # seed 1: the first passage is decided at ~99 s
    assert 0 <= st["team"]["passages_mirrored"] <= st["team"]["passages_decided"]
    assert st["improved"]["passages_decided"] == 0  # the laboratory chain has no such step
