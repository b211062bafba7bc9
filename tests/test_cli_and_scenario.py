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
