"""An etcdraft orderer cluster with one node per host (network namespaces, see :mod:`.hosts`).

:func:`up_raft` generates the orderer organisation's material with cryptogen
(each node's TLS certificate names its host's address), a channel whose
orderer section lists every node as a consenter, one ``orderer.yaml`` per node
(listening on its host's address only; Raft traffic on the main TLS listener,
the node's TLS certificate as its cluster client certificate; Prometheus
metrics on the operations port), starts each node inside its host and joins
each one to the channel with the channel participation API. :func:`raft_leader`
reads who leads from the nodes' ``consensus_etcdraft_is_leader`` metric,
:func:`channel_status` what a node says of its channel. ``lifecycle.down(d)``
stops the cluster like any network.

A consortium with peers (:mod:`.multihost`) lists its orderers as ``RaftNode``s
with :meth:`~.multihost.ConsortiumNet.raft_nodes`, so :func:`raft_leader` works on it too.
"""

from __future__ import annotations

import json
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from .admin import Admin
from .config import orderer_node
from .hosts import HostNet
from .install import Installation, installed
from .layout import CHANNEL, DOMAIN, FABRIC_LOGGING_SPEC, STATE_MARKER, FabricNetworkError, Layout
from .ports import Ports
from .processes import ProcessSpec, launch, write_specs

RAFT_PORT = 7050
ADMIN_PORT = 7053
OPERATIONS_PORT = 8443


@dataclass(frozen=True)
class RaftNode:
    """One orderer node: its process name, host (namespace) and address."""

    name: str
    netns: str | None
    address: str
    port: int = RAFT_PORT
    operations_port: int = OPERATIONS_PORT  #: where its Prometheus metrics are read

    @property
    def endpoint(self) -> str:
        return f"{self.address}:{self.port}"


def _sig(rule: str) -> dict[str, str]:
    return {"Type": "Signature", "Rule": rule}


def _meta(rule: str) -> dict[str, str]:
    return {"Type": "ImplicitMeta", "Rule": rule}


def _org_dir(d: Path) -> Path:
    return d / "crypto" / "ordererOrganizations" / DOMAIN


def _node_dir(d: Path, node: RaftNode) -> Path:
    return _org_dir(d) / "orderers" / f"{node.name}.{DOMAIN}"


def _channel_config(d: Path, nodes: list[RaftNode]) -> dict[str, Any]:
    """configtx.yaml: the orderer organisation, one application organisation, every node a consenter."""
    org = {"Name": "OrdererMSP", "ID": "OrdererMSP", "MSPDir": str(_org_dir(d) / "msp"),
           "Policies": {"Readers": _sig("OR('OrdererMSP.member')"), "Writers": _sig("OR('OrdererMSP.member')"),
                        "Admins": _sig("OR('OrdererMSP.admin')")},
           "OrdererEndpoints": [n.endpoint for n in nodes]}
    app_org = {"Name": "Org1MSP", "ID": "Org1MSP",
               "MSPDir": str(d / "crypto" / "peerOrganizations" / f"org1.{DOMAIN}" / "msp"),
               "Policies": {"Readers": _sig("OR('Org1MSP.member')"), "Writers": _sig("OR('Org1MSP.member')"),
                            "Admins": _sig("OR('Org1MSP.admin')"), "Endorsement": _sig("OR('Org1MSP.peer')")}}
    consenters = [{"Host": n.address, "Port": RAFT_PORT,
                   "ClientTLSCert": str(_node_dir(d, n) / "tls" / "server.crt"),
                   "ServerTLSCert": str(_node_dir(d, n) / "tls" / "server.crt")} for n in nodes]
    orderer = {"OrdererType": "etcdraft",
               "EtcdRaft": {"Consenters": consenters,
                            "Options": {"TickInterval": "100ms", "ElectionTick": 10, "HeartbeatTick": 1,
                                        "MaxInflightBlocks": 5, "SnapshotIntervalSize": "16 MB"}},
               "BatchTimeout": "5ms",
               "BatchSize": {"MaxMessageCount": 6, "AbsoluteMaxBytes": "10 MB", "PreferredMaxBytes": "2 MB"},
               "Organizations": [org],
               "Policies": {"Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
                            "Admins": _meta("MAJORITY Admins"), "BlockValidation": _meta("ANY Writers")},
               "Capabilities": {"V2_0": True}}
    application = {"Organizations": [app_org],
                   "Policies": {"Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
                                "Admins": _meta("MAJORITY Admins"),
                                "LifecycleEndorsement": _meta("MAJORITY Endorsement"),
                                "Endorsement": _meta("MAJORITY Endorsement")},
                   "Capabilities": {"V2_5": True}}
    channel = {"Policies": {"Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
                            "Admins": _meta("MAJORITY Admins")},
               "Capabilities": {"V2_0": True}}
    return {"Organizations": [org, app_org],
            "Profiles": {"RaftChannel": {**channel, "Orderer": orderer, "Application": application}}}


def _node_yaml(inst: Installation, d: Path, node: RaftNode) -> dict[str, Any]:
    """orderer.yaml of one node: its host's address only, TLS, Raft on the main listener, metrics on."""
    cfg = yaml.safe_load((inst.config_dir / "orderer.yaml").read_text())
    orderer_node(cfg, tls=_node_dir(d, node) / "tls", msp_dir=_node_dir(d, node) / "msp",
                 home=d / "orderers" / node.name, address=node.address, port=RAFT_PORT,
                 admin=f"{node.address}:{ADMIN_PORT}", operations=f"{node.address}:{OPERATIONS_PORT}",
                 admin_client_ca=_org_dir(d) / "users" / f"Admin@{DOMAIN}" / "tls" / "ca.crt")
    cfg["Metrics"]["Provider"] = "prometheus"
    return cfg


def _crypto(admin: Admin, inst: Installation, d: Path, nodes: list[RaftNode]) -> None:
    spec = {"OrdererOrgs": [{"Name": "Orderer", "Domain": DOMAIN, "EnableNodeOUs": True,
                             "Specs": [{"Hostname": n.name, "SANS": [n.address]} for n in nodes]}],
            "PeerOrgs": [{"Name": "Org1", "Domain": f"org1.{DOMAIN}", "EnableNodeOUs": True,
                          "Specs": [{"Hostname": "peer1"}], "Users": {"Count": 1}}]}
    path = d / "config" / "crypto-config.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    admin.run([str(inst.binary("cryptogen")), "generate", f"--config={path}", f"--output={d / 'crypto'}"])


def osnadmin(admin: Admin, inst: Installation, d: Path, node: RaftNode, *args: str) -> dict[str, Any]:
    """``osnadmin channel ARGS`` against ``node``'s admin endpoint (mutual TLS as the orderer admin)."""
    user_tls = _org_dir(d) / "users" / f"Admin@{DOMAIN}" / "tls"
    out = admin.run([str(inst.binary("osnadmin")), "channel", *args, "-o", f"{node.address}:{ADMIN_PORT}",
                     "--ca-file", str(_node_dir(d, node) / "tls" / "ca.crt"),
                     "--client-cert", str(user_tls / "client.crt"), "--client-key", str(user_tls / "client.key")],
                    retries=10, retry_on=("connection refused",))
    return json.loads(out[out.index("{"):out.rindex("}") + 1]) if "{" in out else {}


def channel_status(d: Path, node: RaftNode, fabric_home: Path | None = None) -> dict[str, Any]:
    """``osnadmin channel list --channelID uwbchannel`` of ``node`` (status, consensusRelation, height)."""
    inst = installed(fabric_home)
    return osnadmin(Admin(inst, Layout(d), Ports()), inst, d, node, "list", "--channelID", CHANNEL)


def up_raft(d: Path, net: HostNet, hosts: list[str], *, fabric_home: Path | None = None,
            say: Callable[[str], None] = lambda _m: None) -> list[RaftNode]:
    """Bring up one etcdraft orderer per host in ``hosts`` (all consenters of ``uwbchannel``) in ``d``."""
    inst = installed(fabric_home)
    nodes = [RaftNode(f"orderer{i}", net.netns(h), net.addresses[h]) for i, h in enumerate(hosts, start=1)]
    d.mkdir(parents=True, exist_ok=True)
    (d / STATE_MARKER).write_text("state of a uwbledger Fabric orderer cluster\n")
    admin = Admin(inst, Layout(d), Ports())
    (d / "logs").mkdir(exist_ok=True)
    _crypto(admin, inst, d, nodes)
    ctx = d / "config" / "configtx"
    ctx.mkdir(parents=True, exist_ok=True)
    (ctx / "configtx.yaml").write_text(yaml.safe_dump(_channel_config(d, nodes), sort_keys=False))
    block = d / "channel" / f"{CHANNEL}.block"
    block.parent.mkdir(exist_ok=True)
    admin.run([str(inst.binary("configtxgen")), "-profile", "RaftChannel", "-outputBlock", str(block),
               "-channelID", CHANNEL, "-configPath", str(ctx)])
    specs: dict[str, ProcessSpec] = {}
    for node in nodes:
        home = d / "orderers" / node.name
        home.mkdir(parents=True, exist_ok=True)
        (home / "orderer.yaml").write_text(yaml.safe_dump(_node_yaml(inst, d, node), sort_keys=False))
        specs[node.name] = ProcessSpec(
            argv=(str(inst.binary("orderer")),), cwd=home, log=d / "logs" / f"{node.name}.log",
            ports=(RAFT_PORT, ADMIN_PORT, OPERATIONS_PORT), marker=str(inst.binary("orderer")),
            env={"FABRIC_CFG_PATH": str(home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
            netns=node.netns, address=node.address)
    write_specs(d, specs)
    for node in nodes:
        say(f"starting {node.name} on {node.endpoint} ({node.netns})")
        launch(d, node.name, specs[node.name])
    for node in nodes:
        osnadmin(admin, inst, d, node, "join", "--channelID", CHANNEL, "--config-block", str(block))
    return nodes


def raft_leader(nodes: list[RaftNode], timeout_s: float = 60.0, exclude: tuple[str, ...] = ()) -> str:
    """The name of the node that reports itself Raft leader of ``uwbchannel`` (waits up to ``timeout_s``)."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # the bridge, never a proxy
    deadline = time.monotonic() + timeout_s
    while True:
        for node in nodes:
            if node.name in exclude:
                continue
            try:
                with opener.open(f"http://{node.address}:{node.operations_port}/metrics", timeout=2) as r:
                    text = r.read().decode()
            except OSError:
                continue
            if f'consensus_etcdraft_is_leader{{channel="{CHANNEL}"}} 1' in text:
                return node.name
        if time.monotonic() > deadline:
            raise FabricNetworkError(f"no Raft leader of {CHANNEL} among {[n.name for n in nodes]} "
                                     f"within {timeout_s:.0f} s")
        time.sleep(0.1)
