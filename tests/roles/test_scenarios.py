"""The swarm scenarios load, match their generator, and run end to end with ``uwbledger run``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from uwbledger.roles.swarm import SWARM_COST, SWARM_F_LOC_MIN_HZ, SWARM_F_UWB_MAX_HZ, swarm_positions, write_swarm_scenario
from uwbledger.scenario import k_from_rates, load_scenario, scenario_dir


@pytest.mark.parametrize("name, n, n_orgs", [("swarm-50", 50, 6), ("swarm-200", 200, 10), ("swarm-500", 500, 10)])
def test_swarm_scenarios_load(name, n, n_orgs):
    sc = load_scenario(name)
    assert sc.n == n and sc.node_ids == tuple(range(1, n + 1))
    assert sc.k == 8 == k_from_rates(sc.f_uwb_max_hz, sc.f_loc_min_hz)
    assert (sc.f_uwb_max_hz, sc.f_loc_min_hz) == (SWARM_F_UWB_MAX_HZ, SWARM_F_LOC_MIN_HZ)
    # the swarm scenarios allocate by the listeners' TDoA bound (the paper's cost clusters at scale)
    assert sc.solver == "auto" and sc.cost == "tdoa-crlb" == SWARM_COST and sc.always_active == (1, 2)
    assert len(sc.orgs) == n_orgs
    fixed = [nd for nd in sc.nodes if nd.fixed]
    assert [nd.id for nd in fixed] == [1, 2, 3, 4]
    assert fixed[0].position == (0.0, 0.0, 0.0) and fixed[1].position[1] == 0.0 and fixed[1].position[0] > 0
    robots = [nd for nd in sc.nodes if not nd.fixed]
    assert all(len(r.waypoints) == 4 for r in robots)
    owners = {r.owner for r in robots}
    assert owners == {o.name for o in sc.orgs}
    side = fixed[1].position[0]
    pts = np.array([r.start[:2] for r in robots] + [w for r in robots for w in r.waypoints])
    assert (pts >= 0).all() and (pts <= side).all()
    assert sc.duration_s <= 60.0  # kept short so the pipeline's run time stays reasonable


@pytest.mark.parametrize("name, n, seed, duration", [("swarm-50", 50, 50, 60.0), ("swarm-200", 200, 200, 60.0),
                                                     ("swarm-500", 500, 500, 30.0)])
def test_shipped_scenarios_match_the_generator(tmp_path, name, n, seed, duration):
    out = tmp_path / f"{name}.toml"
    write_swarm_scenario(out, n, n_orgs=6 if n == 50 else 10, seed=seed, duration_s=duration)
    shipped = tomllib.loads((scenario_dir() / f"{name}.toml").read_text())
    assert tomllib.loads(out.read_text()) == shipped


def test_swarm_positions_layout():
    p = swarm_positions(50, seed=1)
    assert p.shape == (50, 2)
    assert np.array_equal(p[0], [0.0, 0.0]) and p[1, 1] == 0.0 and p[1, 0] > 0
    assert np.array_equal(swarm_positions(50, seed=1), p)
    with pytest.raises(ValueError):
        swarm_positions(3)


def _run_available() -> bool:
    try:
        import uwbledger.app.run  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.parametrize("name", ["swarm-50", "swarm-200"])
def test_swarm_scenario_runs_end_to_end(tmp_path, name):
    assert _run_available(), "uwbledger run (uwbledger.app.run) is missing"
    out = tmp_path / "run"
    # default options: the calibration session scales with n (3 rounds of all n (n - 1) / 2 pairs)
    proc = subprocess.run([sys.executable, "-m", "uwbledger.cli", "run", name, "--ledger", "none",
                           "--duration", "2.2", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    n = int(name.split("-")[1])
    assert summary["calibration"]["pairs"] == n * (n - 1) // 2 and summary["calibration"]["rounds"] >= 3
    assert summary["rmse_active_m"] < 0.3 and summary["rmse_passive_m"] < 0.3
    assert (out / "roles.csv").exists() and (out / "positions.csv").exists()
    text = json.dumps(summary)
    assert "NaN" not in text and "Infinity" not in text
    assert math.isfinite(float(len(text)))
