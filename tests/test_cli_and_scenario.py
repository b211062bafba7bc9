import pytest

from uwbledger import cli
from uwbledger.scenario import ScenarioError, k_from_rates, load_scenario, parse_scenario


def test_paper_scenario_loads():
    sc = load_scenario("paper")
    assert sc.n == 8
    assert sc.node_ids == tuple(range(1, 9))
    assert sc.k == 4 == k_from_rates(sc.f_uwb_max_hz, sc.f_loc_min_hz)
    assert sc.always_active == (1, 2)
    fixed = [nd for nd in sc.nodes if nd.fixed]
    assert [nd.id for nd in fixed] == [1, 2]
    assert fixed[0].position == (0.0, 0.0, 0.0)
    assert fixed[1].position[1] == 0.0 and fixed[1].position[0] > 0
    assert len(sc.orgs) == 6


def test_bad_scenario_names_the_field():
    with pytest.raises(ScenarioError, match="owner"):
        parse_scenario({"orgs": [{"name": "A"}], "nodes": [{"id": 1, "owner": "B", "fixed": True, "position": [0, 0, 0]}]})
    with pytest.raises(ScenarioError, match="finite"):
        parse_scenario({"orgs": [{"name": "A"}], "nodes": [{"id": 1, "owner": "A", "fixed": True, "position": [0, float("nan"), 0]}]})


def test_cli_lists_commands():
    parser = cli.build_parser()
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--help"])
    assert exc.value.code == 0


def test_run_rejects_bad_input_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["run", "no-such-scenario", "--out", str(out), "--quiet"]) == 2
    assert "no-such-scenario" in capsys.readouterr().err
    assert cli.main(["run", "--duration", "-5", "--out", str(out), "--quiet"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert cli.main(["run", "--duration", "2", "--variants", "magic", "--out", str(out), "--quiet"]) == 2
    assert "magic" in capsys.readouterr().err
    assert cli.main(["run", "--duration", "2", "--hysteresis", "1.5", "--out", str(out), "--quiet"]) == 2
    assert "hysteresis" in capsys.readouterr().err
    assert cli.main(["run", "--duration", "2", "--motion-prior", "-1", "--out", str(out), "--quiet"]) == 2
    assert "--motion-prior must be in [0, 100] metres, got -1" in capsys.readouterr().err
    assert not out.exists()


def test_paper_waypoints_switch_between_inner_and_outer():
    """Every robot's waypoints include one inside and one outside the team's convex envelope."""
    import numpy as np
    from scipy.spatial import ConvexHull

    sc = load_scenario("paper")
    robots = [nd for nd in sc.nodes if not nd.fixed]
    rounds = max(len(nd.waypoints) for nd in robots)
    on_hull = {nd.id: [] for nd in robots}
    for w in range(rounds):
        pts = np.array([nd.position[:2] for nd in sc.nodes if nd.fixed] +
                       [nd.waypoints[w % len(nd.waypoints)] for nd in robots])
        hull = set(ConvexHull(pts).vertices)
        for a, nd in enumerate(robots, start=2):
            on_hull[nd.id].append(a in hull)
    for nid, flags in on_hull.items():
        assert any(flags) and not all(flags), (nid, flags)
    area = ConvexHull(np.array([w for nd in robots for w in nd.waypoints] + [[0, 0], [3.4, 0]])).volume
    assert 12 < area < 30  # "about 20 m^2"


def test_command_help_shows_the_commands_own_options(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--duration" in out and "--ledger" in out


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["no-such-command"])
    assert exc.value.code == 2
