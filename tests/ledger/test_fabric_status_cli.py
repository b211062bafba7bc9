"""``uwbledger fabric status --json`` prints JSON also when there is no network (no Fabric binaries needed)."""

from __future__ import annotations

import json

from uwbledger.cli import main


def test_status_json_without_a_network(tmp_path, capsys):
    assert main(["fabric", "status", "--json", "--dir", str(tmp_path / "none")]) == 1
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["network"] is False and "no network was brought up" in doc["error"] and out.err == ""
    assert not (tmp_path / "none").exists()
