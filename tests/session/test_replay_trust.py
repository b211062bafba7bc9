"""``uwbledger replay --trust``: the consistency check between owners on the real TIERS recording."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from uwbledger import cli
from uwbledger.ledger import open_ledger
from uwbledger.ledger.api import TRUST
from uwbledger.session.replay import replay
from uwbledger.io.mapping import load_mapping

from tests.session.test_replay import BAG, MAPPING, _need_bag

#: who owns which node in the six-organisation copy of the shipped mapping (frame nodes one owner,
#: each robot its own, the two other fixed nodes a sixth)
OWNER = {1: 1, 2: 1, 3: 2, 4: 3, 5: 4, 7: 5, 6: 6, 8: 6}


def _six_orgs(tmp: Path) -> Path:
    text = MAPPING.read_text().replace('[[orgs]]\nname = "TIERS"\n',
                                       "".join(f'[[orgs]]\nname = "Org{i}"\n' for i in range(1, 7)))
    text = re.sub(r"\[\[nodes\]\]\nid = (\d+)\n",
                  lambda m: f'[[nodes]]\nid = {m.group(1)}\nowner = "Org{OWNER[int(m.group(1))]}"\n', text)
    out = tmp / "six-orgs.toml"
    out.write_text(text)
    return out


def test_honest_recording_of_six_owners_is_tested_and_nobody_flagged(tmp_path: Path, capsys) -> None:
    """Every tick's evidence is assessed on the ledger (ranges and listeners' TDoA); the honest
    recording gives no flag and no suspect."""
    _need_bag()
    mapping = _six_orgs(tmp_path)
    assert cli.main(["replay", str(BAG), "--mapping", str(mapping), "--out", str(tmp_path / "r"), "--trust"]) == 0
    assert "trust: defence on" in capsys.readouterr().out
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    t = s["trust"]
    assert t["defence"] is True and t["adversaries"] == {}
    assert t["suspect_since_s"] == {} and t["flagged_ticks"] == {} and t["honest_flagged"] == []
    assert min(t["witness_organisations"].values()) >= 2
    session = open_ledger("embedded", tmp_path / "r" / "ledger", None)
    try:
        org = session.gateway("Org2/client").get_network().get_contract(TRUST)
        rec = json.loads(org.evaluate_transaction("GetRanges", str(s["ticks"] // 2)))["records"]
        assert {r["msp"] for r in rec} >= {"Org1MSP", "Org2MSP"}
        assert any(r.get("tdoa") for r in rec)  # the passive listeners' evidence went on the ledger too
        assert json.loads(org.evaluate_transaction("GetSuspects"))["suspects"] == {}
    finally:
        session.close()


def test_one_owner_cannot_be_tested_and_says_so(tmp_path: Path, capsys) -> None:
    _need_bag()
    assert cli.main(["replay", str(BAG), "--mapping", str(MAPPING), "--out", str(tmp_path / "r"), "--trust"]) == 0
    out = capsys.readouterr().out
    assert "no node has two other organisations to test it" in out
    t = json.loads((tmp_path / "r" / "summary.json").read_text())["trust"]
    assert set(t["witness_organisations"].values()) == {0}


def test_trust_without_a_ledger_is_one_line_and_writes_nothing(tmp_path: Path, capsys) -> None:
    _need_bag()
    out = tmp_path / "r"
    rc = cli.main(["replay", str(BAG), "--mapping", str(MAPPING), "--out", str(out), "--trust", "--ledger", "none"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "needs a ledger" in err and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(ValueError, match="needs a ledger"):
        replay(BAG, load_mapping(MAPPING), out, ledger="none", trust=True)
