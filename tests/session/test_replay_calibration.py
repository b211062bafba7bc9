"""Replay's range bias: from the UWB ranges alone by default, mocap only when asked (in-sample)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from uwbledger.io.bags import read_bag
from uwbledger.io.mapping import load_mapping, parse_mapping
from uwbledger.session.replay import replay

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / ".." / "shared" / "data" / "tiers-shortbag"
MAPPING = ROOT / "examples" / "tiers-shortbag.toml"


def test_default_is_uwb_only() -> None:
    base = {"orgs": [{"name": "A"}], "roles": {"k": 3},
            "nodes": [{"id": 1, "fixed": True}, {"id": 2, "fixed": True}, {"id": 3, "body": "b"}]}
    mp = parse_mapping(base)
    assert mp.range_bias_from_uwb and not mp.range_bias_from_mocap
    assert parse_mapping({**base, "estimation": {"range_bias_m": "mocap"}}).range_bias_from_mocap


def test_shortbag_uwb_only_calibration_is_reported_and_mocap_is_in_sample(tmp_path: Path) -> None:
    if not (BAG / "metadata.yaml").is_file():
        pytest.fail(f"the real recording is missing: expected it at {BAG}")
    mp = load_mapping(MAPPING)
    rec = read_bag(BAG, mp.topics)
    out = replay(BAG, mp, tmp_path / "uwb", recording=rec, variants=("improved",))
    info = out.summary["replay"]
    cal = info["uwb_calibration"]
    assert mp.range_bias_from_uwb and cal["model"] in ("node", "common") and cal["reason"]
    assert info["range_bias_note"].startswith("UWB-only calibration (no mocap)")
    # this recording (17 s, four robots moving) does not identify the bias: the prior is used, and the
    # common fit found is within two standard errors of the in-sample mocap figure
    inn = replay(BAG, replace(mp, range_bias_from_uwb=False, range_bias_from_mocap=True), tmp_path / "mocap",
                 recording=rec, variants=("improved",))
    mocap_bias = inn.summary["replay"]["range_bias_m"]
    assert "in-sample" in inn.summary["replay"]["range_bias_note"]
    if cal["model"] == "common":
        assert abs(cal["offsets_m"]["all"] - mocap_bias) <= 2 * cal["se_m"]["all"]
    assert cal["used"] in ("node", "common", "prior")
    assert out.summary["relative"]["chains"]["improved"]["per_node_m"]
