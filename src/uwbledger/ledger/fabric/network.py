"""A real Hyperledger Fabric v2.5 network of native processes on 127.0.0.1.

Topology (one channel, ``uwbchannel``):

* one orderer (etcdraft, single consenter), joined with the channel
  participation API (``osnadmin channel join``; no system channel), TLS on;
* six organisations ``Org1..Org6`` (MSP ids ``Org1MSP..Org6MSP``), one peer
  each (``peer1..peer6``), every peer its organisation's anchor peer, NodeOUs
  enabled (admin / client / peer / orderer OUs), TLS on;
* the chaincodes ``pathtracking`` and ``roleallocation`` as chaincode as a
  service: the peers have ``vm.endpoint`` blank and only the ``ccaas``
  external builder; each chaincode is one Python server process
  (``python -m uwbledger.ledger.fabric.chaincode_server``) that the peers dial;
  endorsement policy ``/Channel/Application/Endorsement`` = ``MAJORITY
  Endorsement`` (4 of 6 organisations).

Crypto material comes from one ``fabric-ca-server`` per organisation
(``ca-org1`` .. ``ca-org6``, ``ca-orderer``) when fabric-ca was built by
``uwbledger fabric install``, otherwise from ``cryptogen`` (same directory
layout; ``network.json`` says which). All configuration is generated here from Fabric's sampleconfig
files (installed by :mod:`uwbledger.ledger.fabric.install`), overriding paths,
ports, TLS, NodeOUs and builders.

State directory layout (default ``~/.local/state/uwbledger/fabric-network``,
``$UWBLEDGER_FABRIC_DIR`` or ``--dir``)::

    network.json     everything a client needs (read it with load_network)
    processes.json   how to (re)start each process
    run/NAME.pid     pid of each running process
    logs/NAME.log    each process's log; logs/admin.log: every CLI call made
    crypto/ config/ channel/ chaincode/ orderer/ peers/

Process names: ``orderer``, ``peer1`` .. ``peer6``, ``pathtracking``,
``roleallocation`` (the chaincode servers), ``ca-org1`` .. ``ca-org6``,
``ca-orderer`` (with fabric-ca).
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml

from .install import FABRIC_VERSION, Installation, installed

CHANNEL = "uwbchannel"
N_ORGS = 6
CHAINCODES = ("pathtracking", "roleallocation", "trust")
CHAINCODE_VERSION = "1.0"
CHAINCODE_SEQUENCE = 1
DOMAIN = "uwbledger.local"
ENDORSEMENT_POLICY = "MAJORITY Endorsement"
ENDORSEMENT_POLICY_REF = "/Channel/Application/Endorsement"
#: Orderer batching tuned for latency: cut a block after this long (or MaxMessageCount txs).
DEFAULT_BATCH_TIMEOUT = "5ms"
DEFAULT_MAX_MESSAGE_COUNT = 6
DEFAULT_PORT_BASE = 17000
DEFAULT_DIR_DISPLAY = "~/.local/state/uwbledger/fabric-network"
CHAINCODE_SERVER_MODULE = "uwbledger.ledger.fabric.chaincode_server"
STATE_MARKER = ".uwbledger-fabric-network"
#: Log level of the orderer and peers: nothing per transaction (at "info" every
#: block and every gateway call is logged, a measurable share of a peer's CPU).
FABRIC_LOGGING_SPEC = os.environ.get("UWBLEDGER_FABRIC_LOGGING_SPEC", "warning")
#: How long a process may take to start listening before up() gives up (seconds).
READY_TIMEOUT_S = 60.0


class FabricNetworkError(RuntimeError):
    """The network could not be brought up / down / inspected; the message says why."""


def state_dir(directory: str | os.PathLike[str] | None = None) -> Path:
    """Resolve the state directory: argument, ``$UWBLEDGER_FABRIC_DIR``, or the default."""
    if directory:
        return Path(directory).expanduser().resolve()
    env = os.environ.get("UWBLEDGER_FABRIC_DIR")
    if env:
        return Path(env).expanduser().resolve()
    return Path.home() / ".local" / "state" / "uwbledger" / "fabric-network"


# --------------------------------------------------------------------------
# Ports
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Ports:
    """The port block; every listener binds 127.0.0.1 only."""

    base: int = DEFAULT_PORT_BASE

    @property
    def orderer(self) -> int:
        return self.base + 50

    @property
    def orderer_admin(self) -> int:
        return self.base + 53

    @property
    def orderer_operations(self) -> int:
        return self.base + 443

    def peer(self, i: int) -> int:
        """Peer ``i`` (1..6) gRPC (and gossip) port."""
        return self.base + 51 + 100 * i

    def peer_chaincode(self, i: int) -> int:
        return self.peer(i) + 1

    def peer_operations(self, i: int) -> int:
        return self.peer(i) + 2

    def chaincode_server(self, k: int) -> int:
        return self.base + 900 + k

    def ca(self, i: int) -> int:
        """fabric-ca-server of organisation ``i`` (1..6); ``i = 0``: the orderer organisation's CA."""
        return self.base + 54 + 100 * i

    def ca_operations(self, i: int) -> int:
        return self.ca(i) + 1

    def all(self) -> list[int]:
        ports = [self.orderer, self.orderer_admin, self.orderer_operations]
        for i in range(1, N_ORGS + 1):
            ports += [self.peer(i), self.peer_chaincode(i), self.peer_operations(i)]
        ports += [self.chaincode_server(k) for k in range(len(CHAINCODES))]
        ports += [p for i in range(N_ORGS + 1) for p in (self.ca(i), self.ca_operations(i))]
        return ports


def free_port_base(candidates: Iterable[int]) -> int:
    """The first port base among ``candidates`` whose whole block is free on 127.0.0.1.

    For test sessions and benchmarks that may run side by side on one machine.
    (Another program can still take a port between this check and ``up``; ``up``
    then fails with the port named.)
    """
    tried = []
    low, high = ephemeral_port_range()
    for base in candidates:
        tried.append(base)
        ports = Ports(base).all()
        if any(low <= p <= high for p in ports):
            # The kernel hands these ports out as source ports of outgoing connections: a peer
            # dialling a not-yet-listening neighbour on such a port can end up connected to itself
            # (TCP self-connect), which then holds the port (seen in CI: gossip "bad certificate",
            # approvals never committed). Never place a network there.
            continue
        if not any(_port_open(p) for p in ports):
            return base
    raise FabricNetworkError(f"no free port block among bases {tried} outside the ephemeral port range "
                             f"{low}-{high}")


def ephemeral_port_range() -> tuple[int, int]:
    """The kernel's range of ephemeral (automatic source) ports; Linux's default where unreadable."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[:2]
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


# --------------------------------------------------------------------------
# network.json
# --------------------------------------------------------------------------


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
    admin: Identity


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
                          o["operations"], o["msp_id"], _identity(o["admin"]))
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


# --------------------------------------------------------------------------
# Paths of the generated material
# --------------------------------------------------------------------------


class _Layout:
    def __init__(self, d: Path) -> None:
        self.d = d
        self.crypto = d / "crypto"
        self.config = d / "config"
        self.channel = d / "channel"
        self.chaincode = d / "chaincode"
        self.logs = d / "logs"
        self.run = d / "run"

    def org_domain(self, i: int) -> str:
        return f"org{i}.{DOMAIN}"

    def peer_host(self, i: int) -> str:
        return f"peer{i}.{self.org_domain(i)}"

    def org_dir(self, i: int) -> Path:
        return self.crypto / "peerOrganizations" / self.org_domain(i)

    def peer_dir(self, i: int) -> Path:
        return self.org_dir(i) / "peers" / self.peer_host(i)

    def user_dir(self, i: int, user: str) -> Path:
        return self.org_dir(i) / "users" / f"{user}@{self.org_domain(i)}"

    @property
    def orderer_org_dir(self) -> Path:
        return self.crypto / "ordererOrganizations" / DOMAIN

    @property
    def orderer_host(self) -> str:
        return f"orderer.{DOMAIN}"

    @property
    def orderer_node_dir(self) -> Path:
        return self.orderer_org_dir / "orderers" / self.orderer_host

    @property
    def orderer_admin_dir(self) -> Path:
        return self.orderer_org_dir / "users" / f"Admin@{DOMAIN}"

    def peer_home(self, i: int) -> Path:
        return self.d / "peers" / f"peer{i}"

    @property
    def orderer_home(self) -> Path:
        return self.d / "orderer"

    @property
    def block(self) -> Path:
        return self.channel / f"{CHANNEL}.block"


def _single(directory: Path, pattern: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise FabricNetworkError(f"expected exactly one {pattern} in {directory}, found {len(found)}")
    return found[0]


def _identity_dict(msp_id: str, user_dir: Path) -> dict[str, str]:
    msp = user_dir / "msp"
    return {
        "msp_id": msp_id,
        "msp_dir": str(msp),
        "cert": str(_single(msp / "signcerts", "*.pem")),
        "key": str(_single(msp / "keystore", "*_sk")),
        "tls_cert": str(user_dir / "tls" / "client.crt"),
        "tls_key": str(user_dir / "tls" / "client.key"),
    }


# --------------------------------------------------------------------------
# Process management
# --------------------------------------------------------------------------


def _clean_env() -> dict[str, str]:
    """The parent environment without Fabric variables that would override generated config."""
    return {
        k: v for k, v in os.environ.items()
        if not k.startswith(("CORE_", "ORDERER_", "FABRIC_CFG_PATH", "FABRIC_LOGGING_SPEC", "CONFIGTX_"))
    }


def _read_specs(d: Path) -> dict[str, dict[str, Any]]:
    path = d / "processes.json"
    if not path.is_file():
        raise FabricNetworkError(f"{path} does not exist: no network was brought up in {d}")
    return json.loads(path.read_text())


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False))
    tmp.replace(path)


def _pid_alive(pid: int, marker: str) -> bool:
    """True if ``pid`` runs and its command line contains ``marker`` (guards against pid reuse)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    if state == b"Z":
        return False
    return marker in cmdline


def _running_pid(d: Path, name: str, spec: dict[str, Any]) -> int | None:
    pid_file = d / "run" / f"{name}.pid"
    if not pid_file.is_file():
        return None
    try:
        pid = int(pid_file.read_text().strip())
    except ValueError:
        return None
    return pid if _pid_alive(pid, spec["marker"]) else None


def _log_tail(path: Path, lines: int = 40) -> str:
    if not path.is_file():
        return f"(no log at {path})"
    text = path.read_text(errors="replace").splitlines()
    return "\n".join(text[-lines:])


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _reap(pid: int) -> None:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass


def _launch(d: Path, name: str, spec: dict[str, Any], timeout: float = READY_TIMEOUT_S) -> int:
    """Start a process from its spec, record its pid, wait until its ports listen."""
    if _running_pid(d, name, spec) is not None:
        raise FabricNetworkError(f"{name} is already running")
    for port in spec["ports"]:
        if _port_open(port):
            raise FabricNetworkError(
                f"cannot start {name}: 127.0.0.1:{port} is already in use by another program "
                "(choose another --port-base)"
            )
    log_path = Path(spec["log"])
    log_path.parent.mkdir(parents=True, exist_ok=True)
    env = _clean_env()
    env.update(spec["env"])
    with open(log_path, "ab") as log:
        log.write(f"\n==== {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} starting {name}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            spec["argv"], cwd=spec["cwd"], env=env, stdin=subprocess.DEVNULL, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True,
        )
    (d / "run").mkdir(exist_ok=True)
    (d / "run" / f"{name}.pid").write_text(f"{proc.pid}\n")
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise FabricNetworkError(
                f"{name} exited with code {proc.returncode} while starting; last lines of {log_path}:\n"
                f"{_log_tail(log_path)}"
            )
        if all(_port_open(p) for p in spec["ports"]):
            break
        if time.monotonic() > deadline:
            _terminate(proc.pid, spec["marker"], kill=True)
            raise FabricNetworkError(
                f"{name} did not listen on {spec['ports']} within {timeout:.0f} s; last lines of {log_path}:\n"
                f"{_log_tail(log_path)}"
            )
        time.sleep(0.1)
    return proc.pid


def _terminate(pid: int, marker: str, kill: bool = False, timeout: float = 15.0) -> None:
    """Signal a process (and its session's process group) and wait until it is gone."""
    if not _pid_alive(pid, marker):
        return
    sig = signal.SIGKILL if kill else signal.SIGTERM
    try:
        os.killpg(pid, sig)  # started with start_new_session=True: pgid == pid
    except ProcessLookupError:
        return
    except PermissionError:
        os.kill(pid, sig)
    deadline = time.monotonic() + timeout
    while _pid_alive(pid, marker):
        _reap(pid)
        if time.monotonic() > deadline:
            if sig == signal.SIGKILL:
                raise FabricNetworkError(f"pid {pid} survived SIGKILL")
            sig = signal.SIGKILL
            try:
                os.killpg(pid, sig)
            except ProcessLookupError:
                return
            deadline = time.monotonic() + 5.0
        time.sleep(0.05)
    _reap(pid)


def stop_process(directory: str | os.PathLike[str] | None, name: str, kill: bool = False) -> None:
    """Stop one process of the network by name (``orderer``, ``peer1``..``peer6``,
    ``pathtracking``, ``roleallocation``); ``kill=True`` sends SIGKILL (a crash)."""
    d = state_dir(directory)
    specs = _read_specs(d)
    if name not in specs:
        raise FabricNetworkError(f"no process {name!r}; known: {', '.join(specs)}")
    pid = _running_pid(d, name, specs[name])
    if pid is None:
        raise FabricNetworkError(f"{name} is not running")
    _terminate(pid, specs[name]["marker"], kill=kill)
    (d / "run" / f"{name}.pid").unlink(missing_ok=True)


def start_process(directory: str | os.PathLike[str] | None, name: str) -> int:
    """Start one (stopped) process of the network again; returns its pid once it listens."""
    d = state_dir(directory)
    specs = _read_specs(d)
    if name not in specs:
        raise FabricNetworkError(f"no process {name!r}; known: {', '.join(specs)}")
    pid = _launch(d, name, specs[name])
    if name in CHAINCODES:
        _update_chaincode_pid(d, name, pid)
    return pid


def _update_chaincode_pid(d: Path, name: str, pid: int | None) -> None:
    path = d / "network.json"
    if path.is_file():
        raw = json.loads(path.read_text())
        if name in raw.get("chaincodes", {}):
            raw["chaincodes"][name]["pid"] = pid
            _write_json(path, raw)


def process_names(directory: str | os.PathLike[str] | None = None) -> list[str]:
    return list(_read_specs(state_dir(directory)))


# --------------------------------------------------------------------------
# Configuration generation
# --------------------------------------------------------------------------


def _crypto_config(ports: Ports) -> dict[str, Any]:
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


def _node_ou_config(ca_file: str) -> str:
    cfg = {"NodeOUs": {"Enable": True, **{
        key: {"Certificate": f"cacerts/{ca_file}", "OrganizationalUnitIdentifier": ou} for key, ou in _NODE_OU_TYPES
    }}}
    return yaml.safe_dump(cfg, sort_keys=False)


@dataclass(frozen=True)
class _CaOrg:
    """One organisation as its CA sees it; ``i = 0`` is the orderer organisation."""

    i: int
    ca_name: str
    domain: str
    org_dir: Path  #: crypto/{peer,orderer}Organizations/<domain>
    node_kind: str  #: "peer" or "orderer"
    node_host: str
    users: tuple[tuple[str, str], ...]  #: (directory user name, fabric-ca identity type)


def _ca_orgs(lay: _Layout) -> list[_CaOrg]:
    orgs = [_CaOrg(0, "ca-orderer", DOMAIN, lay.orderer_org_dir, "orderer", lay.orderer_host,
                   (("Admin", "admin"),))]
    for i in range(1, N_ORGS + 1):
        orgs.append(_CaOrg(i, f"ca-org{i}", lay.org_domain(i), lay.org_dir(i), "peer", lay.peer_host(i),
                           (("Admin", "admin"), ("User1", "client"))))
    return orgs


def _ca_specs(inst: Installation, lay: _Layout, ports: Ports, bootstrap_secret: str) -> dict[str, dict[str, Any]]:
    specs = {}
    for org in _ca_orgs(lay):
        home = lay.d / "ca" / org.ca_name
        home.mkdir(parents=True, exist_ok=True)
        cn = f"ca.{org.domain}"
        specs[org.ca_name] = {
            "argv": [str(inst.binary("fabric-ca-server")), "start", "--home", str(home),
                     "-b", f"registrar:{bootstrap_secret}", "--address", "127.0.0.1", "--port", str(ports.ca(org.i)),
                     "--ca.name", org.ca_name, "--csr.cn", cn, "--csr.hosts", f"127.0.0.1,localhost,{cn}",
                     "--tls.enabled"],
            "cwd": str(home),
            "env": {"FABRIC_CA_SERVER_OPERATIONS_LISTENADDRESS": f"127.0.0.1:{ports.ca_operations(org.i)}",
                    "FABRIC_CA_SERVER_METRICS_PROVIDER": "disabled"},
            "log": str(lay.logs / f"{org.ca_name}.log"), "ports": [ports.ca(org.i)],
            "marker": str(inst.binary("fabric-ca-server")),
        }
    return specs


def _enroll_org(admin: "_Admin", lay: _Layout, ports: Ports, org: _CaOrg, bootstrap_secret: str) -> None:
    """Register and enroll the node, admin and client identities of one organisation at its CA,
    each with an enrollment (MSP) certificate and a TLS certificate (the CA's ``tls`` profile)."""
    import secrets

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
    ca_file = "ca.pem"
    ou_config = _node_ou_config(ca_file)

    def enroll(name: str, id_type: str, dest: Path, hosts: list[str], tls_names: tuple[str, str]) -> None:
        secret = secrets.token_hex(16)
        run("register", "-u", f"https://{url}", "--id.name", name, "--id.secret", secret, "--id.type", id_type)
        msp = dest / "msp"
        run("enroll", "-u", f"https://{name}:{secret}@{url}", "-M", str(msp), "--csr.hosts", ",".join(hosts))
        # name the CA file predictably so msp/config.yaml (NodeOUs) can point at it
        cacerts = sorted((msp / "cacerts").glob("*.pem"))
        if len(cacerts) != 1:
            raise FabricNetworkError(f"enrollment of {name} at {org.ca_name}: expected one CA cert, got {cacerts}")
        cacerts[0].rename(msp / "cacerts" / ca_file)
        (msp / "config.yaml").write_text(ou_config)
        tmp = dest / "tls-enroll"
        run("enroll", "-u", f"https://{name}:{secret}@{url}", "-M", str(tmp), "--enrollment.profile", "tls",
            "--csr.hosts", ",".join(hosts))
        tls = dest / "tls"
        tls.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(_single(tmp / "signcerts", "*.pem"), tls / tls_names[0])
        shutil.copyfile(_single(tmp / "keystore", "*_sk"), tls / tls_names[1])
        (tls / tls_names[1]).chmod(0o600)
        shutil.copyfile(_single(tmp / "tlscacerts", "*.pem"), tls / "ca.crt")
        shutil.rmtree(tmp)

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
        shutil.copyfile(ca_cert, msp / sub / ca_file)  # one CA per org issues both enrollment and TLS certs
    (msp / "config.yaml").write_text(ou_config)


def _crypto_fabric_ca(d: Path, inst: Installation, lay: _Layout, ports: Ports, admin: "_Admin",
                      specs: dict[str, dict[str, Any]]) -> None:
    import secrets

    bootstrap_secret = secrets.token_hex(16)
    secret_file = d / "ca" / "registrar.secret"
    secret_file.parent.mkdir(parents=True, exist_ok=True)
    secret_file.write_text(bootstrap_secret + "\n")
    secret_file.chmod(0o600)
    ca_specs = _ca_specs(inst, lay, ports, bootstrap_secret)
    specs.update(ca_specs)
    _write_json(d / "processes.json", specs)
    with ThreadPoolExecutor(len(ca_specs)) as pool:
        list(pool.map(lambda n: _launch(d, n, ca_specs[n]), ca_specs))
    with ThreadPoolExecutor(len(ca_specs)) as pool:
        list(pool.map(lambda org: _enroll_org(admin, lay, ports, org, bootstrap_secret), _ca_orgs(lay)))


def _sig(rule: str) -> dict[str, str]:
    return {"Type": "Signature", "Rule": rule}


def _meta(rule: str) -> dict[str, str]:
    return {"Type": "ImplicitMeta", "Rule": rule}


def _configtx(lay: _Layout, ports: Ports, batch_timeout: str, max_message_count: int) -> dict[str, Any]:
    orderer_org = {
        "Name": "OrdererMSP", "ID": "OrdererMSP", "MSPDir": str(lay.orderer_org_dir / "msp"),
        "Policies": {
            "Readers": _sig("OR('OrdererMSP.member')"),
            "Writers": _sig("OR('OrdererMSP.member')"),
            "Admins": _sig("OR('OrdererMSP.admin')"),
        },
        "OrdererEndpoints": [f"127.0.0.1:{ports.orderer}"],
    }
    orgs = []
    for i in range(1, N_ORGS + 1):
        m = f"Org{i}MSP"
        orgs.append({
            "Name": m, "ID": m, "MSPDir": str(lay.org_dir(i) / "msp"),
            "Policies": {
                "Readers": _sig(f"OR('{m}.admin', '{m}.peer', '{m}.client')"),
                "Writers": _sig(f"OR('{m}.admin', '{m}.client')"),
                "Admins": _sig(f"OR('{m}.admin')"),
                "Endorsement": _sig(f"OR('{m}.peer')"),
            },
            # every peer is its organisation's anchor peer (written into the genesis block)
            "AnchorPeers": [{"Host": "127.0.0.1", "Port": ports.peer(i)}],
        })
    tls = lay.orderer_node_dir / "tls"
    orderer = {
        "OrdererType": "etcdraft",
        "EtcdRaft": {
            "Consenters": [{
                "Host": "127.0.0.1", "Port": ports.orderer,
                "ClientTLSCert": str(tls / "server.crt"), "ServerTLSCert": str(tls / "server.crt"),
            }],
            # single consenter: short ticks so the leader is elected about 1 s after start
            "Options": {
                "TickInterval": "100ms", "ElectionTick": 10, "HeartbeatTick": 1,
                "MaxInflightBlocks": 5, "SnapshotIntervalSize": "16 MB",
            },
        },
        "BatchTimeout": batch_timeout,
        "BatchSize": {"MaxMessageCount": max_message_count, "AbsoluteMaxBytes": "10 MB",
                      "PreferredMaxBytes": "2 MB"},
        "Organizations": [orderer_org],
        "Policies": {
            "Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
            "Admins": _meta("MAJORITY Admins"), "BlockValidation": _meta("ANY Writers"),
        },
        "Capabilities": {"V2_0": True},
    }
    application = {
        "Organizations": orgs,
        "Policies": {
            "Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
            "Admins": _meta("MAJORITY Admins"),
            "LifecycleEndorsement": _meta(ENDORSEMENT_POLICY),
            "Endorsement": _meta(ENDORSEMENT_POLICY),
        },
        "Capabilities": {"V2_5": True},
    }
    channel = {
        "Policies": {"Readers": _meta("ANY Readers"), "Writers": _meta("ANY Writers"),
                     "Admins": _meta("MAJORITY Admins")},
        "Capabilities": {"V2_0": True},
    }
    return {
        "Organizations": [orderer_org, *orgs],
        "Profiles": {"UwbChannel": {**channel, "Orderer": orderer, "Application": application}},
    }


def _orderer_yaml(inst: Installation, lay: _Layout, ports: Ports) -> dict[str, Any]:
    cfg = yaml.safe_load((inst.config_dir / "orderer.yaml").read_text())
    tls = lay.orderer_node_dir / "tls"
    home = lay.orderer_home
    g = cfg["General"]
    g["ListenAddress"] = "127.0.0.1"
    g["ListenPort"] = ports.orderer
    g["TLS"].update({
        "Enabled": True, "PrivateKey": str(tls / "server.key"), "Certificate": str(tls / "server.crt"),
        "RootCAs": [str(tls / "ca.crt")], "ClientAuthRequired": False, "ClientRootCAs": [],
    })
    # Raft traffic (none with a single consenter, but required) shares the main listener.
    g["Cluster"].update({
        "ClientCertificate": str(tls / "server.crt"), "ClientPrivateKey": str(tls / "server.key"),
        "ListenPort": None, "ListenAddress": None, "ServerCertificate": None, "ServerPrivateKey": None,
    })
    g["BootstrapMethod"] = "none"
    g["BootstrapFile"] = ""
    g["LocalMSPDir"] = str(lay.orderer_node_dir / "msp")
    g["LocalMSPID"] = "OrdererMSP"
    cfg["FileLedger"]["Location"] = str(home / "ledger")
    cfg["Consensus"] = {"WALDir": str(home / "etcdraft" / "wal"), "SnapDir": str(home / "etcdraft" / "snapshot")}
    cfg["Operations"]["ListenAddress"] = f"127.0.0.1:{ports.orderer_operations}"
    cfg["Operations"]["TLS"]["Enabled"] = False
    cfg["Metrics"]["Provider"] = "disabled"
    cfg["Admin"]["ListenAddress"] = f"127.0.0.1:{ports.orderer_admin}"
    cfg["Admin"]["TLS"].update({
        "Enabled": True, "Certificate": str(tls / "server.crt"), "PrivateKey": str(tls / "server.key"),
        "RootCAs": [str(tls / "ca.crt")], "ClientAuthRequired": True,
        "ClientRootCAs": [str(lay.orderer_admin_dir / "tls" / "ca.crt")],
    })
    cfg["ChannelParticipation"]["Enabled"] = True
    return cfg


def _core_yaml(inst: Installation, lay: _Layout, ports: Ports, i: int) -> dict[str, Any]:
    cfg = yaml.safe_load((inst.config_dir / "core.yaml").read_text())
    p = cfg["peer"]
    addr = f"127.0.0.1:{ports.peer(i)}"
    cc_addr = f"127.0.0.1:{ports.peer_chaincode(i)}"
    tls = lay.peer_dir(i) / "tls"
    home = lay.peer_home(i)
    p["id"] = lay.peer_host(i)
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
    p["mspConfigPath"] = str(lay.peer_dir(i) / "msp")
    p["localMspId"] = f"Org{i}MSP"
    p.setdefault("gateway", {})["enabled"] = True
    cfg["vm"]["endpoint"] = ""  # no Docker: chaincode only through the external builder
    cfg["chaincode"]["externalBuilders"] = [{
        "name": "ccaas", "path": str(inst.builder_dir), "propagateEnvironment": ["HOME", "PATH"],
    }]
    cfg["ledger"]["state"]["stateDatabase"] = "goleveldb"
    cfg["ledger"].setdefault("snapshots", {})["rootDir"] = str(home / "production" / "snapshots")
    cfg["operations"]["listenAddress"] = f"127.0.0.1:{ports.peer_operations(i)}"
    cfg["operations"]["tls"]["enabled"] = False
    cfg["metrics"]["provider"] = "disabled"
    return cfg


def _chaincode_tls(out: Path) -> dict[str, Path]:
    """TLS material for the peer -> chaincode-server link (chaincode as a service).

    A small ECDSA P-256 CA, a server certificate for 127.0.0.1/localhost (the
    Python chaincode servers) and a client certificate the peers present
    (mutual TLS). Generated with ``cryptography``: cryptogen has no notion of a
    chaincode server identity.
    """
    import datetime as _dt

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(minutes=5)
    until = now + _dt.timedelta(days=3650)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "uwbledger chaincode"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("chaincode-tls-ca")).issuer_name(name("chaincode-tls-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))

    def leaf(cn: str, usage: x509.ObjectIdentifier) -> tuple[bytes, bytes]:
        import ipaddress
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
                .add_extension(x509.SubjectAlternativeName([
                    x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        return cert.public_bytes(serialization.Encoding.PEM), pem_key(key)

    files = {"ca": out / "ca.crt", "server_cert": out / "server.crt", "server_key": out / "server.key",
             "client_cert": out / "client.crt", "client_key": out / "client.key"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    cert, key = leaf("chaincode-server", ExtendedKeyUsageOID.SERVER_AUTH)
    files["server_cert"].write_bytes(cert)
    files["server_key"].write_bytes(key)
    cert, key = leaf("peer-chaincode-client", ExtendedKeyUsageOID.CLIENT_AUTH)
    files["client_cert"].write_bytes(cert)
    files["client_key"].write_bytes(key)
    for k in ("server_key", "client_key"):
        files[k].chmod(0o600)
    return files


def _ccaas_package(name: str, address: str, dest: Path, tls: dict[str, Path] | None) -> tuple[str, str]:
    """Write a chaincode-as-a-service package; returns (label, package id).

    The tar members have fixed mtimes, so the id only changes with connection.json.
    """
    label = f"{name}_{CHAINCODE_VERSION}"
    conn: dict[str, Any] = {"address": address, "dial_timeout": "10s", "tls_required": tls is not None}
    if tls is not None:
        conn.update({
            "client_auth_required": True,
            "root_cert": tls["ca"].read_text(),
            "client_cert": tls["client_cert"].read_text(),
            "client_key": tls["client_key"].read_text(),
        })
    connection = json.dumps(conn, indent=2).encode()
    metadata = json.dumps({"type": "ccaas", "label": label}).encode()

    def tar_bytes(files: Iterable[tuple[str, bytes]]) -> bytes:
        buf = io.BytesIO()
        # gzip header mtime fixed to 0 so the package id is stable across runs
        with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz:
            with tarfile.open(fileobj=gz, mode="w") as tar:
                for fname, data in files:
                    info = tarfile.TarInfo(fname)
                    info.size = len(data)
                    info.mode = 0o644
                    info.mtime = 0
                    tar.addfile(info, io.BytesIO(data))
        return buf.getvalue()

    code = tar_bytes([("connection.json", connection)])
    pkg = tar_bytes([("metadata.json", metadata), ("code.tar.gz", code)])
    dest.write_bytes(pkg)
    return label, f"{label}:{hashlib.sha256(pkg).hexdigest()}"


# --------------------------------------------------------------------------
# CLI calls (peer, osnadmin, configtxgen, cryptogen)
# --------------------------------------------------------------------------


class _Admin:
    def __init__(self, inst: Installation, lay: _Layout, ports: Ports) -> None:
        self.inst, self.lay, self.ports = inst, lay, ports
        self.log_path = lay.logs / "admin.log"

    def run(self, argv: list[str], env: dict[str, str] | None = None, retries: int = 0,
            retry_on: tuple[str, ...] = (), timeout: float = 120.0) -> str:
        full_env = _clean_env()
        full_env["FABRIC_LOGGING_SPEC"] = "warning"
        full_env.update(env or {})
        for attempt in range(retries + 1):
            t0 = time.monotonic()
            proc = subprocess.run(argv, env=full_env, capture_output=True, text=True, timeout=timeout,
                                  cwd=self.lay.d)
            with open(self.log_path, "a") as log:
                log.write(f"$ {' '.join(argv)}  # exit {proc.returncode}, {time.monotonic() - t0:.2f} s\n"
                          f"{proc.stdout}{proc.stderr}\n")
            if proc.returncode == 0:
                return proc.stdout + proc.stderr
            out = proc.stdout + proc.stderr
            if attempt < retries and any(r in out for r in retry_on):
                time.sleep(1.0)
                continue
            raise FabricNetworkError(f"{Path(argv[0]).name} {' '.join(argv[1:3])} failed (exit {proc.returncode}):\n"
                                     f"{out.strip()[-3000:]}")
        raise AssertionError("unreachable")

    def peer_env(self, i: int, user: str = "Admin") -> dict[str, str]:
        return {
            "FABRIC_CFG_PATH": str(self.lay.peer_home(i)),
            "CORE_PEER_LOCALMSPID": f"Org{i}MSP",
            "CORE_PEER_MSPCONFIGPATH": str(self.lay.user_dir(i, user) / "msp"),
            "CORE_PEER_ADDRESS": f"127.0.0.1:{self.ports.peer(i)}",
            "CORE_PEER_TLS_ENABLED": "true",
            "CORE_PEER_TLS_ROOTCERT_FILE": str(self.lay.peer_dir(i) / "tls" / "ca.crt"),
        }

    def peer(self, i: int, *args: str, **kw: Any) -> str:
        return self.run([str(self.inst.binary("peer")), *args], env=self.peer_env(i), **kw)

    @property
    def orderer_args(self) -> list[str]:
        return ["-o", f"127.0.0.1:{self.ports.orderer}", "--tls",
                "--cafile", str(self.lay.orderer_node_dir / "tls" / "ca.crt")]


def channel_height(directory: str | os.PathLike[str] | None, org: int) -> int:
    """Block height of ``uwbchannel`` on peer ``org`` (1..6), via ``peer channel getinfo``."""
    d = state_dir(directory)
    info = load_network(d)
    inst = installed(Path(info.raw["fabric_home"]))
    admin = _Admin(inst, _Layout(d), Ports(info.port_base))
    out = admin.peer(org, "channel", "getinfo", "-c", CHANNEL, timeout=30.0)
    start = out.index("{")
    return int(json.loads(out[start:out.rindex("}") + 1])["height"])


def query_committed(directory: str | os.PathLike[str] | None, name: str, org: int = 1) -> dict[str, Any]:
    """``peer lifecycle chaincode querycommitted --output json`` for chaincode ``name`` on peer ``org``."""
    d = state_dir(directory)
    info = load_network(d)
    inst = installed(Path(info.raw["fabric_home"]))
    admin = _Admin(inst, _Layout(d), Ports(info.port_base))
    out = admin.peer(org, "lifecycle", "chaincode", "querycommitted", "--channelID", CHANNEL,
                     "--name", name, "--output", "json", timeout=30.0)
    return json.loads(out[out.index("{"):out.rindex("}") + 1])


def peer_cli(directory: str | os.PathLike[str] | None, org: int, *args: str, timeout: float = 60.0) -> str:
    """Run ``peer ARGS`` as ``Org<org>`` admin against that org's peer; returns its output."""
    d = state_dir(directory)
    info = load_network(d)
    inst = installed(Path(info.raw["fabric_home"]))
    return _Admin(inst, _Layout(d), Ports(info.port_base)).peer(org, *args, timeout=timeout)


# --------------------------------------------------------------------------
# up / down / status
# --------------------------------------------------------------------------


def _chaincode_server_available() -> bool:
    import importlib.util
    try:
        return importlib.util.find_spec(CHAINCODE_SERVER_MODULE) is not None
    except ModuleNotFoundError:
        return False


def up(
    directory: str | os.PathLike[str] | None = None,
    *,
    port_base: int | None = None,
    batch_timeout: str = DEFAULT_BATCH_TIMEOUT,
    max_message_count: int = DEFAULT_MAX_MESSAGE_COUNT,
    chaincode_servers: bool = True,
    chaincode_tls: bool = True,
    crypto: str = "auto",
    fabric_home: Path | None = None,
    log: Callable[[str], None] | None = None,
) -> NetworkInfo:
    """Bring the network up from nothing (or restart a stopped one in ``directory``).

    Raises :class:`FabricNetworkError` (with log tails) if any step fails; processes
    started by a failed ``up`` are stopped again.
    """
    say = log or (lambda _msg: None)
    d = state_dir(directory)
    if (d / "network.json").is_file() and (d / "processes.json").is_file():
        return _restart(d, say)
    if d.exists() and any(d.iterdir()):
        if not (d / STATE_MARKER).exists():
            raise FabricNetworkError(f"{d} exists, is not empty and is not a uwbledger Fabric network directory")
        raise FabricNetworkError(
            f"{d} holds a partial network (an earlier 'up' failed): run 'uwbledger fabric down --wipe --dir {d}'"
        )
    if not chaincode_servers:
        say("chaincode servers will NOT be started (--no-chaincode-servers): invokes will fail")
    elif not _chaincode_server_available():
        raise FabricNetworkError(
            f"{CHAINCODE_SERVER_MODULE} is not importable, so the chaincodes could not run; "
            "install uwbledger[fabric] or pass --no-chaincode-servers for a lifecycle-only network"
        )
    inst = installed(fabric_home)
    if crypto == "auto":
        crypto = "fabric-ca" if inst.has_fabric_ca else "cryptogen"
        if crypto == "cryptogen":
            say("fabric-ca is not installed (see 'uwbledger fabric install'): crypto material from cryptogen")
    if crypto not in ("fabric-ca", "cryptogen"):
        raise FabricNetworkError(f"crypto must be 'auto', 'fabric-ca' or 'cryptogen', not {crypto!r}")
    if crypto == "fabric-ca" and not inst.has_fabric_ca:
        raise FabricNetworkError("crypto='fabric-ca' but fabric-ca-server/-client are not installed")
    ports = Ports(port_base if port_base is not None else int(os.environ.get("UWBLEDGER_FABRIC_PORT_BASE",
                                                                                DEFAULT_PORT_BASE)))
    busy = [p for p in ports.all() if _port_open(p)]
    if busy:
        raise FabricNetworkError(f"ports already in use on 127.0.0.1: {busy}; choose another --port-base")
    d.mkdir(parents=True, exist_ok=True)
    (d / STATE_MARKER).write_text("state of a uwbledger Fabric network; 'uwbledger fabric down --wipe' removes it\n")
    t_start = time.monotonic()
    try:
        return _bring_up(d, inst, ports, batch_timeout, max_message_count, chaincode_servers, chaincode_tls,
                         crypto, say, t_start)
    except BaseException:
        try:
            down(d, wipe=False)
        except Exception:  # pragma: no cover - best effort cleanup, the original error matters
            pass
        raise


def _bring_up(d: Path, inst: Installation, ports: Ports, batch_timeout: str, max_message_count: int,
              chaincode_servers: bool, chaincode_tls: bool, crypto: str, say: Callable[[str], None],
              t_start: float) -> NetworkInfo:
    lay = _Layout(d)
    for sub in (lay.config, lay.channel, lay.chaincode, lay.logs, lay.run, lay.orderer_home):
        sub.mkdir(parents=True, exist_ok=True)
    admin = _Admin(inst, lay, ports)

    def step(msg: str) -> None:
        say(f"[{time.monotonic() - t_start:6.1f} s] {msg}")

    specs: dict[str, dict[str, Any]] = {}
    # 1. crypto material, NodeOUs on
    if crypto == "fabric-ca":
        step(f"crypto material: {N_ORGS + 1} fabric-ca-servers (one per organisation), register + enroll")
        _crypto_fabric_ca(d, inst, lay, ports, admin, specs)
    else:
        step("crypto material (cryptogen, NodeOUs enabled)")
        cc_path = lay.config / "crypto-config.yaml"
        cc_path.write_text(yaml.safe_dump(_crypto_config(ports), sort_keys=False))
        admin.run([str(inst.binary("cryptogen")), "generate", f"--config={cc_path}", f"--output={lay.crypto}"])

    # 2. channel genesis block
    step(f"genesis block of {CHANNEL} (etcdraft, BatchTimeout {batch_timeout}, MaxMessageCount {max_message_count})")
    ctx_dir = lay.config / "configtx"
    ctx_dir.mkdir(exist_ok=True)
    (ctx_dir / "configtx.yaml").write_text(
        yaml.safe_dump(_configtx(lay, ports, batch_timeout, max_message_count), sort_keys=False))
    admin.run([str(inst.binary("configtxgen")), "-profile", "UwbChannel", "-outputBlock", str(lay.block),
               "-channelID", CHANNEL, "-configPath", str(ctx_dir)])

    # 3. process specs
    (lay.orderer_home / "orderer.yaml").write_text(yaml.safe_dump(_orderer_yaml(inst, lay, ports), sort_keys=False))
    specs["orderer"] = {
        "argv": [str(inst.binary("orderer"))], "cwd": str(lay.orderer_home),
        "env": {"FABRIC_CFG_PATH": str(lay.orderer_home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
        "log": str(lay.logs / "orderer.log"), "ports": [ports.orderer, ports.orderer_admin],
        "marker": str(inst.binary("orderer")),
    }
    for i in range(1, N_ORGS + 1):
        home = lay.peer_home(i)
        home.mkdir(parents=True, exist_ok=True)
        (home / "core.yaml").write_text(yaml.safe_dump(_core_yaml(inst, lay, ports, i), sort_keys=False))
        specs[f"peer{i}"] = {
            "argv": [str(inst.binary("peer")), "node", "start"], "cwd": str(home),
            "env": {"FABRIC_CFG_PATH": str(home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
            "log": str(lay.logs / f"peer{i}.log"), "ports": [ports.peer(i), ports.peer_operations(i)],
            "marker": str(inst.binary("peer")),
        }
    _write_json(d / "processes.json", specs)

    # 4. start orderer and peers
    step("starting orderer and 6 peers")
    _launch(d, "orderer", specs["orderer"])
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda i: _launch(d, f"peer{i}", specs[f"peer{i}"]), range(1, N_ORGS + 1)))

    # 5. orderer joins the channel (channel participation API), then every peer
    step(f"osnadmin channel join {CHANNEL}")
    adm_tls = lay.orderer_admin_dir / "tls"
    osn = [str(inst.binary("osnadmin")), "channel"]
    osn_conn = ["-o", f"127.0.0.1:{ports.orderer_admin}", "--ca-file", str(lay.orderer_node_dir / "tls" / "ca.crt"),
                "--client-cert", str(adm_tls / "client.crt"), "--client-key", str(adm_tls / "client.key")]
    admin.run([*osn, "join", "--channelID", CHANNEL, "--config-block", str(lay.block), *osn_conn])
    _wait_orderer_active(admin, osn, osn_conn)
    step("6 peers join the channel")
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda i: admin.peer(i, "channel", "join", "-b", str(lay.block), retries=10,
                                           retry_on=("connection refused", "Unavailable")), range(1, N_ORGS + 1)))

    # 6. chaincode packages (ccaas) installed on every peer
    chaincodes: dict[str, dict[str, Any]] = {}
    cc_tls = _chaincode_tls(lay.crypto / "chaincode") if chaincode_tls else None
    for k, name in enumerate(CHAINCODES):
        address = f"127.0.0.1:{ports.chaincode_server(k)}"
        pkg = lay.chaincode / f"{name}.tar.gz"
        label, pkg_id = _ccaas_package(name, address, pkg, cc_tls)
        calc = admin.peer(1, "lifecycle", "chaincode", "calculatepackageid", str(pkg)).strip()
        if calc != pkg_id:
            raise FabricNetworkError(f"package id mismatch for {name}: peer says {calc}, computed {pkg_id}")
        chaincodes[name] = {"label": label, "version": CHAINCODE_VERSION, "sequence": CHAINCODE_SEQUENCE,
                            "package_id": pkg_id, "address": address, "tls": cc_tls is not None, "pid": None,
                            "package": str(pkg)}
    step(f"installing {', '.join(CHAINCODES)} on 6 peers")
    jobs = [(i, name) for i in range(1, N_ORGS + 1) for name in CHAINCODES]
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda job: admin.peer(job[0], "lifecycle", "chaincode", "install",
                                             chaincodes[job[1]]["package"]), jobs))
    for i in range(1, N_ORGS + 1):
        out = admin.peer(i, "lifecycle", "chaincode", "queryinstalled", "--output", "json")
        ids = {c["package_id"] for c in json.loads(out[out.index("{"):]).get("installed_chaincodes", [])}
        missing = [n for n, c in chaincodes.items() if c["package_id"] not in ids]
        if missing:
            raise FabricNetworkError(f"peer{i} does not list {missing} as installed: {ids}")

    # 7. chaincode servers (Python, chaincode as a service)
    if chaincode_servers:
        step("starting chaincode servers")
        for k, name in enumerate(CHAINCODES):
            c = chaincodes[name]
            specs[name] = {
                "argv": [sys.executable, "-m", CHAINCODE_SERVER_MODULE, "--chaincode", name,
                         "--address", c["address"], "--package-id", c["package_id"],
                         *([] if cc_tls is None else [
                             "--tls-cert", str(cc_tls["server_cert"]), "--tls-key", str(cc_tls["server_key"]),
                             "--client-ca", str(cc_tls["ca"])])],
                "cwd": str(d), "env": {"PYTHONUNBUFFERED": "1"},
                "log": str(lay.logs / f"{name}.log"), "ports": [ports.chaincode_server(k)],
                "marker": CHAINCODE_SERVER_MODULE,
            }
            _write_json(d / "processes.json", specs)
            c["pid"] = _launch(d, name, specs[name])

    # 8. approve for every organisation, then commit
    step("approveformyorg x 6 orgs x 2 chaincodes")
    common = ["--channelID", CHANNEL, "--version", CHAINCODE_VERSION, "--sequence", str(CHAINCODE_SEQUENCE)]
    retry_on = ("no Raft leader", "SERVICE_UNAVAILABLE", "connection refused", "Unavailable")
    # The peer CLI waits for each approval's commit event (30 s by default). Twelve approvals at once
    # on a 2-core machine that may also run a second network can take longer than that (seen once in
    # CI: "timed out waiting for txid on all peers"); a timed-out approval cannot simply be retried
    # (it may still commit), so wait longer instead.
    wait = ["--waitForEventTimeout", "120s"]
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda job: admin.peer(
            job[0], "lifecycle", "chaincode", "approveformyorg", *admin.orderer_args, *common, *wait,
            "--name", job[1], "--package-id", chaincodes[job[1]]["package_id"], retries=20, retry_on=retry_on,
            timeout=180.0,
        ), jobs))
    step("commit (endorsed by all 6 peers)")
    peer_args: list[str] = []
    for i in range(1, N_ORGS + 1):
        peer_args += ["--peerAddresses", f"127.0.0.1:{ports.peer(i)}",
                      "--tlsRootCertFiles", str(lay.peer_dir(i) / "tls" / "ca.crt")]
    for name in CHAINCODES:
        ready = admin.peer(1, "lifecycle", "chaincode", "checkcommitreadiness", *common, "--name", name,
                           "--output", "json")
        approvals = json.loads(ready[ready.index("{"):])["approvals"]
        if not all(approvals.get(f"Org{i}MSP") for i in range(1, N_ORGS + 1)):
            raise FabricNetworkError(f"{name}: not approved by every organisation: {approvals}")
        admin.peer(1, "lifecycle", "chaincode", "commit", *admin.orderer_args, *common, *wait, "--name", name,
                   *peer_args, retries=5, retry_on=retry_on, timeout=180.0)

    # 9. network.json
    info = _write_network_json(d, inst, lay, ports, chaincodes, batch_timeout, max_message_count, crypto)
    _wait_committed_everywhere(admin)
    step(f"network up ({len(specs)} processes)")
    return info


def _wait_orderer_active(admin: _Admin, osn: list[str], osn_conn: list[str], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        out = admin.run([*osn, "list", "--channelID", CHANNEL, *osn_conn])
        body = json.loads(out[out.index("{"):out.rindex("}") + 1])
        if body.get("status") == "active" and body.get("consensusRelation") == "consenter":
            return
        if time.monotonic() > deadline:
            raise FabricNetworkError(f"orderer did not become an active consenter of {CHANNEL}: {body}")
        time.sleep(0.2)


def _wait_committed_everywhere(admin: _Admin, timeout: float = 60.0) -> None:
    """Every peer sees both chaincode definitions committed (commit events may race peers)."""
    deadline = time.monotonic() + timeout
    for i in range(1, N_ORGS + 1):
        for name in CHAINCODES:
            while True:
                try:
                    admin.peer(i, "lifecycle", "chaincode", "querycommitted", "--channelID", CHANNEL,
                               "--name", name, timeout=30.0)
                    break
                except FabricNetworkError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)


def _write_network_json(d: Path, inst: Installation, lay: _Layout, ports: Ports, chaincodes: dict[str, Any],
                        batch_timeout: str, max_message_count: int, crypto: str) -> NetworkInfo:
    orgs = {}
    for i in range(1, N_ORGS + 1):
        m = f"Org{i}MSP"
        orgs[f"Org{i}"] = {
            "msp_id": m,
            "ca": _ca_entry(lay, ports, i, f"ca-org{i}") if crypto == "fabric-ca" else None,
            "peer": {
                "name": f"peer{i}", "endpoint": f"127.0.0.1:{ports.peer(i)}",
                "tls_ca_cert": str(lay.peer_dir(i) / "tls" / "ca.crt"), "host_override": lay.peer_host(i),
                "operations": f"127.0.0.1:{ports.peer_operations(i)}",
            },
            "admin": _identity_dict(m, lay.user_dir(i, "Admin")),
            "client": _identity_dict(m, lay.user_dir(i, "User1")),
        }
    raw = {
        "channel": CHANNEL,
        "fabric_version": FABRIC_VERSION,
        "bin_dir": str(inst.bin_dir),
        "fabric_home": str(inst.home),
        "port_base": ports.base,
        "crypto": crypto,
        "endorsement_policy": ENDORSEMENT_POLICY,
        "endorsement_policy_reference": ENDORSEMENT_POLICY_REF,
        "orderer": {
            "endpoint": f"127.0.0.1:{ports.orderer}",
            "tls_ca_cert": str(lay.orderer_node_dir / "tls" / "ca.crt"),
            "host_override": lay.orderer_host,
            "admin_endpoint": f"127.0.0.1:{ports.orderer_admin}",
            "operations": f"127.0.0.1:{ports.orderer_operations}",
            "msp_id": "OrdererMSP",
            "ca": _ca_entry(lay, ports, 0, "ca-orderer") if crypto == "fabric-ca" else None,
            "admin": _identity_dict("OrdererMSP", lay.orderer_admin_dir),
            "batch_timeout": batch_timeout,
            "max_message_count": max_message_count,
        },
        "orgs": orgs,
        "chaincodes": chaincodes,
    }
    _write_json(d / "network.json", raw)
    return load_network(d)


def _ca_entry(lay: _Layout, ports: Ports, i: int, name: str) -> dict[str, str]:
    return {"name": name, "endpoint": f"127.0.0.1:{ports.ca(i)}",
            "tls_ca_cert": str(lay.d / "ca" / name / "ca-cert.pem")}


def _restart(d: Path, say: Callable[[str], None]) -> NetworkInfo:
    """Start every stopped process of an existing network (its ledgers are kept)."""
    specs = _read_specs(d)
    order = ([n for n in specs if n.startswith("ca-")] + ["orderer"] + [n for n in specs if n.startswith("peer")]
             + [n for n in specs if n in CHAINCODES])
    started = []
    for name in order:
        if _running_pid(d, name, specs[name]) is None:
            pid = _launch(d, name, specs[name])
            if name in CHAINCODES:
                _update_chaincode_pid(d, name, pid)
            started.append(name)
    say(f"restarted {len(started)} process(es): {', '.join(started) or 'none (all running)'}")
    return load_network(d)


def down(directory: str | os.PathLike[str] | None = None, wipe: bool = False) -> list[str]:
    """Stop every process the network started (by pid file); ``wipe`` removes the state dir.

    Returns the names of the processes that were running and are now stopped.
    """
    d = state_dir(directory)
    stopped: list[str] = []
    if (d / "processes.json").is_file():
        specs = _read_specs(d)
        # in waves: chaincode servers and peers (in parallel), then the orderer, then the CAs
        waves: dict[int, list[str]] = {}
        for name in specs:
            waves.setdefault(2 if name.startswith("ca-") else 1 if name == "orderer" else 0, []).append(name)

        def stop_one(name: str) -> str | None:
            pid = _running_pid(d, name, specs[name])
            if pid is not None:
                _terminate(pid, specs[name]["marker"])
            (d / "run" / f"{name}.pid").unlink(missing_ok=True)
            return name if pid is not None else None

        for wave in sorted(waves):
            with ThreadPoolExecutor(len(waves[wave])) as pool:
                stopped += [n for n in pool.map(stop_one, sorted(waves[wave])) if n is not None]
        for name in CHAINCODES:
            if name in specs:
                _update_chaincode_pid(d, name, None)
    if wipe and d.exists():
        if not (d / STATE_MARKER).exists():
            raise FabricNetworkError(f"refusing to remove {d}: it is not a uwbledger Fabric network directory")
        shutil.rmtree(d)
    return stopped


def status(directory: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Each process (running? pid) and the block height of ``uwbchannel`` per peer."""
    d = state_dir(directory)
    specs = _read_specs(d)
    procs = {}
    for name, spec in specs.items():
        pid = _running_pid(d, name, spec)
        procs[name] = {"running": pid is not None, "pid": pid, "log": spec["log"],
                       "listen": [f"127.0.0.1:{p}" for p in spec["ports"]], **_cpu_and_rss(pid)}
    heights: dict[str, int | str] = {}
    if (d / "network.json").is_file():
        for i in range(1, N_ORGS + 1):
            name = f"peer{i}"
            if not procs.get(name, {}).get("running"):
                heights[name] = "down"
                continue
            try:
                heights[name] = channel_height(d, i)
            except FabricNetworkError as exc:
                heights[name] = f"error: {str(exc).splitlines()[-1]}"
    return {"dir": str(d), "processes": procs, "heights": heights}


def _cpu_and_rss(pid: int | None) -> dict[str, float]:
    """CPU time used so far (user + system, seconds) and resident memory (MiB) of a process."""
    if pid is None:
        return {}
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tck = os.sysconf("SC_CLK_TCK")
        page = os.sysconf("SC_PAGE_SIZE")
        return {"cpu_s": (int(fields[11]) + int(fields[12])) / tck, "rss_mib": int(fields[21]) * page / 2**20}
    except (OSError, IndexError, ValueError):
        return {}


def format_status(st: dict[str, Any]) -> str:
    lines = [f"network: {st['dir']}"]
    for name, p in st["processes"].items():
        state = f"running (pid {p['pid']})" if p["running"] else "stopped"
        if p["running"] and "cpu_s" in p:
            state += f" cpu {p['cpu_s']:.1f} s, {p['rss_mib']:.0f} MiB"
        h = st["heights"].get(name)
        listen = ",".join(p.get("listen", []))
        lines.append(f"  {name:<15} {state:<44} {listen:<32}" + (f" {CHANNEL} height {h}" if h is not None else ""))
    return "\n".join(lines)
