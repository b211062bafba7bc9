"""The trust defence in the simulated session: a lying owner is caught, honest ones are not, --no-trust is off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uwbledger.ledger import open_client
from uwbledger.scenario import load_scenario
from uwbledger.session.simulated import run_experiment

#: the liar (node 6) lies from 30 s; 50 s leaves 20 s to catch it (13 s measured, docs/trust.md)
DURATION_S = 50.0


@pytest.fixture(scope="module")
def offset_runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    sc = load_scenario("byzantine-offset")
    out = {}
    for trust in (None, False):  # default (on for an [adversary] scenario) and --no-trust, same seed
        d = tmp_path_factory.mktemp(f"trust-{trust}")
        out[trust] = run_experiment(sc, d / "run", duration_s=DURATION_S, variants=("improved",), trust=trust,
                                    calibration_s=0)
    return out


def test_offset_liar_is_suspect_and_never_active_after(offset_runs: dict) -> None:
    o = offset_runs[None]
    t = o.summary["trust"]
    assert t["defence"] is True
    assert t["adversaries"] == {"6": 30.0}
    assert set(t["suspect_since_s"]) == {"6"}  # the liar, and only it
    since = t["suspect_since_s"]["6"]
    assert 30.0 < since <= DURATION_S
    assert t["time_to_suspect_s"]["6"] == pytest.approx(since - 30.0)
    assert t["honest_flagged"] == [] and t["honest_suspect"] == []
    assert 0 < t["honest_relative_rmse_m"] < 0.5
    # the roles the team used: node 6 never active in a tick measured after it became suspect
    chain = o.run.chains[0]
    after = o.run.t > since + 1e-9
    col = o.run.node_ids.index(6)
    assert after.any() and not chain.used[after][:, col].any()
    # the report says so
    html = (o.out_dir / "report.html").read_text()
    assert "Trust between owners" in html and "liar, detected" in html


def test_the_ledger_holds_the_evidence_and_the_suspect(offset_runs: dict) -> None:
    o = offset_runs[None]
    sc = load_scenario("byzantine-offset")
    client = open_client("embedded", o.out_dir / "ledger", sc)
    try:
        assert client.get_suspects() == (6,)
        assert client.trust_query("GetRanges", "10")  # ranges recorded with the positions
        cfg = client.role_config()
        assert cfg.get("trust") is True
    finally:
        client.close()


def test_no_trust_gives_defence_off_and_no_suspects(offset_runs: dict) -> None:
    o = offset_runs[False]
    t = o.summary["trust"]
    assert t["defence"] is False
    assert t["adversaries"] == {"6": 30.0}  # the liar is simulated either way
    assert t["suspect_since_s"] == {} and t["flagged_ticks"] == {} and t["time_to_suspect_s"] == {"6": None}
    sc = load_scenario("byzantine-offset")
    client = open_client("embedded", o.out_dir / "ledger", sc)
    try:
        cfg = client.role_config()
        assert "trust" not in cfg
        assert client.get_suspects() == ()
    finally:
        client.close()
    # same seed, same world: identical until the lie starts, then the liar's records move the listeners
    on, off = offset_runs[None].run.chains[0], o.run.chains[0]
    before = o.run.t <= 30.0
    assert np.array_equal(on.est[before], off.est[before])
    assert not np.array_equal(on.est, off.est)


def test_honest_run_with_defence_has_no_suspects(tmp_path: Path) -> None:
    """Seed 4 draws node 1 an antenna delay 0.14 m short (2.6 sigma): under one constant bias it
    contradicted every peer and was suspect at 2 s; the check subtracts the calibration's offsets."""
    sc = load_scenario("paper")
    o = run_experiment(sc, tmp_path / "run", duration_s=20.0, variants=("improved",), trust=True, seed=4)
    t = o.summary["trust"]
    assert t["defence"] is True and t["adversaries"] == {}
    assert t["suspect_since_s"] == {} and t["flagged_ticks"] == {} and t["honest_flagged"] == []
    client = open_client("embedded", o.out_dir / "ledger", sc)
    try:
        offsets = client.trust_query("GetConfig")["offsets_mm"]
    finally:
        client.close()
    assert offsets == {k: round(1000 * v) for k, v in o.summary["calibration"]["offsets_m"].items()}


def test_honest_default_run_has_no_trust_section(tmp_path: Path) -> None:
    o = run_experiment(load_scenario("paper"), tmp_path / "run", duration_s=2.0, variants=("improved",),
                       ledger="none")
    assert "trust" not in o.summary


def test_defence_without_a_ledger_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs a ledger"):
        run_experiment(load_scenario("byzantine-offset"), tmp_path / "run", duration_s=2.0, ledger="none",
                       trust=True)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("name", ["byzantine-ranges", "byzantine-replay"])
def test_served_long_ranges_and_replay_are_suspect_within_two_seconds(tmp_path: Path, name: str) -> None:
    """The liar serving long ranges is contradicted by the honest ends' records; the replayed position by
    every peer's range (two organisations beyond 3x the tolerance: suspect on the first flag). Only it."""
    o = run_experiment(load_scenario(name), tmp_path / "run", duration_s=34.0, variants=("improved",), seed=1)
    t = o.summary["trust"]
    assert t["defence"] is True and set(t["suspect_since_s"]) == {"6"}
    assert 0 <= t["time_to_suspect_s"]["6"] <= 2.0
    assert t["honest_flagged"] == [] and t["honest_suspect"] == []
