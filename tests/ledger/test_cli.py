"""``uwbledger ledger ...`` commands, run in-process through the real CLI dispatcher."""

from __future__ import annotations

import json
import sqlite3

from uwbledger.cli import main

REC = '{"tick":0,"t_ms":100,"source":"uwb","positions":[{"node":4,"x_mm":1,"y_mm":2,"z_mm":3,"quality_ppm":5}]}'


def test_ledger_cli_end_to_end(tmp_path, capsys):
    d = str(tmp_path / "l")
    assert main(["ledger", "init", d]) == 0
    assert "6 organisations, policy majority (4 endorsements)" in capsys.readouterr().out
    assert main(["ledger", "init", d]) == 1
    assert "already exists" in capsys.readouterr().err

    assert main(["ledger", "invoke", d, "--identity", "Org2/client", "pathtracking", "RecordPositions", REC]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out) == {"nodes": [4], "source": "uwb", "t_ms": 100, "tick": 0}
    assert "committed tx" in out.err
    assert main(["ledger", "invoke", d, "--identity", "Org1/client", "pathtracking", "RecordPositions", REC]) == 1
    assert "node 4 is owned by Org2MSP, caller is Org1MSP" in capsys.readouterr().err
    assert main(["ledger", "invoke", d, "--identity", "Org9/client", "pathtracking", "GetNodes"]) == 1
    assert "no organisation 'Org9'" in capsys.readouterr().err
    assert main(["ledger", "invoke", d, "--identity", "Org3/client", "--evaluate",
                 "pathtracking", "GetLatest", "4", "uwb"]) == 0
    assert json.loads(capsys.readouterr().out)["x_mm"] == 1

    assert main(["ledger", "show", d]) == 0
    out = capsys.readouterr().out
    assert "height 4" in out and "pathtracking:RecordPositions" in out and '"k":4' in out
    assert main(["ledger", "history", d, "pathtracking:latest/uwb/0000000004"]) == 0
    assert "block 3 tx 0" in capsys.readouterr().out
    assert main(["ledger", "history", d, "nope"]) == 1
    capsys.readouterr()

    assert main(["ledger", "verify", d]) == 0
    assert capsys.readouterr().out.startswith("OK: 4 blocks")
    db = sqlite3.connect(tmp_path / "l" / "ledger.sqlite")
    db.execute("UPDATE blocks SET data = data || x'00' WHERE number = 2")
    db.commit()
    db.close()
    assert main(["ledger", "verify", d]) == 1
    assert "FAILED at block 2" in capsys.readouterr().err


def test_ledger_cli_json(tmp_path, capsys):
    d = str(tmp_path / "l")
    assert main(["ledger", "init", d]) == 0
    assert main(["ledger", "invoke", d, "--identity", "Org2/client", "pathtracking", "RecordPositions", REC]) == 0
    capsys.readouterr()
    assert main(["ledger", "show", d, "--json"]) == 0
    show = json.loads(capsys.readouterr().out)
    assert show["height"] == 4 and len(show["organisations"]) == 6 and show["required_endorsements"] == 4
    assert show["state"]["role config"]["k"] == 4
    assert "pathtracking:RecordPositions" in show["latest_blocks"][-1]["functions"]
    assert main(["ledger", "history", d, "pathtracking:latest/uwb/0000000004", "--json"]) == 0
    (w,) = json.loads(capsys.readouterr().out)["writes"]
    assert w["block"] == 3 and w["txnum"] == 0 and len(w["tx_id"]) == 64 and json.loads(w["value"])["x_mm"] == 1
    assert main(["ledger", "verify", d, "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] is True and rep["blocks"] == 4 and rep["first_bad_block"] is None
    db = sqlite3.connect(tmp_path / "l" / "ledger.sqlite")
    db.execute("UPDATE blocks SET data = data || x'00' WHERE number = 2")
    db.commit()
    db.close()
    assert main(["ledger", "verify", d, "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] is False and rep["first_bad_block"] == 2
