"""The chaincode shim against a fake peer: a gRPC client in the test plays the
peer's side of ``protos.Chaincode/Connect`` (no Fabric needed)."""

from __future__ import annotations

import datetime
import json
import queue
import threading
from typing import Sequence

import grpc
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from fabric_protos.common import common_pb2
from fabric_protos.ledger.queryresult import kv_query_result_pb2
from fabric_protos.msp import identities_pb2
from fabric_protos.peer import chaincode_pb2, chaincode_shim_pb2, chaincode_shim_pb2_grpc, proposal_pb2, proposal_response_pb2
from google.protobuf import timestamp_pb2
from hypothesis import given, settings, strategies as st

from uwbledger.ledger.api import ChaincodeStub, ContractError
from uwbledger.ledger.fabric.chaincode_server import build_server
from uwbledger.ledger.fabric.shim import ChaincodeHandler, StreamClosed

Msg = chaincode_shim_pb2.ChaincodeMessage
PACKAGE_ID = "toy_1.0:0123abcd"
CHANNEL = "uwbchannel"
CERT = b"-----BEGIN CERTIFICATE-----\nfake\n-----END CERTIFICATE-----\n"


class BatchContract:
    name = "batch"

    def invoke(self, stub: ChaincodeStub, function: str, args: Sequence[bytes]) -> bytes:
        n = int(args[0])
        for i in range(n):
            stub.put_state(f"k{i:04d}", b"first")
            stub.put_state(f"k{i:04d}", f"v{i}".encode())  # last write wins
        if function == "put_then_reject":
            raise ContractError("rejected after writing")
        return b"done"


class ToyContract:
    """A tiny contract exercising every stub call."""

    name = "toy"

    def invoke(self, stub: ChaincodeStub, function: str, args: Sequence[bytes]) -> bytes:
        if function == "put":
            stub.put_state(args[0].decode(), args[1])
            return b"ok"
        if function == "get":
            v = stub.get_state(args[0].decode())
            return b"<none>" if v is None else v
        if function == "whoami":
            c = stub.get_creator()
            return json.dumps(
                {"msp": c.msp_id, "cert": c.cert_pem.decode(), "tx": stub.get_tx_id(),
                 "ts": list(stub.get_tx_timestamp()), "ch": stub.get_channel_id()}
            ).encode()
        if function == "range":
            return json.dumps([[k, v.decode()] for k, v in stub.get_state_by_range(args[0].decode(), args[1].decode())]).encode()
        if function == "history":
            return json.dumps([[h.tx_id, h.value.decode(), list(h.timestamp), h.is_delete]
                               for h in stub.get_history_for_key(args[0].decode())]).encode()
        if function == "call":
            return stub.invoke_chaincode(args[0].decode(), list(args[1:]))
        if function == "reject":
            raise ContractError("node 7 is not owned by Org2MSP")
        if function == "crash":
            raise ZeroDivisionError("boom")
        raise ContractError(f"unknown function {function!r}")


class FakePeer:
    """The peer's end of one Connect stream."""

    def __init__(self, channel: grpc.Channel):
        self._out: "queue.Queue[Msg | None]" = queue.Queue()
        stub = chaincode_shim_pb2_grpc.ChaincodeStub(channel)
        self._in = stub.Connect(iter(self._out.get, None))

    def send(self, msg: Msg) -> None:
        self._out.put(msg)

    def recv(self, timeout: float = 10.0) -> Msg:
        result: list = []
        t = threading.Thread(target=lambda: result.append(next(self._in)))
        t.start()
        t.join(timeout)
        if not result:
            raise AssertionError("no message from the chaincode within the timeout")
        return result[0]

    def handshake(self, write_batch: bool = False) -> Msg:
        reg = self.recv()
        self.send(Msg(type=Msg.REGISTERED))
        params = chaincode_pb2.ChaincodeAdditionalParams(use_write_batch=write_batch, max_size_write_batch=100)
        self.send(Msg(type=Msg.READY, payload=params.SerializeToString()))
        return reg

    def transaction(self, txid: str, *args: bytes, channel: str = CHANNEL, msp: str = "Org1MSP", ts=(1_700_000_000, 123)) -> None:
        self.send(
            Msg(
                type=Msg.TRANSACTION,
                txid=txid,
                channel_id=channel,
                payload=chaincode_pb2.ChaincodeInput(args=list(args)).SerializeToString(),
                proposal=signed_proposal(txid, channel, msp, ts),
            )
        )

    def respond(self, req: Msg, payload: bytes = b"") -> None:
        self.send(Msg(type=Msg.RESPONSE, txid=req.txid, channel_id=req.channel_id, payload=payload))

    def close(self) -> None:
        self._out.put(None)


def signed_proposal(txid: str, channel: str, msp: str, ts) -> proposal_pb2.SignedProposal:
    chdr = common_pb2.ChannelHeader(
        type=common_pb2.ENDORSER_TRANSACTION, channel_id=channel, tx_id=txid,
        timestamp=timestamp_pb2.Timestamp(seconds=ts[0], nanos=ts[1]),
    )
    shdr = common_pb2.SignatureHeader(
        creator=identities_pb2.SerializedIdentity(mspid=msp, id_bytes=CERT).SerializeToString(), nonce=b"n" * 24
    )
    hdr = common_pb2.Header(channel_header=chdr.SerializeToString(), signature_header=shdr.SerializeToString())
    prop = proposal_pb2.Proposal(header=hdr.SerializeToString())
    return proposal_pb2.SignedProposal(proposal_bytes=prop.SerializeToString(), signature=b"sig")


def completed(msg: Msg) -> proposal_response_pb2.Response:
    assert msg.type == Msg.COMPLETED, Msg.Type.Name(msg.type)
    return proposal_response_pb2.Response.FromString(msg.payload)


@pytest.fixture(scope="module")
def server():
    srv, port = build_server(ToyContract(), PACKAGE_ID, "127.0.0.1:0")
    srv.start()
    yield f"127.0.0.1:{port}"
    srv.stop(0)


@pytest.fixture
def peer(server):
    channel = grpc.insecure_channel(server)
    p = FakePeer(channel)
    reg = p.handshake()
    assert reg.type == Msg.REGISTER
    assert chaincode_pb2.ChaincodeID.FromString(reg.payload).name == PACKAGE_ID
    yield p
    p.close()
    channel.close()


def test_put_state_then_completed(peer):
    peer.transaction("tx1", b"put", b"node/1", b"\x00\x01binary")
    req = peer.recv()
    assert req.type == Msg.PUT_STATE and req.txid == "tx1" and req.channel_id == CHANNEL
    put = chaincode_shim_pb2.PutState.FromString(req.payload)
    assert (put.key, put.value, put.collection) == ("node/1", b"\x00\x01binary", "")
    peer.respond(req)
    res = completed(peer.recv())
    assert (res.status, res.payload) == (200, b"ok")


def test_write_batch_when_peer_offers_it(server):
    srv, port = build_server(BatchContract(), PACKAGE_ID, "127.0.0.1:0")
    srv.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    p = FakePeer(channel)
    try:
        p.handshake(write_batch=True)
        p.transaction("txb", b"put", b"150")
        first = p.recv()
        assert first.type == Msg.WRITE_BATCH_STATE
        recs = list(chaincode_shim_pb2.WriteBatchState.FromString(first.payload).rec)
        p.respond(first)
        second = p.recv()
        assert second.type == Msg.WRITE_BATCH_STATE
        recs += list(chaincode_shim_pb2.WriteBatchState.FromString(second.payload).rec)
        p.respond(second)
        assert completed(p.recv()).payload == b"done"
        assert [(r.key, r.value, r.type) for r in recs] == [
            (f"k{i:04d}", f"v{i}".encode(), chaincode_shim_pb2.WriteRecord.PUT_STATE) for i in range(150)]
        # a rejected transaction sends none of its writes
        p.transaction("txc", b"put_then_reject", b"3")
        res = completed(p.recv())
        assert res.status == 500 and res.message == "rejected after writing"
    finally:
        p.close()
        channel.close()
        srv.stop(0)


def test_get_state_absent_is_none(peer):
    peer.transaction("tx2", b"get", b"missing")
    req = peer.recv()
    assert req.type == Msg.GET_STATE
    assert chaincode_shim_pb2.GetState.FromString(req.payload).key == "missing"
    peer.respond(req, b"")
    assert completed(peer.recv()).payload == b"<none>"


def test_creator_txid_timestamp_channel_from_proposal(peer):
    peer.transaction("tx-who", b"whoami", msp="Org4MSP", ts=(1_712_345_678, 987_654_321), channel="otherchannel")
    res = completed(peer.recv())
    assert res.status == 200
    got = json.loads(res.payload)
    assert got == {"msp": "Org4MSP", "cert": CERT.decode(), "tx": "tx-who", "ts": [1_712_345_678, 987_654_321], "ch": "otherchannel"}


def test_contract_error_becomes_status_500_with_message(peer):
    peer.transaction("tx3", b"reject")
    res = completed(peer.recv())
    assert res.status == 500 and res.message == "node 7 is not owned by Org2MSP"


def test_contract_bug_is_reported_not_fatal(peer):
    peer.transaction("tx4", b"crash")
    res = completed(peer.recv())
    assert res.status == 500 and "ZeroDivisionError" in res.message
    # the stream still serves
    peer.transaction("tx5", b"get", b"k")
    req = peer.recv()
    peer.respond(req, b"v")
    assert completed(peer.recv()).payload == b"v"


def test_peer_error_on_state_call_rejects_transaction(peer):
    peer.transaction("tx6", b"put", b"k", b"v")
    req = peer.recv()
    peer.send(Msg(type=Msg.ERROR, txid=req.txid, channel_id=req.channel_id, payload=b"PUT_STATE failed: read-only"))
    res = completed(peer.recv())
    assert res.status == 500 and "read-only" in res.message


def test_concurrent_transactions_routed_by_channel_and_txid(peer):
    # 12 transactions in flight at once, two of them sharing a txid on different channels.
    txs = [(f"ctx{i}", CHANNEL) for i in range(11)] + [("ctx0", "otherchannel")]
    for txid, ch in txs:
        peer.transaction(txid, b"get", f"key-{txid}-{ch}".encode(), channel=ch)
    requests = [peer.recv() for _ in txs]
    assert all(r.type == Msg.GET_STATE for r in requests)
    assert sorted((r.txid, r.channel_id) for r in requests) == sorted(txs)
    # answer in reverse order, with a value naming the transaction
    for r in reversed(requests):
        peer.respond(r, f"value-{r.txid}-{r.channel_id}".encode())
    done = {}
    for _ in txs:
        m = peer.recv()
        done[(m.txid, m.channel_id)] = completed(m).payload
    assert done == {(t, c): f"value-{t}-{c}".encode() for t, c in txs}


def test_range_query_pages_with_next_and_close(peer):
    peer.transaction("txr", b"range", b"pos/", b"pos0")
    req = peer.recv()
    assert req.type == Msg.GET_STATE_BY_RANGE
    rq = chaincode_shim_pb2.GetStateByRange.FromString(req.payload)
    assert (rq.startKey, rq.endKey) == ("pos/", "pos0")

    def page(keys, more):
        return chaincode_shim_pb2.QueryResponse(
            results=[chaincode_shim_pb2.QueryResultBytes(resultBytes=kv_query_result_pb2.KV(namespace="toy", key=k, value=k.upper().encode()).SerializeToString()) for k in keys],
            has_more=more, id="it-1",
        ).SerializeToString()

    peer.respond(req, page(["pos/1", "pos/2"], True))
    nxt = peer.recv()
    assert nxt.type == Msg.QUERY_STATE_NEXT and chaincode_shim_pb2.QueryStateNext.FromString(nxt.payload).id == "it-1"
    peer.respond(nxt, page(["pos/3"], False))
    close = peer.recv()
    assert close.type == Msg.QUERY_STATE_CLOSE and chaincode_shim_pb2.QueryStateClose.FromString(close.payload).id == "it-1"
    peer.respond(close, chaincode_shim_pb2.QueryResponse(id="it-1").SerializeToString())
    res = completed(peer.recv())
    assert json.loads(res.payload) == [["pos/1", "POS/1"], ["pos/2", "POS/2"], ["pos/3", "POS/3"]]


def test_history_is_returned_oldest_first(peer):
    peer.transaction("txh", b"history", b"roles/latest")
    req = peer.recv()
    assert req.type == Msg.GET_HISTORY_FOR_KEY
    assert chaincode_shim_pb2.GetHistoryForKey.FromString(req.payload).key == "roles/latest"
    mods = [("t3", b"c", 30), ("t2", b"b", 20), ("t1", b"a", 10)]  # the peer sends newest first
    resp = chaincode_shim_pb2.QueryResponse(
        results=[chaincode_shim_pb2.QueryResultBytes(resultBytes=kv_query_result_pb2.KeyModification(
            tx_id=t, value=v, timestamp=timestamp_pb2.Timestamp(seconds=s, nanos=5)).SerializeToString()) for t, v, s in mods],
        has_more=False, id="h-1",
    )
    peer.respond(req, resp.SerializeToString())
    close = peer.recv()
    assert close.type == Msg.QUERY_STATE_CLOSE
    peer.respond(close)
    assert json.loads(completed(peer.recv()).payload) == [["t1", "a", [10, 5], False], ["t2", "b", [20, 5], False], ["t3", "c", [30, 5], False]]


def _invoke_answer(status: int, payload: bytes = b"", message: str = "") -> bytes:
    inner = Msg(type=Msg.COMPLETED, payload=proposal_response_pb2.Response(status=status, payload=payload, message=message).SerializeToString())
    return inner.SerializeToString()


def test_invoke_chaincode(peer):
    peer.transaction("txi", b"call", b"pathtracking", b"latest", b"3")
    req = peer.recv()
    assert req.type == Msg.INVOKE_CHAINCODE
    spec = chaincode_pb2.ChaincodeSpec.FromString(req.payload)
    assert spec.chaincode_id.name == "pathtracking" and list(spec.input.args) == [b"latest", b"3"]
    peer.respond(req, _invoke_answer(200, b'{"x": 1}'))
    res = completed(peer.recv())
    assert (res.status, res.payload) == (200, b'{"x": 1}')


def test_invoke_chaincode_rejection_propagates_message(peer):
    peer.transaction("txj", b"call", b"pathtracking", b"latest")
    req = peer.recv()
    peer.respond(req, _invoke_answer(500, message="no positions recorded yet"))
    res = completed(peer.recv())
    assert res.status == 500 and res.message == "no positions recorded yet"


def test_keepalive_is_echoed(peer):
    peer.send(Msg(type=Msg.KEEPALIVE))
    assert peer.recv().type == Msg.KEEPALIVE


def test_malformed_input_answers_error(peer):
    peer.send(Msg(type=Msg.TRANSACTION, txid="bad", channel_id=CHANNEL, payload=b"\xff\xff\xff"))
    m = peer.recv()
    assert m.type == Msg.ERROR and m.txid == "bad"


def test_missing_proposal_answers_error(peer):
    peer.send(Msg(type=Msg.TRANSACTION, txid="noprop", channel_id=CHANNEL,
                  payload=chaincode_pb2.ChaincodeInput(args=[b"get", b"k"]).SerializeToString()))
    m = peer.recv()
    assert m.type == Msg.ERROR and b"proposal" in m.payload


@settings(max_examples=25, deadline=None)
@given(key=st.text(min_size=1, max_size=40).filter(lambda s: "\x00" not in s), value=st.binary(min_size=1, max_size=256))
def test_put_state_round_trips_arbitrary_bytes(server, key, value):
    channel = grpc.insecure_channel(server)
    p = FakePeer(channel)
    try:
        p.handshake()
        p.transaction("txp", b"put", key.encode(), value)
        req = p.recv()
        put = chaincode_shim_pb2.PutState.FromString(req.payload)
        assert (put.key, put.value) == (key, value)
        p.respond(req)
        assert completed(p.recv()).status == 200
    finally:
        p.close()
        channel.close()


def test_stream_close_fails_waiting_transaction():
    """A transaction waiting on the peer is failed (not hung) when the stream ends."""
    incoming: "queue.Queue[Msg | None]" = queue.Queue()
    h = ChaincodeHandler(ToyContract(), PACKAGE_ID, call_timeout_s=30)
    out = h.run(iter(incoming.get, None))
    assert next(out).type == Msg.REGISTER
    incoming.put(Msg(type=Msg.REGISTERED))
    incoming.put(Msg(type=Msg.READY))
    assert h.ready.wait(5)
    errors: list[Exception] = []

    def waiter():
        try:
            h.call(CHANNEL, "txw", Msg.GET_STATE, b"")
        except Exception as exc:  # noqa: BLE001 - recorded for the assertion
            errors.append(exc)

    t = threading.Thread(target=waiter)
    t.start()
    assert next(out).type == Msg.GET_STATE
    incoming.put(None)  # the peer goes away
    t.join(5)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], StreamClosed)


def test_unanswered_call_times_out():
    incoming: "queue.Queue[Msg | None]" = queue.Queue()
    h = ChaincodeHandler(ToyContract(), PACKAGE_ID, call_timeout_s=0.2)
    out = h.run(iter(incoming.get, None))
    next(out)
    with pytest.raises(ContractError, match="no answer from the peer"):
        h.call(CHANNEL, "txt", Msg.GET_STATE, b"")
    incoming.put(None)


def _self_signed(cn: str) -> tuple[bytes, bytes]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    pem_key = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    return cert.public_bytes(serialization.Encoding.PEM), pem_key


def test_mutual_tls_server():
    srv_cert, srv_key = _self_signed("cc.example")
    cli_cert, cli_key = _self_signed("peer0.org1.example")
    other_cert, other_key = _self_signed("intruder.example")
    srv, port = build_server(ToyContract(), PACKAGE_ID, "127.0.0.1:0", tls_cert=srv_cert, tls_key=srv_key, client_ca=cli_cert)
    srv.start()
    opts = [("grpc.ssl_target_name_override", "cc.example")]
    try:
        good = grpc.secure_channel(f"127.0.0.1:{port}", grpc.ssl_channel_credentials(srv_cert, cli_key, cli_cert), opts)
        p = FakePeer(good)
        assert p.handshake().type == Msg.REGISTER
        p.close()
        good.close()
        bad = grpc.secure_channel(f"127.0.0.1:{port}", grpc.ssl_channel_credentials(srv_cert, other_key, other_cert), opts)
        with pytest.raises(grpc.FutureTimeoutError):
            grpc.channel_ready_future(bad).result(timeout=2)
        bad.close()
    finally:
        srv.stop(0)


# --------------------------------------------------------------------------
# The real contracts through the shim, against an in-memory peer, give the
# same bytes as the embedded ledger's simulator (same tx ids and timestamps).
# --------------------------------------------------------------------------


class MemoryPeer:
    """Drives one ChaincodeHandler per chaincode like a peer would (no gRPC)."""

    def __init__(self, contracts):
        self.state: dict[str, dict[str, bytes]] = {name: {} for name in contracts}
        self.history: dict[tuple[str, str], list[kv_query_result_pb2.KeyModification]] = {}
        self.streams = {}
        for name, contract in contracts.items():
            incoming: "queue.Queue[Msg | None]" = queue.Queue()
            h = ChaincodeHandler(contract, f"{name}_1.0:x")
            out = h.run(iter(incoming.get, None))
            assert next(out).type == Msg.REGISTER
            incoming.put(Msg(type=Msg.REGISTERED))
            incoming.put(Msg(type=Msg.READY))
            assert h.ready.wait(5)
            self.streams[name] = (incoming, out)

    def close(self):
        for incoming, _ in self.streams.values():
            incoming.put(None)

    def _run(self, cc, args, proposal, txid, writes) -> Msg:
        incoming, out = self.streams[cc]
        incoming.put(Msg(type=Msg.TRANSACTION, txid=txid, channel_id=CHANNEL, proposal=proposal,
                         payload=chaincode_pb2.ChaincodeInput(args=args).SerializeToString()))
        state = self.state[cc]
        while True:
            m = next(out)
            ans = b""
            if m.type in (Msg.COMPLETED, Msg.ERROR):
                return m
            if m.type == Msg.GET_STATE:
                ans = state.get(chaincode_shim_pb2.GetState.FromString(m.payload).key, b"")
            elif m.type == Msg.PUT_STATE:
                p = chaincode_shim_pb2.PutState.FromString(m.payload)
                writes.setdefault(cc, {})[p.key] = p.value
            elif m.type == Msg.GET_STATE_BY_RANGE:
                q = chaincode_shim_pb2.GetStateByRange.FromString(m.payload)
                keys = sorted(k for k in state if q.startKey <= k and (not q.endKey or k < q.endKey))
                ans = chaincode_shim_pb2.QueryResponse(id="r", has_more=False, results=[
                    chaincode_shim_pb2.QueryResultBytes(resultBytes=kv_query_result_pb2.KV(
                        namespace=cc, key=k, value=state[k]).SerializeToString()) for k in keys]).SerializeToString()
            elif m.type == Msg.GET_HISTORY_FOR_KEY:
                key = chaincode_shim_pb2.GetHistoryForKey.FromString(m.payload).key
                mods = list(reversed(self.history.get((cc, key), [])))  # newest first, like Fabric
                ans = chaincode_shim_pb2.QueryResponse(id="h", has_more=False, results=[
                    chaincode_shim_pb2.QueryResultBytes(resultBytes=km.SerializeToString()) for km in mods]).SerializeToString()
            elif m.type == Msg.QUERY_STATE_CLOSE:
                pass
            elif m.type == Msg.INVOKE_CHAINCODE:
                spec = chaincode_pb2.ChaincodeSpec.FromString(m.payload)
                inner = self._run(spec.chaincode_id.name, list(spec.input.args), proposal, txid, writes)
                ans = inner.SerializeToString()
            else:
                raise AssertionError(f"unexpected {Msg.Type.Name(m.type)}")
            incoming.put(Msg(type=Msg.RESPONSE, txid=m.txid, channel_id=m.channel_id, payload=ans))

    def call(self, ident, cc, fn, args, txid, ts) -> bytes:
        chdr = common_pb2.ChannelHeader(type=common_pb2.ENDORSER_TRANSACTION, channel_id=CHANNEL, tx_id=txid,
                                        timestamp=timestamp_pb2.Timestamp(seconds=ts[0], nanos=ts[1]))
        shdr = common_pb2.SignatureHeader(creator=identities_pb2.SerializedIdentity(
            mspid=ident.msp_id, id_bytes=ident.cert_pem).SerializeToString(), nonce=b"n")
        prop = proposal_pb2.Proposal(header=common_pb2.Header(channel_header=chdr.SerializeToString(),
                                                              signature_header=shdr.SerializeToString()).SerializeToString())
        sp = proposal_pb2.SignedProposal(proposal_bytes=prop.SerializeToString())
        writes: dict[str, dict[str, bytes]] = {}
        res = completed(self._run(cc, [fn.encode()] + args, sp, txid, writes))
        if res.status != 200:
            raise ContractError(res.message)
        for ns, kv in writes.items():
            for k, v in kv.items():
                self.state[ns][k] = v
                self.history.setdefault((ns, k), []).append(kv_query_result_pb2.KeyModification(
                    tx_id=txid, value=v, timestamp=timestamp_pb2.Timestamp(seconds=ts[0], nanos=ts[1])))
        return bytes(res.payload)


def test_real_contracts_match_embedded_simulator(monkeypatch):
    import uwbledger.roles
    from tests.ledger._harness import Harness, make_identities, standin_allocate
    from uwbledger.ledger.contracts import all_contracts

    if not hasattr(uwbledger.roles, "allocate"):  # until the roles room lands
        monkeypatch.setattr(uwbledger.roles, "allocate", standin_allocate, raising=False)
    ids = make_identities(("Org1", "Org2"))
    h = Harness(ids)
    mp = MemoryPeer(all_contracts())
    owners = {"1": "Org1MSP", "2": "Org1MSP", "3": "Org1MSP", "4": "Org2MSP", "5": "Org2MSP"}
    xy = {1: (0, 0), 2: (3400, 0), 3: (1700, 1500), 4: (0, 3000), 5: (3400, 3000)}

    def tick(t, dx):
        out = []
        for org, nodes in (("Org1", [1, 2, 3]), ("Org2", [4, 5])):
            body = json.dumps({"tick": t, "t_ms": 1000 + 200 * t, "source": "uwb", "positions": [
                {"node": n, "x_mm": xy[n][0] + dx, "y_mm": xy[n][1] - dx, "z_mm": 0, "quality_ppm": 950000} for n in nodes]})
            out.append((f"{org}/client", "pathtracking", "RecordPositions", body))
        out.append(("Org2/client", "roleallocation", "AllocateRoles", str(t)))
        return out

    calls = [("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": owners})),
             ("Org1/admin", "roleallocation", "SetConfig", json.dumps({"k": 3, "always_active": [1, 2], "cost": "tiers-triangles", "solver": "exhaustive"}))]
    for t in range(4):
        calls += tick(t, 37 * t)
    calls += [("Org1/client", "roleallocation", "GetAssignments", "0", "3"),
              ("Org1/client", "roleallocation", "GetAssignmentHistory"),
              ("Org2/client", "pathtracking", "GetPath", "4", "uwb", "0", "99999"),
              ("Org2/client", "pathtracking", "GetLatestHistory", "3", "uwb"),
              ("Org2/client", "pathtracking", "RecordPositions", tick(9, 0)[0][3])]  # Org2 may not record Org1's nodes
    try:
        for label, cc, fn, *args in calls:
            try:
                want = ("ok", h.call(label, cc, fn, *args))
            except ContractError as exc:
                want = ("err", str(exc))
            n = h.n
            try:
                got = ("ok", mp.call(ids[label], cc, fn, [a.encode() for a in args], f"tx{n:06d}", (1_700_000_000 + n, 0)))
            except ContractError as exc:
                got = ("err", str(exc))
            assert got == want, (fn, args)
        assert want[0] == "err" and "access denied" in want[1]
        # identical world state, key by key
        assert mp.state == {ns: {k: v for (n2, k), (v, _ver) in h.state.values.items() if n2 == ns} for ns in mp.state}
        assert len(mp.state["roleallocation"]) == 6  # config, 4 ticks, latest
    finally:
        mp.close()


def test_push_transport_with_feed_and_sender():
    sent: "queue.Queue[Msg | None]" = queue.Queue()
    h = ChaincodeHandler(ToyContract(), PACKAGE_ID, sender=sent.put)
    assert h.register_message().type == Msg.REGISTER
    assert h.feed(Msg(type=Msg.REGISTERED)) and h.feed(Msg(type=Msg.READY))
    assert h.feed(Msg(type=Msg.TRANSACTION, txid="tf", channel_id=CHANNEL, proposal=signed_proposal("tf", CHANNEL, "Org1MSP", (1, 2)),
                      payload=chaincode_pb2.ChaincodeInput(args=[b"get", b"k"]).SerializeToString()))
    req = sent.get(timeout=5)
    assert req.type == Msg.GET_STATE and req.txid == "tf"
    assert h.feed(Msg(type=Msg.RESPONSE, txid="tf", channel_id=CHANNEL, payload=b"val"))
    assert completed(sent.get(timeout=5)).payload == b"val"
    # a message that is wrong for the state ends the stream with an ERROR
    assert not h.feed(Msg(type=Msg.REGISTERED, txid="x"))
    assert sent.get(timeout=5).type == Msg.ERROR
    h.close()
    assert sent.get(timeout=5) is None
