"""The embedded ledger end to end: identities, endorsement, MVCC, blocks, reopen, tamper detection."""

from __future__ import annotations

import base64
import os
import json
import shutil
import sqlite3
from pathlib import Path

import pytest

from uwbledger.ledger import open_ledger
from uwbledger.ledger.api import CommitError, EndorseError, EvaluateError, GatewayError, SubmitError
from uwbledger.ledger.client import LedgerClient, LedgerInputError, get_latest
from uwbledger.ledger.embedded import EmbeddedLedger, LedgerError
from uwbledger.ledger.embedded import blocks as B
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.ledger.identity import create_ca, issue_identity, save_identity
from uwbledger.scenario import load_scenario

SC = load_scenario("paper")
START = {nd.id: (nd.position or nd.start)[:2] for nd in SC.nodes}


def tick_positions(tick: int) -> dict[int, tuple[float, float, float, float]]:
    return {n: (x + 0.01 * tick * (n % 3), y - 0.005 * tick, 0.0, 0.95) for n, (x, y) in START.items()}


@pytest.fixture(scope="module")
def base_ledger(tmp_path_factory) -> Path:
    """A paper-layout ledger with 5 ticks recorded and allocated (kept closed; copy to mutate)."""
    path = tmp_path_factory.mktemp("ledger") / "l"
    with open_ledger("embedded", path, SC) as led:
        client = LedgerClient(led, SC)
        for t in range(5):
            client.record_tick(t, 0.2 * t, {"uwb": tick_positions(t)})
            client.allocate_roles(t)
    return path


@pytest.fixture
def ledger_copy(base_ledger, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(base_ledger, dst)
    (dst / "LOCK").unlink(missing_ok=True)
    return dst


def test_round_trip_and_verify(base_ledger):
    rep = verify_ledger(base_ledger)
    assert rep.ok, rep.summary()
    # genesis + deploy(2 blocks) + 5 x (records block + allocation block)
    assert rep.blocks == 13 and rep.valid == 2 + 5 * 7
    with EmbeddedLedger(base_ledger) as led:
        client = LedgerClient(led, SC)
        a = client.get_assignment()
        assert a.tick == 4 and len(a.active) == SC.k and {1, 2} <= set(a.active)
        assert a.role_of(a.passive[0]) == "passive"
        rec = client.get_latest(8)
        assert rec.tick == 4 and rec.msp_id == "Org6MSP"
        assert rec.x == pytest.approx(tick_positions(4)[8][0], abs=5e-4)
        assert [r.tick for r in client.get_path(5, "uwb", 0.2, 0.6)] == [1, 2, 3]
        # A record block carries all six organisations' transactions of the tick: one fsync.
        header, data, meta = led.store.block(3)
        assert len(B.unpack_data(data)) == 6 and json.loads(meta)["validation"] == ["VALID"] * 6
        env = B.parse_envelope(B.unpack_data(data)[0])
        assert len(env.endorsements) == 4  # majority of 6 organisations
        assert len({e["msp_id"] for e in env.endorsements}) == 4


def test_reopen_keeps_everything_and_continues(ledger_copy):
    with open_ledger("embedded", ledger_copy, SC) as led:
        assert led.height == 13
        client = LedgerClient(led, SC)
        client.record_tick(5, 1.0, {"uwb": tick_positions(5), "reference": tick_positions(5)})
        assert client.allocate_roles(5).tick == 5
    with open_ledger("embedded", ledger_copy, SC, create=False) as led:
        assert led.height == 15
        c = led.gateway("Org2/client").get_network().get_contract("pathtracking")
        assert get_latest(c, 4, "reference").tick == 5
    assert verify_ledger(ledger_copy).ok


def test_second_open_is_refused(ledger_copy):
    with EmbeddedLedger(ledger_copy):
        with pytest.raises(LedgerError, match="open in another process"):
            EmbeddedLedger(ledger_copy)
    with pytest.raises(LedgerError, match="no embedded ledger here"):
        EmbeddedLedger(ledger_copy / "nothing")


def test_rejections_change_nothing(ledger_copy):
    with EmbeddedLedger(ledger_copy) as led:
        h0 = led.height
        org2 = led.gateway("Org2/client").get_network().get_contract("pathtracking")
        body = json.dumps({"tick": 9, "t_ms": 9000, "source": "uwb", "positions": [
            {"node": 3, "x_mm": 0, "y_mm": 0, "z_mm": 0, "quality_ppm": 1}]})
        with pytest.raises(EndorseError, match="node 3 is owned by Org1MSP, caller is Org2MSP") as ei:
            org2.submit_transaction("RecordPositions", body)
        assert ei.value.transaction_id
        with pytest.raises(EvaluateError, match="unknown node 99"):
            org2.evaluate_transaction("GetLatest", "99", "uwb")
        with pytest.raises(GatewayError, match="chaincode 'nope' is not deployed"):
            led.gateway("Org2/client").get_network().get_contract("nope")
        with pytest.raises(GatewayError, match="channel 'other' does not exist"):
            led.gateway("Org2/client").get_network("other")
        client = LedgerClient(led, SC)
        bad = tick_positions(9)
        bad[4] = (float("nan"), 0.0, 0.0, 0.5)
        with pytest.raises(LedgerInputError, match="node 4 x is nan"):
            client.record_tick(9, 1.8, {"uwb": bad})
        with pytest.raises(LedgerInputError, match="node 6 quality = 1.5"):
            client.record_tick(9, 1.8, {"uwb": {6: (0.0, 0.0, 0.0, 1.5)}})
        assert led.height == h0
        assert client.get_latest(4).tick == 4
    assert verify_ledger(ledger_copy).ok


def test_identity_from_unknown_ca_is_rejected(ledger_copy):
    rogue_ca = create_ca("Org1", "Org1MSP")  # same names, different CA key
    save_identity(ledger_copy / "crypto", issue_identity(rogue_ca, "mallory", "client"))
    with EmbeddedLedger(ledger_copy) as led:
        h0 = led.height
        c = led.gateway("Org1/mallory").get_network().get_contract("pathtracking")
        body = json.dumps({"tick": 9, "t_ms": 9000, "source": "uwb", "positions": [
            {"node": 3, "x_mm": 0, "y_mm": 0, "z_mm": 0, "quality_ppm": 1}]})
        with pytest.raises(EndorseError, match="not issued by CA"):
            c.submit_transaction("RecordPositions", body)
        with pytest.raises(EvaluateError, match="not issued by CA"):
            c.evaluate_transaction("GetNodes")
        # A peer identity is a valid member but may not submit.
        peer = led.gateway("Org1/peer0").get_network().get_contract("roleallocation")
        with pytest.raises(EndorseError, match="only admin or client may submit"):
            peer.submit_transaction("AllocateRoles", "10")
        assert led.height == h0


def test_mvcc_conflict_in_one_block(ledger_copy):
    with EmbeddedLedger(ledger_copy) as led:
        roles = led.gateway("Org3/client").get_network().get_contract("roleallocation")
        first = roles.submit_async("AllocateRoles", "10")
        second = roles.submit_async("AllocateRoles", "11")  # simulated on the same state
        s1, s2 = first.get_status(), second.get_status()
        assert s1.successful and s1.block_number == s2.block_number
        assert s2.code == "MVCC_READ_CONFLICT"
        with pytest.raises(CommitError) as ei:
            a, b = roles.submit_async("AllocateRoles", "12"), roles.submit_async("AllocateRoles", "13")
            a.get_status()
            assert b.get_status().code == "MVCC_READ_CONFLICT"
            raise CommitError("second was invalidated", code=b.get_status().code)
        assert ei.value.code == "MVCC_READ_CONFLICT"
        assert json.loads(roles.evaluate_transaction("GetAssignment"))["tick"] == 12
    rep = verify_ledger(ledger_copy)
    assert rep.ok and rep.codes["MVCC_READ_CONFLICT"] == 2


@pytest.mark.parametrize("policy,count", [("any", 1), ("all", 6), ("3", 3)])
def test_endorsement_policy_is_configurable(tmp_path, policy, count):
    with open_ledger("embedded", tmp_path / "l", SC, policy=policy) as led:
        assert led.config.required_endorsements() == count
        _, data, _ = led.store.block(led.height - 1)
        assert len(B.parse_envelope(B.unpack_data(data)[0]).endorsements) == count
    assert verify_ledger(tmp_path / "l").ok


# -- tamper detection -------------------------------------------------------------

def _flip(blob: bytes, i: int) -> bytes:
    return blob[:i] + bytes([blob[i] ^ 0x01]) + blob[i + 1:]


TAMPER = [
    ("block header", "UPDATE blocks SET header=? WHERE number=4", lambda db: _flip(_col(db, "header", 4), 10), 4),
    ("block data", "UPDATE blocks SET data=? WHERE number=5", lambda db: _flip(_col(db, "data", 5), 300), 5),
    ("block metadata", "UPDATE blocks SET metadata=? WHERE number=6",
     lambda db: _col(db, "metadata", 6).replace(b'"VALID"]', b'"MVCC_READ_CONFLICT"]'), 6),
    ("genesis config", "UPDATE blocks SET data=? WHERE number=0", lambda db: _flip(_col(db, "data", 0), 500), 0),
]


def _col(db: sqlite3.Connection, col: str, number: int) -> bytes:
    return bytes(db.execute(f"SELECT {col} FROM blocks WHERE number=?", (number,)).fetchone()[0])


@pytest.mark.parametrize("what,sql,value,block", TAMPER, ids=[t[0] for t in TAMPER])
def test_verify_names_first_tampered_block(ledger_copy, what, sql, value, block):
    db = sqlite3.connect(ledger_copy / "ledger.sqlite")
    db.execute(sql, (value(db),))
    db.commit()
    db.close()
    rep = verify_ledger(ledger_copy)
    assert not rep.ok and rep.first_bad_block == block, rep.summary()


@pytest.mark.parametrize("table", ["state", "state insert", "history", "history delete", "txs", "missing block"])
def test_verify_detects_derived_table_changes(ledger_copy, table):
    db = sqlite3.connect(ledger_copy / "ledger.sqlite")
    if table == "state":
        db.execute("UPDATE state SET value=replace(value, '\"quality_ppm\":950000', '\"quality_ppm\":950001') "
                   "WHERE key='latest/uwb/0000000005'")
    elif table == "state insert":
        db.execute("INSERT INTO state VALUES ('pathtracking', 'latest/uwb/0000000099', x'7b7d', 5, 0)")
    elif table == "history delete":
        db.execute("DELETE FROM history WHERE key='latest/uwb/0000000005' AND block=7")
    elif table == "history":
        db.execute("UPDATE history SET ts_ns=ts_ns+1 WHERE key='latest/uwb/0000000005' AND block=5")
    elif table == "txs":
        db.execute("UPDATE txs SET code='MVCC_READ_CONFLICT' WHERE block=7")
    else:
        db.execute("DELETE FROM blocks WHERE number=8")
    assert db.total_changes >= 1
    db.commit()
    db.close()
    rep = verify_ledger(ledger_copy)
    assert not rep.ok, rep.summary()
    assert rep.first_bad_block is not None


def test_verify_checks_signatures_even_if_chain_is_rehashed(ledger_copy):
    """An attacker who edits a transaction and recomputes every hash is caught by the signatures."""
    db = sqlite3.connect(ledger_copy / "ledger.sqlite")
    rows = db.execute("SELECT number, header, data, metadata FROM blocks ORDER BY number").fetchall()
    prev = B.ZERO_HASH
    for number, header, data, meta in rows:
        data = bytes(data)
        if number == 5:
            envs = B.unpack_data(data)
            e = json.loads(envs[0])
            resp = json.loads(e["response"])
            value = base64.b64decode(resp["rwset"]["writes"][0][2])
            forged = value.replace(b'"quality_ppm":950000', b'"quality_ppm":950001')  # forge a quality
            assert forged != value
            resp["rwset"]["writes"][0][2] = base64.b64encode(forged).decode()
            e["response"] = B.canonical_json(resp).decode()
            envs[0] = B.canonical_json(e)
            data = B.pack_data(envs)
        header = B.make_header(number, prev, data)
        prev = B.block_hash(header)
        db.execute("UPDATE blocks SET header=?, data=? WHERE number=?", (header, data, number))
    db.commit()
    db.close()
    rep = verify_ledger(ledger_copy)
    assert not rep.ok and rep.first_bad_block == 5
    assert "signature" in rep.problem or "response" in rep.problem, rep.problem


def test_verify_detects_raw_byte_flip_in_file(ledger_copy):
    raw = (ledger_copy / "ledger.sqlite").read_bytes()
    assert not (ledger_copy / "ledger.sqlite-wal").exists() or \
        (ledger_copy / "ledger.sqlite-wal").stat().st_size == 0
    i = raw.index(b"RecordPositions")  # the function name inside a stored proposal of a block
    (ledger_copy / "ledger.sqlite").write_bytes(_flip(raw, i + 3))
    rep = verify_ledger(ledger_copy)
    assert not rep.ok and rep.first_bad_block is not None and rep.first_bad_block >= 3, rep.summary()


def test_non_deterministic_chaincode_is_refused(ledger_copy):
    class Flaky:
        name = "roleallocation"

        def invoke(self, stub, function, args):
            stub.put_state("x", os.urandom(8))
            return b"ok"

    with EmbeddedLedger(ledger_copy) as led:
        led.contracts["roleallocation"] = Flaky()
        c = led.gateway("Org1/client").get_network().get_contract("roleallocation")
        h0 = led.height
        with pytest.raises(EndorseError, match="endorsements differ between peers"):
            c.submit_transaction("Anything")
        assert led.height == h0


def test_open_ledger_errors(tmp_path, ledger_copy):
    with pytest.raises(ValueError, match="unknown ledger backend 'sqlite'"):
        open_ledger("sqlite", tmp_path / "x", SC)
    with pytest.raises(LedgerError, match="create=False"):
        open_ledger("embedded", tmp_path / "missing", SC, create=False)
    from dataclasses import replace

    fewer = replace(SC, orgs=SC.orgs[:5], nodes=tuple(n for n in SC.nodes if n.owner != "Org6"))
    with pytest.raises(LedgerError, match="differ from the scenario"):
        open_ledger("embedded", ledger_copy, fewer)
    with pytest.raises(ValueError, match="endorsement policy must be"):
        open_ledger("embedded", tmp_path / "p", SC, policy="most")
    with open_ledger("embedded", ledger_copy, SC) as led:  # the failed open released the lock
        assert led.backend == "embedded" and "Org6/client" in led.identities


def _endorsed(led, label="Org2/client", tick=20):
    from uwbledger.ledger.client import encode_positions

    return led.endorse(led.identity(label), "pathtracking", "RecordPositions",
                       [encode_positions(tick, tick * 0.2, "uwb", {4: (1.0, 1.0, 0.0, 0.5)})])


def test_committer_invalidates_bad_transactions(ledger_copy):
    with EmbeddedLedger(ledger_copy, verify_signatures_at_commit=True) as led:
        parts, result = _endorsed(led)
        parts.signature = parts.signature[:-2] + bytes([parts.signature[-2] ^ 1, parts.signature[-1]])
        assert led.submit(parts, result).get_status().code == "BAD_PROPOSAL"
        parts, result = _endorsed(led)
        parts.endorsements = parts.endorsements[:3]  # below the majority of 6
        assert led.submit(parts, result).get_status().code == "ENDORSEMENT_POLICY_FAILURE"
        parts, result = _endorsed(led)
        good = led.submit(parts, result)
        assert good.get_status().successful
        with pytest.raises(SubmitError, match="duplicate transaction id"):
            led.submit(parts, result)  # the same signed transaction replayed
        assert good.get_status().successful
        assert get_latest(led.gateway("Org1/client").get_network().get_contract("pathtracking"), 4).tick == 20
    rep = verify_ledger(ledger_copy)
    assert rep.ok, rep.summary()
    assert rep.codes == {"VALID": 38, "BAD_PROPOSAL": 1, "ENDORSEMENT_POLICY_FAILURE": 1}


def test_execution_once_produces_verifiable_ledger(tmp_path):
    with open_ledger("embedded", tmp_path / "l", SC, execution="once") as led:
        client = LedgerClient(led, SC)
        for t in range(3):
            client.step(t, 0.2 * t, {"uwb": tick_positions(t)})
        _, data, _ = led.store.block(led.height - 2)
        assert len(B.parse_envelope(B.unpack_data(data)[0]).endorsements) == 4
    assert verify_ledger(tmp_path / "l").ok


def test_cached_creator_check_still_rejects_unknown_ca_and_expiry(ledger_copy, monkeypatch):
    """The per-certificate MSP check is cached; the cache must not let anything else through."""
    import datetime as dt
    from types import SimpleNamespace

    import uwbledger.ledger.embedded.ledger as L

    rogue_ca = create_ca("Org1", "Org1MSP")
    save_identity(ledger_copy / "crypto", issue_identity(rogue_ca, "mallory", "client"))
    with EmbeddedLedger(ledger_copy) as led:
        good = led.gateway("Org1/client").get_network().get_contract("pathtracking")
        good.evaluate_transaction("GetNodes")  # Org1/client's certificate is now cached
        assert len(led._known_certs) == 1
        bad = led.gateway("Org1/mallory").get_network().get_contract("pathtracking")
        for _ in range(2):  # a rejection is never cached as a pass
            with pytest.raises(EvaluateError, match="not issued by CA"):
                bad.evaluate_transaction("GetNodes")
        assert len(led._known_certs) == 1
        # The cached certificate is rejected once its validity period has ended.
        later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=20 * 365)

        class FutureDatetime(dt.datetime):
            @classmethod
            def now(cls, tz=None):
                return later

        monkeypatch.setattr(L, "_dt", SimpleNamespace(datetime=FutureDatetime, timezone=dt.timezone))
        h0 = led.height
        with pytest.raises(EndorseError, match="not valid at"):
            good.submit_transaction("GetNodes")
        assert led.height == h0


def test_tampered_proposal_signature_rejected_with_cached_certificate(ledger_copy):
    with EmbeddedLedger(ledger_copy) as led:
        ident = led.identity("Org1/client")
        led.gateway(ident).get_network().get_contract("pathtracking").evaluate_transaction("GetNodes")
        pb, sig, prop = led._proposal(ident, "pathtracking", "GetNodes", [], None)
        led._check_proposal(pb, sig, prop, EndorseError)  # valid
        with pytest.raises(EndorseError, match="signature does not verify"):
            led._check_proposal(pb.replace(b"GetNodes", b"GetNodez"), sig, prop, EndorseError)


def test_replay_refused_from_the_tx_index_alone(ledger_copy):
    """A replay is refused from the tx index even when the in-memory statuses are gone (and after
    a reopen, from the index loaded at open), and a replay that reaches the committer is DUPLICATE_TXID."""
    with EmbeddedLedger(ledger_copy) as led:
        parts, result = _endorsed(led)
        assert hash(parts.tx_id) not in led._tx_hashes
        assert led.submit(parts, result).get_status().successful
        assert hash(parts.tx_id) in led._tx_hashes
        led._status.clear()
        with pytest.raises(SubmitError, match="duplicate transaction id"):
            led.submit(parts, result)
    with EmbeddedLedger(ledger_copy) as led:
        assert hash(parts.tx_id) in led._tx_hashes  # loaded from the tx index at open
        with pytest.raises(SubmitError, match="duplicate transaction id"):
            led.submit(parts, result)
        # Past the orderer's check (as if ordered by someone else): the committer refuses it.
        h = led.height
        led._queue.append((parts, parts.envelope(), False))
        led._queued_ids.add(parts.tx_id)
        led.flush()
        assert led.store.block(h) is not None
        meta = json.loads(led.store.block(h)[2])
        assert meta["validation"] == ["DUPLICATE_TXID"]


def test_default_commit_verifies_what_was_not_produced_here(ledger_copy, monkeypatch):
    """Without verify_signatures_at_commit, a changed or foreign transaction is still verified at commit."""
    calls = []
    real = B.check_signatures
    monkeypatch.setattr(B, "check_signatures", lambda *a, **k: calls.append(a[1].tx_id) or real(*a, **k))
    with EmbeddedLedger(ledger_copy) as led:
        assert not led.verify_signatures_at_commit
        parts, result = _endorsed(led)  # produced here, unchanged: committed without re-verification
        assert led.submit(parts, result).get_status().successful
        assert calls == []
        parts, result = _endorsed(led, tick=21)
        parts.signature = parts.signature[:-2] + bytes([parts.signature[-2] ^ 1, parts.signature[-1]])
        assert led.submit(parts, result).get_status().code == "BAD_PROPOSAL"
        parts, result = _endorsed(led, tick=22)
        e = dict(parts.endorsements[1])
        sig = base64.b64decode(e["signature"])
        e["signature"] = base64.b64encode(sig[:-1] + bytes([sig[-1] ^ 1])).decode()
        parts.endorsements = [parts.endorsements[0], e] + parts.endorsements[2:]
        assert led.submit(parts, result).get_status().code == "ENDORSEMENT_POLICY_FAILURE"
        # A transaction this ledger never endorsed (parsed from bytes) is verified too, and can be valid.
        other, res2 = _endorsed(led, tick=23)
        foreign = B.parse_envelope(other.envelope())
        led._produced.clear()
        assert led.submit(foreign, res2).get_status().successful
        assert len(calls) == 3
    rep = verify_ledger(ledger_copy)
    assert rep.ok, rep.summary()
