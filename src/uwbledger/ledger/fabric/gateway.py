"""Fabric Gateway client in Python (grpcio + official protos + cryptography).

Talks to a peer's ``gateway.Gateway`` service (Evaluate, Endorse, Submit,
CommitStatus) and implements the client seam of
:mod:`uwbledger.ledger.api`: ``Gateway -> Network -> Contract`` with
``evaluate_transaction`` / ``submit_transaction`` / ``submit_async``.

The shape follows the official Fabric Gateway client: a contract call is a
*proposal* (signed ``SignedProposal``) that is either evaluated, or endorsed
into a *transaction* (the gateway returns the unsigned envelope; we sign it),
submitted to the orderer and then followed by a *commit* status request. The
lower-level steps are public here (:meth:`FabricContract.new_proposal`,
:meth:`Proposal.endorse`, :meth:`Transaction.submit`, :meth:`Commit.get_status`)
so a caller can, e.g., choose the endorsing organisations.

Why hand-written: there is no maintained Python Fabric Gateway client; the
protocol is four unary gRPC calls over the official protos.

All timeouts are seconds; every call has one, so a dead peer produces a typed
error, never a hang.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from concurrent.futures import Executor, Future
from concurrent.futures import wait as wait_futures
from dataclasses import dataclass
from typing import Sequence

import grpc
from fabric_protos.common import common_pb2
from fabric_protos.gateway import gateway_pb2, gateway_pb2_grpc
from fabric_protos.peer import (
    chaincode_pb2,
    proposal_pb2,
    proposal_response_pb2,
    transaction_pb2,
)
from google.protobuf import timestamp_pb2
from google.rpc import status_pb2

from uwbledger.ledger.api import (
    CHANNEL,
    CommitError,
    CommitStatusError,
    EndorseError,
    EvaluateError,
    GatewayError,
    Status,
    SubmitError,
)
from uwbledger.ledger.fabric.signing import Identity, Signer

NONCE_BYTES = 24

#: The gateway's message when endorsers computed different results. With one
#: chaincode and deterministic contracts this only happens when the endorsing
#: peers are at different block heights (a peer has not yet committed the
#: block the previous transaction went into), so re-endorsing a moment later
#: succeeds. Nothing was ordered, so a retry cannot duplicate anything.
PAYLOAD_MISMATCH = "ProposalResponsePayloads do not match"


@dataclass(frozen=True)
class Timeouts:
    """Per-call gRPC deadlines, seconds."""

    evaluate_s: float = 10.0
    endorse_s: float = 20.0
    submit_s: float = 10.0
    commit_status_s: float = 60.0
    #: re-endorsements after a payload mismatch between lagging peers
    endorse_retries: int = 6
    #: first back-off before re-endorsing, doubled each retry (seconds)
    endorse_retry_backoff_s: float = 0.005
    #: longest wait for a gateway's peer to commit what the session saw committed elsewhere
    read_your_writes_s: float = 10.0


def _error_details(err: grpc.RpcError) -> list[str]:
    """The gateway's per-endorser ``ErrorDetail``s from the gRPC status details."""
    out: list[str] = []
    md = err.trailing_metadata() if hasattr(err, "trailing_metadata") else None
    for key, value in md or ():
        if key != "grpc-status-details-bin":
            continue
        try:
            st = status_pb2.Status.FromString(value)
        except Exception:  # malformed details: keep the top-level message only
            continue
        for any_msg in st.details:
            detail = gateway_pb2.ErrorDetail()
            if any_msg.Unpack(detail):
                out.append(f"{detail.address} ({detail.msp_id}): {detail.message}")
    return out


def _raise(cls: type[GatewayError], what: str, err: grpc.RpcError, tx_id: str) -> None:
    code = err.code() if hasattr(err, "code") else None
    msg = err.details() if hasattr(err, "details") else str(err)
    name = code.name if code is not None else "UNKNOWN"
    raise cls(f"{what} failed: {name}: {msg}", transaction_id=tx_id, details=_error_details(err)) from err


def _as_bytes(arg: str | bytes) -> bytes:
    if isinstance(arg, (bytes, bytearray)):
        return bytes(arg)
    if isinstance(arg, str):
        return arg.encode("utf-8")
    raise TypeError(f"transaction arguments must be str or bytes, not {type(arg).__name__}")


class ReadYourWrites:
    """Read-your-writes across the gateways (peers) of one client session.

    Each organisation's peer commits a block on its own schedule, so a transaction
    whose commit was reported by one organisation's peer may not yet be visible on
    another's. The Fabric Gateway runs a proposal first on its own peer and gives up
    if that one fails (it has no other peer of the organisation), so a proposal that
    reads what the session just wrote (role allocation reading the tick's positions)
    can fail on a peer one block behind. Before a gateway endorses or evaluates, this
    waits (Gateway.CommitStatus on that peer, which returns once the peer has
    committed the transaction) until its peer has committed the latest transaction
    the session saw committed anywhere; a peer known to be there already costs nothing.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: tuple[int, str, str] | None = None  #: (block, transaction id, channel)
        self._seen: dict[str, int] = {}  #: peer endpoint -> highest block known committed there

    def committed(self, gw: "FabricGateway", channel: str, status: Status) -> None:
        """``status`` was reported by ``gw``'s peer (so that peer has its block)."""
        with self._lock:
            if self._latest is None or status.block_number > self._latest[0]:
                self._latest = (status.block_number, status.transaction_id, channel)
            self._seen[gw.endpoint] = max(self._seen.get(gw.endpoint, -1), status.block_number)

    def wait(self, gw: "FabricGateway") -> None:
        """Return once ``gw``'s peer has committed the session's latest committed transaction.

        Best effort: if the peer cannot say within ``read_your_writes_s`` (down,
        restarting), the caller's own call goes ahead and reports what it finds.
        """
        with self._lock:
            latest = self._latest
            if latest is None or self._seen.get(gw.endpoint, -1) >= latest[0]:
                return
        try:
            gw._commit_status(latest[2], latest[1], gw.timeouts.read_your_writes_s)
        except GatewayError:
            return
        with self._lock:
            self._seen[gw.endpoint] = max(self._seen.get(gw.endpoint, -1), latest[0])


class FabricGateway:
    """A connection to one peer's Gateway service with one signing identity."""

    def __init__(
        self,
        endpoint: str,
        *,
        identity: Identity,
        signer: Signer,
        tls_root_cert: bytes | None,
        host_override: str | None = None,
        identity_name: str = "",
        client_tls_cert: bytes | None = None,
        client_tls_key: bytes | None = None,
        timeouts: Timeouts = Timeouts(),
    ):
        """``endpoint`` is ``host:port`` of the peer; ``tls_root_cert`` its org's TLS CA (PEM).

        ``tls_root_cert=None`` means plaintext (tests only). ``host_override``
        is the name in the peer's TLS certificate when dialling an IP.
        """
        self.endpoint = endpoint
        self.identity = identity
        self.signer = signer
        self.identity_name = identity_name or identity.msp_id
        self.timeouts = timeouts
        options = [
            # Reconnect quickly after a peer restart; fail calls fast while down.
            ("grpc.initial_reconnect_backoff_ms", 200),
            ("grpc.min_reconnect_backoff_ms", 200),
            ("grpc.max_reconnect_backoff_ms", 2000),
            ("grpc.max_receive_message_length", 100 * 1024 * 1024),
        ]
        if host_override:
            options.append(("grpc.ssl_target_name_override", host_override))
        if tls_root_cert is None:
            self._channel = grpc.insecure_channel(endpoint, options=options)
        else:
            creds = grpc.ssl_channel_credentials(
                root_certificates=tls_root_cert, private_key=client_tls_key, certificate_chain=client_tls_cert
            )
            self._channel = grpc.secure_channel(endpoint, creds, options=options)
        self._stub = gateway_pb2_grpc.GatewayStub(self._channel)
        self._creator = identity.serialize()
        #: with an executor, :meth:`FabricContract.submit_async` is pipelined (see there)
        self.executor: Executor | None = None
        #: re-endorsements done by :meth:`Proposal.endorse_with_retry` on this connection
        self.endorse_retries = 0
        #: shared by the gateways of one ledger session (see :class:`ReadYourWrites`); None: off
        self.read_your_writes: ReadYourWrites | None = None

    # -- Gateway protocol ---------------------------------------------------
    def get_network(self, name: str = CHANNEL) -> "FabricNetwork":
        return FabricNetwork(self, name)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "FabricGateway":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- low-level calls (used by Proposal / Transaction / Commit) -------------
    def _evaluate(self, req: gateway_pb2.EvaluateRequest) -> gateway_pb2.EvaluateResponse:
        try:
            return self._stub.Evaluate(req, timeout=self.timeouts.evaluate_s)
        except grpc.RpcError as err:
            _raise(EvaluateError, "evaluate", err, req.transaction_id)
            raise  # unreachable

    def _endorse(self, req: gateway_pb2.EndorseRequest) -> gateway_pb2.EndorseResponse:
        try:
            return self._stub.Endorse(req, timeout=self.timeouts.endorse_s)
        except grpc.RpcError as err:
            _raise(EndorseError, "endorse", err, req.transaction_id)
            raise

    def _submit(self, req: gateway_pb2.SubmitRequest) -> None:
        try:
            self._stub.Submit(req, timeout=self.timeouts.submit_s)
        except grpc.RpcError as err:
            _raise(SubmitError, "submit", err, req.transaction_id)

    def _commit_status(self, channel: str, tx_id: str, timeout_s: float | None) -> gateway_pb2.CommitStatusResponse:
        req = gateway_pb2.CommitStatusRequest(transaction_id=tx_id, channel_id=channel, identity=self._creator).SerializeToString()
        signed = gateway_pb2.SignedCommitStatusRequest(request=req, signature=self.signer.sign(req))
        try:
            return self._stub.CommitStatus(signed, timeout=timeout_s if timeout_s is not None else self.timeouts.commit_status_s)
        except grpc.RpcError as err:
            _raise(CommitStatusError, "commit status", err, tx_id)
            raise


class FabricNetwork:
    """One channel seen through a :class:`FabricGateway`."""

    def __init__(self, gateway: FabricGateway, name: str):
        self.gateway = gateway
        self.name = name

    def get_contract(self, chaincode_name: str) -> "FabricContract":
        return FabricContract(self, chaincode_name)


class FabricContract:
    """A chaincode on a channel: evaluate or submit its transactions."""

    def __init__(self, network: FabricNetwork, chaincode_name: str):
        self.network = network
        self.chaincode_name = chaincode_name

    # -- high level (the api.Contract protocol) -----------------------------------
    def evaluate_transaction(self, function: str, *args: str | bytes) -> bytes:
        return self.new_proposal(function, *args).evaluate()

    def submit_transaction(self, function: str, *args: str | bytes) -> bytes:
        commit = self.submit_async(function, *args)
        commit.require_valid()
        return commit.result

    def submit_async(self, function: str, *args: str | bytes) -> "Commit":
        """Endorse and submit; the caller waits for the commit with ``get_status``.

        Without an executor on the gateway (the default of a bare
        :class:`FabricGateway`) this returns after Gateway.Submit, and
        endorsement/submit errors are raised here. With one
        (``gateway.executor``, set by the ledger session) the proposal is
        built and signed here -- so ``transaction_id`` is known at once -- and
        endorse + submit run on the executor: several ``submit_async`` calls
        in a row (a tick's record transactions) are endorsed concurrently
        instead of one after another. The returned :class:`PendingCommit`
        then raises the :class:`EndorseError` / :class:`SubmitError` from
        ``get_status`` / ``require_valid`` / ``result``; nothing is lost or
        hidden, the error only surfaces at the first call that needs it.
        """
        proposal = self.new_proposal(function, *args)
        executor = self.network.gateway.executor
        if executor is None:
            return proposal.endorse_with_retry().submit()
        return PendingCommit(self, proposal.transaction_id,
                             executor.submit(lambda: proposal.endorse_with_retry().submit()))

    # -- low level ------------------------------------------------------------
    def new_proposal(
        self,
        function: str,
        *args: str | bytes,
        endorsing_organizations: Sequence[str] | None = None,
        transient: dict[str, bytes] | None = None,
    ) -> "Proposal":
        """Build and sign a proposal for ``function(args)``.

        ``endorsing_organizations`` (MSP ids) pins who endorses; by default
        the gateway picks a set satisfying the endorsement policy.
        """
        gw = self.network.gateway
        channel = self.network.name
        nonce = os.urandom(NONCE_BYTES)
        creator = gw._creator
        tx_id = hashlib.sha256(nonce + creator).hexdigest()
        ts = timestamp_pb2.Timestamp()
        ts.GetCurrentTime()
        chdr = common_pb2.ChannelHeader(
            type=common_pb2.ENDORSER_TRANSACTION,
            channel_id=channel,
            tx_id=tx_id,
            timestamp=ts,
            extension=proposal_pb2.ChaincodeHeaderExtension(
                chaincode_id=chaincode_pb2.ChaincodeID(name=self.chaincode_name)
            ).SerializeToString(),
        )
        shdr = common_pb2.SignatureHeader(creator=creator, nonce=nonce)
        header = common_pb2.Header(channel_header=chdr.SerializeToString(), signature_header=shdr.SerializeToString())
        spec = chaincode_pb2.ChaincodeInvocationSpec(
            chaincode_spec=chaincode_pb2.ChaincodeSpec(
                type=chaincode_pb2.ChaincodeSpec.UNDEFINED,
                chaincode_id=chaincode_pb2.ChaincodeID(name=self.chaincode_name),
                input=chaincode_pb2.ChaincodeInput(args=[_as_bytes(function)] + [_as_bytes(a) for a in args]),
            )
        )
        payload = proposal_pb2.ChaincodeProposalPayload(input=spec.SerializeToString(), TransientMap=transient or {})
        proposal = proposal_pb2.Proposal(header=header.SerializeToString(), payload=payload.SerializeToString())
        proposal_bytes = proposal.SerializeToString()
        signed = proposal_pb2.SignedProposal(proposal_bytes=proposal_bytes, signature=gw.signer.sign(proposal_bytes))
        return Proposal(self, tx_id, signed, list(endorsing_organizations or []), timestamp=(ts.seconds, ts.nanos))


@dataclass
class Proposal:
    """A signed transaction proposal, ready to evaluate or endorse."""

    contract: FabricContract
    transaction_id: str
    signed_proposal: proposal_pb2.SignedProposal
    endorsing_organizations: list[str]
    timestamp: tuple[int, int]  #: (seconds, nanos) signed in the header

    @property
    def _gw(self) -> FabricGateway:
        return self.contract.network.gateway

    @property
    def _channel(self) -> str:
        return self.contract.network.name

    def evaluate(self, target_organizations: Sequence[str] | None = None) -> bytes:
        """Run on one peer without ordering; return the contract's result."""
        req = gateway_pb2.EvaluateRequest(
            transaction_id=self.transaction_id,
            channel_id=self._channel,
            proposed_transaction=self.signed_proposal,
            target_organizations=list(target_organizations or []),
        )
        if self._gw.read_your_writes is not None and not target_organizations:
            self._gw.read_your_writes.wait(self._gw)
        resp = self._gw._evaluate(req)
        if resp.result.status >= 400:  # the gateway normally raises; guard anyway
            raise EvaluateError(resp.result.message, transaction_id=self.transaction_id)
        return bytes(resp.result.payload)

    def endorse(self, endorsing_organizations: Sequence[str] | None = None) -> "Transaction":
        """Collect endorsements; return the prepared (signed) transaction."""
        orgs = list(endorsing_organizations if endorsing_organizations is not None else self.endorsing_organizations)
        req = gateway_pb2.EndorseRequest(
            transaction_id=self.transaction_id,
            channel_id=self._channel,
            proposed_transaction=self.signed_proposal,
            endorsing_organizations=orgs,
        )
        if self._gw.read_your_writes is not None:
            self._gw.read_your_writes.wait(self._gw)
        resp = self._gw._endorse(req)
        env = resp.prepared_transaction
        try:
            result = transaction_result(env)
        except Exception as exc:
            raise EndorseError(f"malformed prepared transaction: {exc}", transaction_id=self.transaction_id) from exc
        signed_env = common_pb2.Envelope(payload=env.payload, signature=self._gw.signer.sign(env.payload))
        return Transaction(self.contract, self.transaction_id, signed_env, result)


    def endorse_with_retry(self) -> "Transaction":
        """:meth:`endorse`, re-endorsing (same proposal) while the endorsers disagree only
        because some peers lag behind (see :data:`PAYLOAD_MISMATCH`).

        Any other endorsement error, or a mismatch that outlasts the retries,
        is raised as :class:`EndorseError`. ``retries`` on the returned
        transaction counts the re-endorsements.
        """
        t = self._gw.timeouts
        delay = t.endorse_retry_backoff_s
        for attempt in range(t.endorse_retries + 1):
            try:
                tx = self.endorse()
                tx.retries = attempt
                return tx
            except EndorseError as exc:
                lagging = bool(exc.details) and all(PAYLOAD_MISMATCH in d for d in exc.details)
                if not lagging or attempt == t.endorse_retries:
                    raise
            self._gw.endorse_retries += 1
            time.sleep(delay)
            delay *= 2
        raise AssertionError("unreachable")


def transaction_result(env: common_pb2.Envelope) -> bytes:
    """The chaincode response payload inside an endorsed transaction envelope."""
    payload = common_pb2.Payload.FromString(env.payload)
    tx = transaction_pb2.Transaction.FromString(payload.data)
    cap = transaction_pb2.ChaincodeActionPayload.FromString(tx.actions[0].payload)
    prp = proposal_response_pb2.ProposalResponsePayload.FromString(cap.action.proposal_response_payload)
    action = proposal_pb2.ChaincodeAction.FromString(prp.extension)
    return bytes(action.response.payload)


@dataclass
class Transaction:
    """An endorsed, client-signed transaction envelope."""

    contract: FabricContract
    transaction_id: str
    envelope: common_pb2.Envelope
    result: bytes
    retries: int = 0  #: re-endorsements needed (lagging peers)

    def submit(self) -> "Commit":
        gw = self.contract.network.gateway
        gw._submit(
            gateway_pb2.SubmitRequest(
                transaction_id=self.transaction_id,
                channel_id=self.contract.network.name,
                prepared_transaction=self.envelope,
            )
        )
        return Commit(self.contract, self.transaction_id, self.result)


def validation_code_name(code: int) -> str:
    """``TxValidationCode`` name of ``code`` (``"VALID"``, ``"MVCC_READ_CONFLICT"``, ...)."""
    try:
        return transaction_pb2.TxValidationCode.Name(code)
    except ValueError:
        return f"UNKNOWN_VALIDATION_CODE_{code}"


@dataclass
class Commit:
    """A submitted transaction (``api.SubmittedTransaction``)."""

    contract: FabricContract
    transaction_id: str
    result: bytes
    _status: Status | None = None

    def get_status(self, timeout_s: float | None = None) -> Status:
        """Wait (at most ``timeout_s`` seconds) for the commit; return its status."""
        if self._status is None:
            gw = self.contract.network.gateway
            resp = gw._commit_status(self.contract.network.name, self.transaction_id, timeout_s)
            self._status = Status(
                transaction_id=self.transaction_id,
                code=validation_code_name(resp.result),
                block_number=int(resp.block_number),
            )
            if gw.read_your_writes is not None:
                gw.read_your_writes.committed(gw, self.contract.network.name, self._status)
        return self._status

    def require_valid(self, timeout_s: float | None = None) -> Status:
        """:meth:`get_status`, raising :class:`CommitError` (with the validation code) unless VALID."""
        status = self.get_status(timeout_s)
        if not status.successful:
            raise CommitError(
                f"transaction {status.transaction_id} invalidated at commit: {status.code} (block {status.block_number})",
                transaction_id=status.transaction_id,
                code=status.code,
            )
        return status


class PendingCommit:
    """A transaction being endorsed and submitted on an executor (``api.SubmittedTransaction``).

    ``get_status`` / ``require_valid`` / ``result`` first wait for endorse +
    submit to finish (re-raising their :class:`EndorseError` /
    :class:`SubmitError`), then behave like :class:`Commit`'s.
    """

    def __init__(self, contract: FabricContract, transaction_id: str, future: "Future[Commit]"):
        self.contract = contract
        self.transaction_id = transaction_id
        self._future = future

    @property
    def submitted(self) -> Commit:
        """The :class:`Commit` once Gateway.Submit returned (blocks until then; raises its error)."""
        return self._future.result()

    @property
    def result(self) -> bytes:
        return self.submitted.result

    def get_status(self, timeout_s: float | None = None) -> Status:
        return self.submitted.get_status(timeout_s)

    def require_valid(self, timeout_s: float | None = None) -> Status:
        return self.submitted.require_valid(timeout_s)


def submit_batch(calls: Sequence[tuple[FabricContract, str, Sequence[str | bytes]]], executor: Executor) -> list[PendingCommit]:
    """Endorse ``calls`` (``(contract, function, args)``) concurrently, then submit them together.

    Returns once every endorsed transaction went through Gateway.Submit (like
    a synchronous ``submit_async``), one :class:`PendingCommit` per call in
    order. The submits are held back until the last endorsement is in, so
    the orderer receives them within about a millisecond and cuts them into
    one block (with ``MaxMessageCount`` >= ``len(calls)``): one block to
    validate and commit on every peer instead of up to ``len(calls)``. A call
    whose endorsement or submit failed is not retried; its PendingCommit
    raises that error from ``get_status``; the others are submitted anyway.
    """
    proposals = [contract.new_proposal(function, *args) for contract, function, args in calls]
    endorsed = [executor.submit(p.endorse_with_retry) for p in proposals]
    wait_futures(endorsed)  # the barrier: every endorsement done (or failed)

    def submit(i: int) -> Commit:
        return endorsed[i].result().submit()  # re-raises the endorsement error, if any

    submitted = [executor.submit(submit, i) for i in range(len(calls))]
    wait_futures(submitted)  # errors stay in the futures, raised by PendingCommit.get_status
    return [PendingCommit(c, p.transaction_id, f) for (c, _, _), p, f in zip(calls, proposals, submitted)]
