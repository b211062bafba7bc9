"""Faults under a 5 Hz record + allocate load on the multi-host consortium: six organisations and
three etcdraft orderers, each on a host of its own (network namespaces on a bridge, made and
removed here).

Each test asserts that no acknowledged transaction is lost (every acknowledged id is VALID in the
blocks of every surviving peer) and that every peer ends at one height, one last-block hash and one
state digest. Figures (time without commits, latency, catch-up) are printed (``-s``), not asserted.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from tests.ledger.fabric._faults import FAULT_TIMEOUTS, assert_nothing_lost, endorse_named, run_fault
from uwbledger.ledger.api import GatewayError
from uwbledger.ledger.fabric import digest, multihost, processes, raft
from uwbledger.bench.fabric_load import LoadGenerator, LoadReport, load_scenario

pytestmark = [pytest.mark.fabric, pytest.mark.slow]

#: how long one organisation stays cut off
PARTITION_S = 30.0


def _netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


@pytest.fixture(scope="module")
def consortium(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[multihost.ConsortiumNet, object]]:
    from uwbledger.ledger.fabric.install import install

    install()
    net, c = multihost.hostnet_consortium(6, 3, prefix=f"uwf{os.getpid() % 10000}",
                                          extra_hosts=("org7",))
    d = tmp_path_factory.mktemp("faults-mh") / "c"
    with net:
        try:
            cn = multihost.up_consortium(d, c, net=net)
            print(f"multi-host consortium up in {cn.seconds:.1f} s")
            yield cn, net
        finally:
            multihost.down_consortium(d)
    left = {n for n in _netns_names() if n.startswith(f"{net.prefix}-")}
    assert not left, f"the test's namespaces were not all removed: {left}"
    alive = _alive_processes(d)
    assert not alive, f"processes left running after the consortium was taken down: {alive}"


def _alive_processes(d: Path) -> list[str]:
    """Member processes (every folder under ``d/members``, Org7's too) whose pid still runs."""
    from uwbledger.ledger.fabric.processes import read_specs, running_pid

    return [f"{f.parent.name}/{name}" for f in sorted((d / "members").glob("*/processes.json"))
            for name, spec in read_specs(f.parent).items() if running_pid(f.parent, name, spec)]


@pytest.fixture(scope="module")
def load_session(consortium):
    """A session of every organisation the consortium has now (seven once the join test ran)."""
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.network import load_network

    cn, _net = consortium
    view = cn.d / "view7" if (cn.d / "view7" / "network.json").is_file() else cn.view
    scenario = load_scenario(sorted(load_network(view).orgs, key=lambda o: int(o[3:])))
    s = open_fabric_ledger(view, scenario, timeouts=FAULT_TIMEOUTS, require_fresh=False)
    yield s, scenario
    s.close()


def test_seventh_organisation_joins_the_consortium_and_endorses(consortium) -> None:
    """Org7's admin initialises its own folder on its own host; the config update adding it is
    signed by the admins of Org1..Org3 and submitted by Org4's (each in its own host and folder);
    its peer joins, approves the chaincodes and endorses (one of the 4 of 7 MAJORITY needs)."""
    from uwbledger.ledger.api import CHANNEL
    from uwbledger.ledger.client import encode_positions
    from uwbledger.ledger.fabric import configupdate
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.consortium import local_consortium
    from uwbledger.ledger.fabric.member import client_view, init_org

    cn, net = consortium
    t0 = time.monotonic()
    hosts = {f"Org{i}": net.addresses[f"org{i}"] for i in range(1, 8)}
    c7 = local_consortium(hosts, n_orgs=7, n_orderers=3,
                          orderer_hosts={n.name: n.host for n in cn.consortium.orderers})
    folder = cn.d / "members" / "Org7"
    init_org(c7, "Org7", folder, netns=net.netns("org7"))
    m = cn.members
    configupdate.add_member_org(cn.channel_dir, folder, [m["Org1"], m["Org2"], m["Org3"]], m["Org4"],
                                cn.d / "add-org7")
    view = client_view(cn.d / "view7", [*m.values(), folder], cn.channel_dir).parent
    config = configupdate.fetch_config(configupdate.member_cli(folder, cn.channel_dir), cn.d / "after-org7")
    assert configupdate.application_orgs(config) == [f"Org{i}MSP" for i in range(1, 8)]
    print(f"Org7 joined the multi-host channel in {time.monotonic() - t0:.1f} s")

    orgs = [f"Org{i}" for i in range(1, 8)]
    with open_fabric_ledger(view, load_scenario(orgs), timeouts=FAULT_TIMEOUTS) as s:
        assert len(digest.settle(s, orgs)) == 7
        c = s.gateway("Org7/client").get_network(CHANNEL).get_contract("pathtracking")
        codes = {}
        for k, endorsers in enumerate((["Org7MSP", "Org1MSP", "Org2MSP", "Org3MSP"], ["Org1MSP", "Org2MSP", "Org3MSP"])):
            body = encode_positions(0, 1.0 + k, "uwb", {9: (1.0, 1.0, 0.0, 0.9)})  # node 9: Org7's robot
            tx = endorse_named(c.new_proposal("RecordPositions", body, endorsing_organizations=endorsers))
            codes[len(endorsers)] = tx.submit().get_status().code
        assert codes == {4: "VALID", 3: "ENDORSEMENT_POLICY_FAILURE"}, codes


def _peer_catch_up(cn: multihost.ConsortiumNet, org: str, reference: str, timeout_s: float = 180.0) -> float:
    """Seconds until ``org``'s peer has the height ``reference``'s peer has now, read with each
    admin's own ``peer channel getinfo`` in its own host (a new connection every time, so what is
    measured is the peer's catch-up, not a client's reconnection)."""
    from uwbledger.ledger.fabric import configupdate
    from uwbledger.ledger.fabric.layout import FabricNetworkError

    t0 = time.monotonic()
    target = configupdate.height(configupdate.member_cli(cn.members[reference], cn.channel_dir))
    cli = configupdate.member_cli(cn.members[org], cn.channel_dir)
    while time.monotonic() - t0 < timeout_s:
        try:
            if configupdate.height(cli) >= target:
                return time.monotonic() - t0
        except FabricNetworkError:
            pass
        time.sleep(0.2)
    return float("inf")


def _spike(report: LoadReport, at: float) -> dict[str, float]:
    """Time without commits after ``at``, and latency before / around it (seconds)."""
    gap, _ = report.longest_gap(after=at)
    before = report.latencies(before=at)
    around = report.latencies(after=at - 1.0, before=at + gap + 1.0)
    return {"no_commit_s": round(gap, 3), "latency_p50_before_s": round(float(np.percentile(before, 50)), 3),
            "latency_max_around_s": round(float(around.max()), 3) if around.size else float("nan")}


def test_sigkill_of_the_raft_leader(consortium, load_session) -> None:
    cn, _net = consortium
    session, scenario = load_session
    nodes = cn.raft_nodes()
    figures: dict[str, object] = {}

    def fault(gen: LoadGenerator) -> dict[str, object]:
        leader = raft.raft_leader(nodes)
        folder, proc = cn.process(leader)
        t = gen.mark("kill")
        processes.stop_process(folder, proc, kill=True)
        figures["killed"] = leader
        figures["new_leader"] = raft.raft_leader(nodes, exclude=(leader,))
        t_new = gen.now()
        figures["new_leader_after_s"] = round(t_new - t, 3)
        while gen.acks_after(t_new) == 0 and gen.now() - t < 60:  # commits resume
            time.sleep(0.05)
        time.sleep(3.0)
        processes.start_process(folder, proc)  # restarts from its own files
        gen.mark("restarted")
        return figures

    report, figures, first = run_fault(session, scenario, fault)
    figures.update(_spike(report, report.marks["kill"]))
    print(f"leader SIGKILL: {figures}; load {report.summary()}")
    assert figures["new_leader"] != figures["killed"]
    assert any(a.t_ack > report.marks["kill"] + figures["no_commit_s"] for a in report.acks), "commits did not resume"
    assert_nothing_lost(session, report, first, [o.name for o in cn.consortium.orgs])


def test_one_organisation_cut_off_for_30_s_catches_up(consortium, load_session) -> None:
    cn, net = consortium
    session, scenario = load_session
    org = "Org3"
    figures: dict[str, float] = {}

    def fault(gen: LoadGenerator) -> dict[str, float]:
        gen.mark("cut")
        net.cut(org.lower())
        time.sleep(PARTITION_S)
        net.heal(org.lower())
        heal = gen.mark("heal")
        figures["catch_up_s"] = round(_peer_catch_up(cn, org, "Org1"), 3)
        # its robots' client notices its old connections are dead only when they time out
        while not gen.acked_by(org, after=heal) and gen.now() - heal < 120:
            time.sleep(0.2)
        return figures

    report, figures, first = run_fault(session, scenario, fault, after_s=5.0)
    cut, heal = report.marks["cut"], report.marks["heal"]
    others = [a for a in report.acks if a.org != org and cut + 12.0 < a.t_ack < heal]
    figures["others_acked_during_cut"] = len(others)
    figures["org_errors_during_cut"] = sum(f.org == org and cut < f.t < heal for f in report.failures)
    back = [a.t_ack for a in report.acks if a.org == org and a.t_ack > heal]
    figures["own_client_back_after_heal_s"] = round(min(back) - heal, 3) if back else float("inf")
    print(f"{org} cut {PARTITION_S:.0f} s: {figures}; load {report.summary()}")
    assert others, "the other organisations must keep committing (4 of the 5 others suffice)"
    assert figures["catch_up_s"] < 120, f"{org}'s peer did not catch up"
    assert any(a.org == org and a.t_ack > heal for a in report.acks), f"{org}'s robots never committed again"
    assert_nothing_lost(session, report, first, [o.name for o in cn.consortium.orgs])


def test_two_of_three_orderers_cut_off_stop_commits_until_healed(consortium, load_session) -> None:
    cn, net = consortium
    session, scenario = load_session
    cut_nodes = [n.name for n in cn.raft_nodes()][:2]
    figures: dict[str, float] = {}

    def fault(gen: LoadGenerator) -> dict[str, float]:
        gen.mark("cut")
        for n in cut_nodes:
            net.cut(n)
        time.sleep(15.0)
        for n in cut_nodes:
            net.heal(n)
        t = gen.mark("heal")
        while gen.acks_after(t) == 0 and gen.now() - t < 60:
            time.sleep(0.05)
        figures["resumed_after_heal_s"] = round(gen.now() - t, 3)
        return figures

    report, figures, first = run_fault(session, scenario, fault)
    cut, heal = report.marks["cut"], report.marks["heal"]
    # blocks ordered before the cut may still reach the peers for a moment; after that nothing commits
    late = [a for a in report.acks if cut + 3.0 < a.t_ack < heal]
    errors = [f for f in report.failures if cut < f.t < heal + 1.0]
    figures["errors_during_cut"] = len(errors)
    print(f"2 of 3 orderers cut: {figures}; errors {report.errors_by_type()}; load {report.summary()}")
    assert not late, f"{len(late)} transactions committed without an orderer majority: {late[:3]}"
    assert errors and all(f.error in {c.__name__ for c in _gateway_errors()} for f in errors), errors[:3]
    assert figures["resumed_after_heal_s"] < 60, "commits did not resume after healing"
    assert_nothing_lost(session, report, first, [o.name for o in cn.consortium.orgs])


def _gateway_errors() -> list[type]:
    """Every typed error of the client's errors module."""
    import uwbledger.ledger.api as api

    return [c for c in vars(api).values() if isinstance(c, type) and issubclass(c, GatewayError)]


def test_every_process_of_one_organisation_restarts_from_its_files(consortium, load_session) -> None:
    cn, _net = consortium
    session, scenario = load_session
    org = "Org5"
    folder = cn.members[org]
    names = list(processes.read_specs(folder))
    figures: dict[str, object] = {"processes": names}

    def fault(gen: LoadGenerator) -> dict[str, object]:
        gen.mark("kill")
        for name in names:
            processes.stop_process(folder, name, kill=True)
        time.sleep(5.0)
        gen.mark("start")
        for name in names:  # the spec order: CA, peer, chaincode servers
            processes.start_process(folder, name)
        figures["catch_up_s"] = round(digest.catch_up_time(session, org, "Org1"), 3)
        gen.mark("caught_up")
        return figures

    report, figures, first = run_fault(session, scenario, fault)
    print(f"{org} restarted: {figures}; load {report.summary()}")
    assert any(a.org == org and a.t_ack > report.marks["caught_up"] for a in report.acks), f"{org} did not recover"
    assert_nothing_lost(session, report, first, [o.name for o in cn.consortium.orgs])
