"""The real Fabric network: up, channel membership, lifecycle, restart, down.

All tests but the last share the session network of ``conftest.fabric_network``.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

from uwbledger.ledger.fabric import network as net

pytestmark = pytest.mark.fabric

ORGS = [f"Org{i}" for i in range(1, 7)]
MSPS = [f"Org{i}MSP" for i in range(1, 7)]


def _heights(directory: Path) -> list[int]:
    return [net.channel_height(directory, i) for i in range(1, 7)]


def _wait_same_height(directory: Path, at_least: int = 0, timeout: float = 60.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while True:
        heights = _heights(directory)
        if len(set(heights)) == 1 and heights[0] >= at_least:
            return heights
        if time.monotonic() > deadline:
            return heights
        time.sleep(0.5)


def _invoke(info: net.NetworkInfo, org: int, chaincode: str, args: list[str], endorsers: list[int]) -> str:
    peers: list[str] = []
    for i in endorsers:
        p = info.org(f"Org{i}").peer
        peers += ["--peerAddresses", p.endpoint, "--tlsRootCertFiles", str(p.tls_ca_cert)]
    return net.peer_cli(
        info.dir, org, "chaincode", "invoke", "-o", info.orderer.endpoint, "--tls", "--cafile",
        str(info.orderer.tls_ca_cert), "-C", info.channel, "-n", chaincode, *peers, "--waitForEvent",
        "-c", json.dumps({"Args": args}),
    )


def test_network_json_describes_every_org_and_process(fabric_network: net.NetworkInfo) -> None:
    info = net.load_network(fabric_network.dir)
    assert info.channel == "uwbchannel"
    assert info.fabric_version == "2.5.16"
    assert sorted(info.orgs) == ORGS
    assert [info.orgs[o].msp_id for o in ORGS] == MSPS
    for org in info.orgs.values():
        for ident in (org.admin, org.client):
            assert ident.cert.is_file() and ident.key.is_file(), ident
        assert org.peer.tls_ca_cert.is_file()
    assert info.orderer.tls_ca_cert.is_file()
    assert sorted(info.chaincodes) == ["pathtracking", "roleallocation", "trust"]
    st = net.status(info.dir)
    expected = {"orderer", *(f"peer{i}" for i in range(1, 7)), "pathtracking", "roleallocation", "trust"}
    if info.raw["crypto"] == "fabric-ca":
        expected |= {"ca-orderer", *(f"ca-org{i}" for i in range(1, 7))}
    else:
        assert info.raw["crypto"] == "cryptogen"
    assert set(st["processes"]) == expected
    not_running = [n for n, p in st["processes"].items() if not p["running"]]
    assert not not_running, f"not running: {not_running}"
    for name, c in info.chaincodes.items():
        assert c.pid == st["processes"][name]["pid"]
        assert c.tls, "peer->chaincode-server link should be mutual TLS"


def test_identities_carry_node_ous(fabric_network: net.NetworkInfo) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    for org in fabric_network.orgs.values():
        for ident, ou in ((org.admin, "admin"), (org.client, "client")):
            cert = x509.load_pem_x509_certificate(ident.cert.read_bytes())
            ous = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)]
            assert ou in ous, (ident.cert, ous)
        import yaml

        node_ous = yaml.safe_load((org.admin.msp_dir / "config.yaml").read_text())["NodeOUs"]
        assert node_ous["Enable"] is True
        assert {node_ous[f"{k}OUIdentifier"]["OrganizationalUnitIdentifier"]
                for k in ("Admin", "Client", "Peer", "Orderer")} == {"admin", "client", "peer", "orderer"}


def test_each_org_has_its_own_ca(fabric_network: net.NetworkInfo) -> None:
    """Every certificate of an organisation (enrollment and TLS) chains to that organisation's CA."""
    from cryptography import x509

    if fabric_network.raw["crypto"] != "fabric-ca":
        pytest.fail("fabric-ca did not build, the network runs on cryptogen material (see install.json)")
    issuers = set()
    for name, org in fabric_network.orgs.items():
        ca_entry = fabric_network.raw["orgs"][name]["ca"]
        ca = x509.load_pem_x509_certificate(Path(ca_entry["tls_ca_cert"]).read_bytes())
        for path in (org.admin.cert, org.client.cert, org.admin.tls_cert, org.peer.tls_ca_cert):
            cert = x509.load_pem_x509_certificate(path.read_bytes())
            if path == org.peer.tls_ca_cert:
                assert cert == ca
            else:
                cert.verify_directly_issued_by(ca)
        issuers.add(ca.subject.rfc4514_string())
    assert len(issuers) == 6, issuers


def test_every_peer_joined_the_channel_at_the_same_height(fabric_network: net.NetworkInfo) -> None:
    for i in range(1, 7):
        out = net.peer_cli(fabric_network.dir, i, "channel", "list")
        assert "uwbchannel" in out.split(), f"peer{i}: {out}"
    heights = _wait_same_height(fabric_network.dir)
    assert len(set(heights)) == 1, heights
    # genesis, >= 1 block of (batched) approvals, then the two commits, one after the other
    assert heights[0] >= 4


def test_chaincodes_committed_with_majority_policy_and_all_approvals(fabric_network: net.NetworkInfo) -> None:
    from fabric_protos.peer import policy_pb2

    for name in ("pathtracking", "roleallocation", "trust"):
        for org in (1, 4, 6):
            q = net.query_committed(fabric_network.dir, name, org)
            assert q["approvals"] == {m: True for m in MSPS}, q
            assert q["sequence"] == 1 and q["version"] == "1.0"
            policy = policy_pb2.ApplicationPolicy.FromString(base64.b64decode(q["validation_parameter"]))
            assert policy.WhichOneof("Type") == "channel_config_policy_reference"
            assert policy.channel_config_policy_reference == "/Channel/Application/Endorsement"


def test_channel_config_endorsement_is_majority_with_six_anchor_peers(fabric_network: net.NetworkInfo,
                                                                       tmp_path: Path) -> None:
    from fabric_protos.common import common_pb2, configtx_pb2, policies_pb2
    from fabric_protos.peer import configuration_pb2

    block_file = tmp_path / "config.block"
    net.peer_cli(fabric_network.dir, 2, "channel", "fetch", "config", str(block_file), "-c", "uwbchannel",
                 "-o", fabric_network.orderer.endpoint, "--tls", "--cafile", str(fabric_network.orderer.tls_ca_cert))
    block = common_pb2.Block.FromString(block_file.read_bytes())
    env = common_pb2.Envelope.FromString(block.data.data[0])
    payload = common_pb2.Payload.FromString(env.payload)
    config = configtx_pb2.ConfigEnvelope.FromString(payload.data).config
    app = config.channel_group.groups["Application"]
    for pname in ("Endorsement", "LifecycleEndorsement"):
        pol = app.policies[pname].policy
        assert pol.type == policies_pb2.Policy.IMPLICIT_META
        meta = policies_pb2.ImplicitMetaPolicy.FromString(pol.value)
        assert meta.rule == policies_pb2.ImplicitMetaPolicy.MAJORITY and meta.sub_policy == "Endorsement"
    assert sorted(app.groups) == MSPS
    for i, msp in enumerate(MSPS, start=1):
        anchors = configuration_pb2.AnchorPeers.FromString(app.groups[msp].values["AnchorPeers"].value)
        assert [(a.host, a.port) for a in anchors.anchor_peers] == [("127.0.0.1", fabric_network.port_base + 51 + 100 * i)]
    orderer = config.channel_group.groups["Orderer"]
    assert orderer.values["ConsensusType"].value  # present
    from fabric_protos.orderer import configuration_pb2 as ocfg

    assert ocfg.ConsensusType.FromString(orderer.values["ConsensusType"].value).type == "etcdraft"
    batch = ocfg.BatchSize.FromString(orderer.values["BatchSize"].value)
    assert batch.max_message_count == fabric_network.max_message_count
    assert ocfg.BatchTimeout.FromString(orderer.values["BatchTimeout"].value).timeout == fabric_network.batch_timeout


def test_peers_have_no_docker_only_the_ccaas_builder_and_tls(fabric_network: net.NetworkInfo) -> None:
    import yaml

    for i in range(1, 7):
        core = yaml.safe_load((fabric_network.dir / "peers" / f"peer{i}" / "core.yaml").read_text())
        assert core["vm"]["endpoint"] == ""
        builders = core["chaincode"]["externalBuilders"]
        assert [b["name"] for b in builders] == ["ccaas"]
        assert all((Path(builders[0]["path"]) / "bin" / x).is_file() for x in ("detect", "build", "release"))
        assert core["peer"]["tls"]["enabled"] is True
        assert core["peer"]["localMspId"] == f"Org{i}MSP"
        assert core["peer"]["listenAddress"].startswith("127.0.0.1:")
        assert core["peer"]["keepalive"]["deliveryClient"]["interval"] == "60s"  # one host: Fabric's default
    orderer = yaml.safe_load((fabric_network.dir / "orderer" / "orderer.yaml").read_text())
    assert orderer["General"]["TLS"]["Enabled"] is True
    assert orderer["General"]["BootstrapMethod"] == "none"  # no system channel
    assert orderer["ChannelParticipation"]["Enabled"] is True
    assert orderer["Admin"]["TLS"]["ClientAuthRequired"] is True


def test_chaincode_package_is_ccaas_with_tls(fabric_network: net.NetworkInfo) -> None:
    for name, cc in fabric_network.chaincodes.items():
        pkg = Path(fabric_network.raw["chaincodes"][name]["package"])
        with tarfile.open(pkg) as tar:
            meta = json.load(tar.extractfile("metadata.json"))
            code = tarfile.open(fileobj=tar.extractfile("code.tar.gz"))
            conn = json.load(code.extractfile("connection.json"))
        assert meta == {"type": "ccaas", "label": cc.label}
        assert conn["address"] == cc.address and conn["tls_required"] is True
        assert conn["client_auth_required"] is True and "BEGIN CERTIFICATE" in conn["root_cert"]
        calc = net.peer_cli(fabric_network.dir, 1, "lifecycle", "chaincode", "calculatepackageid", str(pkg)).strip()
        assert calc == cc.package_id


def test_invoke_reaches_the_python_chaincode_server(fabric_network: net.NetworkInfo) -> None:
    out = net.peer_cli(fabric_network.dir, 5, "chaincode", "query", "-C", "uwbchannel", "-n", "pathtracking",
                       "-c", json.dumps({"Args": ["GetNodes"]}))
    assert "nodes" in json.loads(out)


def test_status_cli_reports_processes_and_heights(fabric_network: net.NetworkInfo) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "uwbledger.cli", "fabric", "status", "--json", "--dir", str(fabric_network.dir)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    st = json.loads(proc.stdout)
    assert all(p["running"] for p in st["processes"].values())
    assert all(p["cpu_s"] > 0 and p["rss_mib"] > 1 for p in st["processes"].values())
    heights = [st["heights"][f"peer{i}"] for i in range(1, 7)]
    assert all(isinstance(h, int) and h > 1 for h in heights), heights


def test_killed_peer_restarts_and_catches_up(fabric_network: net.NetworkInfo) -> None:
    d = fabric_network.dir
    before = _wait_same_height(d)
    net.stop_process(d, "peer2", kill=True)
    assert not net.status(d)["processes"]["peer2"]["running"]
    with pytest.raises(net.FabricNetworkError, match="not running"):
        net.stop_process(d, "peer2")
    # MAJORITY of 6 = 4 endorsements, from peers that are up
    change = ["SetNodes", json.dumps({"nodes": {"7": "Org1MSP"}})]
    current = json.loads(net.peer_cli(d, 1, "chaincode", "query", "-C", "uwbchannel", "-n", "pathtracking",
                                      "-c", json.dumps({"Args": ["GetNodes"]})))["nodes"]
    if not current:  # the deployment's first registry
        _invoke(fabric_network, 1, "pathtracking", change, [1, 3, 4, 5])
    else:  # a registry change is a team decision: proposed, then approved by a majority of the owners
        _invoke(fabric_network, 1, "pathtracking", ["Propose", *change], [1, 3, 4, 5])
        voters = sorted(set(current.values()))
        pending = json.loads(net.peer_cli(d, 1, "chaincode", "query", "-C", "uwbchannel", "-n", "pathtracking",
                                          "-c", json.dumps({"Args": ["GetProposals", "open"]})))["proposals"]
        pid = next(p["id"] for p in pending if p["argument"] == json.loads(change[1]))
        for msp in [v for v in voters if v not in ("Org1MSP", "Org2MSP")][:len(voters) // 2]:  # peer2 is down
            _invoke(fabric_network, int(msp[3:-3]), "pathtracking", ["Approve", pid], [1, 3, 4, 5])
    others = [net.channel_height(d, i) for i in (1, 3, 4, 5, 6)]
    assert min(others) > before[0]
    net.start_process(d, "peer2")
    after = _wait_same_height(d, at_least=max(others))
    assert len(set(after)) == 1 and after[0] >= max(others), after
    nodes = json.loads(net.peer_cli(d, 2, "chaincode", "query", "-C", "uwbchannel", "-n", "pathtracking",
                                    "-c", json.dumps({"Args": ["GetNodes"]})))
    assert nodes["nodes"].get("7") == "Org1MSP"


def test_unknown_process_name_is_a_clear_error(fabric_network: net.NetworkInfo) -> None:
    with pytest.raises(net.FabricNetworkError, match="no process 'peer9'"):
        net.stop_process(fabric_network.dir, "peer9")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


def test_down_stops_everything_restart_keeps_ledger_and_wipe_removes_state(tmp_path: Path) -> None:
    """A second, lifecycle-only network on its own port block: up, down, up (restart), down --wipe."""
    from .conftest import test_port_base

    d = tmp_path / "net2"
    base = test_port_base(skip=1)
    try:
        net.up(d, port_base=base, chaincode_servers=False)
        st = net.status(d)
        pids = [p["pid"] for p in st["processes"].values()]
        assert len(pids) == (14 if net.load_network(d).raw["crypto"] == "fabric-ca" else 7)
        assert all(_alive(p) for p in pids)
        height = net.channel_height(d, 1)
        stopped = net.down(d)
        assert sorted(stopped) == sorted(st["processes"])
        assert not any(_alive(p) for p in pids), "down left processes behind"
        assert not list((d / "run").glob("*.pid"))
        assert d.is_dir(), "down without --wipe keeps the state"
        net.up(d)  # restart from the kept state
        assert _wait_same_height(d, at_least=height)[0] >= height
        pids = [p["pid"] for p in net.status(d)["processes"].values()]
    finally:
        net.down(d, wipe=True)
    assert not any(_alive(p) for p in pids), "down --wipe left processes behind"
    assert not d.exists()


def test_up_refuses_busy_ports_and_changes_nothing(tmp_path: Path) -> None:
    import socket

    from .conftest import test_port_base

    base = test_port_base(skip=2)
    d = tmp_path / "net3"
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", base + 50))  # the orderer's port
        s.listen()
        with pytest.raises(net.FabricNetworkError, match=rf"ports already in use on 127.0.0.1: \[{base + 50}\]"):
            net.up(d, port_base=base)
    assert not d.exists()


def test_up_and_wipe_refuse_a_foreign_directory(tmp_path: Path) -> None:
    d = tmp_path / "not-a-network"
    d.mkdir()
    (d / "precious.txt").write_text("keep me")
    with pytest.raises(net.FabricNetworkError, match="not a uwbledger Fabric network directory"):
        net.up(d)
    with pytest.raises(net.FabricNetworkError, match="refusing to remove"):
        net.down(d, wipe=True)
    assert (d / "precious.txt").read_text() == "keep me"
    with pytest.raises(net.FabricNetworkError, match="network.json does not exist"):
        net.load_network(d)


def test_free_port_base_never_picks_a_block_in_the_ephemeral_port_range(monkeypatch) -> None:
    """A network's listen ports inside the kernel's ephemeral range can be taken by a TCP self-connect."""
    from uwbledger.ledger.fabric import network as fn

    monkeypatch.setattr(fn, "ephemeral_port_range", lambda: (32768, 60999))
    try:
        assert fn.free_port_base([33000, 32000, 31000]) == 31000
    except fn.FabricNetworkError:  # 31000's block is in use on this machine right now: still never 32000/33000
        pass
    with pytest.raises(fn.FabricNetworkError, match="ephemeral"):
        fn.free_port_base([33000, 40000])
