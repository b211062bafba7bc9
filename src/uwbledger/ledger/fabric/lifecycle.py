"""Bringing a network up from nothing, restarting a stopped one, taking it down.

A first :func:`up` runs these steps, each logged with its elapsed time: crypto
material (fabric-ca or cryptogen), the channel's genesis block, the orderer's
and peers' configuration and processes, the channel joins (channel
participation API, then ``peer channel join``), the chaincode packages
installed on every peer, the chaincode servers, approval by every organisation
and the commit, and finally ``network.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from .admin import Admin
from .chaincode import ccaas_package
from .chaincode import chaincode_tls as chaincode_tls_material
from .config import configtx, core_yaml, orderer_yaml
from .enrollment import crypto_fabric_ca, cryptogen_config
from .info import NetworkInfo, load_network
from .install import FABRIC_VERSION, Installation, installed
from .layout import (CHAINCODE_SEQUENCE, CHAINCODE_SERVER_MODULE, CHAINCODE_VERSION, CHAINCODES, CHANNEL,
                     DEFAULT_BATCH_TIMEOUT, DEFAULT_MAX_MESSAGE_COUNT, DEFAULT_PORT_BASE, ENDORSEMENT_POLICY,
                     ENDORSEMENT_POLICY_REF, FABRIC_LOGGING_SPEC, N_ORGS, STATE_MARKER, FabricNetworkError, Layout,
                     identity_dict, state_dir, write_json)
from .ports import Ports, port_open
from .processes import ProcessSpec, launch, read_specs, running_pid, terminate, update_chaincode_pid, write_specs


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
    busy = [p for p in ports.all() if port_open(p)]
    if busy:
        raise FabricNetworkError(f"ports already in use on 127.0.0.1: {busy}; choose another --port-base")
    d.mkdir(parents=True, exist_ok=True)
    (d / STATE_MARKER).write_text("state of a uwbledger Fabric network; 'uwbledger fabric down --wipe' removes it\n")
    t_start = time.monotonic()
    lay = Layout(d)
    try:
        return _bring_up(_Build(d, inst, lay, ports, Admin(inst, lay, ports), say, t_start),
                         batch_timeout, max_message_count, chaincode_servers, chaincode_tls, crypto)
    except BaseException:
        try:
            down(d, wipe=False)
        except Exception:  # pragma: no cover - best effort cleanup, the original error matters
            pass
        raise


@dataclass(frozen=True)
class _Build:
    """What every step of a first ``up`` works with."""

    d: Path
    inst: Installation
    lay: Layout
    ports: Ports
    admin: Admin
    say: Callable[[str], None]
    t_start: float

    def step(self, msg: str) -> None:
        self.say(f"[{time.monotonic() - self.t_start:6.1f} s] {msg}")


def _bring_up(b: _Build, batch_timeout: str, max_message_count: int, chaincode_servers: bool,
              chaincode_tls: bool, crypto: str) -> NetworkInfo:
    lay = b.lay
    for sub in (lay.config, lay.channel, lay.chaincode, lay.logs, lay.run, lay.orderer_home):
        sub.mkdir(parents=True, exist_ok=True)
    specs: dict[str, ProcessSpec] = {}
    _crypto_material(b, crypto, specs)
    _genesis_block(b, batch_timeout, max_message_count)
    _node_specs(b, specs)
    write_specs(b.d, specs)
    b.step("starting orderer and 6 peers")
    launch(b.d, "orderer", specs["orderer"])
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda i: launch(b.d, f"peer{i}", specs[f"peer{i}"]), range(1, N_ORGS + 1)))
    _join_channel(b)
    chaincodes, cc_tls = _install_chaincodes(b, chaincode_tls)
    if chaincode_servers:
        _start_chaincode_servers(b, chaincodes, cc_tls, specs)
    _approve_and_commit(b, chaincodes)
    info = _write_network_json(b.d, b.inst, lay, b.ports, chaincodes, batch_timeout, max_message_count, crypto)
    _wait_committed_everywhere(b.admin)
    b.step(f"network up ({len(specs)} processes)")
    return info


def _crypto_material(b: _Build, crypto: str, specs: dict[str, ProcessSpec]) -> None:
    """Identities of every organisation, NodeOUs on: from the CAs (their specs join ``specs``) or cryptogen."""
    if crypto == "fabric-ca":
        b.step(f"crypto material: {N_ORGS + 1} fabric-ca-servers (one per organisation), register + enroll")
        crypto_fabric_ca(b.d, b.inst, b.lay, b.ports, b.admin, specs)
    else:
        b.step("crypto material (cryptogen, NodeOUs enabled)")
        cc_path = b.lay.config / "crypto-config.yaml"
        cc_path.write_text(yaml.safe_dump(cryptogen_config(), sort_keys=False))
        b.admin.run([str(b.inst.binary("cryptogen")), "generate", f"--config={cc_path}", f"--output={b.lay.crypto}"])


def _genesis_block(b: _Build, batch_timeout: str, max_message_count: int) -> None:
    b.step(f"genesis block of {CHANNEL} (etcdraft, BatchTimeout {batch_timeout}, "
           f"MaxMessageCount {max_message_count})")
    ctx_dir = b.lay.config / "configtx"
    ctx_dir.mkdir(exist_ok=True)
    (ctx_dir / "configtx.yaml").write_text(
        yaml.safe_dump(configtx(b.lay, b.ports, batch_timeout, max_message_count), sort_keys=False))
    b.admin.run([str(b.inst.binary("configtxgen")), "-profile", "UwbChannel", "-outputBlock", str(b.lay.block),
                 "-channelID", CHANNEL, "-configPath", str(ctx_dir)])


def _node_specs(b: _Build, specs: dict[str, ProcessSpec]) -> None:
    """Write orderer.yaml and each peer's core.yaml; add the orderer's and peers' specs."""
    inst, lay, ports = b.inst, b.lay, b.ports
    (lay.orderer_home / "orderer.yaml").write_text(yaml.safe_dump(orderer_yaml(inst, lay, ports), sort_keys=False))
    specs["orderer"] = ProcessSpec(
        argv=(str(inst.binary("orderer")),), cwd=lay.orderer_home,
        env={"FABRIC_CFG_PATH": str(lay.orderer_home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
        log=lay.logs / "orderer.log", ports=(ports.orderer, ports.orderer_admin),
        marker=str(inst.binary("orderer")),
    )
    for i in range(1, N_ORGS + 1):
        home = lay.peer_home(i)
        home.mkdir(parents=True, exist_ok=True)
        (home / "core.yaml").write_text(yaml.safe_dump(core_yaml(inst, lay, ports, i), sort_keys=False))
        specs[f"peer{i}"] = ProcessSpec(
            argv=(str(inst.binary("peer")), "node", "start"), cwd=home,
            env={"FABRIC_CFG_PATH": str(home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
            log=lay.logs / f"peer{i}.log", ports=(ports.peer(i), ports.peer_operations(i)),
            marker=str(inst.binary("peer")),
        )


def _join_channel(b: _Build) -> None:
    """The orderer joins the channel (channel participation API), then every peer."""
    b.step(f"osnadmin channel join {CHANNEL}")
    lay = b.lay
    b.admin.join_orderer(f"127.0.0.1:{b.ports.orderer_admin}", lay.orderer_node_dir / "tls" / "ca.crt",
                         lay.orderer_admin_dir / "tls", CHANNEL, lay.block, timeout_s=60.0)
    b.step("6 peers join the channel")
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda i: b.admin.join_peer(b.admin.peer_env(i), lay.block), range(1, N_ORGS + 1)))


def _install_chaincodes(b: _Build, chaincode_tls: bool) -> tuple[dict[str, dict[str, Any]], dict[str, Path] | None]:
    """Package each chaincode (ccaas) and install it on every peer.

    Returns their ``network.json`` entries and the chaincode link's TLS files (None: plain TCP).
    """
    chaincodes: dict[str, dict[str, Any]] = {}
    cc_tls = chaincode_tls_material(b.lay.crypto / "chaincode") if chaincode_tls else None
    for k, name in enumerate(CHAINCODES):
        address = f"127.0.0.1:{b.ports.chaincode_server(k)}"
        pkg = b.lay.chaincode / f"{name}.tar.gz"
        label, pkg_id = ccaas_package(name, address, pkg, cc_tls)
        calc = b.admin.peer(1, "lifecycle", "chaincode", "calculatepackageid", str(pkg)).strip()
        if calc != pkg_id:
            raise FabricNetworkError(f"package id mismatch for {name}: peer says {calc}, computed {pkg_id}")
        chaincodes[name] = {"label": label, "version": CHAINCODE_VERSION, "sequence": CHAINCODE_SEQUENCE,
                            "package_id": pkg_id, "address": address, "tls": cc_tls is not None, "pid": None,
                            "package": str(pkg)}
    b.step(f"installing {', '.join(CHAINCODES)} on 6 peers")
    jobs = [(i, name) for i in range(1, N_ORGS + 1) for name in CHAINCODES]
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda job: b.admin.install(b.admin.peer_env(job[0]), chaincodes[job[1]]["package"]), jobs))
    for i in range(1, N_ORGS + 1):
        out = b.admin.peer(i, "lifecycle", "chaincode", "queryinstalled", "--output", "json")
        ids = {c["package_id"] for c in json.loads(out[out.index("{"):]).get("installed_chaincodes", [])}
        missing = [n for n, c in chaincodes.items() if c["package_id"] not in ids]
        if missing:
            raise FabricNetworkError(f"peer{i} does not list {missing} as installed: {ids}")
    return chaincodes, cc_tls


def _start_chaincode_servers(b: _Build, chaincodes: dict[str, dict[str, Any]], cc_tls: dict[str, Path] | None,
                             specs: dict[str, ProcessSpec]) -> None:
    """One Python chaincode server per chaincode (chaincode as a service); the peers dial it."""
    b.step("starting chaincode servers")
    for k, name in enumerate(CHAINCODES):
        c = chaincodes[name]
        specs[name] = ProcessSpec(
            argv=(sys.executable, "-m", CHAINCODE_SERVER_MODULE, "--chaincode", name,
                  "--address", c["address"], "--package-id", c["package_id"],
                  *([] if cc_tls is None else [
                      "--tls-cert", str(cc_tls["server_cert"]), "--tls-key", str(cc_tls["server_key"]),
                      "--client-ca", str(cc_tls["ca"])])),
            cwd=b.d, env={"PYTHONUNBUFFERED": "1"},
            log=b.lay.logs / f"{name}.log", ports=(b.ports.chaincode_server(k),),
            marker=CHAINCODE_SERVER_MODULE,
        )
        write_specs(b.d, specs)
        c["pid"] = launch(b.d, name, specs[name])


def _approve_and_commit(b: _Build, chaincodes: dict[str, dict[str, Any]]) -> None:
    """Every organisation approves each chaincode definition, then organisation 1 commits it."""
    b.step(f"approveformyorg x {N_ORGS} orgs x {len(CHAINCODES)} chaincodes")
    admin = b.admin
    definition = ["--channelID", CHANNEL, "--version", CHAINCODE_VERSION, "--sequence", str(CHAINCODE_SEQUENCE)]
    jobs = [(i, name) for i in range(1, N_ORGS + 1) for name in CHAINCODES]
    with ThreadPoolExecutor(N_ORGS) as pool:
        list(pool.map(lambda job: admin.approve(admin.peer_env(job[0]), admin.orderer_args, definition, job[1],
                                                chaincodes[job[1]]["package_id"]), jobs))
    b.step("commit (endorsed by all 6 peers)")
    peer_args: list[str] = []
    for i in range(1, N_ORGS + 1):
        peer_args += ["--peerAddresses", f"127.0.0.1:{b.ports.peer(i)}",
                      "--tlsRootCertFiles", str(b.lay.peer_dir(i) / "tls" / "ca.crt")]
    msp_ids = {f"Org{i}MSP" for i in range(1, N_ORGS + 1)}
    for name in CHAINCODES:
        admin.commit(admin.peer_env(1), admin.orderer_args, definition, name, peer_args, msp_ids)


def _wait_committed_everywhere(admin: Admin, timeout: float = 60.0) -> None:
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


def _write_network_json(d: Path, inst: Installation, lay: Layout, ports: Ports, chaincodes: dict[str, Any],
                        batch_timeout: str, max_message_count: int, crypto: str) -> NetworkInfo:
    """Write ``network.json`` (everything a client needs) and read it back."""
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
            "admin": identity_dict(m, lay.user_dir(i, "Admin")),
            "client": identity_dict(m, lay.user_dir(i, "User1")),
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
            "admin": identity_dict("OrdererMSP", lay.orderer_admin_dir),
            "batch_timeout": batch_timeout,
            "max_message_count": max_message_count,
        },
        "orgs": orgs,
        "chaincodes": chaincodes,
    }
    write_json(d / "network.json", raw)
    return load_network(d)


def _ca_entry(lay: Layout, ports: Ports, i: int, name: str) -> dict[str, str]:
    """A CA's entry in ``network.json``."""
    return {"name": name, "endpoint": f"127.0.0.1:{ports.ca(i)}",
            "tls_ca_cert": str(lay.d / "ca" / name / "ca-cert.pem")}


def _restart(d: Path, say: Callable[[str], None]) -> NetworkInfo:
    """Start every stopped process of an existing network (its ledgers are kept)."""
    specs = read_specs(d)
    order = ([n for n in specs if n.startswith("ca-")] + ["orderer"] + [n for n in specs if n.startswith("peer")]
             + [n for n in specs if n in CHAINCODES])
    started = []
    for name in order:
        if running_pid(d, name, specs[name]) is None:
            pid = launch(d, name, specs[name])
            if name in CHAINCODES:
                update_chaincode_pid(d, name, pid)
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
        specs = read_specs(d)
        # in waves: chaincode servers and peers (in parallel), then the orderer, then the CAs
        waves: dict[int, list[str]] = {}
        for name in specs:
            waves.setdefault(2 if name.startswith("ca-") else 1 if name == "orderer" else 0, []).append(name)

        def stop_one(name: str) -> str | None:
            pid = running_pid(d, name, specs[name])
            if pid is not None:
                terminate(pid, specs[name].marker)
            (d / "run" / f"{name}.pid").unlink(missing_ok=True)
            return name if pid is not None else None

        for wave in sorted(waves):
            with ThreadPoolExecutor(len(waves[wave])) as pool:
                stopped += [n for n in pool.map(stop_one, sorted(waves[wave])) if n is not None]
        for name in CHAINCODES:
            if name in specs:
                update_chaincode_pid(d, name, None)
    if wipe and d.exists():
        if not (d / STATE_MARKER).exists():
            raise FabricNetworkError(f"refusing to remove {d}: it is not a uwbledger Fabric network directory")
        shutil.rmtree(d)
    return stopped
