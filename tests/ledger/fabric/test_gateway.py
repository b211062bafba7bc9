"""The Fabric Gateway client against an in-process fake ``gateway.Gateway``
service that checks what a real peer checks (signatures, txid binding,
low-S) and answers with the peer's error shapes (status details carrying
``gateway.ErrorDetail``)."""

from __future__ import annotations

import hashlib
import threading
import time
from concurrent import futures

import grpc
import pytest
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from fabric_protos.common import common_pb2
from fabric_protos.gateway import gateway_pb2, gateway_pb2_grpc
from fabric_protos.msp import identities_pb2
from fabric_protos.peer import chaincode_pb2, proposal_pb2, proposal_response_pb2, transaction_pb2
from google.protobuf import any_pb2
from google.rpc import status_pb2
from hypothesis import given, settings, strategies as st

from uwbledger.ledger.api import (
    CommitError,
    CommitStatusError,
    Contract,
    EndorseError,
    EvaluateError,
    Gateway,
    SubmitError,
)
from uwbledger.ledger.fabric.gateway import FabricGateway, Timeouts, transaction_result
from uwbledger.ledger.fabric.signing import Identity, Signer, is_low_s, to_low_s

P256_N = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551


def _verify(pub: ec.EllipticCurvePublicKey, sig: bytes, msg: bytes) -> None:
    assert is_low_s(sig), "high-S signature would be rejected by Fabric"
    pub.verify(sig, msg, ec.ECDSA(hashes.SHA256()))


def _abort(context, code, message, details=()):
    st_ = status_pb2.Status(code=code.value[0], message=message)
    for addr, msp, msg in details:
        a = any_pb2.Any()
        a.Pack(gateway_pb2.ErrorDetail(address=addr, msp_id=msp, message=msg))
        st_.details.append(a)
    context.set_trailing_metadata((("grpc-status-details-bin", st_.SerializeToString()),))
    context.abort(code, message)


class FakeGateway(gateway_pb2_grpc.GatewayServicer):
    def __init__(self, pub: ec.EllipticCurvePublicKey):
        self.pub = pub
        self.submitted: dict[str, bytes] = {}
        self.endorse_orgs: list[list[str]] = []
        self.committed = threading.Event()
        self.attempts: dict[str, int] = {}

    def _check_proposal(self, sp: proposal_pb2.SignedProposal, tx_id: str, channel: str):
        _verify(self.pub, sp.signature, sp.proposal_bytes)
        prop = proposal_pb2.Proposal.FromString(sp.proposal_bytes)
        hdr = common_pb2.Header.FromString(prop.header)
        chdr = common_pb2.ChannelHeader.FromString(hdr.channel_header)
        shdr = common_pb2.SignatureHeader.FromString(hdr.signature_header)
        assert chdr.type == common_pb2.ENDORSER_TRANSACTION
        assert chdr.tx_id == tx_id == hashlib.sha256(shdr.nonce + shdr.creator).hexdigest()
        assert chdr.channel_id == channel
        assert chdr.timestamp.seconds > 1_600_000_000
        ext = proposal_pb2.ChaincodeHeaderExtension.FromString(chdr.extension)
        cpp = proposal_pb2.ChaincodeProposalPayload.FromString(prop.payload)
        cis = chaincode_pb2.ChaincodeInvocationSpec.FromString(cpp.input)
        assert cis.chaincode_spec.chaincode_id.name == ext.chaincode_id.name
        ident = identities_pb2.SerializedIdentity.FromString(shdr.creator)
        return ident, list(cis.chaincode_spec.input.args)

    def Evaluate(self, request, context):
        ident, args = self._check_proposal(request.proposed_transaction, request.transaction_id, request.channel_id)
        if args[0] == b"reject":
            _abort(context, grpc.StatusCode.UNKNOWN, "evaluate call to endorser returned error: chaincode response 500, no such node",
                   [("peer0.org1:7051", "Org1MSP", "chaincode response 500, no such node")])
        return gateway_pb2.EvaluateResponse(result=proposal_response_pb2.Response(status=200, payload=b"|".join(args) + b"@" + ident.mspid.encode()))

    def Endorse(self, request, context):
        ident, args = self._check_proposal(request.proposed_transaction, request.transaction_id, request.channel_id)
        self.endorse_orgs.append(list(request.endorsing_organizations))
        self.attempts[request.transaction_id] = self.attempts.get(request.transaction_id, 0) + 1
        if args[0] == b"lagging" and self.attempts[request.transaction_id] <= int(args[1]):
            _abort(context, grpc.StatusCode.ABORTED, "failed to collect enough transaction endorsements, see attached details for more info",
                   [("peer0.org2:8051", "Org2MSP", "ProposalResponsePayloads do not match"),
                    ("peer0.org3:9051", "Org3MSP", "ProposalResponsePayloads do not match")])
        if args[0] == b"reject":
            _abort(context, grpc.StatusCode.ABORTED, "failed to endorse transaction, see attached details for more info",
                   [("peer0.org2:8051", "Org2MSP", "chaincode response 500, node 3 is owned by Org1MSP"),
                    ("peer0.org3:9051", "Org3MSP", "chaincode response 500, node 3 is owned by Org1MSP")])
        action = proposal_pb2.ChaincodeAction(response=proposal_response_pb2.Response(status=200, payload=b"res:" + b",".join(args)))
        prp = proposal_response_pb2.ProposalResponsePayload(extension=action.SerializeToString())
        cap = transaction_pb2.ChaincodeActionPayload(action=transaction_pb2.ChaincodeEndorsedAction(proposal_response_payload=prp.SerializeToString()))
        tx = transaction_pb2.Transaction(actions=[transaction_pb2.TransactionAction(payload=cap.SerializeToString())])
        payload = common_pb2.Payload(data=tx.SerializeToString())
        env = common_pb2.Envelope(payload=payload.SerializeToString())
        return gateway_pb2.EndorseResponse(prepared_transaction=env)

    def Submit(self, request, context):
        env = request.prepared_transaction
        try:
            _verify(self.pub, env.signature, env.payload)
        except (InvalidSignature, AssertionError):
            _abort(context, grpc.StatusCode.PERMISSION_DENIED, "bad envelope signature")
        res = transaction_result(env)
        if res.startswith(b"res:down"):
            _abort(context, grpc.StatusCode.UNAVAILABLE, "no orderers available")
        self.submitted[request.transaction_id] = res
        return gateway_pb2.SubmitResponse()

    def CommitStatus(self, request, context):
        _verify(self.pub, request.signature, request.request)
        req = gateway_pb2.CommitStatusRequest.FromString(request.request)
        res = self.submitted[req.transaction_id]
        if res.startswith(b"res:slow"):
            time.sleep(1.0)
        code = transaction_pb2.ENDORSEMENT_POLICY_FAILURE if res.startswith(b"res:policy") else transaction_pb2.VALID
        return gateway_pb2.CommitStatusResponse(result=code, block_number=7)


@pytest.fixture(scope="module")
def gw():
    key = ec.generate_private_key(ec.SECP256R1())
    fake = FakeGateway(key.public_key())
    server = grpc.server(futures.ThreadPoolExecutor(4))
    gateway_pb2_grpc.add_GatewayServicer_to_server(fake, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    ident = Identity("Org1MSP", b"-----BEGIN CERTIFICATE-----\nx\n-----END CERTIFICATE-----\n")
    g = FabricGateway(f"127.0.0.1:{port}", identity=ident, signer=Signer(key), tls_root_cert=None,
                      identity_name="Org1/client", timeouts=Timeouts(commit_status_s=0.3))
    g.fake = fake
    yield g
    g.close()
    server.stop(0)


def test_implements_the_api_protocols(gw):
    # api.Gateway / api.Contract are not runtime-checkable: check their members.
    for proto, obj in ((Gateway, gw), (Contract, gw.get_network().get_contract("pathtracking"))):
        members = [m for m in vars(proto) if not m.startswith("_")] + list(getattr(proto, "__annotations__", {}))
        assert members and all(hasattr(obj, m) for m in members), proto
    assert gw.identity_name == "Org1/client"
    assert gw.get_network().get_contract("pathtracking").chaincode_name == "pathtracking"


def test_evaluate(gw):
    c = gw.get_network("uwbchannel").get_contract("pathtracking")
    assert c.evaluate_transaction("latest", "3", b"\x01") == b"latest|3|\x01@Org1MSP"


def test_evaluate_error_carries_txid_and_details(gw):
    c = gw.get_network().get_contract("pathtracking")
    with pytest.raises(EvaluateError) as ei:
        c.evaluate_transaction("reject")
    e = ei.value
    assert e.transaction_id and len(e.transaction_id) == 64
    assert e.details == ["peer0.org1:7051 (Org1MSP): chaincode response 500, no such node"]
    assert "UNKNOWN" in str(e)


def test_submit_transaction_returns_result_after_valid_commit(gw):
    c = gw.get_network().get_contract("roleallocation")
    assert c.submit_transaction("allocate", "5") == b"res:allocate,5"


def test_endorse_error_lists_every_endorser(gw):
    c = gw.get_network().get_contract("pathtracking")
    with pytest.raises(EndorseError) as ei:
        c.submit_transaction("reject", "3")
    assert len(ei.value.transaction_id) == 64
    assert [d.split(" ")[0] for d in ei.value.details] == ["peer0.org2:8051", "peer0.org3:9051"]
    assert all("node 3 is owned by Org1MSP" in d for d in ei.value.details)


def test_commit_error_has_validation_code(gw):
    c = gw.get_network().get_contract("pathtracking")
    with pytest.raises(CommitError) as ei:
        c.submit_transaction("policy")
    assert ei.value.code == "ENDORSEMENT_POLICY_FAILURE" and len(ei.value.transaction_id) == 64


def test_submit_error(gw):
    with pytest.raises(SubmitError, match="UNAVAILABLE"):
        gw.get_network().get_contract("pathtracking").submit_async("down")


def test_commit_status_timeout_is_typed(gw):
    commit = gw.get_network().get_contract("pathtracking").submit_async("slow")
    with pytest.raises(CommitStatusError, match="DEADLINE_EXCEEDED") as ei:
        commit.get_status()
    assert ei.value.transaction_id == commit.transaction_id


def test_low_level_endorse_on_chosen_orgs(gw):
    c = gw.get_network().get_contract("pathtracking")
    prop = c.new_proposal("record", "tick")
    tx = prop.endorse(endorsing_organizations=["Org1MSP"])
    assert gw.fake.endorse_orgs[-1] == ["Org1MSP"]
    assert tx.result == b"res:record,tick" and tx.transaction_id == prop.transaction_id
    status = tx.submit().get_status()
    assert status.successful and status.block_number == 7


def test_transaction_ids_are_unique(gw):
    c = gw.get_network().get_contract("pathtracking")
    ids = {c.new_proposal("f").transaction_id for _ in range(200)}
    assert len(ids) == 200


def test_unreachable_peer_fails_fast_with_typed_error():
    key = ec.generate_private_key(ec.SECP256R1())
    g = FabricGateway("127.0.0.1:1", identity=Identity("Org1MSP", b"x"), signer=Signer(key), tls_root_cert=None,
                      timeouts=Timeouts(endorse_s=2, evaluate_s=2))
    try:
        with pytest.raises(EndorseError, match="UNAVAILABLE|DEADLINE"):
            g.get_network().get_contract("pathtracking").submit_async("f")
        with pytest.raises(EvaluateError):
            g.get_network().get_contract("pathtracking").evaluate_transaction("f")
    finally:
        g.close()


def test_bad_argument_type_is_rejected(gw):
    with pytest.raises(TypeError, match="str or bytes"):
        gw.get_network().get_contract("pathtracking").new_proposal("f", 3)  # type: ignore[arg-type]


@settings(max_examples=50, deadline=None)
@given(msg=st.binary(max_size=512))
def test_signatures_are_low_s_and_verify(msg):
    key = ec.generate_private_key(ec.SECP256R1())
    sig = Signer(key).sign(msg)
    _verify(key.public_key(), sig, msg)


def test_to_low_s_flips_high_s():
    from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature

    key = ec.generate_private_key(ec.SECP256R1())
    r, s = decode_dss_signature(key.sign(b"m", ec.ECDSA(hashes.SHA256())))
    high = encode_dss_signature(r, s if s > P256_N // 2 else P256_N - s)
    assert not is_low_s(high)
    low = to_low_s(high)
    assert is_low_s(low)
    key.public_key().verify(low, b"m", ec.ECDSA(hashes.SHA256()))


def test_endorse_retried_while_peers_lag(gw):
    c = gw.get_network().get_contract("roleallocation")
    before = gw.endorse_retries
    tx = c.new_proposal("lagging", "2").endorse_with_retry()
    assert tx.retries == 2 and gw.endorse_retries == before + 2
    assert gw.fake.attempts[tx.transaction_id] == 3
    assert c.submit_transaction("lagging", "1") == b"res:lagging,1"


def test_endorse_mismatch_that_persists_is_raised(gw):
    c = gw.get_network().get_contract("roleallocation")
    with pytest.raises(EndorseError, match="ProposalResponsePayloads do not match") as ei:
        c.submit_async("lagging", "99")
    assert gw.fake.attempts[ei.value.transaction_id] == gw.timeouts.endorse_retries + 1


def test_contract_rejection_is_not_retried(gw):
    c = gw.get_network().get_contract("pathtracking")
    with pytest.raises(EndorseError) as ei:
        c.submit_async("reject")
    assert gw.fake.attempts[ei.value.transaction_id] == 1


def test_backend_rejects_bad_identity_labels(tmp_path, monkeypatch):
    from uwbledger.ledger.fabric.backend import FabricBackendError, connect, open_fabric_ledger

    class _Info:  # the two fields connect() reads before dialling
        dir = tmp_path
        orgs = {"Org1": None}

    for label in ("Org1/peer", "org1/client", "Org1", "Org7/client"):
        with pytest.raises(FabricBackendError, match="identity|no organisation"):
            connect(None, label, network=_Info())
    monkeypatch.setenv("UWBLEDGER_FABRIC_DIR", str(tmp_path / "no-network"))
    with pytest.raises(FabricBackendError, match="network.json"):
        open_fabric_ledger(tmp_path / "run" / "ledger")


@pytest.fixture()
def pipelined(gw):
    """The module's gateway with an executor, as a :class:`FabricLedgerSession` sets it."""
    pool = futures.ThreadPoolExecutor(4)
    gw.executor = pool
    yield gw
    gw.executor = None
    pool.shutdown(wait=True)


def test_pipelined_submits_commit_and_keep_their_ids(pipelined):
    from uwbledger.ledger.fabric.gateway import PendingCommit

    c = pipelined.get_network().get_contract("pathtracking")
    subs = [c.submit_async("record", str(i)) for i in range(6)]
    assert all(isinstance(s, PendingCommit) and len(s.transaction_id) == 64 for s in subs)
    assert len({s.transaction_id for s in subs}) == 6
    for i, s in enumerate(subs):
        assert s.get_status().successful
        assert s.result == f"res:record,{i}".encode()
        assert pipelined.fake.submitted[s.transaction_id]  # really sent to the (fake) orderer


def test_pipelined_errors_surface_at_get_status(pipelined):
    c = pipelined.get_network().get_contract("pathtracking")
    rejected = c.submit_async("reject")  # returns at once; the endorsement error is kept
    with pytest.raises(EndorseError) as ei:
        rejected.get_status()
    assert ei.value.transaction_id == rejected.transaction_id
    with pytest.raises(EndorseError):
        rejected.result
    down = c.submit_async("down")
    with pytest.raises(SubmitError, match="UNAVAILABLE"):
        down.require_valid()
    with pytest.raises(CommitError) as ce:
        c.submit_transaction("policy")  # submit_transaction waits: same errors as without executor
    assert ce.value.code == "ENDORSEMENT_POLICY_FAILURE"


def test_submit_batch_submits_after_every_endorsement(pipelined):
    from uwbledger.ledger.fabric.gateway import submit_batch

    c = pipelined.get_network().get_contract("pathtracking")
    calls = [(c, "record", [str(i)]) for i in range(5)] + [(c, "reject", [])]
    subs = submit_batch(calls, pipelined.executor)
    assert len(subs) == 6
    for i, s in enumerate(subs[:5]):  # already submitted when submit_batch returns
        assert pipelined.fake.submitted[s.transaction_id]
        assert s.get_status().successful and s.result == f"res:record,{i}".encode()
    assert subs[5].transaction_id not in pipelined.fake.submitted
    with pytest.raises(EndorseError) as ei:
        subs[5].get_status()
    assert ei.value.transaction_id == subs[5].transaction_id


def test_read_your_writes_waits_only_for_peers_behind_the_latest_commit() -> None:
    from uwbledger.ledger.api import CommitStatusError, Status
    from uwbledger.ledger.fabric.gateway import ReadYourWrites, Timeouts

    class Peer:  # stands in for a FabricGateway: records Gateway.CommitStatus calls
        def __init__(self, endpoint: str, fail: bool = False) -> None:
            self.endpoint, self.timeouts, self.calls, self.fail = endpoint, Timeouts(), [], fail

        def _commit_status(self, channel: str, tx_id: str, timeout_s: float | None) -> None:
            self.calls.append((channel, tx_id, timeout_s))
            if self.fail:
                raise CommitStatusError("peer down", transaction_id=tx_id)

    ryw = ReadYourWrites()
    p1, p2, p3 = Peer("127.0.0.1:1"), Peer("127.0.0.1:2"), Peer("127.0.0.1:3", fail=True)
    ryw.wait(p1)  # nothing committed yet: nothing to wait for
    ryw.committed(p1, "ch", Status("tx5", "VALID", 5))
    ryw.committed(p2, "ch", Status("tx4", "MVCC_READ_CONFLICT", 4))  # an invalid tx is in its block too
    ryw.wait(p1)
    assert p1.calls == []  # p1 reported block 5 itself
    ryw.wait(p2)
    assert p2.calls == [("ch", "tx5", Timeouts().read_your_writes_s)]  # p2 had only seen block 4
    ryw.wait(p2)
    assert len(p2.calls) == 1  # now known to have block 5
    ryw.wait(p3)  # a peer that cannot answer: the caller's own call goes ahead (and reports what it finds)
    ryw.wait(p3)
    assert len(p3.calls) == 2  # not marked as caught up
