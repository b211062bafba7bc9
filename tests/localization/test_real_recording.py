"""On the real TIERS recording, all-range LS beats the released two-anchor method against mocap."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BAG = Path(os.environ.get("UWBLEDGER_TIERS_BAG", ROOT.parent / "shared" / "data" / "tiers-shortbag"))


@pytest.mark.skipif(not BAG.exists(), reason="the tiers-shortbag recording is not present (set UWBLEDGER_TIERS_BAG)")
def test_all_range_ls_beats_two_anchor_acos_on_real_data():
    spec = importlib.util.spec_from_file_location("localize_tiers", ROOT / "benchmarks" / "localize_tiers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.run(BAG, window_s=1.0)
    m = res["methods"]
    assert res["ls_nodes_flagged_not_ok"] == 0
    assert m["ls"]["rmse_m"] < 0.3 and m["soft_l1"]["rmse_m"] < 0.3
    assert m["ls"]["rmse_m"] < 0.5 * m["acos_bias"]["rmse_m"]
