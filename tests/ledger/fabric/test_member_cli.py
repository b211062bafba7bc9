"""The consortium members' commands, run as each admin would: every member on its own folder, only
public bundles, the channel folder and the update file handed around; here every host is 127.0.0.1
(two organisations, one orderer), then a transaction through the client view; then a third
organisation, named ``Acme`` (a name of its own, not ``Org<N>``), joins by a configuration update that
both admins (the majority of two) sign."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Iterator

import pytest

from uwbledger.cli import main as cli_main
from uwbledger.ledger.api import PATH_TRACKING
from uwbledger.ledger.client import encode_positions
from uwbledger.ledger.fabric.backend import FabricLedgerSession, connect
from uwbledger.ledger.fabric.consortium import Consortium, load_consortium, local_consortium
from uwbledger.ledger.fabric.install import install
from uwbledger.ledger.fabric.ports import port_open
from uwbledger.ledger.fabric.processes import read_specs, running_pid

pytestmark = pytest.mark.fabric


def test_a_bad_consortium_file_is_one_line_and_creates_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text('[[orgs]]\nname = "Org1"\nhost = "10.0.0.1"\npeer_port = 99999\n'
                   '[[orderers]]\nname = "orderer1"\nhost = "10.0.0.7"\n')
    rc = cli_main(["fabric", "org-init", str(bad), "--org", "Org1", "--dir", str(tmp_path / "org1")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "orgs[0].peer_port: must be a TCP port" in err
    assert "Traceback" not in err and not (tmp_path / "org1").exists()


class Bed:
    """The two-organisation consortium of this module: its description, folders, channel folder."""

    def __init__(self, d: Path, c: Consortium) -> None:
        self.d, self.c, self.toml = d, c, d / "consortium.toml"
        self.dirs = {"Org1": d / "org1", "Org2": d / "org2", "orderer1": d / "orderer1"}
        self.channel = d / "exchange" / "channel"


@pytest.fixture(scope="module")
def bed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bed]:
    from .conftest import test_port_base

    install()
    b = Bed(tmp_path_factory.mktemp("members"), local_consortium(n_orgs=2, n_orderers=1,
                                                                 port_base=test_port_base(skip=4)))
    b.toml.write_text(b.c.to_toml())
    try:
        yield b
    finally:
        for d in sorted(b.d.iterdir()):
            if (d / "member.json").is_file():
                cli_main(["fabric", "down", "--dir", str(d)])
    left = [f"{f.parent.name}/{n}" for f in b.d.glob("*/processes.json") for n, spec in read_specs(f.parent).items()
            if running_pid(f.parent, n, spec) is not None]
    assert not left, f"still running: {left}"
    ports = [b.c.org("Org1").peer_port, b.c.org("Org2").ca_port, b.c.orderer("orderer1").port]
    deadline = time.monotonic() + 10.0  # a stopped process's listener may take a moment to close
    while any(port_open(p) for p in ports) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(port_open(p) for p in ports), [p for p in ports if port_open(p)]


def test_each_admin_builds_its_part_from_its_own_folder(bed: Bed, capsys: pytest.CaptureFixture) -> None:
    toml, dirs, ch = bed.toml, bed.dirs, bed.channel
    for org in ("Org1", "Org2"):
        assert cli_main(["fabric", "org-init", str(toml), "--org", org, "--dir", str(dirs[org])]) == 0
    assert cli_main(["fabric", "orderer-init", str(toml), "--orderer", "orderer1", "--dir",
                     str(dirs["orderer1"])]) == 0
    bundles = []
    for name, d in dirs.items():
        out = bed.d / "exchange" / f"{name}.json"
        assert cli_main(["fabric", "export", "--dir", str(d), "--out", str(out)]) == 0
        assert b"PRIVATE KEY" not in out.read_bytes()
        bundles += ["--bundle", str(out)]
    # a bundle missing: refused, naming it
    assert cli_main(["fabric", "channel-create", str(toml), *bundles[:2], "--out", str(ch)]) == 2
    assert "missing ['Org2', 'orderer1']" in capsys.readouterr().err
    assert cli_main(["fabric", "channel-create", str(toml), *bundles, "--out", str(ch)]) == 0
    for d in dirs.values():
        assert cli_main(["fabric", "join", "--dir", str(d), "--channel", str(ch)]) == 0
    for org in ("Org1", "Org2"):
        assert cli_main(["fabric", "approve", "--dir", str(dirs[org]), "--channel", str(ch)]) == 0
    assert cli_main(["fabric", "commit", "--dir", str(dirs["Org1"]), "--channel", str(ch)]) == 0
    view = bed.d / "view"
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


def _with_acme(bed: Bed) -> Path:
    """The consortium file with the new organisation's entry (its own ports on this host)."""
    c3 = local_consortium(n_orgs=5, n_orderers=1, port_base=bed.c.org("Org1").peer_port - 151).org("Org5")
    entry = (f'\n[[orgs]]\nname = "Acme"\nhost = "{c3.host}"\npeer_port = {c3.peer_port}\n'
             f"peer_operations_port = {c3.peer_operations_port}\nca_port = {c3.ca_port}\n"
             f"ca_operations_port = {c3.ca_operations_port}\nchaincode_port = {c3.chaincode_port}\n")
    path = bed.d / "consortium3.toml"
    path.write_text(bed.toml.read_text() + entry)
    assert [o.name for o in load_consortium(path).orgs] == ["Org1", "Org2", "Acme"]
    return path


def _run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    rc = cli_main(["fabric", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_a_third_organisation_joins_by_an_update_both_admins_sign(bed: Bed, capsys: pytest.CaptureFixture) -> None:
    """Acme's admin makes its folder and bundle; Org1's admin builds the update from the bundle;
    signed by Org1 alone it is refused (1 of 2 is no majority); Org2 signs it in its own folder,
    Org1 submits; Acme joins its peer and approves; a transaction endorsed by Acme's and Org2's peers is
    valid, by Acme's alone it is not."""
    dirs, ch, ex = bed.dirs, bed.channel, bed.d / "exchange"
    acme = bed.d / "acme"
    assert _run(capsys, "org-init", str(_with_acme(bed)), "--org", "Acme", "--dir", str(acme))[0] == 0
    assert _run(capsys, "export", "--dir", str(acme), "--out", str(ex / "Acme.json"))[0] == 0
    # hostile input on the running channel: an existing member's bundle, an orderer's folder, junk to sign
    before = sorted(p.name for p in ex.iterdir())
    for argv, message in (
            (["add-org-update", "--dir", str(dirs["Org1"]), "--channel", str(ch), "--bundle", str(ex / "Org2.json"),
              "--out", str(ex / "x.pb")], "Org2 (Org2MSP) is already a member of uwbchannel"),
            (["add-org-update", "--dir", str(dirs["orderer1"]), "--channel", str(ch), "--bundle",
              str(ex / "Acme.json"), "--out", str(ex / "x.pb")], "orderer1 is an orderer node"),
            (["sign-update", "--dir", str(dirs["Org2"]), "--update", str(ex / "Acme.json")],
             "not a channel configuration update envelope")):
        rc, _out, err = _run(capsys, *argv)
        assert rc == 2 and err.count("\n") == 1 and message in err, err
    assert sorted(p.name for p in ex.iterdir()) == before

    update = ex / "add-acme.pb"
    rc, out, err = _run(capsys, "add-org-update", "--dir", str(dirs["Org1"]), "--channel", str(ch),
                        "--bundle", str(ex / "Acme.json"), "--out", str(update))
    assert rc == 0 and "adds AcmeMSP to uwbchannel; signed by nobody yet" in out, err
    alone = ex / "add-acme-org1-alone.pb"
    shutil.copyfile(update, alone)
    rc, _out, err = _run(capsys, "submit-update", "--dir", str(dirs["Org1"]), "--channel", str(ch), "--update",
                         str(alone))
    assert rc == 1 and "1 sub-policies were satisfied, but this policy requires 2" in err, err
    rc, out, err = _run(capsys, "sign-update", "--dir", str(dirs["Org2"]), "--update", str(update))
    assert rc == 0 and "signed by Org2MSP" in out, err
    rc, out, err = _run(capsys, "submit-update", "--dir", str(dirs["Org1"]), "--channel", str(ch), "--update",
                        str(update))
    assert rc == 0 and "signed by Org2MSP, Org1MSP" in out, err
    assert _run(capsys, "join", "--dir", str(acme), "--channel", str(ch))[0] == 0  # returns once caught up
    # the same update again: the channel's configuration moved on, refused
    assert _run(capsys, "submit-update", "--dir", str(dirs["Org1"]), "--channel", str(ch), "--update",
                str(update))[0] == 1
    assert _run(capsys, "approve", "--dir", str(acme), "--channel", str(ch))[0] == 0

    view = bed.d / "view3"  # Org2's and Acme's robots (Org2 owns node 1)
    assert _run(capsys, "client-view", "--out", str(view), "--member", str(dirs["Org2"]), "--member", str(acme),
                "--channel", str(ch))[0] == 0
    with FabricLedgerSession(view) as session:
        session.wait_ready(label="Acme/admin")
        assert session.organisations == ["Org2", "Acme"]
        assert session.height("Acme") >= 3  # genesis, the update adding Acme, Acme's approvals
    gw = connect(view, "Org2/client")
    try:  # MAJORITY of 3 is 2: Acme's peer counts toward it, alone it is not enough
        contract = gw.get_network().get_contract(PATH_TRACKING)
        codes = {}
        for k, endorsers in enumerate((["AcmeMSP", "Org2MSP"], ["AcmeMSP"])):
            body = encode_positions(0, 1.0 + k, "uwb", {1: (1.0, 1.0, 0.0, 0.9)})
            tx = contract.new_proposal("RecordPositions", body, endorsing_organizations=endorsers).endorse_with_retry()
            codes[len(endorsers)] = tx.submit().get_status().code
        assert codes == {2: "VALID", 1: "ENDORSEMENT_POLICY_FAILURE"}, codes
    finally:
        gw.close()
