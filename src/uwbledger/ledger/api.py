"""The two seams of the ledger room, shared by both backends.

1. **Chaincode side** -- :class:`ChaincodeStub` is the thin interface the smart
   contracts (``uwbledger.ledger.contracts``) are written against. The embedded
   backend and the Fabric chaincode-as-a-service shim each provide an adapter,
   so the contracts run unchanged on both ledgers.

2. **Client side** -- :class:`Gateway` -> :class:`Network` -> :class:`Contract`
   with ``evaluate_transaction`` / ``submit_transaction`` / ``submit_async``,
   shaped after the Hyperledger Fabric Gateway client API, and typed errors
   that carry the transaction id. A :class:`LedgerSession` (what
   :func:`uwbledger.ledger.open_ledger` returns for either backend) hands out a
   Gateway per identity; what a backend can do beyond that protocol it declares
   in :data:`BACKEND_CAPABILITIES`.

Nothing here does I/O; it only fixes names and types.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, Sequence, runtime_checkable

from uwbledger.errors import UwbledgerError

# Chaincode (contract) names, identical on both ledgers.
PATH_TRACKING = "pathtracking"
ROLE_ALLOCATION = "roleallocation"
TRUST = "trust"
CHANNEL = "uwbchannel"


# --------------------------------------------------------------------------
# Chaincode side
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Creator:
    """The identity that signed the transaction proposal."""

    msp_id: str  #: organisation MSP id, e.g. ``"Org1MSP"``
    cert_pem: bytes  #: the X.509 certificate (PEM) of the submitting identity


@dataclass(frozen=True)
class HistoryEntry:
    """One committed write of a key, oldest first."""

    tx_id: str
    timestamp: tuple[int, int]  #: (seconds, nanos) since the Unix epoch, from the tx header
    value: bytes
    is_delete: bool = False


@runtime_checkable
class ChaincodeStub(Protocol):
    """What a contract may ask of the ledger during one transaction.

    Reads see the committed state (plus the transaction's own writes are *not*
    visible to its reads, as in Fabric). Writes become visible only after the
    transaction is endorsed, ordered, validated and committed.
    """

    def get_state(self, key: str) -> bytes | None: ...

    def put_state(self, key: str, value: bytes) -> None: ...

    def get_state_by_range(self, start_key: str, end_key: str) -> Iterator[tuple[str, bytes]]:
        """Keys in ``[start_key, end_key)`` in lexicographic order."""
        ...

    def get_history_for_key(self, key: str) -> Sequence[HistoryEntry]: ...

    def get_creator(self) -> Creator: ...

    def get_tx_id(self) -> str: ...

    def get_tx_timestamp(self) -> tuple[int, int]:
        """(seconds, nanos) chosen by the client and signed in the proposal."""
        ...

    def get_channel_id(self) -> str: ...

    def invoke_chaincode(self, chaincode_name: str, args: Sequence[bytes]) -> bytes:
        """Call another chaincode on the same channel (Fabric's InvokeChaincode).

        Its reads join this transaction's read set; role allocation uses this
        to read the latest positions held by the path-tracking chaincode.
        Raises :class:`ContractError` if the called chaincode rejects.
        """
        ...


class ContractError(UwbledgerError):
    """Raised by a contract to reject a transaction; nothing it wrote is kept.

    The message must name the problem (argument, node, limit) so the client
    sees why. On Fabric this becomes a chaincode response with status 500.
    """


@runtime_checkable
class SmartContract(Protocol):
    """A contract: ``invoke(stub, function, args)`` returns the result bytes."""

    name: str

    def invoke(self, stub: ChaincodeStub, function: str, args: Sequence[bytes]) -> bytes: ...


# --------------------------------------------------------------------------
# Client side
# --------------------------------------------------------------------------


class GatewayError(UwbledgerError):
    """Base of every client-side ledger error."""

    def __init__(self, message: str, *, transaction_id: str | None = None, details: Sequence[str] = ()):
        super().__init__(message)
        self.transaction_id = transaction_id
        self.details = list(details)

    def __str__(self) -> str:  # pragma: no cover - formatting only
        base = super().__str__()
        if self.transaction_id:
            base = f"{base} (tx {self.transaction_id})"
        if self.details:
            base = base + "; " + "; ".join(self.details)
        return base


class EndorseError(GatewayError):
    """The proposal was rejected during endorsement (contract error, policy, ACL, unknown identity)."""


class EvaluateError(GatewayError):
    """An evaluate (query) was rejected."""


class SubmitError(GatewayError):
    """The endorsed transaction could not be handed to the orderer."""


class CommitStatusError(GatewayError):
    """The commit status could not be obtained (timeout, peer down)."""


class CommitError(GatewayError):
    """The transaction was ordered but invalidated at commit (MVCC conflict, endorsement policy)."""

    def __init__(self, message: str, *, transaction_id: str | None = None, code: str = "", details: Sequence[str] = ()):
        super().__init__(message, transaction_id=transaction_id, details=details)
        self.code = code  #: validation code name, e.g. ``"MVCC_READ_CONFLICT"``


@dataclass(frozen=True)
class Status:
    """Commit status of a submitted transaction."""

    transaction_id: str
    code: str  #: ``"VALID"`` or the validation code that invalidated it
    block_number: int

    @property
    def successful(self) -> bool:
        return self.code == "VALID"


class SubmittedTransaction(Protocol):
    transaction_id: str
    result: bytes

    def get_status(self, timeout_s: float | None = None) -> Status: ...


class Contract(Protocol):
    chaincode_name: str

    def evaluate_transaction(self, function: str, *args: str | bytes) -> bytes: ...

    def submit_transaction(self, function: str, *args: str | bytes) -> bytes:
        """Endorse, submit, wait for commit; raise CommitError if invalidated."""
        ...

    def submit_async(self, function: str, *args: str | bytes) -> SubmittedTransaction:
        """Endorse and submit; the caller waits for commit with ``get_status``."""
        ...


class Network(Protocol):
    name: str

    def get_contract(self, chaincode_name: str) -> Contract: ...


class Gateway(Protocol):
    identity_name: str  #: ``"Org1/client"`` style label of the connected identity

    def get_network(self, name: str = CHANNEL) -> Network: ...

    def close(self) -> None: ...


@dataclass
class LatencyLog:
    """Wall-clock durations (seconds) of ledger calls, keyed by a label."""

    samples: dict[str, list[float]] = field(default_factory=dict)

    def add(self, label: str, seconds: float) -> None:
        self.samples.setdefault(label, []).append(seconds)


class LedgerSession(Protocol):
    """What :func:`uwbledger.ledger.open_ledger` returns, for either backend."""

    backend: str  #: ``"embedded"`` or ``"fabric"``
    identities: Sequence[str]  #: labels such as ``"Org1/client"``

    def gateway(self, label: str) -> Gateway: ...

    def close(self) -> None: ...


class BackgroundSyncSession(LedgerSession, Protocol):
    """A session whose commits can be made durable on a helper thread (``background_sync``)."""

    def sync_in_background(self) -> None:
        """Start the fsync of everything committed so far; the next call (or :meth:`sync`) waits for it."""
        ...

    def sync(self) -> None:
        """Wait until everything committed so far is durable."""
        ...


class BatchSession(LedgerSession, Protocol):
    """A session that endorses and submits several transactions together (``batch_submit``)."""

    def submit_batch(self, calls: Sequence[tuple[Any, str, Sequence[str | bytes]]]) -> list[Any]:
        """``[(contract, function, args), ...]`` -> one submitted transaction each, sharing one block."""
        ...


@dataclass(frozen=True)
class Capabilities:
    """What a backend's session can do beyond :class:`LedgerSession`."""

    #: :class:`BackgroundSyncSession`: a tick's blocks fsynced on a helper thread
    background_sync: bool = False
    #: :class:`BatchSession`: a tick's record transactions endorsed and submitted together
    batch_submit: bool = False
    #: ``get_status(durable=False)``: committed and visible before the fsync
    visible_before_durable: bool = False


#: each backend's declared capabilities, by :attr:`LedgerSession.backend`
BACKEND_CAPABILITIES: dict[str, Capabilities] = {
    "embedded": Capabilities(background_sync=True, batch_submit=True, visible_before_durable=True),
    "fabric": Capabilities(batch_submit=True),
}


def capabilities_of(session: LedgerSession) -> Capabilities:
    """The declared :class:`Capabilities` of ``session``'s backend (none for an unknown backend)."""
    return BACKEND_CAPABILITIES.get(session.backend, Capabilities())
