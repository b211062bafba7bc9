"""``network.json``: everything a client or test needs to reach a network, as typed records."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .layout import FabricNetworkError, state_dir


@dataclass(frozen=True)
class Identity:
    """An enrolled identity: MSP directory and its signing certificate and key (PEM files)."""

    msp_id: str
    msp_dir: Path
    cert: Path  #: msp/signcerts/*.pem
    key: Path  #: msp/keystore/priv_sk
    tls_cert: Path  #: TLS client certificate
    tls_key: Path


@dataclass(frozen=True)
class PeerInfo:
    name: str  #: process name, e.g. "peer1"
    org: str  #: "Org1"
    msp_id: str
    endpoint: str  #: "127.0.0.1:17151"
    tls_ca_cert: Path
    host_override: str  #: TLS server name, e.g. "peer1.org1.uwbledger.local" (the cert also has IP SAN 127.0.0.1)
    operations: str  #: "127.0.0.1:17153" (HTTP, /healthz)


@dataclass(frozen=True)
class OrgInfo:
    name: str
    msp_id: str
    peer: PeerInfo
    admin: Identity
    client: Identity


@dataclass(frozen=True)
class OrdererInfo:
    endpoint: str
    tls_ca_cert: Path
    host_override: str
    admin_endpoint: str
    operations: str
    msp_id: str
    admin: Identity | None  #: None in an organisation's own client view (no orderer admin there)


@dataclass(frozen=True)
class ChaincodeInfo:
    name: str
    label: str
    version: str
    sequence: int
    package_id: str
    address: str  #: where the chaincode server listens (the peers dial it)
    tls: bool  #: whether the peer→chaincode-server link uses TLS
    pid: int | None  #: chaincode server pid when network.json was last written (None: not started)


@dataclass(frozen=True)
class NetworkInfo:
    """Everything a client or test needs, as read from ``network.json``."""

    dir: Path
    channel: str
    fabric_version: str
    bin_dir: Path
    orderer: OrdererInfo
    orgs: dict[str, OrgInfo]  #: "Org1" -> OrgInfo
    chaincodes: dict[str, ChaincodeInfo]
    endorsement_policy: str
    batch_timeout: str
    max_message_count: int
    port_base: int
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    def org(self, name_or_msp: str) -> OrgInfo:
        for org in self.orgs.values():
            if name_or_msp in (org.name, org.msp_id):
                return org
        raise KeyError(f"no organisation {name_or_msp!r} in {self.dir / 'network.json'}")

    @property
    def peers(self) -> list[PeerInfo]:
        return [o.peer for o in self.orgs.values()]


def _identity(d: dict[str, Any]) -> Identity:
    return Identity(d["msp_id"], Path(d["msp_dir"]), Path(d["cert"]), Path(d["key"]),
                    Path(d["tls_cert"]), Path(d["tls_key"]))


def load_network(directory: str | os.PathLike[str] | None = None) -> NetworkInfo:
    """Read ``network.json`` of a network brought up by :func:`up`."""
    d = state_dir(directory)
    path = d / "network.json"
    if not path.is_file():
        raise FabricNetworkError(f"{path} does not exist: run 'uwbledger fabric up --dir {d}' first")
    raw = json.loads(path.read_text())
    o = raw["orderer"]
    orderer = OrdererInfo(o["endpoint"], Path(o["tls_ca_cert"]), o["host_override"], o["admin_endpoint"],
                          o["operations"], o["msp_id"], _identity(o["admin"]) if o.get("admin") else None)
    orgs = {}
    for name, org in raw["orgs"].items():
        p = org["peer"]
        peer = PeerInfo(p["name"], name, org["msp_id"], p["endpoint"], Path(p["tls_ca_cert"]),
                        p["host_override"], p["operations"])
        orgs[name] = OrgInfo(name, org["msp_id"], peer, _identity(org["admin"]), _identity(org["client"]))
    ccs = {
        name: ChaincodeInfo(name, c["label"], c["version"], int(c["sequence"]), c["package_id"], c["address"],
                            bool(c["tls"]), c.get("pid"))
        for name, c in raw["chaincodes"].items()
    }
    return NetworkInfo(
        dir=d, channel=raw["channel"], fabric_version=raw["fabric_version"], bin_dir=Path(raw["bin_dir"]),
        orderer=orderer, orgs=orgs, chaincodes=ccs, endorsement_policy=raw["endorsement_policy"],
        batch_timeout=raw["orderer"]["batch_timeout"], max_message_count=int(raw["orderer"]["max_message_count"]),
        port_base=int(raw["port_base"]), raw=raw,
    )
