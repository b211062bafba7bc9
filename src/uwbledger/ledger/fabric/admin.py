"""The network's administrator: Fabric's command-line tools (peer, osnadmin, configtxgen, cryptogen, fabric-ca-client)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any

from .info import load_network
from .install import Installation, installed
from .layout import FabricNetworkError, Layout, org_number, state_dir
from .ports import Ports
from .processes import clean_env


class Admin:
    """Runs Fabric's command-line tools for the network, each call logged to ``logs/admin.log``."""

    def __init__(self, inst: Installation, lay: Layout, ports: Ports, *, netns: str | None = None,
                 peer_envs: dict[int | str, dict[str, str]] | None = None) -> None:
        self.inst, self.lay, self.ports = inst, lay, ports
        self.log_path = lay.logs / "admin.log"
        #: run every tool inside this network namespace (the admin's own host), None: here
        self.netns = netns
        #: the ``peer`` CLI environment per organisation (its name, and N for ``Org<N>``), when not the
        #: one-machine layout's
        self.peer_envs = peer_envs or {}

    def run(self, argv: list[str], env: dict[str, str] | None = None, retries: int = 0,
            retry_on: tuple[str, ...] = (), timeout: float = 120.0) -> str:
        """Run ``argv``; retry while its output names one of ``retry_on``; raise with the output tail."""
        full_env = clean_env()
        full_env["FABRIC_LOGGING_SPEC"] = "warning"
        full_env.update(env or {})
        if self.netns:
            argv = ["ip", "netns", "exec", self.netns, *argv]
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
            shown = argv[4:] if self.netns else argv
            raise FabricNetworkError(f"{Path(shown[0]).name} {' '.join(shown[1:3])} failed (exit {proc.returncode}):\n"
                                     f"{out.strip()[-3000:]}")
        raise AssertionError("unreachable")

    def peer_env(self, i: int | str, user: str = "Admin") -> dict[str, str]:
        """Environment of the ``peer`` CLI acting as ``user`` of organisation ``i`` (N of ``Org<N>``, or
        the organisation's name in a consortium's view) against its peer."""
        if i in self.peer_envs:
            return dict(self.peer_envs[i])
        if isinstance(i, str):
            raise FabricNetworkError(f"no organisation {i!r} in this network")
        return {
            "FABRIC_CFG_PATH": str(self.lay.peer_home(i)),
            "CORE_PEER_LOCALMSPID": f"Org{i}MSP",
            "CORE_PEER_MSPCONFIGPATH": str(self.lay.user_dir(i, user) / "msp"),
            "CORE_PEER_ADDRESS": f"127.0.0.1:{self.ports.peer(i)}",
            "CORE_PEER_TLS_ENABLED": "true",
            "CORE_PEER_TLS_ROOTCERT_FILE": str(self.lay.peer_dir(i) / "tls" / "ca.crt"),
        }

    def peer(self, i: int | str, *args: str, **kw: Any) -> str:
        """``peer ARGS`` as organisation ``i``'s admin."""
        return self.run([str(self.inst.binary("peer")), *args], env=self.peer_env(i), **kw)

    @property
    def orderer_args(self) -> list[str]:
        """The ``peer`` CLI's arguments that name the orderer (TLS)."""
        return ["-o", f"127.0.0.1:{self.ports.orderer}", "--tls",
                "--cafile", str(self.lay.orderer_node_dir / "tls" / "ca.crt")]


    # -- the channel and chaincode steps, shared by the one-machine network and the consortium members --

    def join_orderer(self, admin_endpoint: str, ca_file: Path, client_tls: Path, channel: str, block: Path,
                     timeout_s: float = 120.0) -> None:
        """``osnadmin channel join`` (mutual TLS with ``client_tls/client.{crt,key}``), then wait until the
        node is an active consenter of ``channel``."""
        osn = [str(self.inst.binary("osnadmin")), "channel"]
        conn = ["-o", admin_endpoint, "--ca-file", str(ca_file), "--client-cert", str(client_tls / "client.crt"),
                "--client-key", str(client_tls / "client.key")]
        self.run([*osn, "join", "--channelID", channel, "--config-block", str(block), *conn], retries=10,
                 retry_on=("connection refused",))
        deadline = time.monotonic() + timeout_s
        while True:
            out = self.run([*osn, "list", "--channelID", channel, *conn], retries=10, retry_on=("connection refused",))
            body = json.loads(out[out.index("{"):out.rindex("}") + 1])
            if body.get("status") == "active" and body.get("consensusRelation") == "consenter":
                return
            if time.monotonic() > deadline:
                raise FabricNetworkError(f"orderer {admin_endpoint} did not become an active consenter of {channel}: "
                                         f"{body}")
            time.sleep(0.2)

    def join_peer(self, env: dict[str, str], block: Path) -> None:
        """``peer channel join`` as the admin in ``env`` against its own peer (retried while it starts)."""
        self.run([str(self.inst.binary("peer")), "channel", "join", "-b", str(block)], env=env, retries=10,
                 retry_on=("connection refused", "Unavailable"))

    def install(self, env: dict[str, str], package: Path | str) -> None:
        """``peer lifecycle chaincode install`` of a package on the peer in ``env``."""
        self.lifecycle(env, "install", str(package), retries=10, retry_on=("connection refused", "Unavailable"))

    def lifecycle(self, env: dict[str, str], *args: str, **kw: Any) -> str:
        """``peer lifecycle chaincode ARGS`` with the ``peer`` CLI environment ``env``."""
        return self.run([str(self.inst.binary("peer")), "lifecycle", "chaincode", *args], env=env, **kw)

    def approve(self, env: dict[str, str], orderer_args: list[str], definition: list[str], name: str,
                package_id: str) -> None:
        """``approveformyorg`` of chaincode ``name`` with ``package_id``, as the admin in ``env``."""
        # The peer CLI waits for the approval's commit event (30 s by default); on a loaded 2-core
        # machine that can take longer (seen in CI: "timed out waiting for txid on all peers"). A
        # timed-out approval cannot simply be retried (it may still commit), so wait longer instead.
        self.lifecycle(env, "approveformyorg", *orderer_args, *definition, "--waitForEventTimeout", "120s",
                       "--name", name, "--package-id", package_id, retries=20, retry_on=RETRY_ORDERING,
                       timeout=180.0)

    def commit(self, env: dict[str, str], orderer_args: list[str], definition: list[str], name: str,
               peer_args: list[str], msp_ids: set[str], timeout_s: float = 120.0) -> None:
        """Wait until every organisation in ``msp_ids`` approved chaincode ``name``, then commit it,
        endorsed by the peers in ``peer_args`` (``--peerAddresses A --tlsRootCertFiles F`` each)."""
        deadline = time.monotonic() + timeout_s
        while True:
            out = self.lifecycle(env, "checkcommitreadiness", *definition, "--name", name, "--output", "json")
            approvals = json.loads(out[out.index("{"):])["approvals"]
            if msp_ids <= {msp for msp, ok in approvals.items() if ok}:
                break
            if time.monotonic() > deadline:
                raise FabricNetworkError(f"{name}: not approved by every organisation: {approvals}")
            time.sleep(0.5)
        self.lifecycle(env, "commit", *orderer_args, *definition, "--waitForEventTimeout", "120s", "--name", name,
                       *peer_args, retries=5, retry_on=RETRY_ORDERING, timeout=180.0)


#: CLI failures worth retrying while the ordering service elects a leader or a node starts
RETRY_ORDERING = ("no Raft leader", "SERVICE_UNAVAILABLE", "connection refused", "Unavailable")


def admin_for(directory: str | os.PathLike[str] | None) -> Admin:
    """The administrator of the network brought up in ``directory`` (read from ``network.json``)."""
    d = state_dir(directory)
    info = load_network(d)
    envs: dict[int | str, dict[str, str]] = {}
    for name, org in info.raw["orgs"].items():
        cfg_dir = org["peer"].get("cfg_dir")
        if cfg_dir:  # a view over organisations' own folders (multi-host): each peer's files are named
            n = org_number(name)
            envs[name if n is None else n] = envs[name] = {
                "FABRIC_CFG_PATH": cfg_dir, "CORE_PEER_LOCALMSPID": org["msp_id"],
                "CORE_PEER_MSPCONFIGPATH": org["admin"]["msp_dir"], "CORE_PEER_ADDRESS": org["peer"]["endpoint"],
                "CORE_PEER_TLS_ENABLED": "true", "CORE_PEER_TLS_ROOTCERT_FILE": org["peer"]["tls_ca_cert"]}
    return Admin(installed(Path(info.raw["fabric_home"])), Layout(d), Ports(info.port_base), peer_envs=envs)
