"""`uwbledger bench localization` runs and prints consistent figures (no timing asserted)."""

from __future__ import annotations

import json
import math

from uwbledger.cli import main as cli_main
from uwbledger.bench.localization import _two_anchor_acos, run


def test_bench_run_small():
    res = run(n=6, seed=3)
    r = res["results"]
    expected = {"multilaterate_ls", "multilaterate_soft_l1", "released_two_anchor_acos", "solve_active_frame_k4",
                "solve_active_frame_k4_soft_l1", "tdoa_ls_inside", "tdoa_ls_prior_inside", "tdoa_grid_inside",
                "tdoa_ls_outside", "tdoa_ls_prior_outside", "tdoa_grid_outside"}
    assert set(r) == expected
    for name, s in r.items():
        assert s["n"] >= 6 and all(math.isfinite(s[k]) for k in ("median_us", "p90_us", "rmse_m")), name
    assert r["tdoa_ls_inside"]["rmse_m"] < 0.2
    assert r["multilaterate_ls"]["rmse_m"] < 0.5
    assert set(res["ratios"]) >= {"tdoa_grid_over_ls_time_inside", "released_two_anchor_over_ls_rmse"}


def test_released_baseline_has_the_acos_flaw():
    # the released code's y comes from acos: a node below the axis is reported above it
    p = _two_anchor_acos(math.hypot(1.0, 1.5), math.hypot(2.4, 1.5), 3.4)
    assert abs(p[0] - 1.0) < 1e-9 and abs(p[1] - 1.5) < 1e-9  # true position was (1.0, -1.5)


def test_cli_json(capsys):
    assert cli_main(["bench", "localization", "--n", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["config"]["n"] == 2 and "results" in out
