"""A moving team end to end: ``run --bag-out`` of team-4-moving (a real ROS 2 bag, rosbags) replayed
with the shipped example mapping: no static node, named frame nodes, ids with gaps."""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import pytest

from uwbledger import cli
from uwbledger.io.mapping import parse_mapping

ROOT = Path(__file__).resolve().parents[2]
MAPPING = ROOT / "examples" / "team-4-moving.toml"


@pytest.fixture(scope="module")
def team_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("team-run") / "run"
    rc = cli.main(["run", str(ROOT / "scenarios" / "team-4-moving.toml"), "--ledger", "none", "--duration", "40",
                   "--quiet", "--bag-out", "--out", str(out)])
    assert rc == 0
    assert (out / "rosbag2" / "metadata.yaml").is_file()
    return out


def test_run_bag_replays_with_the_example_mapping(team_bag: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "replay"
    rc = cli.main(["replay", str(team_bag / "rosbag2"), "--mapping", str(MAPPING), "--out", str(out),
                   "--ledger", "embedded"])
    printed = capsys.readouterr().out
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["primary_variant"] == "team" and list(s["variants"]) == ["team", "improved"]
    assert s["frame"] == {**s["frame"], "origin": 5, "axis": 6, "moving": True, "rule": "named"}
    assert "node 5 at the origin, node 6 on +x" in printed and "classical MDS" in printed
    rel = s["relative"]
    team = rel["chains"]["team"]["per_node_m"]
    assert set(team) == {"2", "5", "6", "9"}
    # the team chain's shape error on the replayed bag is that of the run (decimetres), far below the
    # laboratory chain's, whose frame is the two smallest active ids with a fixed-width prior
    assert max(team.values()) < 0.5, team
    assert rel["chains"]["team"]["overall_m"] < rel["chains"]["improved"]["overall_m"]
    base = rel["baseline_mds"]
    assert set(base["per_node_m"]) == {"2", "5", "6", "9"} and "every pair" in base["measures"]
    cal = s["replay"]["uwb_calibration"]
    assert cal["model"] in ("node", "common") and "se_m" in cal
    assert s["replay"]["static_nodes_located_once"] == [] and (out / "ledger").is_dir()
    run = json.loads((team_bag / "summary.json").read_text())
    assert s["ticks"] >= run["ticks"] - 5  # the whole recording is replayed


def _example() -> dict:
    return tomllib.loads(MAPPING.read_text())


def test_a_node_declared_fixed_that_moves_is_one_line(team_bag: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    text = MAPPING.read_text().replace('body = "n_9"\nfixed = false', 'body = "n_9"\nfixed = true')
    assert text != MAPPING.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = tmp_path / "o"
    rc = cli.main(["replay", str(team_bag / "rosbag2"), "--mapping", str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "node(s) declared fixed move" in err and "9" in err and "Traceback" not in err
    assert not out.exists()  # nothing written


def test_moving_frame_and_a_node_without_mocap_is_one_line(team_bag: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    data = _example()
    nodes = data["nodes"]
    extra = "\n[[nodes]]\nid = 11\nowner = \"OrgA\"\nfixed = true\n"
    bad = tmp_path / "bad.toml"
    bad.write_text(MAPPING.read_text() + extra)
    assert len(nodes) == 4
    rc = cli.main(["replay", str(team_bag / "rosbag2"), "--mapping", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "11" in err


def test_the_example_mapping_parses_with_its_frame() -> None:
    mp = parse_mapping(copy.deepcopy(_example()))
    assert mp.frame_nodes == (5, 6) and mp.always_active == (5, 6) and mp.node_ids == (2, 5, 6, 9)
    assert not any(n.fixed for n in mp.nodes)


def test_identified_node_offsets_reach_the_improved_and_team_chains() -> None:
    from uwbledger.session.replay import replay_estimators

    mp = parse_mapping(copy.deepcopy(_example()))
    offs = {2: 0.12, 5: 0.22, 6: 0.2, 9: 0.18}
    team, improved, paper = replay_estimators(mp, ("team", "improved", "paper"), None, offs, passive_validity=True)
    assert team.team and team.node_offsets_m == offs and improved.node_offsets_m == offs
    assert paper.node_offsets_m is None and not paper.passive_validity and improved.passive_validity
    assert "per-node range offsets 2: 0.120" in improved.description
