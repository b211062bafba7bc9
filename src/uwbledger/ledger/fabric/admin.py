"""The network's administrator: Fabric's command-line tools (peer, osnadmin, configtxgen, cryptogen, fabric-ca-client)."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

from .info import load_network
from .install import Installation, installed
from .layout import FabricNetworkError, Layout, state_dir
from .ports import Ports
from .processes import clean_env


class Admin:
    """Runs Fabric's command-line tools for the network, each call logged to ``logs/admin.log``."""

    def __init__(self, inst: Installation, lay: Layout, ports: Ports, *, netns: str | None = None,
                 peer_envs: dict[int, dict[str, str]] | None = None) -> None:
        self.inst, self.lay, self.ports = inst, lay, ports
        self.log_path = lay.logs / "admin.log"
        #: run every tool inside this network namespace (the admin's own host), None: here
        self.netns = netns
        #: the ``peer`` CLI environment per organisation index, when not the one-machine layout's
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

    def peer_env(self, i: int, user: str = "Admin") -> dict[str, str]:
        """Environment of the ``peer`` CLI acting as ``user`` of organisation ``i`` against its peer."""
        if i in self.peer_envs:
            return dict(self.peer_envs[i])
        return {
            "FABRIC_CFG_PATH": str(self.lay.peer_home(i)),
            "CORE_PEER_LOCALMSPID": f"Org{i}MSP",
            "CORE_PEER_MSPCONFIGPATH": str(self.lay.user_dir(i, user) / "msp"),
            "CORE_PEER_ADDRESS": f"127.0.0.1:{self.ports.peer(i)}",
            "CORE_PEER_TLS_ENABLED": "true",
            "CORE_PEER_TLS_ROOTCERT_FILE": str(self.lay.peer_dir(i) / "tls" / "ca.crt"),
        }

    def peer(self, i: int, *args: str, **kw: Any) -> str:
        """``peer ARGS`` as organisation ``i``'s admin."""
        return self.run([str(self.inst.binary("peer")), *args], env=self.peer_env(i), **kw)

    @property
    def orderer_args(self) -> list[str]:
        """The ``peer`` CLI's arguments that name the orderer (TLS)."""
        return ["-o", f"127.0.0.1:{self.ports.orderer}", "--tls",
                "--cafile", str(self.lay.orderer_node_dir / "tls" / "ca.crt")]


def admin_for(directory: str | os.PathLike[str] | None) -> Admin:
    """The administrator of the network brought up in ``directory`` (read from ``network.json``)."""
    d = state_dir(directory)
    info = load_network(d)
    envs = {}
    for name, org in info.raw["orgs"].items():
        cfg_dir = org["peer"].get("cfg_dir")
        if cfg_dir:  # a view over organisations' own folders (multi-host): each peer's files are named
            envs[int(name[3:])] = {
                "FABRIC_CFG_PATH": cfg_dir, "CORE_PEER_LOCALMSPID": org["msp_id"],
                "CORE_PEER_MSPCONFIGPATH": org["admin"]["msp_dir"], "CORE_PEER_ADDRESS": org["peer"]["endpoint"],
                "CORE_PEER_TLS_ENABLED": "true", "CORE_PEER_TLS_ROOTCERT_FILE": org["peer"]["tls_ca_cert"]}
    return Admin(installed(Path(info.raw["fabric_home"])), Layout(d), Ports(info.port_base), peer_envs=envs)
