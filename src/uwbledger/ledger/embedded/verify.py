"""Offline verification of an embedded ledger: ``uwbledger ledger verify DIR``.

Re-checks, from the stored bytes only and without trusting any cache:

1. SQLite's own page-level integrity (``PRAGMA integrity_check``);
2. block 0: the channel configuration, each peer certificate issued by its org CA;
3. for each later block: number, previous-block hash chain, data hash, and for
   each transaction the proposal/response consistency, tx id, client
   signature and certificate chain, every endorsement signature against the
   org's peer certificate (for a batch endorsement: the transaction's own
   Merkle path from its response to the signed root; a batch signature shared
   by several transactions is verified once, each path is checked), the
   endorsement policy, and MVCC against the replayed state; the recomputed
   validation code must equal the stored one;
4. the replayed world state, key history and tx index must equal the stored
   tables exactly.

The first problem found names its block; nothing is repaired.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from uwbledger.ledger.embedded import blocks as B
from uwbledger.ledger.embedded.stub import MemoryState
from uwbledger.ledger.embedded.store import DB_NAME, NotALedgerError, Store
from uwbledger.ledger.identity import IdentityError, verify_issued_by


@dataclass
class VerifyReport:
    ok: bool = True
    blocks: int = 0
    transactions: int = 0
    valid: int = 0
    first_bad_block: int | None = None
    problem: str = ""
    codes: dict[str, int] = field(default_factory=dict)

    def fail(self, block: int | None, problem: str) -> "VerifyReport":
        self.ok = False
        self.first_bad_block = block
        self.problem = problem
        return self

    def summary(self) -> str:
        if self.ok:
            return (f"OK: {self.blocks} blocks, {self.transactions} transactions "
                    f"({self.valid} valid; codes {dict(sorted(self.codes.items()))}); hash chain, signatures, "
                    f"endorsements and replayed state all hold")
        where = f"block {self.first_bad_block}" if self.first_bad_block is not None else "ledger"
        return f"FAILED at {where}: {self.problem}"


def verify_ledger(path: str | Path) -> VerifyReport:
    """Verify the ledger at ``path`` (a directory made by ``uwbledger ledger init``)."""
    report = VerifyReport()
    db = Path(path) / DB_NAME
    if not db.exists():
        return report.fail(None, f"{db} does not exist")
    try:
        store = Store(db, readonly=True)
    except NotALedgerError as exc:
        return report.fail(None, str(exc))
    try:
        # One read transaction around every read: in WAL mode it sees one snapshot of blocks,
        # state, history and tx index, so blocks a live writer commits meanwhile are neither
        # half-seen nor mistaken for a state that differs from the replay.
        store.db.execute("BEGIN")
        return _verify(store, report)
    except Exception as exc:  # a malformed row must fail verification, never crash it
        return report.fail(report.first_bad_block if report.first_bad_block is not None else report.blocks,
                           f"unreadable data: {type(exc).__name__}: {exc}")
    finally:
        try:
            if store.db.in_transaction:
                store.db.execute("COMMIT")
        finally:
            store.close()


def _verify(store: Store, report: VerifyReport) -> VerifyReport:
    rows = store.db.execute("PRAGMA integrity_check").fetchall()
    if [r[0] for r in rows] != ["ok"]:
        return report.fail(None, f"SQLite integrity check: {'; '.join(str(r[0]) for r in rows[:3])}")
    state = MemoryState()
    history: list[tuple] = []
    txs: dict[str, tuple[int, int, str]] = {}
    config: B.ChannelConfig | None = None
    prev_hash = B.ZERO_HASH
    expected = 0
    creators_ok: set[tuple[str, bytes]] = set()
    verified: set[tuple[bytes, bytes, bytes]] = set()  # (peer cert, signature, message) that verified
    for number, header_bytes, data, metadata in store.blocks():
        report.blocks += 1
        if number != expected:
            return report.fail(expected, f"block {expected} is missing (next stored is {number})")
        expected += 1
        try:
            header = json.loads(header_bytes)
        except ValueError:
            return report.fail(number, "header is not JSON")
        if header_bytes != B.canonical_json(header):
            return report.fail(number, "header bytes are not canonical")
        if header.get("number") != number:
            return report.fail(number, f"header says number {header.get('number')}")
        if header.get("previous_hash") != prev_hash:
            return report.fail(number, "previous-block hash does not match the hash of the block before")
        if header.get("data_hash") != B.sha256_hex(data):
            return report.fail(number, "data hash does not match the block data")
        prev_hash = B.block_hash(header_bytes)
        try:
            envelopes = B.unpack_data(data)
            meta = json.loads(metadata)
            codes = meta["validation"]
        except (ValueError, KeyError) as exc:
            return report.fail(number, f"block data or metadata malformed: {exc}")
        if metadata != B.make_metadata(codes) or len(codes) != len(envelopes):
            return report.fail(number, "metadata does not list one validation code per transaction")
        if number == 0:
            try:
                config = B.ChannelConfig.from_json(json.loads(envelopes[0]))
                if len(envelopes) != 1 or envelopes[0] != B.canonical_json(config.to_json()):
                    raise ValueError("genesis block must hold exactly the canonical channel config")
                for org in config.orgs:
                    verify_issued_by(org.peer_cert_pem, org.ca_pem)
                    verify_issued_by(org.ca_pem, org.ca_pem)
            except (ValueError, KeyError, IdentityError) as exc:
                return report.fail(0, f"channel configuration invalid: {exc}")
            continue
        assert config is not None
        overlay = B.Overlay(state)
        seen: set[str] = set()
        applied = []
        for txnum, env in enumerate(envelopes):
            report.transactions += 1
            try:
                parts = B.parse_envelope(env)
            except (ValueError, KeyError, TypeError) as exc:
                return report.fail(number, f"transaction {txnum} is malformed: {exc}")
            if env != parts.envelope():
                return report.fail(number, f"transaction {txnum} bytes are not canonical")
            code, why = B.validate_tx(config, parts, overlay, seen, lambda t: t in txs, signatures=True,
                                      creators_ok=creators_ok, verified=verified)
            if code in (B.BAD_PROPOSAL, B.ENDORSEMENT_POLICY_FAILURE, B.BAD_RESPONSE) and codes[txnum] == B.VALID:
                return report.fail(number, f"transaction {txnum} ({parts.tx_id[:16]}...): {why}")
            if code != codes[txnum]:
                return report.fail(number, f"transaction {txnum} ({parts.tx_id[:16]}...) is stored as "
                                           f"{codes[txnum]} but re-validates as {code} {why}".rstrip())
            report.codes[code] = report.codes.get(code, 0) + 1
            seen.add(parts.tx_id)
            if parts.tx_id not in txs:
                txs[parts.tx_id] = (number, txnum, code)
            if code == B.VALID:
                report.valid += 1
                overlay.apply(parts.rwset, (number, txnum))
                applied.append((parts, txnum))
        for parts, txnum in applied:
            state.apply(parts.rwset, (number, txnum), parts.tx_id, parts.timestamp)
            s, ns = parts.timestamp
            for (cc, key), value in parts.rwset.writes.items():
                history.append((cc, key, number, txnum, parts.tx_id, s, ns, value))
    if config is None:
        return report.fail(0, "no genesis block")
    # -- stored tables must equal the replay ---------------------------------------
    stored = store.all_state()
    for key in sorted(set(stored) | set(state.values)):
        want, got = state.values.get(key), stored.get(key)
        if want != got:
            blk = (want or got)[1][0]  # type: ignore[index]
            return report.fail(blk, f"world state of {key[0]}:{key[1]} differs from the replay of the blocks "
                                    f"(last written in block {blk})")
    stored_hist = store.all_history()
    history.sort(key=lambda r: (r[0], r[1], r[2], r[3]))
    if stored_hist != history:
        for a, b in zip(stored_hist + [None] * len(history), history + [None] * len(stored_hist)):
            if a != b:
                row = a or b
                return report.fail(row[2], f"key history of {row[0]}:{row[1]} differs from the replay")
    stored_txs = store.all_txs()
    if stored_txs != txs:
        for tx in sorted(set(stored_txs) | set(txs)):
            if stored_txs.get(tx) != txs.get(tx):
                row = txs.get(tx) or stored_txs.get(tx)
                return report.fail(row[0], f"tx index entry of {tx[:16]}... differs from the blocks")
    return report
