"""Thin Fabric chaincode shim over the official protos.

Why our own shim and not ``fabric-chaincode-python``: that package is young
and experimental (it drops chaincode events and logs very noisily), and the
part of the peer<->chaincode protocol our contracts need is small -- the
REGISTER/REGISTERED/READY handshake, TRANSACTION/INIT -> COMPLETED, and the
GET_STATE, PUT_STATE, GET_STATE_BY_RANGE (+ QUERY_STATE_NEXT/CLOSE),
GET_HISTORY_FOR_KEY and INVOKE_CHAINCODE request/response pairs. Writing that
over the ``hyperledger-fabric-protos`` messages keeps the contracts
(:mod:`uwbledger.ledger.contracts`, written against
:class:`uwbledger.ledger.api.ChaincodeStub`) running unchanged on the peer,
with no third-party Python shim in the endorsement path.

Protocol summary (chaincode side of one ``protos.Chaincode/Connect`` stream):

* we send ``REGISTER`` with a ``ChaincodeID{name=<package id>}``;
* the peer answers ``REGISTERED`` then ``READY``, whose optional payload is a
  ``ChaincodeAdditionalParams``: if the peer offers write batching, a
  transaction's writes are buffered and sent as ``WRITE_BATCH_STATE`` before
  ``COMPLETED`` (one round trip instead of one per key; invisible to the
  contract since Fabric reads never see the transaction's own writes),
  otherwise each write is a ``PUT_STATE``;
* the peer sends ``TRANSACTION``/``INIT`` messages (payload
  ``ChaincodeInput``, plus the ``SignedProposal``); each runs in a worker
  thread; its state calls go out as messages carrying the same
  ``(channel_id, txid)`` and the peer's ``RESPONSE``/``ERROR`` is routed back
  by that pair, so many transactions can be in flight on one stream;
* the worker answers ``COMPLETED`` with a marshalled ``peer.Response``
  (status 200 + payload, or 500 + the :class:`ContractError` message);
* ``KEEPALIVE`` is echoed.
"""

from __future__ import annotations

import logging
import queue
import threading
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Sequence

from fabric_protos.common import common_pb2
from fabric_protos.ledger.queryresult import kv_query_result_pb2
from fabric_protos.msp import identities_pb2
from fabric_protos.peer import chaincode_pb2, chaincode_shim_pb2, proposal_pb2, proposal_response_pb2

from uwbledger.ledger.api import Creator, ContractError, HistoryEntry, SmartContract

log = logging.getLogger(__name__)

Msg = chaincode_shim_pb2.ChaincodeMessage
T = chaincode_shim_pb2.ChaincodeMessage  # enum values live on the message class

#: Peer response status codes (shim.OK / shim.ERROR in the Go shim).
STATUS_OK = 200
STATUS_ERROR = 500

#: How long a stub call waits for the peer's RESPONSE before failing the
#: transaction (seconds). The peer's own execute timeout defaults to 30 s.
DEFAULT_CALL_TIMEOUT_S = 30.0


class ShimError(ContractError):
    """The peer answered a state call with ERROR, or the stream broke.

    Subclasses :class:`ContractError` so the transaction is answered with
    status 500 and the peer's message, exactly like a contract rejection.
    """


class StreamClosed(ShimError):
    """The peer stream ended while a transaction was waiting on it."""


@dataclass(frozen=True)
class ProposalContext:
    """What the stub derives from the transaction's ``SignedProposal``."""

    creator: Creator
    timestamp: tuple[int, int]  #: (seconds, nanos) from the ChannelHeader


def parse_signed_proposal(signed: proposal_pb2.SignedProposal) -> ProposalContext:
    """Extract creator (MSP id + certificate) and the client-chosen timestamp.

    Raises :class:`ShimError` if the proposal is missing or malformed.
    """
    if not signed.proposal_bytes:
        raise ShimError("transaction carries no signed proposal")
    try:
        prop = proposal_pb2.Proposal.FromString(signed.proposal_bytes)
        header = common_pb2.Header.FromString(prop.header)
        chdr = common_pb2.ChannelHeader.FromString(header.channel_header)
        shdr = common_pb2.SignatureHeader.FromString(header.signature_header)
        ident = identities_pb2.SerializedIdentity.FromString(shdr.creator)
    except Exception as exc:  # protobuf DecodeError and friends
        raise ShimError(f"malformed signed proposal: {exc}") from exc
    return ProposalContext(
        creator=Creator(msp_id=ident.mspid, cert_pem=bytes(ident.id_bytes)),
        timestamp=(int(chdr.timestamp.seconds), int(chdr.timestamp.nanos)),
    )


class ShimStub:
    """:class:`uwbledger.ledger.api.ChaincodeStub` backed by peer messages.

    One instance per transaction; every call is a request/response round trip
    on the stream, tagged with this transaction's ``(channel_id, txid)``.
    """

    def __init__(self, handler: "ChaincodeHandler", channel_id: str, tx_id: str, ctx: ProposalContext):
        self._handler = handler
        self._channel_id = channel_id
        self._tx_id = tx_id
        self._ctx = ctx
        # key -> value, buffered when the peer accepts WRITE_BATCH_STATE
        self._batch: dict[str, bytes] | None = {} if handler.use_write_batch else None

    # -- identity / header ------------------------------------------------
    def get_creator(self) -> Creator:
        return self._ctx.creator

    def get_tx_id(self) -> str:
        return self._tx_id

    def get_tx_timestamp(self) -> tuple[int, int]:
        return self._ctx.timestamp

    def get_channel_id(self) -> str:
        return self._channel_id

    # -- state --------------------------------------------------------------
    def _call(self, msg_type: int, payload: bytes) -> bytes:
        return self._handler.call(self._channel_id, self._tx_id, msg_type, payload)

    def get_state(self, key: str) -> bytes | None:
        _check_key(key)
        value = self._call(T.GET_STATE, chaincode_shim_pb2.GetState(key=key).SerializeToString())
        # The peer answers an absent key with an empty payload (Fabric does not
        # store empty values: a put of b"" is a delete), so empty means None.
        return value or None

    def put_state(self, key: str, value: bytes) -> None:
        _check_key(key)
        if not isinstance(value, (bytes, bytearray)):
            raise TypeError(f"put_state({key!r}): value must be bytes, not {type(value).__name__}")
        if len(value) == 0:
            raise ContractError(f"put_state({key!r}): empty value (Fabric treats it as a delete)")
        if self._batch is not None:
            self._batch[key] = bytes(value)
            return
        self._call(T.PUT_STATE, chaincode_shim_pb2.PutState(key=key, value=bytes(value)).SerializeToString())

    def flush(self) -> None:
        """Send buffered writes (``WRITE_BATCH_STATE``, in chunks the peer accepts)."""
        if not self._batch:
            return
        records = [
            chaincode_shim_pb2.WriteRecord(key=k, value=v, type=chaincode_shim_pb2.WriteRecord.PUT_STATE)
            for k, v in sorted(self._batch.items())
        ]
        self._batch = {}
        size = max(1, self._handler.max_size_write_batch)
        for i in range(0, len(records), size):
            batch = chaincode_shim_pb2.WriteBatchState(rec=records[i : i + size])
            self._call(T.WRITE_BATCH_STATE, batch.SerializeToString())

    def _iterate(self, first: bytes) -> Iterator[bytes]:
        """Walk a peer-side query iterator, yielding each result's bytes."""
        resp = chaincode_shim_pb2.QueryResponse.FromString(first)
        try:
            while True:
                for r in resp.results:
                    yield r.resultBytes
                if not resp.has_more:
                    break
                nxt = self._call(T.QUERY_STATE_NEXT, chaincode_shim_pb2.QueryStateNext(id=resp.id).SerializeToString())
                resp = chaincode_shim_pb2.QueryResponse.FromString(nxt)
        finally:
            if resp.id:
                try:
                    self._call(T.QUERY_STATE_CLOSE, chaincode_shim_pb2.QueryStateClose(id=resp.id).SerializeToString())
                except ShimError as exc:  # the peer closes exhausted iterators itself
                    log.debug("QUERY_STATE_CLOSE %s: %s", resp.id, exc)

    def get_state_by_range(self, start_key: str, end_key: str) -> Iterator[tuple[str, bytes]]:
        """Keys in ``[start_key, end_key)``; an empty ``end_key`` is open-ended (Fabric)."""
        first = self._call(
            T.GET_STATE_BY_RANGE,
            chaincode_shim_pb2.GetStateByRange(startKey=start_key, endKey=end_key).SerializeToString(),
        )
        # Materialise so the iterator is closed within the transaction even if
        # the contract stops early; ranges in our contracts are small.
        items = [(kv.key, bytes(kv.value)) for kv in map(kv_query_result_pb2.KV.FromString, self._iterate(first))]
        return iter(items)

    def get_history_for_key(self, key: str) -> Sequence[HistoryEntry]:
        """Committed writes of ``key``, oldest first (the peer returns newest first)."""
        _check_key(key)
        first = self._call(T.GET_HISTORY_FOR_KEY, chaincode_shim_pb2.GetHistoryForKey(key=key).SerializeToString())
        entries = []
        for raw in self._iterate(first):
            km = kv_query_result_pb2.KeyModification.FromString(raw)
            entries.append(
                HistoryEntry(
                    tx_id=km.tx_id,
                    timestamp=(int(km.timestamp.seconds), int(km.timestamp.nanos)),
                    value=bytes(km.value),
                    is_delete=bool(km.is_delete),
                )
            )
        entries.reverse()
        return entries

    def invoke_chaincode(self, chaincode_name: str, args: Sequence[bytes]) -> bytes:
        spec = chaincode_pb2.ChaincodeSpec(
            chaincode_id=chaincode_pb2.ChaincodeID(name=chaincode_name),
            input=chaincode_pb2.ChaincodeInput(args=[bytes(a) for a in args]),
        )
        raw = self._call(T.INVOKE_CHAINCODE, spec.SerializeToString())
        # RESPONSE's payload is the called chaincode's own ChaincodeMessage.
        inner = Msg.FromString(raw)
        if inner.type != T.COMPLETED:
            raise ContractError(f"invoke_chaincode({chaincode_name}): {inner.payload.decode('utf-8', 'replace')}")
        res = proposal_response_pb2.Response.FromString(inner.payload)
        if res.status >= 400:
            raise ContractError(res.message or f"invoke_chaincode({chaincode_name}) failed with status {res.status}")
        return bytes(res.payload)


def _check_key(key: str) -> None:
    if not isinstance(key, str) or not key:
        raise ContractError(f"invalid state key {key!r}: must be a non-empty string")


class ChaincodeHandler:
    """The chaincode end of one peer stream.

    Two ways to drive it:

    * ``run(incoming)``: a generator of outgoing messages (the return value of
      a synchronous gRPC streaming method); incoming messages are read on a
      background thread;
    * ``sender=`` + :meth:`feed`: for a transport that pushes messages, it
      calls ``feed(msg)`` for each incoming message (never blocks) and the
      handler calls ``sender(msg)``, from any thread, for each outgoing one
      (``sender(None)`` when the stream is closed).
    """

    def __init__(
        self,
        contract: SmartContract,
        chaincode_id: str,
        *,
        executor: ThreadPoolExecutor | None = None,
        call_timeout_s: float = DEFAULT_CALL_TIMEOUT_S,
        sender: Callable[[Msg | None], None] | None = None,
    ):
        self.contract = contract
        self.chaincode_id = chaincode_id
        self.call_timeout_s = call_timeout_s
        self._own_executor = executor is None
        self._executor = executor or ThreadPoolExecutor(max_workers=16, thread_name_prefix="cc-tx")
        self._out: "queue.Queue[Msg | None]" = queue.Queue()
        self._sender: Callable[[Msg | None], None] = sender or self._out.put
        self._pending: dict[tuple[str, str], "queue.Queue[Msg | None]"] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.state = "created"
        self.ready = threading.Event()
        self.use_write_batch = False
        self.max_size_write_batch = 0

    # -- outgoing -------------------------------------------------------------
    def _send(self, msg: Msg) -> None:
        if self._closed.is_set():
            raise StreamClosed("peer stream closed")
        self._sender(msg)

    def call(self, channel_id: str, tx_id: str, msg_type: int, payload: bytes) -> bytes:
        """Send one request for transaction ``(channel_id, tx_id)``, wait for its answer.

        Returns the RESPONSE payload; raises :class:`ShimError` on ERROR,
        timeout or a closed stream.
        """
        key = (channel_id, tx_id)
        box: "queue.Queue[Msg | None]" = queue.Queue(maxsize=1)
        with self._lock:
            if key in self._pending:
                raise ShimError(f"[{tx_id[:8]}] a request of this transaction is already in flight")
            self._pending[key] = box
        try:
            self._send(Msg(type=msg_type, payload=payload, txid=tx_id, channel_id=channel_id))
            try:
                resp = box.get(timeout=self.call_timeout_s)
            except queue.Empty:
                raise ShimError(
                    f"[{tx_id[:8]}] no answer from the peer to {Msg.Type.Name(msg_type)} within {self.call_timeout_s} s"
                ) from None
        finally:
            with self._lock:
                self._pending.pop(key, None)
        if resp is None:
            raise StreamClosed(f"[{tx_id[:8]}] peer stream closed during {Msg.Type.Name(msg_type)}")
        if resp.type == T.RESPONSE:
            return bytes(resp.payload)
        if resp.type == T.ERROR:
            raise ShimError(resp.payload.decode("utf-8", "replace"))
        raise ShimError(f"[{tx_id[:8]}] unexpected {Msg.Type.Name(resp.type)} in answer to {Msg.Type.Name(msg_type)}")

    # -- incoming -------------------------------------------------------------
    def _route_response(self, msg: Msg) -> None:
        with self._lock:
            box = self._pending.get((msg.channel_id, msg.txid))
        if box is None:
            log.warning("[%s] %s for no waiting transaction; dropped", msg.txid[:8], Msg.Type.Name(msg.type))
            return
        box.put(msg)

    def _handle(self, msg: Msg) -> None:
        if msg.type == T.KEEPALIVE:
            self._send(msg)
            return
        if self.state == "created":
            if msg.type != T.REGISTERED:
                raise ShimError(f"expected REGISTERED, got {Msg.Type.Name(msg.type)}")
            self.state = "established"
            return
        if self.state == "established":
            if msg.type != T.READY:
                raise ShimError(f"expected READY, got {Msg.Type.Name(msg.type)}")
            if msg.payload:
                try:
                    params = chaincode_pb2.ChaincodeAdditionalParams.FromString(msg.payload)
                except Exception:  # an older peer's payload: keep plain PUT_STATE
                    params = chaincode_pb2.ChaincodeAdditionalParams()
                self.use_write_batch = bool(params.use_write_batch)
                # The Go shim never sends batches smaller than 100 records.
                self.max_size_write_batch = max(int(params.max_size_write_batch), 100)
            self.state = "ready"
            log.info("stream ready (peer write batching: %s)", self.use_write_batch)
            self.ready.set()
            return
        if msg.type in (T.RESPONSE, T.ERROR):
            self._route_response(msg)
        elif msg.type in (T.TRANSACTION, T.INIT):
            self._executor.submit(self._run_transaction, msg)
        else:
            raise ShimError(f"cannot handle {Msg.Type.Name(msg.type)} in state {self.state}")

    def register_message(self) -> Msg:
        """The first message of the stream: ``REGISTER`` with our package id."""
        return Msg(type=T.REGISTER, payload=chaincode_pb2.ChaincodeID(name=self.chaincode_id).SerializeToString())

    def feed(self, msg: Msg) -> bool:
        """Handle one incoming message; False if the stream must end (protocol error sent)."""
        try:
            self._handle(msg)
            return True
        except StreamClosed:
            return False
        except ShimError as exc:
            log.error("protocol error: %s", exc)
            try:
                self._send(Msg(type=T.ERROR, payload=str(exc).encode(), txid=msg.txid, channel_id=msg.channel_id))
            except StreamClosed:
                pass
            return False

    def _reader(self, incoming: Iterable[Msg]) -> None:
        try:
            for msg in incoming:
                if not self.feed(msg):
                    break
        except Exception as exc:  # grpc cancellation / stream reset
            log.info("peer stream ended: %s", exc)
        finally:
            self.close()

    def close(self) -> None:
        """Mark the stream closed and fail every transaction waiting on it."""
        if self._closed.is_set():
            return
        self._closed.set()
        with self._lock:
            boxes = list(self._pending.values())
        for box in boxes:
            try:
                box.put_nowait(None)
            except queue.Full:
                pass
        try:
            self._sender(None)
        except RuntimeError:  # the transport (event loop) is already gone
            pass
        if self._own_executor:
            self._executor.shutdown(wait=False)

    def run(self, incoming: Iterable[Msg]) -> Iterator[Msg]:
        """Register, then pump outgoing messages until the stream ends."""
        self._sender(self.register_message())
        threading.Thread(target=self._reader, args=(incoming,), name="cc-stream-reader", daemon=True).start()
        while True:
            msg = self._out.get()
            if msg is None:
                return
            yield msg

    # -- transactions -----------------------------------------------------------
    def _run_transaction(self, msg: Msg) -> None:
        txid, channel = msg.txid, msg.channel_id
        try:
            response = self.execute(msg)
            out = Msg(type=T.COMPLETED, payload=response.SerializeToString(), txid=txid, channel_id=channel)
        except Exception as exc:  # malformed input: answer ERROR like the Go shim
            log.error("[%s] transaction failed before the contract ran: %s", txid[:8], exc)
            out = Msg(type=T.ERROR, payload=str(exc).encode(), txid=txid, channel_id=channel)
        try:
            self._send(out)
        except StreamClosed:
            log.warning("[%s] stream closed before COMPLETED could be sent", txid[:8])

    def execute(self, msg: Msg) -> proposal_response_pb2.Response:
        """Run the contract for one TRANSACTION/INIT message; return the peer.Response."""
        try:
            cc_input = chaincode_pb2.ChaincodeInput.FromString(msg.payload)
        except Exception as exc:
            raise ShimError(f"failed to unmarshal chaincode input: {exc}") from exc
        if not cc_input.args:
            return proposal_response_pb2.Response(status=STATUS_ERROR, message="no function name in the transaction arguments")
        ctx = parse_signed_proposal(msg.proposal)
        stub = ShimStub(self, msg.channel_id, msg.txid, ctx)
        try:
            function = bytes(cc_input.args[0]).decode("utf-8")
        except UnicodeDecodeError:
            return proposal_response_pb2.Response(status=STATUS_ERROR, message="function name is not UTF-8")
        args = [bytes(a) for a in cc_input.args[1:]]
        try:
            result = self.contract.invoke(stub, function, args)
            if isinstance(result, (bytes, bytearray)):
                stub.flush()
        except ContractError as exc:
            return proposal_response_pb2.Response(status=STATUS_ERROR, message=str(exc))
        except Exception as exc:  # a bug in a contract: reject loudly, keep serving
            log.error("[%s] %s.%s raised:\n%s", msg.txid[:8], self.contract.name, function, traceback.format_exc())
            return proposal_response_pb2.Response(
                status=STATUS_ERROR, message=f"internal error in {self.contract.name}.{function}: {type(exc).__name__}: {exc}"
            )
        if not isinstance(result, (bytes, bytearray)):
            return proposal_response_pb2.Response(
                status=STATUS_ERROR,
                message=f"{self.contract.name}.{function} returned {type(result).__name__}, not bytes",
            )
        return proposal_response_pb2.Response(status=STATUS_OK, payload=bytes(result))


ContractFactory = Callable[[], SmartContract]
