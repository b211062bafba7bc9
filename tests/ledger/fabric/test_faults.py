"""Faults under a 5 Hz record + allocate load on the one-machine network (its own, fresh).

Each test asserts that no acknowledged transaction is lost (every acknowledged id is VALID in
the blocks of every surviving peer) and that every peer ends at one height, one last-block
hash and one state digest. Figures are printed (``-s``), never asserted as timings.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from tests.ledger.fabric._faults import FAULT_TIMEOUTS, assert_nothing_lost, endorse_named, run_fault
from tests.ledger.fabric import conftest as fabric_conftest
from uwbledger.ledger.fabric import digest
from uwbledger.bench.fabric_load import Ack, LoadReport, load_scenario

pytestmark = [pytest.mark.fabric, pytest.mark.slow]


@pytest.fixture(scope="module")
def fault_net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    from uwbledger.ledger.fabric import install, network

    d = tmp_path_factory.mktemp("faults") / "net"
    try:
        install.install()
        network.up(d, port_base=fabric_conftest.test_port_base(skip=1))
    except Exception as exc:  # noqa: BLE001 - the tests fail loudly, never skip
        tails = fabric_conftest._log_tails(d)
        network.down(d, wipe=False)
        pytest.fail(f"the fault-test network could not be brought up: {exc}\n{tails}", pytrace=False)
    yield d
    network.down(d, wipe=True)


@pytest.fixture(scope="module")
def load_session(fault_net: Path):
    """A session of every organisation the network has now (seven once the join test ran)."""
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.network import load_network

    scenario = load_scenario(sorted(load_network(fault_net).orgs, key=lambda o: int(o[3:])))
    s = open_fabric_ledger(fault_net, scenario, timeouts=FAULT_TIMEOUTS, require_fresh=False)
    yield s, scenario
    s.close()


def test_seventh_organisation_joins_by_a_majority_signed_update_and_endorses(fault_net: Path) -> None:
    """Org7's admin makes its CA, identities and definition; 3 of 6 admins' signatures are refused,
    4 (a majority) accepted; its peer joins, approves the chaincodes and endorses."""
    import shutil

    from uwbledger.ledger.api import CHANNEL
    from uwbledger.ledger.client import encode_positions
    from uwbledger.ledger.fabric import configupdate
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.ledger.fabric.network import FabricNetworkError

    t0 = time.monotonic()
    envelope = configupdate.propose_org(fault_net, 7)
    assert (fault_net / "crypto" / "peerOrganizations" / "org7.uwbledger.local" / "users").is_dir()
    minority = envelope.with_name("minority.pb")
    shutil.copyfile(envelope, minority)
    for org in (1, 2):
        configupdate.sign_update(configupdate.one_machine_cli(fault_net, org), minority)
    with pytest.raises(FabricNetworkError, match="3 sub-policies were satisfied, but this policy requires 4"):
        configupdate.submit_update(configupdate.one_machine_cli(fault_net, 3), minority)  # 3 of 6 admins: not a majority
    for org in (1, 2, 3):
        configupdate.sign_update(configupdate.one_machine_cli(fault_net, org), envelope)
    configupdate.submit_update(configupdate.one_machine_cli(fault_net, 4), envelope)  # the 4th signature: a majority of 6
    t_update = time.monotonic() - t0
    info = configupdate.join_org(fault_net, 7)
    config = configupdate.fetch_config(configupdate.one_machine_cli(fault_net, 7), fault_net / "config" / "after-org7")
    assert configupdate.application_orgs(config) == [f"Org{i}MSP" for i in range(1, 8)]
    print(f"Org7: update signed and committed in {t_update:.1f} s, joined in {time.monotonic() - t0:.1f} s")

    orgs = [f"Org{i}" for i in range(1, 8)]
    with open_fabric_ledger(fault_net, load_scenario(orgs), timeouts=FAULT_TIMEOUTS) as s:
        assert digest.settle(s, orgs)[6].org == "Org7"  # peer7 replayed the whole chain: same height, state
        c = s.gateway("Org7/client").get_network(CHANNEL).get_contract("pathtracking")  # Org7's own peer
        codes = {}
        for k, endorsers in enumerate((["Org7MSP", "Org1MSP", "Org2MSP", "Org3MSP"], ["Org1MSP", "Org2MSP", "Org3MSP"])):
            body = encode_positions(0, 1.0 + k, "uwb", {9: (1.0, 1.0, 0.0, 0.9)})  # node 9 is Org7's robot
            tx = endorse_named(c.new_proposal("RecordPositions", body, endorsing_organizations=endorsers))
            codes[len(endorsers)] = tx.submit().get_status().code
        # MAJORITY Endorsement of 7 organisations is 4 (7 // 2 + 1), as it was of 6: Org7's
        # endorsement is one of the 4; three organisations without it are not enough
        assert codes == {4: "VALID", 3: "ENDORSEMENT_POLICY_FAILURE"}, codes
        assert c.submit_transaction("RecordPositions", encode_positions(0, 3.0, "uwb", {9: (1.1, 1.0, 0.0, 0.9)}))


def test_restart_every_process_of_one_organisation_from_its_files(fault_net: Path, load_session, tmp_path: Path) -> None:
    """SIGKILL Org3's CA and peer under load, start both again from processes.json and their files."""
    from uwbledger.ledger.fabric import network

    session, scenario = load_session
    org, procs = "Org3", ("ca-org3", "peer3")
    figures: dict[str, float] = {}

    def fault(gen) -> dict[str, float]:
        gen.mark("kill")
        for p in procs:
            network.stop_process(fault_net, p, kill=True)
        time.sleep(5.0)
        gen.mark("start")
        for p in procs:
            network.start_process(fault_net, p)
        figures["catch_up_s"] = digest.catch_up_time(session, org, "Org1")
        gen.mark("caught_up")
        return figures

    report, figures, first = run_fault(session, scenario, fault, log_path=tmp_path / "acks.jsonl")
    print(f"restart {org}: {report.summary()} figures {figures}")
    assert figures["catch_up_s"] < 120, f"{org}'s peer did not catch up: {figures}"
    kill, start = report.marks["kill"], report.marks["start"]
    others = [a for a in report.acks if a.org != org and kill + 1 < a.t_ack < start]
    assert others, "the other organisations must keep committing while Org3 is down"
    down = [f for f in report.failures if f.org == org and kill < f.t < start + 5]
    assert down, "Org3's client must get errors while its peer is down"
    assert any(a.org == org and a.t_ack > report.marks["caught_up"] for a in report.acks), "Org3 did not recover"
    assert (tmp_path / "acks.jsonl").read_text().count("\n") == len(report.acks)
    assert_nothing_lost(session, report, first, session.organisations)


def test_report_gap_and_latency_figures() -> None:
    acks = [Ack(f"t{i}", "record", "Org1", i, t - 0.1, t, 0.0) for i, t in enumerate([0.5, 1.0, 4.0, 4.2])]
    r = LoadReport(acks, [], 4, 5.0, {"kill": 1.2})
    assert r.longest_gap() == (3.0, 1.0)
    assert r.longest_gap(after=1.2) == (pytest.approx(2.8), 1.2)  # counted from the fault
    assert r.longest_gap(after=4.3) == (pytest.approx(0.7), 4.3)  # nothing after: to the end
    assert np.allclose(r.latencies(after=3.0), [0.1, 0.1])
    assert r.rate_hz() == 0.0 and r.summary()["acked"] == 4


def test_a_tick_counts_only_with_its_allocation_and_every_record() -> None:
    def ack(kind: str, org: str, tick: int, t: float) -> Ack:
        return Ack(f"{kind}{org}{tick}", kind, org, tick, t - 0.1, t, 0.0)

    acks = [ack("record", "Org1", 0, 0.2), ack("record", "Org2", 0, 0.2), ack("allocate", "Org1", 0, 0.4),
            ack("record", "Org1", 1, 0.4), ack("allocate", "Org1", 1, 0.6),  # Org2's record of tick 1 lost
            ack("record", "Org1", 2, 0.6), ack("record", "Org2", 2, 0.6)]  # tick 2 never allocated
    r = LoadReport(acks, [], 3, 2.0, {"fault": 1.0}, ("Org1", "Org2"), 5.0, (0.0, 0.2, 0.4))
    assert r.acked_ticks() == [0]
    assert r.rate_hz() == pytest.approx(0.5) and r.rate_hz(after=0.5) == 0.0
    assert r.rate_before("fault") == {"offered_hz": 5.0, "sent_hz": 3.0, "acked_hz": 1.0, "window_s": 1.0}
