"""A six-organisation consortium on six hosts plus three etcdraft orderers on three more, each member
brought up from its own folder by its own steps, every process inside its host's network namespace.

Real Fabric binaries, real namespaces and bridge created and removed by the test (root). The tests
share one consortium and run in order: ``uwbledger run --ledger fabric`` needs it fresh.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Iterator

import pytest

from uwbledger.ledger.api import PATH_TRACKING, ROLE_ALLOCATION
from uwbledger.ledger.client import encode_positions
from uwbledger.ledger.fabric import multihost, processes, raft
from uwbledger.ledger.fabric.install import installed
from uwbledger.ledger.fabric.status import channel_height
from uwbledger.ledger.fabric.backend import connect
from uwbledger.ledger.fabric.install import install
from uwbledger.ledger.fabric.member import open_channel, open_member, osnadmin, read_bundle

pytestmark = [pytest.mark.fabric, pytest.mark.slow]


def _netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


@pytest.fixture(scope="module")
def consortium(tmp_path_factory: pytest.TempPathFactory) -> Iterator[multihost.ConsortiumNet]:
    install()
    prefix = f"uwm{os.getpid() % 10000}"
    net, c = multihost.hostnet_consortium(6, 3, prefix=prefix)
    d = tmp_path_factory.mktemp("consortium") / "c"
    with net:
        try:
            cn = multihost.up_consortium(d, c, net=net)
            print(f"multi-host consortium up in {cn.seconds:.1f} s")
            yield cn
        finally:
            multihost.down_consortium(d)
    left = {n for n in _netns_names() if n.startswith(prefix + "-")}  # other sessions may hold namespaces of their own
    assert not left, f"the test's namespaces were not all removed: {left}"


def test_every_member_runs_inside_its_own_host(consortium: multihost.ConsortiumNet) -> None:
    for name, folder in consortium.members.items():
        ns = consortium.netns[name]
        ns_inode = os.stat(f"/run/netns/{ns}").st_ino
        specs = processes.read_specs(folder)
        assert specs, name
        for proc, spec in specs.items():
            pid = processes.running_pid(folder, proc, spec)
            assert pid is not None, f"{name}/{proc} is not running"
            assert os.stat(f"/proc/{pid}/ns/net").st_ino == ns_inode, f"{name}/{proc} is not in {ns}"
            host = (consortium.consortium.org(name).host if name.startswith("Org")
                    else consortium.consortium.orderer(name).host)
            assert spec.address == host and not host.startswith("127.")
            assert not processes.port_open(spec.ports[0], "127.0.0.1"), f"{name}/{proc} listens on this loopback"
    leader = raft.raft_leader(consortium.raft_nodes())
    assert leader in {n.name for n in consortium.consortium.orderers}
    for node in consortium.raft_nodes():
        st = osnadmin(open_member(consortium.members[node.name]), installed(), "list", "--channelID", "uwbchannel")
        assert (st["status"], st["consensusRelation"]) == ("active", "consenter"), (node.name, st)


def test_members_ping_their_deliver_streams_and_accept_the_pings(consortium: multihost.ConsortiumNet) -> None:
    """A consortium's peers keep their deliver stream from the orderers alive (a partition is noticed
    and redialled within seconds); its orderers accept those pings."""
    import yaml

    from uwbledger.ledger.fabric.config import KEEPALIVE, KEEPALIVE_MIN

    for name, folder in consortium.members.items():
        if name.startswith("Org"):
            p = yaml.safe_load((folder / "home" / "core.yaml").read_text())["peer"]
            assert p["keepalive"]["deliveryClient"] == {"interval": KEEPALIVE, "timeout": KEEPALIVE}, name
            assert p["keepalive"]["minInterval"] == KEEPALIVE_MIN and p["deliveryclient"]["reConnectBackoffThreshold"] == KEEPALIVE
        else:
            o = yaml.safe_load((folder / "home" / "orderer.yaml").read_text())
            assert o["General"]["Keepalive"]["ServerMinInterval"] == KEEPALIVE_MIN, name


def _files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and p.stat().st_size < 2**20]


def test_private_keys_never_leave_their_members_folder(consortium: multihost.ConsortiumNet) -> None:
    """The bundles and the channel folder carry no private key, and no member's key is found in any
    file outside that member's folder (other members, bundles, channel, client view)."""
    ch = open_channel(consortium.channel_dir)
    assert set(ch.bundles) == set(consortium.members)
    for path in [*(consortium.d / "bundles").glob("*.json"), *_files(consortium.channel_dir)]:
        assert b"PRIVATE KEY" not in path.read_bytes(), path
    everything = _files(consortium.d)
    for name, folder in consortium.members.items():
        b = read_bundle(consortium.d / "bundles" / f"{name}.json")
        assert b["msp_id"] == open_member(folder).spec.msp_id
        keys = {p.read_bytes().strip() for p in _files(folder / "users") + _files(folder / "node")
                + _files(folder / "ca" / "server" / "msp" / "keystore") if b"PRIVATE KEY" in p.read_bytes()}
        assert len(keys) >= 4, name  # node: enrollment + TLS, admin: enrollment + TLS, the CA's
        outside = [p for p in everything if folder not in p.parents]
        leaked = [p for p in outside if any(k in p.read_bytes() for k in keys)]
        assert not leaked, f"{name}'s private keys found in {leaked}"


def test_run_on_the_multi_host_network_gives_the_embedded_roles(consortium: multihost.ConsortiumNet, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """``uwbledger run --ledger fabric`` (paper scenario, same seed) writes the roles and positions of
    ``--ledger embedded``; each organisation's records go through its own peer."""
    from .conftest import assert_run_equals_embedded

    t0 = time.monotonic()
    assert_run_equals_embedded(consortium.view, tmp_path, monkeypatch)
    print(f"run --ledger fabric and --ledger embedded: {time.monotonic() - t0:.1f} s")


def test_a_client_of_one_organisation_reaches_the_others_by_discovery(consortium: multihost.ConsortiumNet) -> None:
    """Org3's client is given only its own peer's address; MAJORITY endorsement (4 of 6) needs three
    more peers, which its gateway finds by discovery. Every peer ends with the same state."""
    info_dir = consortium.view
    gw = connect(info_dir, "Org3/client")
    try:
        assert gw.endpoint == consortium.consortium.org("Org3").peer_endpoint
        roles = gw.get_network().get_contract(ROLE_ALLOCATION)
        latest = json.loads(roles.evaluate_transaction("GetAssignment"))
        path = gw.get_network().get_contract(PATH_TRACKING)
        nodes = json.loads(path.evaluate_transaction("GetNodes"))["nodes"]
        mine = min(int(n) for n, msp in nodes.items() if msp == "Org3MSP")
        t_ms = json.loads(path.evaluate_transaction("GetLatest", str(mine), "uwb"))["t_ms"] + 200
        body = encode_positions(latest["tick"] + 1, t_ms / 1000, "uwb", {mine: (1.0, 2.0, 0.0, 0.9)})
        status = path.submit_async("RecordPositions", body).require_valid()
        assert status.code == "VALID" and status.block_number > 0
    finally:
        gw.close()
    answers = {}
    for org in consortium.consortium.orgs:
        g = connect(info_dir, f"{org.name}/client")
        try:
            p = g.get_network().get_contract(PATH_TRACKING).new_proposal("GetLatest", str(mine), "uwb")
            deadline = time.monotonic() + 30
            while True:  # each peer commits the block on its own schedule
                answers[org.name] = p.evaluate(target_organizations=[org.msp_id])
                if json.loads(answers[org.name])["t_ms"] == t_ms:
                    break
                assert time.monotonic() < deadline, f"{org.name}'s peer did not get the record"
                time.sleep(0.2)
        finally:
            g.close()
    assert len(set(answers.values())) == 1 and json.loads(answers["Org1"])["t_ms"] == t_ms
    heights = {o.name: channel_height(info_dir, o.index) for o in consortium.consortium.orgs}
    assert len(set(heights.values())) == 1, heights


def test_an_organisation_stopped_whole_restarts_from_its_folder_and_catches_up(
        consortium: multihost.ConsortiumNet, capsys: pytest.CaptureFixture) -> None:
    from uwbledger.cli import main as cli_main

    folder = consortium.members["Org5"]
    assert cli_main(["fabric", "down", "--dir", str(folder)]) == 0
    assert all(processes.running_pid(folder, n, s) is None for n, s in processes.read_specs(folder).items())
    assert cli_main(["fabric", "up", "--dir", str(folder)]) == 0  # the member's own files: CA, peer, chaincodes
    assert "started 5 process(es)" in capsys.readouterr().out
    want = channel_height(consortium.view, 1)
    deadline = time.monotonic() + 60
    while channel_height(consortium.view, 5) < want:
        assert time.monotonic() < deadline, "peer5 did not catch up"
        time.sleep(0.5)
