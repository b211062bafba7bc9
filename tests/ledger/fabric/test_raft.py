"""Three etcdraft orderers, each on a host of its own (network namespaces): a leader, and a new one after
SIGKILL of the leader; the killed node restarts from its files and rejoins.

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
