"""What each peer holds: block height and hash, every transaction's validation code, a state digest.

Every read here is evaluated on one named peer only (the organisation's own gateway,
``target_organizations=[its MSP id]``), so peers are compared, not the gateway's choice:

- :func:`chain_info`: ``qscc:GetChainInfo`` -- height and the hash of the last block (a
  hash chain: equal heights and equal last hashes mean equal blocks);
- :func:`validation_codes`: ``qscc:GetBlockByNumber`` for a range of blocks -- each
  transaction id with the code this peer's validation gave it (``VALID``, ``MVCC_READ_CONFLICT``, ...);
  the codes are the peer's own (block metadata, outside the block hash);
- :func:`state_digest`: each contract's ``StateDigest`` (sha256 over every key and value of
  its namespace, :mod:`uwbledger.ledger.contracts._common`) as this peer's state has it.

:func:`peer_digest` bundles height, hash and state; :func:`lost_transactions` checks a list
of acknowledged transaction ids against a peer's blocks.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from fabric_protos.common import common_pb2, ledger_pb2
from fabric_protos.peer import transaction_pb2

from uwbledger.ledger.api import CHANNEL, GatewayError

#: The contracts whose state is compared (every chaincode the network runs).
DIGEST_CHAINCODES = ("pathtracking", "roleallocation", "trust")
QSCC = "qscc"


@dataclass(frozen=True)
class PeerDigest:
    """One peer's view: height, hash of its last block, ``{chaincode: (keys, sha256)}``."""

    org: str
    height: int
    block_hash: str
    state: tuple[tuple[str, int, str], ...]

    def same_as(self, other: "PeerDigest") -> bool:
        """Equal chain (height, last hash) and equal state of every contract."""
        return (self.height, self.block_hash, self.state) == (other.height, other.block_hash, other.state)


def _msp(session: Any, org: str) -> str:
    return session.info.orgs[org].msp_id


def _qscc(session: Any, org: str, function: str, *args: str) -> bytes:
    contract = session.gateway(f"{org}/client").get_network(CHANNEL).get_contract(QSCC)
    return contract.new_proposal(function, CHANNEL, *args).evaluate(target_organizations=[_msp(session, org)])


def chain_info(session: Any, org: str) -> tuple[int, str]:
    """``(height, hex hash of the last block)`` of ``org``'s peer."""
    info = ledger_pb2.BlockchainInfo.FromString(_qscc(session, org, "GetChainInfo"))
    return int(info.height), info.currentBlockHash.hex()


def state_digest(session: Any, org: str, chaincodes: Iterable[str] = DIGEST_CHAINCODES) -> tuple[tuple[str, int, str], ...]:
    """``((chaincode, keys, sha256), ...)`` of ``org``'s peer's state."""
    out = []
    net = session.gateway(f"{org}/client").get_network(CHANNEL)
    for cc in chaincodes:
        raw = net.get_contract(cc).new_proposal("StateDigest").evaluate(target_organizations=[_msp(session, org)])
        d = json.loads(raw)
        out.append((cc, int(d["keys"]), str(d["sha256"])))
    return tuple(out)


def peer_digest(session: Any, org: str) -> PeerDigest:
    """Height, last block hash and state digest of ``org``'s peer (read while nothing commits)."""
    height, block_hash = chain_info(session, org)
    state = state_digest(session, org)
    again = chain_info(session, org)
    if again != (height, block_hash):
        raise RuntimeError(f"{org}'s peer committed blocks while its state was read ({height} -> {again[0]})")
    return PeerDigest(org, height, block_hash, state)


def block_codes(raw_block: bytes) -> dict[str, str]:
    """``{transaction id: validation code name}`` of one serialized block (config blocks: none)."""
    block = common_pb2.Block.FromString(raw_block)
    flags = block.metadata.metadata[common_pb2.BlockMetadataIndex.TRANSACTIONS_FILTER]
    out = {}
    for i, env_bytes in enumerate(block.data.data):
        payload = common_pb2.Payload.FromString(common_pb2.Envelope.FromString(env_bytes).payload)
        chdr = common_pb2.ChannelHeader.FromString(payload.header.channel_header)
        if chdr.type != common_pb2.ENDORSER_TRANSACTION:
            continue
        code = flags[i] if i < len(flags) else transaction_pb2.TxValidationCode.NOT_VALIDATED
        out.setdefault(chdr.tx_id, transaction_pb2.TxValidationCode.Name(code))  # a copy later in the block: DUPLICATE_TXID
    return out


def validation_codes(session: Any, org: str, first: int, end: int, threads: int = 4) -> dict[str, str]:
    """``{transaction id: code}`` of blocks ``first..end-1`` as ``org``'s peer validated them.

    An id that occurs more than once (an envelope submitted again) keeps its first occurrence's
    code, as the peer's commit status does; the later copies are ``DUPLICATE_TXID``."""
    def one(n: int) -> dict[str, str]:
        return block_codes(_qscc(session, org, "GetBlockByNumber", str(n)))

    out: dict[str, str] = {}
    with ThreadPoolExecutor(threads) as pool:
        for codes in pool.map(one, range(first, end)):  # in block order
            for tx, code in codes.items():
                out.setdefault(tx, code)
    return out


def lost_transactions(codes: Mapping[str, str], acknowledged: Iterable[str]) -> dict[str, str]:
    """Acknowledged transaction ids that are not ``VALID`` in ``codes``: ``{tx id: code or 'absent'}``."""
    return {tx: codes.get(tx, "absent") for tx in acknowledged if codes.get(tx) != "VALID"}


def settle(session: Any, orgs: Iterable[str], timeout_s: float = 120.0, quiet_s: float = 1.0) -> list[PeerDigest]:
    """Wait until every peer of ``orgs`` is at one height that holds for ``quiet_s``, then read
    each one's :class:`PeerDigest`. Raises ``TimeoutError`` naming the heights if they never meet."""
    orgs = list(orgs)
    deadline = time.monotonic() + timeout_s
    last: dict[str, int | str] = {}
    while True:
        heights: dict[str, int | str] = {}
        for org in orgs:
            try:
                heights[org] = chain_info(session, org)[0]
            except GatewayError as exc:
                heights[org] = type(exc).__name__
        if len(set(heights.values())) == 1 and heights == last:
            return [peer_digest(session, org) for org in orgs]
        if time.monotonic() > deadline:
            raise TimeoutError(f"peers did not reach one height within {timeout_s:.0f} s: {heights}")
        last = heights
        time.sleep(quiet_s)


def catch_up_time(session: Any, org: str, reference: str, timeout_s: float = 120.0) -> float:
    """Seconds until ``org``'s peer reaches the height ``reference``'s peer had when this was
    called (``inf`` if it does not within ``timeout_s``); errors while it is down count as behind."""
    t0 = time.monotonic()
    target = chain_info(session, reference)[0]
    while time.monotonic() - t0 < timeout_s:
        try:
            if chain_info(session, org)[0] >= target:
                return time.monotonic() - t0
        except GatewayError:
            pass
        time.sleep(0.05)
    return float("inf")
