"""The embedded adapter of :class:`uwbledger.ledger.api.ChaincodeStub`.

A contract executes against a read-only view of the committed world state; the
stub records a read-write set (key versions read, range reads, values written)
exactly like a Fabric endorser's transaction simulator. Reads do not see the
transaction's own writes (as in Fabric). ``invoke_chaincode`` runs the called
contract on the same channel, sharing the read-write set (its reads join this
transaction's read set; its writes land in its own namespace).

Versions are ``(block number, tx number)`` of the last committed write.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from typing import Iterator, Mapping, Protocol, Sequence

from uwbledger.ledger.api import ContractError, Creator, HistoryEntry, SmartContract

Version = tuple[int, int]

MAX_KEY_LEN = 1024
MAX_VALUE_BYTES = 1 << 20
MAX_CALL_DEPTH = 4


class StateView(Protocol):
    """Committed world state, per chaincode namespace."""

    def get(self, ns: str, key: str) -> tuple[bytes, Version] | None: ...

    def range(self, ns: str, start: str, end: str) -> Iterator[tuple[str, bytes, Version]]: ...

    def history(self, ns: str, key: str) -> list[HistoryEntry]: ...


@dataclass
class RWSet:
    """Read-write set of one simulated transaction (all namespaces)."""

    reads: dict[tuple[str, str], Version | None] = field(default_factory=dict)
    ranges: list[tuple[str, str, str, list[tuple[str, Version]]]] = field(default_factory=list)
    writes: dict[tuple[str, str], bytes] = field(default_factory=dict)

    def to_json(self) -> dict:
        """Canonical, JSON-ready form (sorted; values base64)."""
        return {
            "reads": [[ns, k, None if v is None else list(v)] for (ns, k), v in sorted(self.reads.items())],
            "ranges": [[ns, s, e, [[k, list(v)] for k, v in res]] for ns, s, e, res in self.ranges],
            "writes": [[ns, k, base64.b64encode(v).decode()] for (ns, k), v in sorted(self.writes.items())],
        }

    @classmethod
    def from_json(cls, obj: Mapping) -> "RWSet":
        rw = cls()
        for ns, k, v in obj["reads"]:
            rw.reads[(ns, k)] = None if v is None else (int(v[0]), int(v[1]))
        for ns, s, e, res in obj["ranges"]:
            rw.ranges.append((ns, s, e, [(k, (int(v[0]), int(v[1]))) for k, v in res]))
        for ns, k, v in obj["writes"]:
            rw.writes[(ns, k)] = base64.b64decode(v, validate=True)
        return rw


class MemoryState:
    """World state and key history held in dicts (used by tests and by ``ledger verify``)."""

    def __init__(self) -> None:
        self.values: dict[tuple[str, str], tuple[bytes, Version]] = {}
        self.hist: dict[tuple[str, str], list[HistoryEntry]] = {}

    def get(self, ns: str, key: str) -> tuple[bytes, Version] | None:
        return self.values.get((ns, key))

    def range(self, ns: str, start: str, end: str) -> Iterator[tuple[str, bytes, Version]]:
        for (n, k) in sorted(self.values):
            if n == ns and start <= k < end:
                v, ver = self.values[(n, k)]
                yield k, v, ver

    def history(self, ns: str, key: str) -> list[HistoryEntry]:
        return list(self.hist.get((ns, key), ()))

    def apply(self, rwset: RWSet, version: Version, tx_id: str, ts: tuple[int, int]) -> None:
        for (ns, k), v in sorted(rwset.writes.items()):
            self.values[(ns, k)] = (v, version)
            self.hist.setdefault((ns, k), []).append(HistoryEntry(tx_id, ts, v))


def mvcc_conflict(view: StateView, rwset: RWSet) -> str | None:
    """Name the first read whose version changed since simulation, or None if all still hold."""
    for (ns, k), ver in sorted(rwset.reads.items()):
        cur = view.get(ns, k)
        cur_ver = None if cur is None else cur[1]
        if cur_ver != ver:
            return f"key {ns}:{k} read at version {ver}, now {cur_ver}"
    for ns, s, e, res in rwset.ranges:
        now = [(k, ver) for k, _, ver in view.range(ns, s, e)]
        if now != res:
            return f"range {ns}:[{s}, {e}) changed since simulation (phantom read)"
    return None


class EmbeddedStub:
    """One contract execution's view of the ledger; implements :class:`ChaincodeStub`."""

    __slots__ = ("_view", "_ns", "_rw", "_creator", "_tx_id", "_ts", "_channel", "_contracts", "_depth",
                 "_get", "_reads", "_writes")

    def __init__(self, view: StateView, ns: str, rwset: RWSet, creator: Creator, tx_id: str,
                 timestamp: tuple[int, int], channel: str, contracts: Mapping[str, SmartContract],
                 depth: int = 0) -> None:
        self._view = view
        self._ns = ns
        self._rw = rwset
        self._creator = creator
        self._tx_id = tx_id
        self._ts = timestamp
        self._channel = channel
        self._contracts = contracts
        self._depth = depth
        # bound once: get_state/put_state run ~10 times per transaction on every endorser
        self._get = view.get
        self._reads = rwset.reads
        self._writes = rwset.writes

    @staticmethod
    def _check_key(key: str) -> None:
        if not isinstance(key, str) or not key or len(key) > MAX_KEY_LEN or "\x00" in key[:1]:
            raise ContractError(f"invalid state key {key!r}")

    def get_state(self, key: str) -> bytes | None:
        if type(key) is not str or not 0 < len(key) <= MAX_KEY_LEN or key[0] == "\x00":  # valid: skip the call
            self._check_key(key)
        ns = self._ns
        got = self._get(ns, key)
        if got is None:
            self._reads.setdefault((ns, key), None)
            return None
        self._reads.setdefault((ns, key), got[1])
        return got[0]

    def put_state(self, key: str, value: bytes) -> None:
        if type(key) is not str or not 0 < len(key) <= MAX_KEY_LEN or key[0] == "\x00":
            self._check_key(key)
        if type(value) is bytes and 0 < len(value) <= MAX_VALUE_BYTES:  # the checks below, fast path
            self._writes[(self._ns, key)] = value
            return
        if not isinstance(value, (bytes, bytearray)) or not value:
            raise ContractError(f"put_state({key!r}): value must be non-empty bytes")
        if len(value) > MAX_VALUE_BYTES:
            raise ContractError(f"put_state({key!r}): value of {len(value)} bytes exceeds {MAX_VALUE_BYTES}")
        self._writes[(self._ns, key)] = bytes(value)

    def get_state_by_range(self, start_key: str, end_key: str) -> Iterator[tuple[str, bytes]]:
        items = list(self._view.range(self._ns, start_key, end_key))
        self._rw.ranges.append((self._ns, start_key, end_key, [(k, ver) for k, _, ver in items]))
        return iter([(k, v) for k, v, _ in items])

    def get_history_for_key(self, key: str) -> Sequence[HistoryEntry]:
        self._check_key(key)
        return self._view.history(self._ns, key)

    def get_creator(self) -> Creator:
        return self._creator

    def get_tx_id(self) -> str:
        return self._tx_id

    def get_tx_timestamp(self) -> tuple[int, int]:
        return self._ts

    def get_channel_id(self) -> str:
        return self._channel

    def invoke_chaincode(self, chaincode_name: str, args: Sequence[bytes]) -> bytes:
        contract = self._contracts.get(chaincode_name)
        if contract is None:
            raise ContractError(f"invoke_chaincode: no chaincode {chaincode_name!r} on channel {self._channel}")
        if self._depth >= MAX_CALL_DEPTH:
            raise ContractError("invoke_chaincode: call depth limit reached")
        if not args:
            raise ContractError("invoke_chaincode: missing function name")
        sub = EmbeddedStub(self._view, chaincode_name, self._rw, self._creator, self._tx_id, self._ts,
                           self._channel, self._contracts, self._depth + 1)
        return contract.invoke(sub, bytes(args[0]).decode("utf-8"), [bytes(a) for a in args[1:]])


def simulate(view: StateView, contracts: Mapping[str, SmartContract], chaincode: str, function: str,
             args: Sequence[bytes], creator: Creator, tx_id: str, timestamp: tuple[int, int],
             channel: str) -> tuple[bytes, RWSet]:
    """Execute one call against ``view``; return (result, read-write set). Raises ContractError."""
    contract = contracts.get(chaincode)
    if contract is None:
        raise ContractError(f"no chaincode {chaincode!r} on channel {channel}")
    rw = RWSet()
    stub = EmbeddedStub(view, chaincode, rw, creator, tx_id, timestamp, channel, contracts)
    result = contract.invoke(stub, function, list(args))
    if type(result) is not bytes:
        if not isinstance(result, (bytes, bytearray)):
            raise ContractError(f"{chaincode}:{function} returned {type(result).__name__}, not bytes")
        result = bytes(result)
    return result, rw
