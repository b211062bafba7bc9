"""Configuration generated from Fabric's sampleconfig: configtx.yaml, orderer.yaml, core.yaml.

Each function returns the YAML document as a dict (the caller writes it); only
paths, ports, TLS, NodeOUs, gossip timings and the builders are overridden.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .install import Installation
from .layout import ENDORSEMENT_POLICY, N_ORGS, Layout
from .ports import Ports


def _sig(rule: str) -> dict[str, str]:
    return {"Type": "Signature", "Rule": rule}


def _meta(rule: str) -> dict[str, str]:
    return {"Type": "ImplicitMeta", "Rule": rule}


def orderer_org_entry(msp_id: str, msp_dir: Path, endpoints: list[str]) -> dict[str, Any]:
    """An orderer organisation of ``configtx.yaml`` (its nodes' client endpoints)."""
    return {
        "Name": msp_id, "ID": msp_id, "MSPDir": str(msp_dir),
        "Policies": {
            "Readers": _sig(f"OR('{msp_id}.member')"),
            "Writers": _sig(f"OR('{msp_id}.member')"),
            "Admins": _sig(f"OR('{msp_id}.admin')"),
        },
        "OrdererEndpoints": list(endpoints),
    }


def app_org_entry(msp_id: str, msp_dir: Path, anchor: tuple[str, int]) -> dict[str, Any]:
    """An application organisation of ``configtx.yaml``; its peer ``anchor`` (host, port) is its anchor peer."""
    m = msp_id
    return {
        "Name": m, "ID": m, "MSPDir": str(msp_dir),
        "Policies": {
            "Readers": _sig(f"OR('{m}.admin', '{m}.peer', '{m}.client')"),
            "Writers": _sig(f"OR('{m}.admin', '{m}.client')"),
            "Admins": _sig(f"OR('{m}.admin')"),
            "Endorsement": _sig(f"OR('{m}.peer')"),
        },
        # written into the genesis block: how the other organisations (and discovery) find its peer
        "AnchorPeers": [{"Host": anchor[0], "Port": anchor[1]}],
    }


def channel_profile(orderer_orgs: list[dict[str, Any]], app_orgs: list[dict[str, Any]],
                    consenters: list[tuple[str, int, Path]], batch_timeout: str, max_message_count: int,
                    endorsement: str = ENDORSEMENT_POLICY, lifecycle_endorsement: str = ENDORSEMENT_POLICY,
                    profile: str = "UwbChannel") -> dict[str, Any]:
    """``configtx.yaml`` of a channel: organisations, etcdraft consenters ``(host, port, TLS cert)``,
    policies (``endorsement``: e.g. ``"MAJORITY Endorsement"``), capabilities."""
    orderer = {
        "OrdererType": "etcdraft",
        "EtcdRaft": {
            "Consenters": [{"Host": h, "Port": port, "ClientTLSCert": str(cert), "ServerTLSCert": str(cert)}
                           for h, port, cert in consenters],
            # short ticks: a leader is elected about 1 s after start (or after losing one)
            "Options": {
                "TickInterval": "100ms", "ElectionTick": 10, "HeartbeatTick": 1,
                "MaxInflightBlocks": 5, "SnapshotIntervalSize": "16 MB",
            },
        },
        "BatchTimeout": batch_timeout,
        "BatchSize": {"MaxMessageCount": max_message_count, "AbsoluteMaxBytes": "10 MB",
                      "PreferredMaxBytes": "2 MB"},
        "Organizations": orderer_orgs,
        "Policies": {
            "Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
            "Admins": _meta("MAJORITY Admins"), "BlockValidation": _meta("ANY Writers"),
        },
        "Capabilities": {"V2_0": True},
    }
    application = {
        "Organizations": app_orgs,
        "Policies": {
            "Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
            "Admins": _meta("MAJORITY Admins"),
            "LifecycleEndorsement": _meta(lifecycle_endorsement),
            "Endorsement": _meta(endorsement),
        },
        "Capabilities": {"V2_5": True},
    }
    channel = {
        "Policies": {"Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
                     "Admins": _meta("MAJORITY Admins")},
        "Capabilities": {"V2_0": True},
    }
    return {
        "Organizations": [*orderer_orgs, *app_orgs],
        "Profiles": {profile: {**channel, "Orderer": orderer, "Application": application}},
    }


def configtx(lay: Layout, ports: Ports, batch_timeout: str, max_message_count: int) -> dict[str, Any]:
    """``configtx.yaml`` of the one-machine channel: one orderer organisation and node, six organisations."""
    orderer_org = orderer_org_entry("OrdererMSP", lay.orderer_org_dir / "msp", [f"127.0.0.1:{ports.orderer}"])
    orgs = [app_org_entry(f"Org{i}MSP", lay.org_dir(i) / "msp", ("127.0.0.1", ports.peer(i)))
            for i in range(1, N_ORGS + 1)]
    cert = lay.orderer_node_dir / "tls" / "server.crt"
    return channel_profile([orderer_org], orgs, [("127.0.0.1", ports.orderer, cert)], batch_timeout,
                           max_message_count)


def orderer_yaml(inst: Installation, lay: Layout, ports: Ports) -> dict[str, Any]:
    """The orderer's ``orderer.yaml``: Fabric's sampleconfig with this network's paths, ports and TLS."""
    cfg = yaml.safe_load((inst.config_dir / "orderer.yaml").read_text())
    orderer_node(cfg, tls=lay.orderer_node_dir / "tls", msp_dir=lay.orderer_node_dir / "msp", home=lay.orderer_home,
                 address="127.0.0.1", port=ports.orderer, admin=f"127.0.0.1:{ports.orderer_admin}",
                 operations=f"127.0.0.1:{ports.orderer_operations}",
                 admin_client_ca=lay.orderer_admin_dir / "tls" / "ca.crt")
    cfg["Metrics"]["Provider"] = "disabled"
    return cfg


def orderer_node(cfg: dict[str, Any], *, tls: Path, msp_dir: Path, home: Path, address: str, port: int, admin: str,
                 operations: str, admin_client_ca: Path, msp_id: str = "OrdererMSP") -> None:
    """Set one orderer node's listeners, TLS, MSP and files in a sampleconfig ``orderer.yaml`` (in place).

    No system channel (channel participation API, admin endpoint with mutual TLS);
    Raft traffic shares the main TLS listener, the node's TLS certificate being its
    cluster client certificate.
    """
    g = cfg["General"]
    g["ListenAddress"] = address
    g["ListenPort"] = port
    g["TLS"].update({
        "Enabled": True, "PrivateKey": str(tls / "server.key"), "Certificate": str(tls / "server.crt"),
        "RootCAs": [str(tls / "ca.crt")], "ClientAuthRequired": False, "ClientRootCAs": [],
    })
    g["Cluster"].update({
        "ClientCertificate": str(tls / "server.crt"), "ClientPrivateKey": str(tls / "server.key"),
        "ListenPort": None, "ListenAddress": None, "ServerCertificate": None, "ServerPrivateKey": None,
    })
    g["BootstrapMethod"] = "none"
    g["BootstrapFile"] = ""
    g["LocalMSPDir"] = str(msp_dir)
    g["LocalMSPID"] = msp_id
    cfg["FileLedger"]["Location"] = str(home / "ledger")
    cfg["Consensus"] = {"WALDir": str(home / "etcdraft" / "wal"), "SnapDir": str(home / "etcdraft" / "snapshot")}
    cfg["Operations"]["ListenAddress"] = operations
    cfg["Operations"]["TLS"]["Enabled"] = False
    cfg["Admin"]["ListenAddress"] = admin
    cfg["Admin"]["TLS"].update({
        "Enabled": True, "Certificate": str(tls / "server.crt"), "PrivateKey": str(tls / "server.key"),
        "RootCAs": [str(tls / "ca.crt")], "ClientAuthRequired": True, "ClientRootCAs": [str(admin_client_ca)],
    })
    cfg["ChannelParticipation"]["Enabled"] = True


#: A consortium member's keepalive on its peer's deliver stream from the orderers (and the ping
#: interval its orderers and peers accept): a stream that died silently in a network partition
#: (packets dropped, no reset) is noticed within seconds and redialled, with a reconnect backoff
#: of at most KEEPALIVE. With Fabric's defaults (60 s pings, 20 s timeout, a backoff growing up
#: to an hour) a peer cut off for 30 s and healed waits on the old stream's TCP retransmissions:
#: 29-41 s before it has blocks again (docs/fabric-deploy.md). Set on consortium members only:
#: the one-machine network's peers share one host and are never partitioned.
KEEPALIVE = "5s"
KEEPALIVE_MIN = "2s"


def partition_keepalive_peer(cfg: dict[str, Any]) -> None:
    """A consortium peer's deliver-stream keepalive and reconnect backoff (core.yaml, in place)."""
    p = cfg["peer"]
    p["keepalive"].update({"minInterval": KEEPALIVE_MIN,
                           "deliveryClient": {"interval": KEEPALIVE, "timeout": KEEPALIVE}})
    p["deliveryclient"]["reConnectBackoffThreshold"] = KEEPALIVE


def partition_keepalive_orderer(cfg: dict[str, Any]) -> None:
    """A consortium orderer accepts the peers' deliver-stream pings (orderer.yaml, in place)."""
    cfg["General"]["Keepalive"]["ServerMinInterval"] = KEEPALIVE_MIN


def core_yaml(inst: Installation, lay: Layout, ports: Ports, i: int) -> dict[str, Any]:
    """Peer ``i``'s ``core.yaml`` on 127.0.0.1 (see :func:`peer_core`)."""
    return peer_core(inst, peer_id=lay.peer_host(i), msp_id=f"Org{i}MSP", host="127.0.0.1", port=ports.peer(i),
                     chaincode_port=ports.peer_chaincode(i), operations_port=ports.peer_operations(i),
                     tls=lay.peer_dir(i) / "tls", msp_dir=lay.peer_dir(i) / "msp", home=lay.peer_home(i))


def peer_core(inst: Installation, *, peer_id: str, msp_id: str, host: str, port: int, chaincode_port: int,
              operations_port: int, tls: Path, msp_dir: Path, home: Path) -> dict[str, Any]:
    """A peer's ``core.yaml``: sampleconfig with its listeners on ``host``, TLS, gossip and the ccaas builder.

    ``host:port`` is also its gossip external endpoint, which the other organisations' peers
    and every gateway's service discovery use to reach it.
    """
    cfg = yaml.safe_load((inst.config_dir / "core.yaml").read_text())
    p = cfg["peer"]
    addr = f"{host}:{port}"
    cc_addr = f"{host}:{chaincode_port}"
    p["id"] = peer_id
    p["networkId"] = "uwbledger"
    p["listenAddress"] = addr
    p["address"] = addr
    p["chaincodeListenAddress"] = cc_addr
    p["chaincodeAddress"] = cc_addr
    gossip = p["gossip"]
    gossip["bootstrap"] = addr
    gossip["endpoint"] = ""
    gossip["externalEndpoint"] = addr  # needed for discovery across organisations
    # one peer per organisation: each pulls blocks from the orderer itself, no election delay
    gossip["useLeaderElection"] = False
    gossip["orgLeader"] = True
    # Loopback network of 6 peers: gossip faster than the WAN-minded defaults (5 s alive,
    # 25 s expiry, 25 s reconnect, 4 s state info push) so a restarted peer is back in every
    # gateway's discovery view (and endorses again) within a couple of seconds. State-info
    # snapshot pulls stay at the default 4 s: each one costs an ECDSA verify per member, and
    # a CPU profile of a peer under load showed gossip verification at ~25 % of its CPU.
    gossip.update({
        "aliveTimeInterval": "1s", "aliveExpirationTimeout": "10s", "reconnectInterval": "2s",
        "publishStateInfoInterval": "1s",
    })
    # Each peer is its organisation's only peer and static leader: it gets every block from
    # the orderer itself, nobody in its organisation to gossip blocks to.
    p["deliveryclient"]["blockGossipEnabled"] = False
    p["deliveryclient"]["reconnectTotalTimeThreshold"] = "3600s"
    p["tls"].update({
        "enabled": True, "clientAuthRequired": False,
        "cert": {"file": str(tls / "server.crt")}, "key": {"file": str(tls / "server.key")},
        "rootcert": {"file": str(tls / "ca.crt")},
    })
    p["fileSystemPath"] = str(home / "production")
    p["mspConfigPath"] = str(msp_dir)
    p["localMspId"] = msp_id
    p.setdefault("gateway", {})["enabled"] = True
    cfg["vm"]["endpoint"] = ""  # no Docker: chaincode only through the external builder
    cfg["chaincode"]["externalBuilders"] = [{
        "name": "ccaas", "path": str(inst.builder_dir), "propagateEnvironment": ["HOME", "PATH"],
    }]
    cfg["ledger"]["state"]["stateDatabase"] = "goleveldb"
    cfg["ledger"].setdefault("snapshots", {})["rootDir"] = str(home / "production" / "snapshots")
    cfg["operations"]["listenAddress"] = f"{host}:{operations_port}"
    cfg["operations"]["tls"]["enabled"] = False
    cfg["metrics"]["provider"] = "disabled"
    return cfg
