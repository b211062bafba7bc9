"""The radio defaults are what benchmarks/fit_radio_to_tiers.py fits on the real recording."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

from uwbledger.radio import RadioParams

ROOT = Path(__file__).resolve().parents[2]
BAG = Path(os.environ.get("UWBLEDGER_TIERS_BAG", ROOT.parent / "shared" / "data" / "tiers-shortbag"))


@pytest.mark.skipif(not BAG.exists(), reason="the tiers-shortbag recording is not present (set UWBLEDGER_TIERS_BAG)")
def test_fit_reproduces_defaults_and_node_map():
    spec = importlib.util.spec_from_file_location("fit_radio_to_tiers", ROOT / "benchmarks" / "fit_radio_to_tiers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.analyse(BAG)
    assert res["node_of_body"] == {"turtlebot1_cap": 7, "turtlebot3_cap": 3, "turtlebot4_cap": 4, "turtlebot5_cap": 5}
    # the identification is clear-cut: runner-up map costs several times more
    assert res["identification_cost_runner_up_m"] > 2 * res["identification_cost_best_m"]
    f = res["fitted"]
    p = RadioParams()
    assert f["tof_bias_m"] == pytest.approx(p.tof_bias_m, abs=5e-4)
    assert f["tof_sigma_m"] == pytest.approx(p.tof_sigma_m, abs=5e-4)
    assert f["node_bias_sigma_m"] == pytest.approx(p.node_bias_sigma_m, abs=5e-4)
    assert f["nlos_prob"] == pytest.approx(p.nlos_prob, abs=5e-4)
    assert f["nlos_bias_mean_m"] == pytest.approx(p.nlos_bias_mean_m, abs=5e-4)
    assert p.outlier_prob <= f["outlier_prob_95_upper_bound"]
    assert 0.15 < min(q["bias_m"] for q in res["pairs"]) and max(q["bias_m"] for q in res["pairs"]) < 0.5
