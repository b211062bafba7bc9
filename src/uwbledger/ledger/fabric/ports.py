"""The port block of a network: every listener on 127.0.0.1, at fixed offsets from one base."""

from __future__ import annotations

import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from .layout import CHAINCODES, DEFAULT_PORT_BASE, N_ORGS, FabricNetworkError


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
        if not any(port_open(p) for p in ports):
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


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """True if something accepts TCP connections on ``host``:``port``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0
