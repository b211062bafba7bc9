"""The consortium members' commands, run as each admin would: every member on its own folder, only
public bundles and the channel folder handed around; here every host is 127.0.0.1 (two organisations,
one orderer), then a transaction through the client view."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uwbledger.cli import main as cli_main
from uwbledger.ledger.api import PATH_TRACKING
from uwbledger.ledger.fabric.backend import FabricLedgerSession, connect
from uwbledger.ledger.fabric.consortium import local_consortium
from uwbledger.ledger.fabric.install import install
from uwbledger.ledger.fabric.ports import port_open

pytestmark = pytest.mark.fabric


def test_a_bad_consortium_file_is_one_line_and_creates_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text('[[orgs]]\nname = "Org1"\nhost = "10.0.0.1"\npeer_port = 99999\n'
                   '[[orderers]]\nname = "orderer1"\nhost = "10.0.0.7"\n')
    rc = cli_main(["fabric", "org-init", str(bad), "--org", "Org1", "--dir", str(tmp_path / "org1")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "orgs[0].peer_port: must be a TCP port" in err
    assert "Traceback" not in err and not (tmp_path / "org1").exists()


def test_each_admin_builds_its_part_from_its_own_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from .conftest import test_port_base

    install()
    c = local_consortium(n_orgs=2, n_orderers=1, port_base=test_port_base(skip=4))
    toml = tmp_path / "consortium.toml"
    toml.write_text(c.to_toml())
    dirs = {"Org1": tmp_path / "org1", "Org2": tmp_path / "org2", "orderer1": tmp_path / "orderer1"}
    try:
        for org in ("Org1", "Org2"):
            assert cli_main(["fabric", "org-init", str(toml), "--org", org, "--dir", str(dirs[org])]) == 0
        assert cli_main(["fabric", "orderer-init", str(toml), "--orderer", "orderer1", "--dir",
                         str(dirs["orderer1"])]) == 0
        bundles = []
        for name, d in dirs.items():
            out = tmp_path / "exchange" / f"{name}.json"
            assert cli_main(["fabric", "export", "--dir", str(d), "--out", str(out)]) == 0
            assert b"PRIVATE KEY" not in out.read_bytes()
            bundles += ["--bundle", str(out)]
        ch = tmp_path / "exchange" / "channel"
        # a bundle missing: refused, naming it
        assert cli_main(["fabric", "channel-create", str(toml), *bundles[:2], "--out", str(ch)]) == 1
        assert "missing ['Org2', 'orderer1']" in capsys.readouterr().err
        assert cli_main(["fabric", "channel-create", str(toml), *bundles, "--out", str(ch)]) == 0
        for d in dirs.values():
            assert cli_main(["fabric", "join", "--dir", str(d), "--channel", str(ch)]) == 0
        for org in ("Org1", "Org2"):
            assert cli_main(["fabric", "approve", "--dir", str(dirs[org]), "--channel", str(ch)]) == 0
        assert cli_main(["fabric", "commit", "--dir", str(dirs["Org1"]), "--channel", str(ch)]) == 0
        view = tmp_path / "view"
        # Org2's own view: its folder and the channel folder, nothing of the other members
        assert cli_main(["fabric", "client-view", "--out", str(view), "--member", str(dirs["Org2"]),
                         "--channel", str(ch)]) == 0
        assert sorted(json.loads((view / "network.json").read_text())["orgs"]) == ["Org2"]
        with FabricLedgerSession(view) as session:  # gossip membership, hence discovery, takes a moment
            session.wait_ready(label="Org2/admin")
        gw = connect(view, "Org2/admin")
        try:  # MAJORITY of 2 is both: Org2's gateway reaches Org1's peer by discovery
            nodes = json.loads(gw.get_network().get_contract(PATH_TRACKING).evaluate_transaction("GetNodes"))
            assert nodes == {"nodes": {}}
            status = gw.get_network().get_contract(PATH_TRACKING).submit_async(
                "SetNodes", json.dumps({"nodes": {"1": "Org2MSP"}})).require_valid()
            assert status.code == "VALID"
        finally:
            gw.close()
    finally:
        for d in dirs.values():
            if d.exists():
                cli_main(["fabric", "down", "--dir", str(d)])
    ports = [c.org("Org1").peer_port, c.org("Org2").ca_port, c.orderer("orderer1").port]
    assert not any(port_open(p) for p in ports)
