"""Separate hosts on one machine: Linux network namespaces joined by a bridge.

A :class:`HostNet` makes one network namespace per host (an organisation, an
orderer node), each with its own address on a private /24, all joined by one
Linux bridge (which has an address of its own, :attr:`HostNet.supervisor`, from
which the supervising process probes the hosts' ports), so the processes of a multi-host Fabric network can be started
each inside its host (:attr:`ProcessSpec.netns`) and reach each other only by
address. ``cut(host)`` takes a host off the bridge (a network partition) and
``heal(host)`` puts it back. Everything is created by :meth:`HostNet.create`
and removed by :meth:`HostNet.remove` (also on errors half-way); names carry a
per-instance prefix so two instances never touch each other's devices.

Needs root (CAP_NET_ADMIN) and the ``ip`` tool (iproute2). The namespaces have
no route out (no default route, no forwarding): traffic stays on the bridge.
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
from dataclasses import dataclass, field

from uwbledger.errors import UwbledgerError


class HostNetError(UwbledgerError, RuntimeError):
    """A namespace, link or address could not be created or removed; the message says which."""


def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise HostNetError(f"ip {' '.join(args)}: {(proc.stderr or proc.stdout).strip()}")


def free_subnet(candidates: list[str] | None = None) -> str:
    """The first /24 among ``candidates`` (default 10.215.0.0/24 .. 10.239.0.0/24) that no route of this
    namespace overlaps, so that test sessions running side by side get bridges of their own."""
    proc = subprocess.run(["ip", "-4", "route", "show"], capture_output=True, text=True)
    if proc.returncode != 0:
        raise HostNetError(f"ip -4 route show: {(proc.stderr or proc.stdout).strip()}")
    routed = []
    for line in proc.stdout.splitlines():
        dest = line.split()[0] if line.strip() else ""
        if dest and dest != "default":
            try:
                routed.append(ipaddress.ip_network(dest, strict=False))
            except ValueError:
                continue
    for cand in candidates or [f"10.{k}.0.0/24" for k in range(215, 240)]:
        net = ipaddress.ip_network(cand)
        if not any(net.overlaps(r) for r in routed):
            return cand
    raise HostNetError(f"no free subnet among {candidates or '10.215-239.0.0/24'}: every one is routed already")


@dataclass
class HostNet:
    """Namespaces ``{prefix}-{host}`` with addresses ``subnet.1, .2, ...`` on bridge ``{prefix}-br``."""

    hosts: tuple[str, ...]
    prefix: str = field(default_factory=lambda: f"uwb{os.getpid() % 100000}")
    subnet: str = "10.211.0.0/24"
    addresses: dict[str, str] = field(default_factory=dict, init=False)  #: host -> IPv4 address
    #: the bridge's own address: the supervising process (this namespace) probes and dials hosts from it
    supervisor: str = field(default="", init=False)
    _made: list[tuple[str, str]] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if shutil.which("ip") is None:
            raise HostNetError("the 'ip' tool (iproute2) is not on PATH: network namespaces need it")
        net = ipaddress.ip_network(self.subnet)
        if len(self.hosts) != len(set(self.hosts)) or len(self.hosts) > net.num_addresses - 3:
            raise HostNetError(f"hosts must be distinct and fit in {self.subnet}: {self.hosts}")
        if len(self.prefix) > 8:
            raise HostNetError(f"prefix {self.prefix!r} is longer than 8 characters (interface names are short)")
        hosts_ip = list(net.hosts())
        self.addresses = {h: str(hosts_ip[i]) for i, h in enumerate(self.hosts)}
        self.supervisor = str(hosts_ip[-1])
        self._prefixlen = net.prefixlen

    def netns(self, host: str) -> str:
        """The namespace name of ``host``."""
        return f"{self.prefix}-{host}"

    def _veth(self, host: str) -> tuple[str, str]:
        i = self.hosts.index(host)
        return f"{self.prefix}h{i}", f"{self.prefix}n{i}"  # bridge side, namespace side (<= 15 chars)

    @property
    def bridge(self) -> str:
        return f"{self.prefix}br"

    def create(self) -> "HostNet":
        """Make the bridge, then per host a namespace, a veth pair and its address; all links up."""
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            self._made.append(("link", self.bridge))
            _ip("addr", "add", f"{self.supervisor}/{self._prefixlen}", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            for host in self.hosts:
                ns = self.netns(host)
                outer, inner = self._veth(host)
                _ip("netns", "add", ns)
                self._made.append(("netns", ns))
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
                self._made.append(("link", outer))
                _ip("link", "set", inner, "netns", ns)
                _ip("link", "set", outer, "master", self.bridge)
                _ip("link", "set", outer, "up")
                _ip("-n", ns, "addr", "add", f"{self.addresses[host]}/{self._prefixlen}", "dev", inner)
                _ip("-n", ns, "link", "set", inner, "up")
        except BaseException:
            self.remove()
            raise
        return self

    def cut(self, host: str) -> None:
        """Take ``host`` off the bridge: nothing reaches it or leaves it until :meth:`heal`."""
        _ip("link", "set", self._veth(host)[0], "down")

    def heal(self, host: str) -> None:
        """Put ``host`` back on the bridge."""
        _ip("link", "set", self._veth(host)[0], "up")

    def exec_prefix(self, host: str) -> list[str]:
        """The argv prefix that runs a program inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.netns(host)]

    def remove(self) -> None:
        """Remove everything this instance made (namespaces take their veth ends with them)."""
        errors = []
        for kind, name in reversed(self._made):
            proc = subprocess.run(["ip", kind, "del", name], capture_output=True, text=True)
            if proc.returncode != 0 and "Cannot find" not in proc.stderr and "No such" not in proc.stderr:
                errors.append(f"ip {kind} del {name}: {proc.stderr.strip()}")
        self._made.clear()
        if errors:
            raise HostNetError("; ".join(errors))

    def __enter__(self) -> "HostNet":
        return self.create()

    def __exit__(self, *exc: object) -> None:
        self.remove()
