"""End to end on a real Fabric v2.5 network (six organisations, majority
endorsement, chaincode as a service running our shim): the Python Gateway
client against the peers' Gateway service.

Uses the session fixture ``fabric_network`` (tests/ledger/fabric/conftest.py);
if the network cannot come up these tests FAIL, they are never skipped.

The chaincode state is shared by every test of the session, so the tests run
one timeline: the first test needs the fresh network (it compares with a
fresh embedded ledger) and later ones continue from the latest tick/time on
the ledger. Nodes are 1..6 (the registry of ``test_network.py`` uses node 7
as Org1's, which these tests never register).
"""

from __future__ import annotations

import datetime
import json
import threading
import time
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from uwbledger.ledger import open_ledger
from uwbledger.ledger.api import (
    PATH_TRACKING,
    ROLE_ALLOCATION,
    CommitError,
    CommitStatusError,
    EndorseError,
    EvaluateError,
    GatewayError,
    SubmitError,
)
from uwbledger.ledger.client import LedgerClient, encode_positions
from uwbledger.ledger.fabric import network as fabnet
from uwbledger.ledger.fabric.backend import FabricBackendError, connect, open_fabric_ledger
from uwbledger.ledger.fabric.gateway import FabricGateway, Timeouts
from uwbledger.ledger.fabric.signing import Identity, Signer
from uwbledger.scenario import parse_scenario

pytestmark = pytest.mark.fabric

#: positions (metres, relative UWB frame) at tick 0; robots drift with the tick
LAYOUT = {1: (0.0, 0.0), 2: (3.4, 0.0), 3: (1.7, 1.4), 4: (0.2, 3.1), 5: (3.3, 3.0), 6: (1.6, 3.8)}
OWNERS = {1: "Org1", 2: "Org1", 3: "Org2", 4: "Org3", 5: "Org4", 6: "Org5"}
FAST = Timeouts(evaluate_s=5, endorse_s=5, submit_s=5, commit_status_s=10)


def _scenario():
    nodes = []
    for nid, (x, y) in LAYOUT.items():
        if nid <= 2:
            nodes.append({"id": nid, "owner": OWNERS[nid], "fixed": True, "position": [x, y, 0.0]})
        else:
            nodes.append({"id": nid, "owner": OWNERS[nid], "start": [x, y, 0.0], "waypoints": [[x, y]]})
    return parse_scenario({
        "name": "fabric-e2e", "seed": 1, "duration_s": 2.0,
        "roles": {"k": 4, "cost": "tiers-triangles", "solver": "exhaustive", "always_active": [1, 2], "hysteresis": 0.0},
        "orgs": [{"name": f"Org{i}"} for i in range(1, 7)],
        "nodes": nodes,
    })


def _positions(tick: int) -> dict[int, tuple[float, float, float, float]]:
    """Deterministic moving layout: robots 3..6 swing by up to 0.8 m, so roles change over ticks."""
    out = {}
    for nid, (x, y) in LAYOUT.items():
        if nid > 2:
            dx = 0.8 * ((tick * (nid - 1)) % 5 - 2) / 2
            dy = 0.6 * ((tick * nid) % 3 - 1)
            x, y = x + dx, y + dy
        out[nid] = (round(x, 3), round(y, 3), 0.0, 0.9)
    return out


@pytest.fixture(scope="module")
def scenario():
    return _scenario()


@pytest.fixture(scope="module")
def session(fabric_network, scenario):
    s = open_fabric_ledger(fabric_network.dir, scenario, require_fresh=True, timeouts=FAST)
    yield s
    s.close()


def _latest(session) -> tuple[int, int]:
    """(next tick, next t_ms) continuing the ledger's timeline."""
    roles = session.gateway("Org1/client").get_network().get_contract(ROLE_ALLOCATION)
    path = session.gateway("Org1/client").get_network().get_contract(PATH_TRACKING)
    try:
        tick = json.loads(roles.evaluate_transaction("GetAssignment"))["tick"] + 1
    except EvaluateError:
        tick = 0
    recs = json.loads(path.evaluate_transaction("GetLatestAll", "uwb"))["positions"]
    t_ms = max([r["record"]["t_ms"] for r in recs if r["record"]] + [0]) + 200
    return tick, t_ms


# ---------------------------------------------------------------------------


def test_chaincode_servers_serve_every_peer(fabric_network, session):
    """Both chaincodes answer on all six peers (each peer dialled the chaincode servers)."""
    for org in session.organisations:
        gw = session.gateway(f"{org}/client")
        p = gw.get_network().get_contract(PATH_TRACKING).new_proposal("GetNodes")
        nodes = json.loads(p.evaluate(target_organizations=[f"{org}MSP"]))["nodes"]
        assert nodes == {str(n): f"{o}MSP" for n, o in OWNERS.items()}
        p = gw.get_network().get_contract(ROLE_ALLOCATION).new_proposal("GetConfig")
        cfg = json.loads(p.evaluate(target_organizations=[f"{org}MSP"]))
        assert (cfg["n"], cfg["k"], cfg["always_active"]) == (6, 4, [1, 2])
    for name, cc in fabric_network.chaincodes.items():
        assert cc.package_id.startswith(f"{name}_")


def test_fabric_roles_equal_embedded_roles(session, scenario, tmp_path):
    """Same positions, same contracts: Fabric and the embedded ledger publish identical assignments."""
    embedded = open_ledger("embedded", tmp_path / "ledger", scenario)
    try:
        fab, emb = LedgerClient(session, scenario), LedgerClient(embedded, scenario)
        tick0, _ = _latest(session)
        assert tick0 == 0, "this test needs the fresh network of the session"
        seen_active = set()
        for tick in range(6):
            t_s = 1.0 + 0.2 * tick
            for c in (fab, emb):
                statuses = c.record_tick(tick, t_s, {"uwb": _positions(tick)})
                assert all(s.successful for s in statuses)
            a_f, a_e = fab.allocate_roles(tick), emb.allocate_roles(tick)
            assert (a_f.tick, a_f.active, a_f.passive, a_f.cost, a_f.inputs_hash) == \
                   (a_e.tick, a_e.active, a_e.passive, a_e.cost, a_e.inputs_hash)
            assert len(a_f.active) == 4 and {1, 2} <= set(a_f.active)
            assert fab.get_assignment(tick) == a_f
            seen_active.add(a_f.active)
        assert len(seen_active) >= 2, "the layout should change the roles at least once"
    finally:
        embedded.close()


def _evaluate_when_committed(contract, function: str, *args: str, org: str, attempts: int = 200):
    """Evaluate on ``org``'s own peer, retrying (50 ms apart) while it has not yet committed the block."""
    for _ in range(attempts - 1):
        try:
            return json.loads(contract.new_proposal(function, *args).evaluate(target_organizations=[org]))
        except EvaluateError:
            time.sleep(0.05)
    return json.loads(contract.new_proposal(function, *args).evaluate(target_organizations=[org]))


def test_submit_and_evaluate_both_contracts(session):
    tick, t_ms = _latest(session)
    statuses = []
    for org in sorted(set(OWNERS.values())):
        mine = {n: p for n, p in _positions(tick).items() if OWNERS[n] == org}
        c = session.gateway(f"{org}/client").get_network().get_contract(PATH_TRACKING)
        commit = c.submit_async("RecordPositions", encode_positions(tick, t_ms / 1000, "uwb", mine))
        statuses.append(commit.require_valid())
    assert all(s.code == "VALID" and s.block_number > 0 for s in statuses)
    # role allocation by Org4's client, read back by Org6 (which owns no node) on its own peer
    alloc = session.gateway("Org4/client").get_network().get_contract(ROLE_ALLOCATION)
    result = json.loads(alloc.submit_transaction("AllocateRoles", str(tick)))
    reader = session.gateway("Org6/client").get_network().get_contract(ROLE_ALLOCATION)
    # The commit status came from Org4's peer; Org6's peer delivers the block a moment later.
    back = _evaluate_when_committed(reader, "GetAssignment", str(tick), org="Org6MSP")
    assert back == result and back["tick"] == tick and len(back["active"]) == 4
    assert sorted(back["active"] + back["passive"]) == [1, 2, 3, 4, 5, 6]
    latest3 = json.loads(reader.network.get_contract(PATH_TRACKING).evaluate_transaction("GetLatest", "3", "uwb"))
    assert (latest3["t_ms"], latest3["msp"], latest3["x_mm"]) == (t_ms, "Org2MSP", round(_positions(tick)[3][0] * 1000))


def test_used_network_is_refused_for_a_new_run(fabric_network, scenario, tmp_path):
    """Fabric state cannot be reset: a second run on the same network fails loudly, naming the fix."""
    with pytest.raises(FabricBackendError, match="already holds role assignments.*fabric down --wipe"):
        open_fabric_ledger(fabric_network.dir, scenario)
    smaller = parse_scenario({
        "name": "smaller", "roles": {"k": 2, "always_active": [1, 2]},
        "orgs": [{"name": f"Org{i}"} for i in range(1, 7)],
        "nodes": [{"id": 1, "owner": "Org1", "fixed": True, "position": [0, 0, 0]},
                  {"id": 2, "owner": "Org1", "fixed": True, "position": [3.4, 0, 0]}],
    })
    with pytest.raises(FabricBackendError, match=r"registers node\(s\) \['3', '4', '5', '6'\]"):
        open_fabric_ledger(fabric_network.dir, smaller, require_fresh=False)
    # a run folder records which network held its ledger
    with open_fabric_ledger(fabric_network.dir, scenario, create=False) as s:
        assert s.identities[:2] == ("Org1/admin", "Org1/client") and len(s.identities) == 12


def test_org2_cannot_record_org1_robot(session):
    tick, t_ms = _latest(session)
    c = session.gateway("Org2/client").get_network().get_contract(PATH_TRACKING)
    body = encode_positions(tick, t_ms / 1000, "uwb", {1: (0.5, 0.5, 0.0, 0.9)})
    with pytest.raises(EndorseError) as ei:
        c.submit_transaction("RecordPositions", body)
    err = ei.value
    assert err.transaction_id and len(err.transaction_id) == 64
    assert err.details and all("access denied: node 1 is owned by Org1MSP, caller is Org2MSP" in d for d in err.details)
    latest = json.loads(c.evaluate_transaction("GetLatest", "1", "uwb"))
    assert latest["t_ms"] < t_ms and latest["msp"] == "Org1MSP"


def _rogue_identity() -> tuple[Identity, Signer]:
    """A client certificate claiming Org1MSP, issued by a CA the channel does not know."""
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "org1.uwbledger.local"),
                         x509.NameAttribute(NameOID.COMMON_NAME, "ca.org1.uwbledger.local")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
          .not_valid_after(now + datetime.timedelta(days=30))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "org1.uwbledger.local"),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, "client"),
                         x509.NameAttribute(NameOID.COMMON_NAME, "User1@org1.uwbledger.local")])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=30))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256()))
    return Identity("Org1MSP", cert.public_bytes(serialization.Encoding.PEM)), Signer(key)


def test_identity_from_unknown_ca_is_rejected(fabric_network, session):
    ident, signer = _rogue_identity()
    peer = fabric_network.orgs["Org1"].peer
    gw = FabricGateway(peer.endpoint, identity=ident, signer=signer, tls_root_cert=Path(peer.tls_ca_cert).read_bytes(),
                       host_override=peer.host_override, identity_name="rogue", timeouts=FAST)
    try:
        c = gw.get_network().get_contract(PATH_TRACKING)
        with pytest.raises(EvaluateError) as ev:
            c.evaluate_transaction("GetNodes")
        assert ev.value.transaction_id and len(ev.value.transaction_id) == 64
        tick, t_ms = _latest(session)
        with pytest.raises(EndorseError) as en:
            c.submit_transaction("RecordPositions", encode_positions(tick, t_ms / 1000, "uwb", {1: (9.0, 9.0, 0.0, 0.9)}))
        text = str(en.value).lower()
        assert "access denied" in text or "creator" in text or "unknown authority" in text, str(en.value)
    finally:
        gw.close()
    latest = json.loads(session.gateway("Org1/client").get_network().get_contract(PATH_TRACKING)
                        .evaluate_transaction("GetLatest", "1", "uwb"))
    assert latest["x_mm"] != 9000


def test_single_org_endorsement_fails_the_policy(session):
    """Endorsed by Org1 alone (MAJORITY needs 4 of 6): ordered, then invalidated at commit."""
    tick, t_ms = _latest(session)
    c = session.gateway("Org1/client").get_network().get_contract(PATH_TRACKING)
    body = encode_positions(tick, t_ms / 1000, "uwb", {1: (0.0, 0.0, 0.0, 0.9), 2: (3.4, 0.0, 0.0, 0.9)})
    tx = c.new_proposal("RecordPositions", body).endorse(endorsing_organizations=["Org1MSP"])
    commit = tx.submit()
    with pytest.raises(CommitError) as ei:
        commit.require_valid()
    assert ei.value.code == "ENDORSEMENT_POLICY_FAILURE"
    assert ei.value.transaction_id == tx.transaction_id
    assert commit.get_status().block_number > 0
    latest = json.loads(c.evaluate_transaction("GetLatest", "1", "uwb"))
    assert latest["t_ms"] < t_ms, "an invalidated transaction must not change the state"


@pytest.mark.slow
def test_peer_and_chaincode_crash_during_5hz_stream(fabric_network, session):
    """Kill peer3 and the pathtracking server mid-stream, restart them: typed errors, nothing lost, catch-up."""
    d = fabric_network.dir
    gw = connect(d, "Org1/client", timeouts=FAST)
    c = gw.get_network().get_contract(PATH_TRACKING)
    _, t_ms0 = _latest(session)
    valid: dict[str, int] = {}  # tx id -> t_ms
    failures: list[GatewayError] = []
    other: list[BaseException] = []
    ops: list[threading.Thread] = []

    def chaos(action):
        def run():
            try:
                action()
            except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
                other.append(exc)
        t = threading.Thread(target=run)
        t.start()
        ops.append(t)

    n_ticks, kill_at, restart_at = 40, 8, 20
    period = 0.2
    start = time.monotonic()
    try:
        for i in range(n_ticks):
            if i == kill_at:
                chaos(lambda: (fabnet.stop_process(d, "peer3", kill=True), fabnet.stop_process(d, "pathtracking", kill=True)))
            if i == restart_at:
                for t in ops:
                    t.join()
                chaos(lambda: (fabnet.start_process(d, "pathtracking"), fabnet.start_process(d, "peer3")))
            t_ms = t_ms0 + 200 * i
            body = encode_positions(i, t_ms / 1000, "uwb", {1: (0.0, 0.0, 0.0, 0.9), 2: (3.4, 0.001 * i, 0.0, 0.9)})
            try:
                commit = c.submit_async("RecordPositions", body)
                status = commit.get_status()
                if status.successful:
                    valid[status.transaction_id] = t_ms
                else:
                    failures.append(CommitError(status.code, transaction_id=status.transaction_id, code=status.code))
            except GatewayError as exc:
                failures.append(exc)
            # 5 Hz pacing (the stream's rate, not an assertion)
            delay = start + period * (i + 1) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for t in ops:
            t.join()
        kinds: dict[str, int] = {}
        for e in failures:
            kinds[type(e).__name__] = kinds.get(type(e).__name__, 0) + 1
        print(f"stream: {len(valid)} VALID of {n_ticks}, failures {kinds}")
        assert not other, other
        assert failures, "killing the chaincode server must make some transactions fail"
        assert all(e.transaction_id for e in failures), "every failure must carry its transaction id"
        assert len(valid) >= kill_at, "transactions before the crash must have committed"
        # After the restart the stream recovers: the last ticks are VALID again.
        last = max(valid.values())
        assert last >= t_ms0 + 200 * (n_ticks - 3), "the stream did not recover after the restart"

        # Nothing committed is lost: every VALID transaction is on the ledger, on peer1 and on peer3.
        h1 = fabnet.channel_height(d, 1)
        deadline = time.monotonic() + 60
        while fabnet.channel_height(d, 3) < h1 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert fabnet.channel_height(d, 3) >= h1, "peer3 did not catch up"
        paths = {}
        for org in ("Org1MSP", "Org3MSP"):
            p = c.new_proposal("GetPath", "1", "uwb", str(t_ms0), str(t_ms0 + 200 * n_ticks))
            paths[org] = json.loads(p.evaluate(target_organizations=[org]))["records"]
        assert paths["Org1MSP"] == paths["Org3MSP"]
        on_ledger = {r["tx_id"]: r["t_ms"] for r in paths["Org1MSP"]}
        assert valid.items() <= on_ledger.items()
        # A transaction may be on the ledger although the client saw no VALID status only
        # if its submit or commit-status call failed (the outcome was unknown to the client).
        unknown = {e.transaction_id for e in failures if isinstance(e, (SubmitError, CommitStatusError))}
        assert set(on_ledger) - set(valid) <= unknown
        latest = {}
        for org in ("Org1MSP", "Org3MSP"):
            p = c.new_proposal("GetLatestAll", "uwb")
            latest[org] = p.evaluate(target_organizations=[org])
        assert latest["Org1MSP"] == latest["Org3MSP"]
    finally:
        for t in ops:
            t.join()
        for name in ("peer3", "pathtracking"):  # leave the network whole for later tests
            try:
                fabnet.start_process(d, name)
            except fabnet.FabricNetworkError:
                pass
        gw.close()


@pytest.mark.slow
def test_uwbledger_run_on_fabric_gives_the_embedded_roles(tmp_path, monkeypatch):
    """``uwbledger run --ledger fabric`` (paper scenario, same seed) writes the roles and positions
    of ``--ledger embedded``. Needs a fresh network of its own: the paper's node owners differ
    from the session network's registry, and Fabric state cannot be reset."""
    from .conftest import assert_run_equals_embedded, test_port_base

    d = tmp_path / "net"
    port_base = test_port_base(skip=3)  # a free block: other test sessions on the machine may hold 28000
    try:
        fabnet.up(d, port_base=port_base)
        assert_run_equals_embedded(d, tmp_path, monkeypatch)
        pointer = json.loads((tmp_path / "fabric" / "ledger" / "fabric-network.json").read_text())
        assert Path(pointer["network_dir"]) == d
    finally:
        fabnet.down(d, wipe=True)
