"""Three etcdraft orderers, each on a host of its own (network namespaces): a leader, and a new one after
SIGKILL of the leader; the killed node restarts from its files and rejoins; with two of the three cut
off nobody leads (no split brain), and after healing a leader is back.

Real orderer binaries (the Fabric install), real namespaces created and removed by the test.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from uwbledger.ledger.fabric import lifecycle, processes, raft
from uwbledger.ledger.fabric.hosts import HostNet
from uwbledger.ledger.fabric.install import install


@pytest.mark.fabric
@pytest.mark.slow
def test_three_orderers_on_three_hosts_elect_a_new_leader_after_the_leader_is_killed(tmp_path: Path) -> None:
    install()
    d = tmp_path / "raft"
    hosts = ("orderer1", "orderer2", "orderer3")
    with HostNet(hosts, prefix=f"uwr{os.getpid() % 10000}", subnet="10.212.0.0/24") as net:
        try:
            nodes = raft.up_raft(d, net, list(hosts))
            for node in nodes:
                st = raft.channel_status(d, node)
                assert st["consensusRelation"] == "consenter", st
            leader = raft.raft_leader(nodes)
            t0 = time.monotonic()
            processes.stop_process(d, leader, kill=True)
            new_leader = raft.raft_leader(nodes, exclude=(leader,), timeout_s=60)
            failover_s = time.monotonic() - t0
            assert new_leader != leader
            print(f"raft fail-over: {leader} killed, {new_leader} leads after {failover_s:.2f} s")
            for node in nodes:
                if node.name != leader:
                    st = raft.channel_status(d, node)
                    assert st["status"] == "active", st
            processes.start_process(d, leader)  # restarts from its own files (WAL, ledger)
            back = next(n for n in nodes if n.name == leader)
            deadline = time.monotonic() + 60
            while True:
                st = raft.channel_status(d, back)
                if st.get("status") == "active" and st.get("consensusRelation") == "consenter":
                    break
                assert time.monotonic() < deadline, st
                time.sleep(0.5)
            assert raft.raft_leader(nodes) in {n.name for n in nodes}
            heights = {n.name: raft.channel_status(d, n)["height"] for n in nodes}
            assert len(set(heights.values())) == 1, heights  # the restarted node has the same chain
        finally:
            lifecycle.down(d, wipe=False)


def _leaders(nodes: list[raft.RaftNode]) -> set[str]:
    """Every node that reports itself leader right now (unreachable nodes report nothing)."""
    out = set()
    for node in nodes:
        try:
            out.add(raft.raft_leader([node], timeout_s=0.0))
        except raft.FabricNetworkError:
            pass
    return out


@pytest.mark.fabric
@pytest.mark.slow
def test_two_of_three_orderers_cut_off_leave_no_leader_until_healed(tmp_path: Path) -> None:
    install()
    d = tmp_path / "raft"
    hosts = ("orderer1", "orderer2", "orderer3")
    with HostNet(hosts, prefix=f"uwp{os.getpid() % 10000}", subnet="10.213.0.0/24") as net:
        try:
            nodes = raft.up_raft(d, net, list(hosts))
            leader = raft.raft_leader(nodes)
            others = [h for h, n in zip(hosts, nodes) if n.name != leader]
            survivor = next(n for h, n in zip(hosts, nodes) if n.name == leader)
            for h in others:  # the leader keeps its host; the two followers are cut off (each alone)
                net.cut(h)
            t0 = time.monotonic()
            # the leader loses its quorum and steps down (etcdraft CheckQuorum); watched from its own host
            deadline = t0 + 30
            while _leaders([survivor]):
                assert time.monotonic() < deadline, "the minority leader kept leading"
                time.sleep(0.1)
            stepped_down_s = time.monotonic() - t0
            time.sleep(3.0)
            assert not _leaders([survivor])  # and nobody is elected in a minority
            for h in others:
                net.heal(h)
            t1 = time.monotonic()
            back = raft.raft_leader(nodes, timeout_s=60)
            print(f"raft partition: minority leader stepped down after {stepped_down_s:.2f} s; "
                  f"after healing {back} leads within {time.monotonic() - t1:.2f} s")
            assert len(_leaders(nodes)) == 1
        finally:
            lifecycle.down(d, wipe=False)
