"""One member of a consortium in its own folder: an organisation (CA, peer, chaincode servers) or an
orderer node (CA, orderer), run by its own admin on its own host.

Each step here reads and writes that one folder (plus public files it is handed):

* :func:`init_org` / :func:`init_orderer` -- start the member's CA, register and enroll its
  identities (node, ``Admin``, and for an organisation ``User1``), write its node's
  configuration and start it; an organisation also packages its chaincodes (its own
  chaincode servers, on its own host), starts the servers and installs the packages on
  its peer. The private keys are made and kept in the folder.
* :func:`export_bundle` -- the public bundle: MSP (CA and TLS CA certificates, NodeOUs),
  endpoints, an orderer's TLS certificate (its consenter identity). No private key.
* :func:`create_channel` -- for the channel's creator: the genesis block from the bundles.
* :func:`join` -- an orderer's admin joins its node (channel participation API); an
  organisation's admin joins its peer.
* :func:`approve` -- an organisation's admin approves the chaincode definitions.
* :func:`commit` -- the creator commits them, endorsed by every organisation's peer.
* :func:`client_view` -- ``network.json`` for clients over the members' folders.

Folder (``member.json`` says which member it is)::

    consortium.toml  member.json  processes.json  run/  logs/
    ca/server/ (CA key)  ca/client/ (registrar)  ca/registrar.secret
    msp/ (the member's public MSP)   node/{msp,tls}   users/{Admin,User1}/{msp,tls}
    home/ (core.yaml or orderer.yaml, and the ledger)   chaincode/ (packages, link TLS)
"""

from __future__ import annotations

import json
import secrets
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from .admin import Admin
from .chaincode import ccaas_package, chaincode_tls
from .config import (app_org_entry, channel_profile, orderer_node, orderer_org_entry, partition_keepalive_orderer,
                     partition_keepalive_peer, peer_core)
from .consortium import Consortium, ConsortiumError, OrdererSpec, OrgSpec, load_consortium
from .enrollment import CA_FILE, ca_server_spec, enroll_identity, node_ou_config
from .install import FABRIC_VERSION, Installation, installed
from .layout import (CHAINCODE_SEQUENCE, CHAINCODE_SERVER_MODULE, CHAINCODE_VERSION, CHAINCODES, DOMAIN,
                     FABRIC_LOGGING_SPEC, FabricInputError, FabricNetworkError, Layout, identity_dict, input_file,
                     org_number, write_json)
from .ports import Ports, port_open
from .processes import ProcessSpec, launch, read_specs, running_pid, write_specs

MEMBER_MARKER = ".uwbledger-fabric-member"
BUNDLE_KIND = "uwbledger-fabric-bundle"
#: a bundle is a few kB of certificates and endpoints; a larger file is refused unread
MAX_BUNDLE_BYTES = 1 << 20
Say = Callable[[str], None]


@dataclass(frozen=True)
class Member:
    """A member's folder, read back: who it is and where its files are."""

    d: Path
    consortium: Consortium
    kind: str  #: "org" or "orderer"
    name: str  #: "Org3", "orderer2", "acme" (a DNS label)
    netns: str | None  #: the network namespace its processes (and its admin's tools) run in

    @property
    def spec(self) -> OrgSpec | OrdererSpec:
        return self.consortium.org(self.name) if self.kind == "org" else self.consortium.orderer(self.name)

    @property
    def domain(self) -> str:
        return f"{self.name.lower()}.{DOMAIN}"

    @property
    def node_host(self) -> str:
        """The node's TLS server name (also in its certificate beside the host address)."""
        return f"{self.node_name}.{self.domain}"

    @property
    def node_name(self) -> str:
        """The node's process name: an orderer node's name; ``peerN`` for ``Org<N>``, ``peer-<name>`` else."""
        if self.kind != "org":
            return self.name
        n = org_number(self.name)
        return f"peer{n}" if n is not None else f"peer-{self.name.lower()}"

    @property
    def ca_name(self) -> str:
        return f"ca-{self.name.lower()}"

    def user(self, name: str) -> Path:
        return self.d / "users" / name

    def admin(self, inst: Installation) -> Admin:
        return Admin(inst, Layout(self.d), Ports(), netns=self.netns)


def open_member(d: Path) -> Member:
    """The member whose folder is ``d`` (made by :func:`init_org` or :func:`init_orderer`)."""
    path = Path(d) / "member.json"
    if not path.is_file():
        raise FabricInputError(f"{d} is not a consortium member's folder (no member.json): run "
                                 "'uwbledger fabric org-init' or 'orderer-init' first")
    raw = json.loads(path.read_text())
    return Member(Path(d).resolve(), load_consortium(Path(d) / "consortium.toml"), raw["kind"], raw["name"],
                  raw.get("netns"))


def new_folder(d: Path, c: Consortium, marker: str, what: str) -> Path:
    """Create the folder ``d`` (refused if it exists and is not empty) with its ``marker`` file
    (saying ``what`` it holds) and the consortium description ``consortium.toml``; returns it resolved."""
    d = Path(d).resolve()
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise FabricInputError(f"{d} exists and is not an empty folder: {what} must start empty")
    d.mkdir(parents=True, exist_ok=True)
    (d / marker).write_text(f"{what}\n")
    (d / "consortium.toml").write_text(c.to_toml())
    return d


def _new_member(c: Consortium, kind: str, name: str, d: Path, netns: str | None) -> Member:
    """Check the name and the folder (absent or empty), then write the folder's marker and description."""
    c.org(name) if kind == "org" else c.orderer(name)
    d = new_folder(d, c, MEMBER_MARKER, "the files of one member of a uwbledger Fabric consortium")
    write_json(d / "member.json", {"kind": kind, "name": name, "netns": netns})
    for sub in ("logs", "run", "home"):
        (d / sub).mkdir()
    return Member(d, c, kind, name, netns)


def _busy(name: str, host: str, ports: list[int]) -> None:
    busy = [p for p in ports if port_open(p, host)]
    if busy:
        raise FabricNetworkError(f"{name}: ports already in use on {host}: {busy}")


def _start_ca(m: Member, inst: Installation, specs: dict[str, ProcessSpec]) -> Callable[..., Any]:
    """Start the member's CA and enroll the registrar; returns ``run(*args)`` for its CA client."""
    s = m.spec
    secret = secrets.token_hex(16)
    (m.d / "ca").mkdir()
    (m.d / "ca" / "registrar.secret").write_text(secret + "\n")
    (m.d / "ca" / "registrar.secret").chmod(0o600)
    specs[m.ca_name] = ca_server_spec(inst, m.d / "ca" / "server", m.ca_name, f"ca.{m.domain}", s.host, s.ca_port,
                                      s.ca_operations_port, secret, m.d / "logs" / f"{m.ca_name}.log", m.netns)
    write_specs(m.d, specs)
    launch(m.d, m.ca_name, specs[m.ca_name])
    admin = m.admin(inst)
    client_home = m.d / "ca" / "client"
    common = ["--caname", m.ca_name, "--tls.certfiles", str(m.d / "ca" / "server" / "ca-cert.pem")]

    def run(*args: str) -> None:
        admin.run([str(inst.binary("fabric-ca-client")), *args, *common],
                  env={"FABRIC_CA_CLIENT_HOME": str(client_home)}, retries=5, retry_on=("connection refused",))

    run("enroll", "-u", f"https://registrar:{secret}@{s.host}:{s.ca_port}", "-M", str(client_home / "msp"))
    return run


def _enroll(m: Member, run: Callable[..., Any]) -> None:
    """The node's, the admin's (and an organisation's client's) identities; the member's public MSP."""
    ou = node_ou_config(CA_FILE)
    url = f"{m.spec.host}:{m.spec.ca_port}"
    node_type = "peer" if m.kind == "org" else "orderer"
    enroll_identity(run, url, m.node_name, node_type, m.d / "node", list(dict.fromkeys([m.spec.host, m.node_host])),
                    ("server.crt", "server.key"), ou, where=m.ca_name)
    users = (("Admin", "admin"), ("User1", "client")) if m.kind == "org" else (("Admin", "admin"),)
    for user, id_type in users:
        enroll_identity(run, url, f"{user.lower()}.{m.domain}", id_type, m.user(user), [f"{user.lower()}.{m.domain}"],
                        ("client.crt", "client.key"), ou, where=m.ca_name)
    for sub in ("cacerts", "tlscacerts"):
        (m.d / "msp" / sub).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(m.d / "ca" / "server" / "ca-cert.pem", m.d / "msp" / sub / CA_FILE)
    (m.d / "msp" / "config.yaml").write_text(ou)


def _begin(c: Consortium, kind: str, name: str, d: Path, netns: str | None, fabric_home: Path | None, say: Say,
           ports: list[int]) -> tuple[Installation, Member, dict[str, ProcessSpec]]:
    """A new member's folder, its ports checked free, its CA started and its identities enrolled."""
    inst = installed(fabric_home)
    if not inst.has_fabric_ca:
        raise FabricNetworkError("fabric-ca-server/-client are not installed (see 'uwbledger fabric install')")
    _busy(name, (c.org(name) if kind == "org" else c.orderer(name)).host, ports)  # before anything is written
    m = _new_member(c, kind, name, d, netns)
    specs: dict[str, ProcessSpec] = {}
    say(f"{name}: CA on {m.spec.host}:{m.spec.ca_port}, enrolling its identities")
    _enroll(m, _start_ca(m, inst, specs))
    return inst, m, specs


def init_org(c: Consortium, name: str, d: Path, *, netns: str | None = None, fabric_home: Path | None = None,
             say: Say = lambda _m: None) -> Member:
    """An organisation's admin, on its host: CA, identities, peer, chaincode servers, packages installed."""
    s = c.org(name)
    inst, m, specs = _begin(c, "org", name, d, netns, fabric_home, say, [
        s.ca_port, s.peer_port, s.peer_operations_port, *(s.chaincode_port + k for k in range(len(CHAINCODES)))])
    cfg = peer_core(inst, peer_id=m.node_host, msp_id=s.msp_id, host=s.host, port=s.peer_port,
                    chaincode_port=s.peer_chaincode_port, operations_port=s.peer_operations_port,
                    tls=m.d / "node" / "tls", msp_dir=m.d / "node" / "msp", home=m.d / "home")
    partition_keepalive_peer(cfg)
    (m.d / "home" / "core.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    specs[m.node_name] = ProcessSpec(
        argv=(str(inst.binary("peer")), "node", "start"), cwd=m.d / "home",
        env={"FABRIC_CFG_PATH": str(m.d / "home"), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
        log=m.d / "logs" / f"{m.node_name}.log", ports=(s.peer_port, s.peer_operations_port),
        marker=str(inst.binary("peer")), netns=netns, address=s.host)
    write_specs(m.d, specs)
    say(f"{name}: peer on {s.peer_endpoint}")
    launch(m.d, m.node_name, specs[m.node_name])
    _org_chaincodes(m, inst, specs, say)
    return m


def _org_chaincodes(m: Member, inst: Installation, specs: dict[str, ProcessSpec], say: Say) -> None:
    """Package each chaincode for this organisation's own servers, start them, install on its peer."""
    s = m.spec
    assert isinstance(s, OrgSpec)
    cc_dir = m.d / "chaincode"
    tls = chaincode_tls(cc_dir / "tls", tuple(dict.fromkeys([s.host, "localhost"])))
    packages: dict[str, Any] = {}
    for k, cc in enumerate(CHAINCODES):
        address = s.chaincode_endpoint(k)
        label, pkg_id = ccaas_package(cc, address, cc_dir / f"{cc}.tar.gz", tls)
        packages[cc] = {"label": label, "package_id": pkg_id, "address": address, "package": str(cc_dir / f"{cc}.tar.gz")}
        specs[cc] = ProcessSpec(
            argv=(sys.executable, "-m", CHAINCODE_SERVER_MODULE, "--chaincode", cc, "--address", address,
                  "--package-id", pkg_id, "--tls-cert", str(tls["server_cert"]), "--tls-key", str(tls["server_key"]),
                  "--client-ca", str(tls["ca"])),
            cwd=m.d, env={"PYTHONUNBUFFERED": "1"}, log=m.d / "logs" / f"{cc}.log", ports=(s.chaincode_port + k,),
            marker=CHAINCODE_SERVER_MODULE, netns=m.netns, address=s.host)
    write_specs(m.d, specs)
    write_json(cc_dir / "packages.json", packages)
    say(f"{m.name}: chaincode servers on {s.host}:{s.chaincode_port}..; installing on its peer")
    for cc in CHAINCODES:
        launch(m.d, cc, specs[cc])
    admin = m.admin(inst)
    for cc in CHAINCODES:
        admin.install(peer_env(m), packages[cc]["package"])


def peer_env(m: Member, user: str = "Admin") -> dict[str, str]:
    """The ``peer`` CLI acting as the organisation's ``user`` against its own peer."""
    s = m.consortium.org(m.name)
    return {"FABRIC_CFG_PATH": str(m.d / "home"), "CORE_PEER_LOCALMSPID": s.msp_id,
            "CORE_PEER_MSPCONFIGPATH": str(m.user(user) / "msp"), "CORE_PEER_ADDRESS": s.peer_endpoint,
            "CORE_PEER_TLS_ENABLED": "true", "CORE_PEER_TLS_ROOTCERT_FILE": str(m.d / "node" / "tls" / "ca.crt")}


def init_orderer(c: Consortium, name: str, d: Path, *, netns: str | None = None, fabric_home: Path | None = None,
                 say: Say = lambda _m: None) -> Member:
    """An orderer node's admin, on its host: CA, node and admin identities, the orderer (no channel yet)."""
    s = c.orderer(name)
    inst, m, specs = _begin(c, "orderer", name, d, netns, fabric_home, say,
                            [s.ca_port, s.port, s.admin_port, s.operations_port])
    cfg = yaml.safe_load((inst.config_dir / "orderer.yaml").read_text())
    orderer_node(cfg, tls=m.d / "node" / "tls", msp_dir=m.d / "node" / "msp", home=m.d / "home", address=s.host,
                 port=s.port, admin=s.admin_endpoint, operations=f"{s.host}:{s.operations_port}",
                 admin_client_ca=m.user("Admin") / "tls" / "ca.crt", msp_id=s.msp_id)
    cfg["Metrics"]["Provider"] = "prometheus"  # consensus_etcdraft_is_leader tells who leads
    partition_keepalive_orderer(cfg)
    (m.d / "home" / "orderer.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    specs[name] = ProcessSpec(
        argv=(str(inst.binary("orderer")),), cwd=m.d / "home",
        env={"FABRIC_CFG_PATH": str(m.d / "home"), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
        log=m.d / "logs" / f"{name}.log", ports=(s.port, s.admin_port, s.operations_port),
        marker=str(inst.binary("orderer")), netns=netns, address=s.host)
    write_specs(m.d, specs)
    say(f"{name}: orderer on {s.endpoint} (admin {s.admin_endpoint})")
    launch(m.d, name, specs[name])
    return m


# -- public bundles ---------------------------------------------------------------------


def export_bundle(d: Path) -> dict[str, Any]:
    """The member's public bundle: MSP certificates, endpoints (and an orderer's consenter TLS certificate)."""
    m = open_member(d)
    s = m.spec
    msp = {"cacerts": (m.d / "msp" / "cacerts" / CA_FILE).read_text(),
           "tlscacerts": (m.d / "msp" / "tlscacerts" / CA_FILE).read_text(),
           "config.yaml": (m.d / "msp" / "config.yaml").read_text()}
    bundle: dict[str, Any] = {"kind": BUNDLE_KIND, "member": m.kind, "name": m.name, "msp_id": s.msp_id,
                              "fabric_version": FABRIC_VERSION, "msp": msp, "host_override": m.node_host,
                              "ca": {"endpoint": f"{s.host}:{s.ca_port}"}}
    if isinstance(s, OrgSpec):
        bundle["peer"] = {"endpoint": s.peer_endpoint, "operations": f"{s.host}:{s.peer_operations_port}",
                          "anchor": [s.host, s.peer_port]}
    else:
        bundle["orderer"] = {"endpoint": s.endpoint, "admin_endpoint": s.admin_endpoint,
                             "operations": f"{s.host}:{s.operations_port}", "host": s.host, "port": s.port,
                             "tls_cert": (m.d / "node" / "tls" / "server.crt").read_text()}
    return bundle


def write_bundle(d: Path, out: Path) -> Path:
    """Write :func:`export_bundle` of the member in ``d`` to ``out`` (JSON)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, export_bundle(d))
    return out


def read_bundle(path: Path) -> dict[str, Any]:
    """A bundle file, checked for its kind and for the absence of any private key."""
    path = input_file(path, "bundle", MAX_BUNDLE_BYTES, "a member's bundle")
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FabricInputError(f"{path}: not a readable bundle: {exc}") from None
    if not isinstance(raw, dict) or raw.get("kind") != BUNDLE_KIND or raw.get("member") not in ("org", "orderer"):
        raise FabricInputError(f"{path}: not a uwbledger Fabric member bundle")
    if "PRIVATE KEY" in json.dumps(raw):
        raise FabricInputError(f"{path}: a bundle must not carry a private key")
    return raw


def check_org_bundle(b: dict[str, Any], where: str) -> tuple[str, str, int]:
    """An organisation's bundle (from :func:`read_bundle`) checked field by field before anything of it
    reaches a channel configuration: name, MSP id, anchor peer, the MSP's certificates and NodeOUs.
    Returns ``(msp_id, anchor host, anchor port)``; raises :class:`FabricInputError` naming the field."""
    from cryptography import x509

    from .consortium import _MSP_RE, _ORG_RE, _host, _port

    if b["member"] != "org":
        raise FabricInputError(f"{where}: {b.get('name')!r} is an orderer node's bundle: an organisation joins")
    for key, pattern, what in (("name", _ORG_RE, "a DNS label"), ("msp_id", _MSP_RE, "an MSP id")):
        if not isinstance(b.get(key), str) or not pattern.fullmatch(b[key]):
            raise FabricInputError(f"{where}: {key} must be {what}, not {b.get(key)!r}")
    anchor = (b.get("peer") or {}).get("anchor") if isinstance(b.get("peer"), dict) else None
    if not isinstance(anchor, list) or len(anchor) != 2:
        raise FabricInputError(f"{where}: peer.anchor must be [host, port], not {anchor!r}")
    try:
        host = _host({"host": anchor[0]}, "host", "peer.anchor.")
        port = _port({"port": anchor[1]}, "port", "peer.anchor.", 0)
    except ConsortiumError as exc:
        raise FabricInputError(f"{where}: {exc}") from None
    msp = b.get("msp")
    if not isinstance(msp, dict):
        raise FabricInputError(f"{where}: msp must be a table of the MSP's files")
    for sub in ("cacerts", "tlscacerts"):
        try:
            x509.load_pem_x509_certificate(str(msp.get(sub)).encode())
        except ValueError:
            raise FabricInputError(f"{where}: msp.{sub} is not a PEM certificate") from None
    try:
        ou = yaml.safe_load(str(msp.get("config.yaml")))
    except yaml.YAMLError:
        ou = None
    if not isinstance(ou, dict) or not isinstance(ou.get("NodeOUs"), dict):
        raise FabricInputError(f"{where}: msp.config.yaml is not an MSP configuration with NodeOUs")
    return b["msp_id"], host, port


def bundle_msp(bundle: dict[str, Any], dest: Path) -> Path:
    """A member's MSP folder (as configtxgen and the peer CLI read it) from its bundle."""
    for sub in ("cacerts", "tlscacerts"):
        (dest / sub).mkdir(parents=True, exist_ok=True)
        (dest / sub / CA_FILE).write_text(bundle["msp"][sub])
    (dest / "config.yaml").write_text(bundle["msp"]["config.yaml"])
    return dest


# -- the channel ------------------------------------------------------------------------


@dataclass(frozen=True)
class Channel:
    """A channel folder as handed to every admin: the genesis block and the members' public bundles."""

    d: Path
    name: str
    bundles: dict[str, dict[str, Any]]  #: member name -> bundle

    @property
    def block(self) -> Path:
        return self.d / f"{self.name}.block"

    def msp(self, member: str) -> Path:
        return self.d / "msp" / member

    def orgs(self) -> list[dict[str, Any]]:
        return [b for b in self.bundles.values() if b["member"] == "org"]

    def orderers(self) -> list[dict[str, Any]]:
        return [b for b in self.bundles.values() if b["member"] == "orderer"]

    def orderer_tls_ca(self, name: str) -> Path:
        return self.msp(name) / "tlscacerts" / CA_FILE


def open_channel(d: Path) -> Channel:
    """The channel folder made by :func:`create_channel`."""
    d = Path(d).resolve()
    path = d / "channel.json"
    if not path.is_file():
        raise FabricInputError(f"{d} is not a channel folder (no channel.json): the channel's creator makes it "
                                 "with 'uwbledger fabric channel-create'")
    raw = json.loads(path.read_text())
    bundles = {n: read_bundle(d / "bundles" / f"{n}.json") for n in raw["members"]}
    ch = Channel(d, raw["channel"], bundles)
    if not ch.block.is_file():
        raise FabricNetworkError(f"{ch.block} is missing")
    return ch


def create_channel(c: Consortium, bundle_files: list[Path], out: Path, *, fabric_home: Path | None = None,
                   say: Say = lambda _m: None) -> Channel:
    """The channel creator: from every member's bundle, the channel folder with the genesis block.

    The bundles must be exactly the consortium's members (by name and MSP id). Every orderer
    node is a consenter (its bundle's TLS certificate); every organisation's peer is its anchor peer.
    """
    inst = installed(fabric_home)
    bundles: dict[str, dict[str, Any]] = {}
    for f in bundle_files:
        b = read_bundle(Path(f))
        if b["name"] in bundles:
            raise FabricInputError(f"{f}: a second bundle of {b['name']}")
        bundles[b["name"]] = b
    want = {o.name: o.msp_id for o in c.orgs} | {n.name: n.msp_id for n in c.orderers}
    have = {n: b["msp_id"] for n, b in bundles.items()}
    if have != want:
        missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
        wrong = sorted(n for n in set(want) & set(have) if want[n] != have[n])
        raise FabricInputError(f"the bundles do not match the consortium: missing {missing}, not members {extra}, "
                                 f"other MSP id {wrong}")
    out = Path(out).resolve()
    if out.exists() and any(out.iterdir()):
        raise FabricInputError(f"{out} exists and is not empty")
    for sub in ("bundles", "msp", "logs"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for n, b in bundles.items():
        write_json(out / "bundles" / f"{n}.json", b)
        bundle_msp(b, out / "msp" / n)
    ch = Channel(out, c.channel, bundles)
    _genesis(c, ch, inst, say)
    write_json(out / "channel.json", {"channel": c.channel, "members": list(want)})
    return ch


def _genesis(c: Consortium, ch: Channel, inst: Installation, say: Say) -> None:
    """configtx.yaml from the bundles, then ``configtxgen -outputBlock``."""
    consenters = []
    orderer_orgs = []
    for n in c.orderers:
        cert = ch.d / "consenters" / f"{n.name}.crt"
        cert.parent.mkdir(exist_ok=True)
        cert.write_text(ch.bundles[n.name]["orderer"]["tls_cert"])
        consenters.append((n.host, n.port, cert))
        orderer_orgs.append(orderer_org_entry(n.msp_id, ch.msp(n.name), [n.endpoint]))
    app = [app_org_entry(o.msp_id, ch.msp(o.name), (o.host, o.peer_port)) for o in c.orgs]
    doc = channel_profile(orderer_orgs, app, consenters, c.batch_timeout, c.max_message_count,
                          endorsement=f"{c.endorsement} Endorsement",
                          lifecycle_endorsement=f"{c.lifecycle_endorsement} Endorsement")
    ctx = ch.d / "configtx"
    ctx.mkdir(exist_ok=True)
    (ctx / "configtx.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    say(f"genesis block of {c.channel}: {len(c.orgs)} organisations, {len(c.orderers)} etcdraft consenters, "
        f"{c.endorsement} endorsement")
    Admin(inst, Layout(ch.d), Ports()).run(
        [str(inst.binary("configtxgen")), "-profile", "UwbChannel", "-outputBlock", str(ch.block),
         "-channelID", c.channel, "-configPath", str(ctx)])


def osnadmin(m: Member, inst: Installation, *args: str) -> dict[str, Any]:
    """``osnadmin channel ARGS`` as the orderer's own admin against its own node (mutual TLS)."""
    s = m.consortium.orderer(m.name)
    tls = m.user("Admin") / "tls"
    out = m.admin(inst).run(
        [str(inst.binary("osnadmin")), "channel", *args, "-o", s.admin_endpoint,
         "--ca-file", str(m.d / "node" / "tls" / "ca.crt"), "--client-cert", str(tls / "client.crt"),
         "--client-key", str(tls / "client.key")], retries=10, retry_on=("connection refused",))
    return json.loads(out[out.index("{"):out.rindex("}") + 1]) if "{" in out else {}


def join(d: Path, channel_dir: Path, *, fabric_home: Path | None = None, timeout_s: float = 120.0) -> None:
    """The member's admin joins its node to the channel: an orderer by the channel participation
    API (then waits until it is an active consenter), a peer with ``peer channel join`` (an
    organisation added later by a configuration update then waits until its peer has caught up)."""
    m, ch, inst = open_member(d), open_channel(channel_dir), installed(fabric_home)
    if m.kind == "orderer":
        s = m.consortium.orderer(m.name)
        m.admin(inst).join_orderer(s.admin_endpoint, m.d / "node" / "tls" / "ca.crt", m.user("Admin") / "tls",
                                   ch.name, ch.block, timeout_s=timeout_s)
        return
    m.admin(inst).join_peer(peer_env(m), ch.block)
    if m.name not in ch.bundles:  # joined by a configuration update after the channel began
        _wait_caught_up(m, ch, inst, timeout_s)


def _wait_caught_up(m: Member, ch: Channel, inst: Installation, timeout_s: float) -> None:
    """Until the member's peer holds the ordering service's newest block (from the genesis block
    it replays the chain; it knows its own admin once it has the block that added its organisation)."""
    import tempfile

    admin, env = m.admin(inst), peer_env(m)
    peer = str(inst.binary("peer"))
    with tempfile.TemporaryDirectory(prefix="uwbledger-join-") as tmp:
        newest = Path(tmp) / "newest.block"
        admin.run([peer, "channel", "fetch", "newest", str(newest), "-c", ch.name, *_orderer_args(ch)], env=env,
                  retries=20, retry_on=("SERVICE_UNAVAILABLE", "FORBIDDEN", "connection refused", "Unavailable"))
        admin.run([str(inst.binary("configtxlator")), "proto_decode", "--input", str(newest), "--type",
                   "common.Block", "--output", str(Path(tmp) / "newest.json")])
        target = int(json.loads((Path(tmp) / "newest.json").read_text())["header"]["number"]) + 1
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            out = admin.run([peer, "channel", "getinfo", "-c", ch.name], env=env, timeout=30.0)
            if int(json.loads(out[out.index("{"):out.rindex("}") + 1])["height"]) >= target:
                return
        except FabricNetworkError as exc:
            if "access denied" not in str(exc):
                raise
        if time.monotonic() > deadline:
            raise FabricNetworkError(f"{m.name}'s peer did not reach height {target} within {timeout_s:.0f} s")
        time.sleep(0.25)


def _orderer_args(ch: Channel, k: int = 0) -> list[str]:
    b = ch.orderers()[k % len(ch.orderers())]
    return ["-o", b["orderer"]["endpoint"], "--tls", "--cafile", str(ch.orderer_tls_ca(b["name"]))]


def _definition(ch: Channel) -> list[str]:
    return ["--channelID", ch.name, "--version", CHAINCODE_VERSION, "--sequence", str(CHAINCODE_SEQUENCE)]


def approve(d: Path, channel_dir: Path, *, fabric_home: Path | None = None) -> None:
    """The organisation's admin approves each chaincode definition with its own package id."""
    m, ch, inst = open_member(d), open_channel(channel_dir), installed(fabric_home)
    if m.kind != "org":
        raise FabricNetworkError(f"{m.name} is an orderer node: only organisations approve chaincodes")
    packages = json.loads((m.d / "chaincode" / "packages.json").read_text())
    k = m.consortium.orgs.index(m.consortium.org(m.name))  # spread the organisations over the orderers
    for cc in CHAINCODES:
        m.admin(inst).approve(peer_env(m), _orderer_args(ch, k), _definition(ch), cc, packages[cc]["package_id"])


def commit(d: Path, channel_dir: Path, *, fabric_home: Path | None = None, timeout_s: float = 120.0) -> None:
    """The creator (an organisation's admin) commits each definition once every organisation approved it,
    endorsed by every organisation's peer."""
    m, ch, inst = open_member(d), open_channel(channel_dir), installed(fabric_home)
    if m.kind != "org":
        raise FabricNetworkError(f"{m.name} is an orderer node: an organisation's admin commits chaincodes")
    peers: list[str] = []
    for b in ch.orgs():
        peers += ["--peerAddresses", b["peer"]["endpoint"],
                  "--tlsRootCertFiles", str(ch.msp(b["name"]) / "tlscacerts" / CA_FILE)]
    for cc in CHAINCODES:
        m.admin(inst).commit(peer_env(m), _orderer_args(ch), _definition(ch), cc, peers,
                             {b["msp_id"] for b in ch.orgs()}, timeout_s=timeout_s)


def wait_committed(d: Path, channel_dir: Path, *, fabric_home: Path | None = None, timeout_s: float = 120.0) -> None:
    """The organisation's own peer lists every chaincode definition as committed."""
    m, ch, inst = open_member(d), open_channel(channel_dir), installed(fabric_home)
    admin = m.admin(inst)
    deadline = time.monotonic() + timeout_s
    for cc in CHAINCODES:
        while True:
            try:
                admin.run([str(inst.binary("peer")), "lifecycle", "chaincode", "querycommitted", "--channelID",
                           ch.name, "--name", cc], env=peer_env(m), timeout=30.0)
                break
            except FabricNetworkError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.25)


# -- what clients read ------------------------------------------------------------------


def _org_entry(m: Member) -> dict[str, Any]:
    s = m.consortium.org(m.name)
    packages = json.loads((m.d / "chaincode" / "packages.json").read_text())
    return {
        "msp_id": s.msp_id, "member_dir": str(m.d), "netns": m.netns,
        "ca": {"name": m.ca_name, "endpoint": f"{s.host}:{s.ca_port}",
               "tls_ca_cert": str(m.d / "ca" / "server" / "ca-cert.pem")},
        "peer": {"name": m.node_name, "endpoint": s.peer_endpoint, "tls_ca_cert": str(m.d / "node" / "tls" / "ca.crt"),
                 "host_override": m.node_host, "operations": f"{s.host}:{s.peer_operations_port}",
                 "cfg_dir": str(m.d / "home")},
        "admin": identity_dict(s.msp_id, m.user("Admin")),
        "client": identity_dict(s.msp_id, m.user("User1")),
        "package_ids": {cc: p["package_id"] for cc, p in packages.items()},
    }


def _orderer_entry(m: Member) -> dict[str, Any]:
    s = m.consortium.orderer(m.name)
    return {"name": m.name, "endpoint": s.endpoint, "tls_ca_cert": str(m.d / "node" / "tls" / "ca.crt"),
            "host_override": m.node_host, "admin_endpoint": s.admin_endpoint,
            "operations": f"{s.host}:{s.operations_port}", "msp_id": s.msp_id, "member_dir": str(m.d),
            "netns": m.netns, "admin": identity_dict(s.msp_id, m.user("Admin")),
            "batch_timeout": m.consortium.batch_timeout, "max_message_count": m.consortium.max_message_count,
            "ca": {"name": m.ca_name, "endpoint": f"{s.host}:{s.ca_port}",
                   "tls_ca_cert": str(m.d / "ca" / "server" / "ca-cert.pem")}}


def _orderer_from_bundle(ch: Channel, b: dict[str, Any], c: Consortium) -> dict[str, Any]:
    """An orderer's client-view entry from its public bundle (no admin identity)."""
    o = b["orderer"]
    return {"name": b["name"], "endpoint": o["endpoint"], "tls_ca_cert": str(ch.orderer_tls_ca(b["name"])),
            "host_override": b["host_override"], "admin_endpoint": o["admin_endpoint"], "operations": o["operations"],
            "msp_id": b["msp_id"], "admin": None, "batch_timeout": c.batch_timeout,
            "max_message_count": c.max_message_count}


def client_view(out: Path, member_dirs: list[Path], channel_dir: Path, *, fabric_home: Path | None = None) -> Path:
    """``out/network.json`` over the given members' folders (their identities and nodes), so that
    :func:`~uwbledger.ledger.fabric.info.load_network` and the ledger session work on it: each
    organisation's clients use its own peer; the gateway finds the others by discovery.

    An organisation's own view passes only its folder (the orderers are then read from the
    channel folder's bundles, without an admin identity); a simulation of every organisation's
    robots passes every folder.
    """
    inst = installed(fabric_home)
    ch = open_channel(channel_dir)
    members = [open_member(p) for p in member_dirs]
    orgs = {m.name: _org_entry(m) for m in members if m.kind == "org"}
    if not orgs:
        raise FabricNetworkError("a client view needs at least one organisation's folder")
    c = members[0].consortium
    orderers = ([_orderer_entry(m) for m in members if m.kind == "orderer"]
                or [_orderer_from_bundle(ch, b, c) for b in ch.orderers()])
    first = next(iter(orgs.values()))
    chaincodes = {cc: {"label": f"{cc}_{CHAINCODE_VERSION}", "version": CHAINCODE_VERSION,
                       "sequence": CHAINCODE_SEQUENCE, "package_id": first["package_ids"][cc],
                       "address": c.org(next(iter(orgs))).chaincode_endpoint(k), "tls": True, "pid": None}
                  for k, cc in enumerate(CHAINCODES)}
    raw = {"channel": ch.name, "fabric_version": FABRIC_VERSION, "bin_dir": str(inst.bin_dir),
           "fabric_home": str(inst.home), "port_base": 0, "crypto": "fabric-ca", "layout": "consortium",
           "endorsement_policy": f"{c.endorsement} Endorsement",
           "endorsement_policy_reference": "/Channel/Application/Endorsement",
           "channel_dir": str(ch.d), "orderer": orderers[0], "orderers": orderers, "orgs": orgs,
           "chaincodes": chaincodes}
    out = Path(out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    write_json(out / "network.json", raw)
    return out / "network.json"


def member_processes(d: Path) -> dict[str, ProcessSpec]:
    """The member's processes (``processes.json`` in its folder), by name."""
    return read_specs(Path(d))


def start_member(d: Path) -> list[str]:
    """Start every stopped process of the member from its folder (CA, then its node, then its
    chaincode servers); its ledger, keys and configuration are the files already there.
    Returns the names started."""
    d = Path(d)
    specs = read_specs(d)
    order = sorted(specs, key=lambda n: (0 if n.startswith("ca-") else 2 if n in CHAINCODES else 1, n))
    started = []
    for name in order:
        if running_pid(d, name, specs[name]) is None:
            launch(d, name, specs[name])
            started.append(name)
    return started


__all__ = ["Channel", "ConsortiumError", "Member", "approve", "bundle_msp", "check_org_bundle", "client_view", "commit",
           "create_channel", "export_bundle", "init_orderer", "init_org", "join", "member_processes", "new_folder",
           "open_channel", "open_member",
           "osnadmin", "read_bundle", "start_member", "wait_committed", "write_bundle"]
