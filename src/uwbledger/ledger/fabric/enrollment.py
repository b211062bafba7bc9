"""Crypto material: one fabric-ca-server per organisation (register + enroll), or cryptogen.

Each organisation's CA issues its node's, its admin's and its client's enrollment
certificate and, with its ``tls`` profile, their TLS certificates; NodeOUs are on
in every MSP. Without fabric-ca, :func:`cryptogen_config` gives cryptogen the same
directory layout.
"""

from __future__ import annotations

import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import yaml

from .install import Installation
from .layout import DOMAIN, N_ORGS, FabricNetworkError, Layout, single
from .ports import Ports
from .processes import ProcessSpec, launch, write_specs

if TYPE_CHECKING:
    from .admin import Admin


def cryptogen_config() -> dict[str, Any]:
    """``crypto-config.yaml`` for cryptogen: the same organisations and layout as the CAs give."""
    sans = ["127.0.0.1", "localhost"]
    return {
        "OrdererOrgs": [{
            "Name": "Orderer", "Domain": DOMAIN, "EnableNodeOUs": True,
            "Specs": [{"Hostname": "orderer", "SANS": sans}],
        }],
        "PeerOrgs": [
            {
                "Name": f"Org{i}", "Domain": f"org{i}.{DOMAIN}", "EnableNodeOUs": True,
                "Specs": [{"Hostname": f"peer{i}", "SANS": sans}],
                "Users": {"Count": 1},
            }
            for i in range(1, N_ORGS + 1)
        ],
    }


# -- crypto material from one fabric-ca-server per organisation -------------------


_NODE_OU_TYPES = (("ClientOUIdentifier", "client"), ("PeerOUIdentifier", "peer"),
                  ("AdminOUIdentifier", "admin"), ("OrdererOUIdentifier", "orderer"))


def node_ou_config(ca_file: str) -> str:
    cfg = {"NodeOUs": {"Enable": True, **{
        key: {"Certificate": f"cacerts/{ca_file}", "OrganizationalUnitIdentifier": ou} for key, ou in _NODE_OU_TYPES
    }}}
    return yaml.safe_dump(cfg, sort_keys=False)


#: the CA certificate's name in every MSP (msp/config.yaml's NodeOUs point at it)
CA_FILE = "ca.pem"


def enroll_identity(run: Callable[..., Any], url: str, name: str, id_type: str, dest: Path, hosts: list[str],
                    tls_names: tuple[str, str], ou_config: str, *, where: str = "the CA") -> None:
    """Register ``name`` (of ``id_type``) at the CA on ``url`` and enroll it twice: an MSP under
    ``dest/msp`` (NodeOUs config, the CA file named :data:`CA_FILE`) and, with the CA's ``tls``
    profile, ``dest/tls/{tls_names}`` plus ``ca.crt``. ``run(*args)`` runs ``fabric-ca-client``
    as the registrar. The private keys are written under ``dest`` only."""
    import secrets

    secret = secrets.token_hex(16)
    run("register", "-u", f"https://{url}", "--id.name", name, "--id.secret", secret, "--id.type", id_type)
    msp = dest / "msp"
    run("enroll", "-u", f"https://{name}:{secret}@{url}", "-M", str(msp), "--csr.hosts", ",".join(hosts))
    cacerts = sorted((msp / "cacerts").glob("*.pem"))
    if len(cacerts) != 1:
        raise FabricNetworkError(f"enrollment of {name} at {where}: expected one CA cert, got {cacerts}")
    cacerts[0].rename(msp / "cacerts" / CA_FILE)
    (msp / "config.yaml").write_text(ou_config)
    tmp = dest / "tls-enroll"
    run("enroll", "-u", f"https://{name}:{secret}@{url}", "-M", str(tmp), "--enrollment.profile", "tls",
        "--csr.hosts", ",".join(hosts))
    tls = dest / "tls"
    tls.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(single(tmp / "signcerts", "*.pem"), tls / tls_names[0])
    shutil.copyfile(single(tmp / "keystore", "*_sk"), tls / tls_names[1])
    (tls / tls_names[1]).chmod(0o600)
    shutil.copyfile(single(tmp / "tlscacerts", "*.pem"), tls / "ca.crt")
    shutil.rmtree(tmp)


@dataclass(frozen=True)
class CaOrg:
    """One organisation as its CA sees it; ``i = 0`` is the orderer organisation."""

    i: int
    ca_name: str
    domain: str
    org_dir: Path  #: crypto/{peer,orderer}Organizations/<domain>
    node_kind: str  #: "peer" or "orderer"
    node_host: str
    users: tuple[tuple[str, str], ...]  #: (directory user name, fabric-ca identity type)


def ca_orgs(lay: Layout) -> list[CaOrg]:
    orgs = [CaOrg(0, "ca-orderer", DOMAIN, lay.orderer_org_dir, "orderer", lay.orderer_host,
                   (("Admin", "admin"),))]
    for i in range(1, N_ORGS + 1):
        orgs.append(CaOrg(i, f"ca-org{i}", lay.org_domain(i), lay.org_dir(i), "peer", lay.peer_host(i),
                           (("Admin", "admin"), ("User1", "client"))))
    return orgs


def ca_server_spec(inst: Installation, home: Path, ca_name: str, cn: str, address: str, port: int, ops_port: int,
                   bootstrap_secret: str, log: Path, netns: str | None = None) -> ProcessSpec:
    """A ``fabric-ca-server`` (TLS on, certificate naming ``address`` and ``cn``) bootstrapped with the
    registrar; its CA key stays in ``home``."""
    home.mkdir(parents=True, exist_ok=True)
    hosts = ",".join(dict.fromkeys([address, "localhost", "127.0.0.1", cn]))
    return ProcessSpec(
        argv=(str(inst.binary("fabric-ca-server")), "start", "--home", str(home),
              "-b", f"registrar:{bootstrap_secret}", "--address", address, "--port", str(port),
              "--ca.name", ca_name, "--csr.cn", cn, "--csr.hosts", hosts, "--tls.enabled"),
        cwd=home,
        env={"FABRIC_CA_SERVER_OPERATIONS_LISTENADDRESS": f"{address}:{ops_port}",
             "FABRIC_CA_SERVER_METRICS_PROVIDER": "disabled"},
        log=log, ports=(port,), marker=str(inst.binary("fabric-ca-server")), netns=netns, address=address,
    )


def ca_specs(inst: Installation, lay: Layout, ports: Ports, bootstrap_secret: str) -> dict[str, ProcessSpec]:
    """One ``fabric-ca-server`` per organisation (TLS on), bootstrapped with the registrar."""
    return {org.ca_name: ca_server_spec(inst, lay.d / "ca" / org.ca_name, org.ca_name, f"ca.{org.domain}", "127.0.0.1",
                                        ports.ca(org.i), ports.ca_operations(org.i), bootstrap_secret,
                                        lay.logs / f"{org.ca_name}.log")
            for org in ca_orgs(lay)}


def enroll_org(admin: "Admin", lay: Layout, ports: Ports, org: CaOrg, bootstrap_secret: str) -> None:
    """Register and enroll the node, admin and client identities of one organisation at its CA,
    each with an enrollment (MSP) certificate and a TLS certificate (the CA's ``tls`` profile)."""
    home = lay.d / "ca" / org.ca_name
    ca_cert = home / "ca-cert.pem"
    client_home = lay.d / "ca" / "clients" / org.ca_name
    client_home.mkdir(parents=True, exist_ok=True)
    url = f"127.0.0.1:{ports.ca(org.i)}"
    ca_client = str(admin.inst.binary("fabric-ca-client"))
    env = {"FABRIC_CA_CLIENT_HOME": str(client_home)}
    common = ["--caname", org.ca_name, "--tls.certfiles", str(ca_cert)]

    def run(*args: str) -> None:
        admin.run([ca_client, *args, *common], env=env, retries=5, retry_on=("connection refused",))

    run("enroll", "-u", f"https://registrar:{bootstrap_secret}@{url}", "-M", str(client_home / "msp"))
    ou_config = node_ou_config(CA_FILE)

    def enroll(name: str, id_type: str, dest: Path, hosts: list[str], tls_names: tuple[str, str]) -> None:
        enroll_identity(run, url, name, id_type, dest, hosts, tls_names, ou_config, where=org.ca_name)

    node_dir = org.org_dir / ("orderers" if org.node_kind == "orderer" else "peers") / org.node_host
    enroll(org.node_host.split(".")[0], org.node_kind, node_dir, [org.node_host, "127.0.0.1", "localhost"],
           ("server.crt", "server.key"))
    for user, id_type in org.users:
        enroll(f"{user.lower()}.{org.domain}", id_type, org.org_dir / "users" / f"{user}@{org.domain}",
               [f"{user.lower()}.{org.domain}"], ("client.crt", "client.key"))
    # the organisation's MSP as written into the channel configuration
    msp = org.org_dir / "msp"
    for sub in ("cacerts", "tlscacerts"):
        (msp / sub).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ca_cert, msp / sub / CA_FILE)  # one CA per org issues both enrollment and TLS certs
    (msp / "config.yaml").write_text(ou_config)


def crypto_fabric_ca(d: Path, inst: Installation, lay: Layout, ports: Ports, admin: "Admin",
                     specs: dict[str, ProcessSpec]) -> None:
    """Start every organisation's CA (added to ``specs``), then enroll all identities in parallel."""
    import secrets

    bootstrap_secret = secrets.token_hex(16)
    secret_file = d / "ca" / "registrar.secret"
    secret_file.parent.mkdir(parents=True, exist_ok=True)
    secret_file.write_text(bootstrap_secret + "\n")
    secret_file.chmod(0o600)
    cas = ca_specs(inst, lay, ports, bootstrap_secret)
    specs.update(cas)
    write_specs(d, specs)
    with ThreadPoolExecutor(len(cas)) as pool:
        list(pool.map(lambda n: launch(d, n, cas[n]), cas))
    with ThreadPoolExecutor(len(cas)) as pool:
        list(pool.map(lambda org: enroll_org(admin, lay, ports, org, bootstrap_secret), ca_orgs(lay)))
