"""Separate hosts on one machine: namespaces on a bridge, processes inside them, partitions, clean-up.

Real network namespaces, veth pairs and a bridge, created and removed by the test
(root is required; the suite runs as root). The processes are Python TCP echo
servers started by the network code's own launcher (:func:`processes.launch`).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from uwbledger.ledger.fabric import processes
from uwbledger.ledger.fabric.hosts import HostNet, HostNetError, free_subnet

ECHO = ("import socket, sys; s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); "
        "s.bind((sys.argv[1], 7051)); s.listen()\n"
        "while True:\n    c, _ = s.accept(); c.sendall(sys.argv[2].encode()); c.close()  # uwb-hosts-echo")


def _netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def _links() -> set[str]:
    out = subprocess.run(["ip", "-br", "link"], capture_output=True, text=True).stdout
    return {line.split()[0].split("@")[0] for line in out.splitlines() if line.strip()}


def _dial(net: HostNet, from_host: str, address: str, timeout: float = 2.0) -> str:
    """Connect from inside ``from_host`` to ``address``:7051; the echo's answer or 'unreachable'."""
    code = ("import socket, sys\ntry:\n    c = socket.create_connection((sys.argv[1], 7051), timeout=float(sys.argv[2]))\n"
            "    print(c.recv(100).decode())\nexcept OSError:\n    print('unreachable')")
    proc = subprocess.run([*net.exec_prefix(from_host), sys.executable, "-c", code, address, str(timeout)],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def _own(prefix: str) -> set[str]:
    """Namespaces and links of the HostNet with ``prefix`` (``{prefix}-host``, ``{prefix}br``, veths)."""
    own = re.compile(rf"{prefix}(-.+|br|[hn][0-9]+)")
    return {n for n in _netns_names() | _links() if own.fullmatch(n)}


def test_hosts_reach_each_other_by_address_until_cut_and_everything_is_removed(tmp_path: Path) -> None:
    prefix = f"uwt{os.getpid() % 10000}"
    net = HostNet(("org1", "org2", "orderer1"), prefix=prefix, subnet=free_subnet())
    pids = {}
    with net:
        assert {net.netns(h) for h in net.hosts} <= _netns_names()
        for host in ("org1", "org2"):
            spec = processes.ProcessSpec(
                argv=(sys.executable, "-c", ECHO, net.addresses[host], f"hello from {host}"), cwd=tmp_path,
                log=tmp_path / f"{host}.log", ports=(7051,), marker="uwb-hosts-echo", netns=net.netns(host),
                address=net.addresses[host])
            pids[host] = processes.launch(tmp_path, host, spec, timeout=30)  # ready = its port answers
        try:
            # each listens on its own address only: org2's echo is not on org1's loopback
            assert _dial(net, "org1", net.addresses["org2"]) == "hello from org2"
            assert _dial(net, "orderer1", net.addresses["org1"]) == "hello from org1"
            assert _dial(net, "org2", "127.0.0.1") == "unreachable"  # nothing of org1's on org2's loopback
            net.cut("org2")
            assert _dial(net, "org1", net.addresses["org2"], timeout=1.0) == "unreachable"
            assert _dial(net, "orderer1", net.addresses["org1"]) == "hello from org1"  # the rest still talk
            net.heal("org2")
            assert _dial(net, "org1", net.addresses["org2"], timeout=5.0) == "hello from org2"
        finally:
            for host, pid in pids.items():
                processes.terminate(pid, "uwb-hosts-echo", kill=True)
    # only this test's own: other sessions on the machine may make namespaces meanwhile
    assert not _own(prefix)


def test_a_failed_create_removes_what_it_made() -> None:
    prefix = f"uwx{os.getpid() % 10000}"
    net = HostNet(("a", "b"), prefix=prefix, subnet=free_subnet())
    subprocess.run(["ip", "netns", "add", net.netns("b")], check=True)  # taken: the second host cannot be made
    try:
        with pytest.raises(HostNetError, match=f"ip netns add {net.netns('b')}"):
            net.create()
        assert net.netns("a") not in _netns_names() and net.bridge not in _links()
    finally:
        subprocess.run(["ip", "netns", "del", net.netns("b")], check=True)
    assert not _own(prefix)


def test_bad_host_lists_are_refused() -> None:
    with pytest.raises(HostNetError, match="distinct"):
        HostNet(("a", "a"))
    with pytest.raises(HostNetError, match="longer than 8"):
        HostNet(("a",), prefix="much-too-long")
