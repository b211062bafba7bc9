"""Batch endorsement: one peer signature per batch over a Merkle root, each tx verifiable on its own."""

from __future__ import annotations

import base64
import json
import shutil
import sqlite3
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.ledger import open_ledger
from uwbledger.ledger.api import EndorseError, EvaluateError, GatewayError
from uwbledger.ledger.client import LedgerClient, encode_positions
from uwbledger.ledger.embedded import EmbeddedLedger
from uwbledger.ledger.embedded import blocks as B
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.ledger.identity import Identity
from uwbledger.scenario import load_scenario

SC = load_scenario("paper")
START = {nd.id: (nd.position or nd.start)[:2] for nd in SC.nodes}


def positions(tick: int) -> dict[int, tuple[float, float, float, float]]:
    return {n: (x + 0.01 * tick, y - 0.02 * tick * (n % 2), 0.0, 0.9) for n, (x, y) in START.items()}


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """Ledger with 3 ticks recorded through the batch path (blocks 3, 5, 7 hold the records)."""
    path = tmp_path_factory.mktemp("batch") / "l"
    with open_ledger("embedded", path, SC) as led:
        client = LedgerClient(led, SC)
        for t in range(3):
            client.step(t, 0.2 * t, {"uwb": positions(t)})
    return path


@pytest.fixture
def copy(base, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(base, dst)
    (dst / "LOCK").unlink(missing_ok=True)
    return dst


def _block_parts(led_or_path, number: int) -> list[B.TxParts]:
    if isinstance(led_or_path, EmbeddedLedger):
        data = led_or_path.store.block(number)[1]
    else:
        db = sqlite3.connect(led_or_path / "ledger.sqlite")
        data = bytes(db.execute("SELECT data FROM blocks WHERE number=?", (number,)).fetchone()[0])
        db.close()
    return [B.parse_envelope(e) for e in B.unpack_data(data)]


# -- the Merkle tree -----------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 40), data=st.data())
def test_merkle_paths_prove_exactly_their_leaf(n, data):
    leaves = [B.merkle_leaf(f"response {i}".encode()) for i in range(n)]
    root, paths = B.merkle_tree(leaves)
    for i in range(n):
        assert B.merkle_root_from_path(leaves[i], i, n, paths[i]) == root
    i = data.draw(st.integers(0, n - 1))
    j = data.draw(st.integers(0, n - 1))
    if j != i:  # another leaf at i's position, or i's leaf at another position, proves something else
        assert B.merkle_root_from_path(leaves[j], i, n, paths[i]) != root
        assert B.merkle_root_from_path(leaves[i], j, n, paths[i]) != root
    if paths[i]:
        k = data.draw(st.integers(0, len(paths[i]) - 1))
        bad = list(paths[i])
        bad[k] = bytes([bad[k][0] ^ 1]) + bad[k][1:]
        assert B.merkle_root_from_path(leaves[i], i, n, bad) != root
        assert B.merkle_root_from_path(leaves[i], i, n, paths[i][:-1]) is None  # a dropped sibling
    assert B.merkle_root_from_path(leaves[i], i, n, paths[i] + [leaves[0]]) is None  # an extra one
    if n > 1:  # a different batch size changes the signed message even when a root happens to match
        assert B.batch_message("c", n, root) != B.batch_message("c", n - 1, root)


def test_merkle_tree_of_one_is_the_leaf():
    leaf = B.merkle_leaf(b"x")
    assert B.merkle_tree([leaf]) == (leaf, [[]])
    with pytest.raises(ValueError):
        B.merkle_tree([])


# -- what the ledger writes ---------------------------------------------------------------

def test_tick_is_one_batch_each_peer_signs_once(base):
    assert verify_ledger(base).ok
    with EmbeddedLedger(base) as led:
        txs = _block_parts(led, 3)
        assert len(txs) == 6 and all(p.proposal["function"] == "RecordPositions" for p in txs)
        sig_of: dict[str, set[str]] = {}
        for p in txs:
            assert len(p.endorsements) == 4 and p.endorsements[0]["msp_id"] == p.creator[0]  # own org first
            assert B.check_signatures(led.config, p) is None  # each tx verifies from its own bytes
            for e in p.endorsements:
                sig_of.setdefault(e["msp_id"], set()).add(e["signature"])
        # 6 orgs, 4 endorsers per tx (own org, then the first others): every peer that endorses
        # something signs once for the batch, over as many leaves as transactions it endorsed
        assert sorted(sig_of) == [f"Org{i}MSP" for i in range(1, 7)]
        assert all(len(s) == 1 for s in sig_of.values())
        sizes = {e["msp_id"]: e["batch"]["size"] for p in txs for e in p.endorsements}
        assert sizes == {"Org1MSP": 6, "Org2MSP": 6, "Org3MSP": 6, "Org4MSP": 4, "Org5MSP": 1, "Org6MSP": 1}


def test_sign_and_verify_counts_per_batch(copy, monkeypatch):
    signs: list[str] = []
    real_sign = Identity.sign
    monkeypatch.setattr(Identity, "sign", lambda self, data: signs.append(self.label) or real_sign(self, data))
    import uwbledger.ledger.embedded.ledger as L

    verifies: list[int] = []
    real_verify = L.verify_signature
    monkeypatch.setattr(L, "verify_signature", lambda *a: verifies.append(1) or real_verify(*a))
    with EmbeddedLedger(copy) as led:
        client = LedgerClient(led, SC)
        client.record_tick(10, 2.0, {"uwb": positions(10)})
        clients = [s for s in signs if s.endswith("/client")]
        peers = [s for s in signs if s.endswith("/peer0")]
        assert len(clients) == 6 and sorted(peers) == sorted(set(peers)) and len(peers) == 6
        assert verifies == []  # own proposals, keys proven to match: not verified again
    assert verify_ledger(copy).ok


def test_batch_call_errors_are_per_call_and_bad_calls_change_nothing(copy):
    with EmbeddedLedger(copy) as led:
        h = led.height
        net = led.gateway("Org2/client").get_network()
        pt = net.get_contract("pathtracking")
        ok = encode_positions(11, 2.2, "uwb", {4: (1.0, 2.0, 0.0, 0.5)})
        for bad in ([("not a contract", "RecordPositions", [ok])], [(pt, "RecordPositions", [1.5])],
                    [(pt, "RecordPositions")]):
            with pytest.raises((GatewayError, TypeError)):
                led.submit_batch(bad)
        assert led.height == h and not led._queue
        # node 1 belongs to Org1: Org2's record of it is refused by the contract; the other goes on
        foreign = encode_positions(11, 2.2, "uwb", {1: (1.0, 2.0, 0.0, 0.5)})
        subs = led.submit_batch([(pt, "RecordPositions", [foreign]), (pt, "RecordPositions", [ok])])
        with pytest.raises(EndorseError):
            subs[0].get_status()
        assert subs[1].get_status().successful
        assert len(_block_parts(led, h)) == 1
    assert verify_ledger(copy).ok


# -- tampering ------------------------------------------------------------------------------

def _with_endorsement(p: B.TxParts, i: int, e: dict) -> B.TxParts:
    ends = [dict(x) for x in p.endorsements]
    ends[i] = e
    return B.parse_envelope(B.TxParts(p.tx_id, p.proposal_bytes, p.signature, p.proposal, p.response_bytes,
                                      p.response, ends, p.rwset).envelope())


def _swap_leaf(p, other):
    e = json.loads(json.dumps(p.endorsements[1]))
    e["batch"]["path"][0] = base64.b64encode(B.merkle_leaf(other.response_bytes)).decode()
    return _with_endorsement(p, 1, e)


def _drop_leaf(p, other):
    e = json.loads(json.dumps(p.endorsements[1]))
    e["batch"]["path"] = e["batch"]["path"][:-1]
    e["batch"]["size"] -= 1
    return _with_endorsement(p, 1, e)


def _move_index(p, other):
    e = json.loads(json.dumps(p.endorsements[1]))
    e["batch"]["index"] = (e["batch"]["index"] + 1) % e["batch"]["size"]
    return _with_endorsement(p, 1, e)


def _other_batch(p, other):
    """The same peer's signature and proof from another batch (same peer, different root)."""
    e = next(x for x in other.endorsements if x["msp_id"] == p.endorsements[1]["msp_id"])
    return _with_endorsement(p, 1, dict(e))


def _forged_response(p, other):
    """A response that is not what the peers endorsed (the leaf hash no longer matches)."""
    resp = json.loads(p.response_bytes)
    resp["payload"] = base64.b64encode(b'{"forged":1}').decode()
    rb = B.canonical_json(resp)
    return B.parse_envelope(B.canonical_json({"type": "tx", "proposal": p.proposal_bytes.decode(),
                                              "signature": B.b64(p.signature), "response": rb.decode(),
                                              "endorsements": p.endorsements}))


def _swapped_response(p, other):
    """Another transaction's (validly endorsed) response under this proposal."""
    return B.parse_envelope(B.canonical_json({"type": "tx", "proposal": p.proposal_bytes.decode(),
                                              "signature": B.b64(p.signature),
                                              "response": other.response_bytes.decode(),
                                              "endorsements": other.endorsements}))


TAMPERS = {"swap a leaf": _swap_leaf, "drop a leaf": _drop_leaf, "move to another index": _move_index,
           "endorsement from another batch": _other_batch, "forged response": _forged_response,
           "swapped response": _swapped_response}


@pytest.mark.parametrize("name", list(TAMPERS))
def test_committer_refuses_tampered_batch_endorsements(copy, name):
    with EmbeddedLedger(copy) as led:
        def batch(tick):
            calls = [(led.identity(f"Org{o}/client"), "pathtracking", "RecordPositions",
                      [encode_positions(tick, tick * 0.2, "uwb", {n: (1.0, 1.0, 0.0, 0.5)})], None)
                     for o, n in ((2, 4), (3, 5), (4, 6))]
            return [got[0] for got in led._endorse_batch(calls)]

        first, second = batch(20), batch(21)
        forged = TAMPERS[name](first[0], second[1])
        sub = led.submit(forged, b"")
        code = sub.get_status().code
        assert code in ("ENDORSEMENT_POLICY_FAILURE", "BAD_RESPONSE"), code
        assert led.submit(first[1], b"").get_status().successful  # the untouched rest of the batch is fine
    assert verify_ledger(copy).ok  # the invalid tx is stored with its code, and re-validates as such


def _rewrite_block(path: Path, number: int, txnum: int, tamper) -> None:
    """Apply ``tamper`` to one stored transaction and re-hash the whole chain (an attacker with the file)."""
    db = sqlite3.connect(path / "ledger.sqlite")
    rows = db.execute("SELECT number, data FROM blocks ORDER BY number").fetchall()
    other = B.parse_envelope(B.unpack_data(bytes(rows[number + 2][1]))[1])  # the next tick's batch
    prev = B.ZERO_HASH
    for n, data in rows:
        data = bytes(data)
        if n == number:
            envs = B.unpack_data(data)
            envs[txnum] = tamper(B.parse_envelope(envs[txnum]), other).envelope()
            data = B.pack_data(envs)
        header = B.make_header(n, prev, data)
        prev = B.block_hash(header)
        db.execute("UPDATE blocks SET header=?, data=? WHERE number=?", (header, data, n))
    db.commit()
    db.close()


@pytest.mark.parametrize("name", list(TAMPERS))
def test_verify_names_block_with_tampered_batch_endorsement(copy, name):
    _rewrite_block(copy, 3, 0, TAMPERS[name])
    rep = verify_ledger(copy)
    assert not rep.ok and rep.first_bad_block == 3, rep.summary()
    assert "endorsement" in rep.problem or "response" in rep.problem, rep.problem


def test_pre_batch_endorsements_still_verify(copy):
    """An endorsement without a batch proof is a signature over the response bytes (older ledgers)."""
    with EmbeddedLedger(copy) as led:
        p = _block_parts(led, 3)[0]
        ends = [{"msp_id": e["msp_id"], "peer": e["peer"],
                 "signature": B.b64(led._peers[e["msp_id"]].sign(p.response_bytes))} for e in p.endorsements]
        legacy = B.parse_envelope(B.TxParts(p.tx_id, p.proposal_bytes, p.signature, p.proposal,
                                            p.response_bytes, p.response, ends, p.rwset).envelope())
        assert B.check_signatures(led.config, legacy) is None
        ends[2] = dict(ends[2], signature=ends[1]["signature"])
        bad = B.parse_envelope(B.TxParts(p.tx_id, p.proposal_bytes, p.signature, p.proposal,
                                         p.response_bytes, p.response, ends, p.rwset).envelope())
        assert "does not verify" in B.check_signatures(led.config, bad)


@pytest.mark.parametrize("batch", [{"index": 0, "size": 0, "path": []}, {"index": -1, "size": 2, "path": []},
                                   {"index": True, "size": 2, "path": []}, {"index": 0, "size": 1},
                                   {"index": 0, "size": 2, "path": ["%%%"]},
                                   {"index": 0, "size": 2, "path": ["AAAA"]}, "not an object"])
def test_malformed_batch_proofs_are_named(copy, batch):
    with EmbeddedLedger(copy) as led:
        p = _block_parts(led, 3)[0]
        forged = _with_endorsement(p, 0, dict(p.endorsements[0], batch=batch))
        why = B.check_signatures(led.config, forged)
        assert why is not None and why.startswith(f"endorsement of {p.endorsements[0]['msp_id']}"), why


# -- proposal signatures of identities held here ---------------------------------------------

def test_identity_whose_key_does_not_match_its_certificate_is_refused(copy):
    with EmbeddedLedger(copy) as led:
        good = led.identity("Org2/client")
        other = led.identity("Org3/client")
        wrong = Identity(good.label, good.org, good.msp_id, good.role, good.cert_pem, other.key)
        h = led.height
        pt = led.gateway(wrong).get_network().get_contract("pathtracking")
        body = encode_positions(30, 6.0, "uwb", {4: (1.0, 1.0, 0.0, 0.5)})
        for _ in range(2):  # a mismatch is never cached as a pass
            with pytest.raises(EndorseError, match="signature does not verify.*does not match its certificate"):
                pt.submit_async("RecordPositions", body)
        with pytest.raises(EvaluateError, match="signature does not verify"):
            pt.evaluate_transaction("GetNodes")
        sub = led.submit_batch([(pt, "RecordPositions", [body])])[0]
        with pytest.raises(EndorseError, match="signature does not verify"):
            sub.get_status()
        assert led.height == h and not led._queue and id(wrong) not in led._keys_ok
        # the right key for the same certificate passes (and is proven once)
        assert led.gateway(good).get_network().get_contract("pathtracking").submit_async(
            "RecordPositions", body).get_status().successful
        assert id(good) in led._keys_ok


def test_ledger_refuses_to_open_with_a_peer_key_that_does_not_match(copy):
    from uwbledger.ledger.embedded import LedgerError

    users = copy / "crypto" / "Org3" / "users"
    shutil.copy(users / "client" / "key.pem", users / "peer0" / "key.pem")
    with pytest.raises(LedgerError, match="Org3/peer0: private key on disk does not match its certificate"):
        EmbeddedLedger(copy)


# -- hand-formatted canonical JSON equals canonical_json -------------------------------------

_text = st.text(max_size=30)  # any unicode, quotes, backslashes, control characters


@settings(max_examples=200, deadline=None)
@given(channel=_text, chaincode=_text, function=_text, args=st.lists(_text, max_size=4), tx_id=_text,
       nonce=_text, ts=st.tuples(st.integers(0, 2**63), st.integers(-5, 10**9)), msp=_text, cert=_text)
def test_proposal_bytes_equal_canonical_json(channel, chaincode, function, args, tx_id, nonce, ts, msp, cert):
    prop = {"channel": channel, "chaincode": chaincode, "function": function, "args": args, "tx_id": tx_id,
            "nonce": nonce, "timestamp": list(ts), "creator": {"msp_id": msp, "cert_pem": cert}}
    got = B.proposal_bytes(channel, chaincode, function, args, tx_id, nonce, ts,
                           B.creator_json(msp, cert.encode("utf-8")))
    assert got == B.canonical_json(prop)


_batch_end = st.fixed_dictionaries({
    "msp_id": _text, "peer": _text, "signature": _text,
    "batch": st.fixed_dictionaries({"index": st.integers(-3, 10**6), "size": st.integers(-3, 10**6),
                                    "path": st.lists(_text, max_size=4)})})
_other_end = st.dictionaries(_text, st.one_of(_text, st.integers(), st.booleans(), st.none()), max_size=5)


@settings(max_examples=200, deadline=None)
@given(ends=st.lists(st.one_of(_batch_end, _other_end), max_size=5), prop=_text, resp=_text,
       sig=st.binary(max_size=80))
def test_envelope_bytes_equal_canonical_json(ends, prop, resp, sig):
    want = B.canonical_json({"type": "tx", "proposal": prop, "signature": B.b64(sig), "response": resp,
                             "endorsements": ends})
    assert B.envelope_bytes(prop.encode("utf-8"), sig, resp.encode("utf-8"), ends) == want


def test_batch_path_queues_the_canonical_envelope(copy):
    with EmbeddedLedger(copy) as led:
        pt = led.gateway("Org2/client").get_network().get_contract("pathtracking")
        led.submit_batch([(pt, "RecordPositions", [encode_positions(40, 8.0, "uwb", {4: (1.0, 1.0, 0.0, 0.5)})])])
        (parts, env, produced), = led._queue
        assert produced and env == parts.envelope() == B.canonical_json(json.loads(env))


def test_changing_the_returned_objects_in_place_cannot_skip_verification(copy):
    """endorse() hands out a copy: a caller editing nested fields in place gets re-verified (the
    envelope differs) or, if the envelope is unchanged, the ledger commits its own copy."""
    with EmbeddedLedger(copy) as led:
        ident = led.identity("Org2/client")
        body = [encode_positions(50, 10.0, "uwb", {4: (1.0, 1.0, 0.0, 0.5)})]
        parts, result = led.endorse(ident, "pathtracking", "RecordPositions", body)
        path = parts.endorsements[1]["batch"]["path"]
        parts.endorsements[1]["batch"]["index"] = 1  # nested edit: the envelope bytes change
        parts.endorsements[1]["batch"]["size"] = 2
        path.append(path[0] if path else B.b64(bytes(32)))
        assert led.submit(parts, result).get_status().code == "ENDORSEMENT_POLICY_FAILURE"
        parts, result = led.endorse(ident, "pathtracking", "RecordPositions",
                                    [encode_positions(51, 10.2, "uwb", {4: (2.0, 2.0, 0.0, 0.5)})])
        ((ns, key), value), = [(k, v) for k, v in parts.rwset.writes.items() if k[1].startswith("latest/")]
        parts.rwset.writes[(ns, key)] = value.replace(b'"x_mm":2000', b'"x_mm":9999')  # not in the envelope
        assert led.submit(parts, result).get_status().successful
        assert b'"x_mm":2000' in led.store.get(ns, key)[0]  # what the endorsers signed, not the edit
    rep = verify_ledger(copy)
    assert rep.ok, rep.summary()
