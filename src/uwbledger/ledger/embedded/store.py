"""SQLite storage of the embedded ledger: blocks, world state, key history, tx index.

Why SQLite: it ships with Python, gives atomic multi-table transactions, and
in WAL mode with ``synchronous=FULL`` every committed transaction is fsynced to
the write-ahead log before ``COMMIT`` returns, so a block acknowledged to a
client survives a SIGKILL or power loss. One block = one SQLite transaction
(block row + state updates + history rows + tx index), so a crash leaves
either the whole block or none of it.

Tables::

    blocks(number PK, header, data, metadata)      header/data/metadata are canonical bytes
    state(ns, key, value, block, txnum)            PK (ns, key): current value and version
    history(ns, key, block, txnum, tx_id, ts_s, ts_ns, value)   every committed write,
                                                   UNIQUE (ns, key, block, txnum)
    txs(tx_id PK, block, txnum, code)              validation code of every ordered tx

Per-block cost (measured, tick of the paper scenario: 16 writes, 6 txs, a
23 KB block): SQLite's CPU goes into the B-tree pages each commit dirties and
appends to the WAL (about 80 4-KiB frames for a records block), not into the
block blob (a 100-byte blob instead: about 6 frames fewer, same CPU). The
history rows (a ~250-byte value each, appended at 16 different keys per tick)
are kept in a rowid table -- appended at its end -- with a unique index on
(ns, key, block, txnum) for the per-key look-ups: about 20 % fewer WAL frames
and ~0.1 ms less CPU per records block than the same rows in a WITHOUT ROWID
table keyed that way (SQLite recommends rowid tables for rows this large).
Ledgers created with the earlier layout keep it; every query works on both.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Iterable, Iterator

from uwbledger.errors import UwbledgerError
from uwbledger.ledger.api import HistoryEntry

Version = tuple[int, int]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS blocks (number INTEGER PRIMARY KEY, header BLOB NOT NULL,
                                   data BLOB NOT NULL, metadata BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS state (ns TEXT NOT NULL, key TEXT NOT NULL, value BLOB NOT NULL,
                                  block INTEGER NOT NULL, txnum INTEGER NOT NULL,
                                  PRIMARY KEY (ns, key)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS history (ns TEXT NOT NULL, key TEXT NOT NULL, block INTEGER NOT NULL,
                                    txnum INTEGER NOT NULL, tx_id TEXT NOT NULL, ts_s INTEGER NOT NULL,
                                    ts_ns INTEGER NOT NULL, value BLOB NOT NULL,
                                    UNIQUE (ns, key, block, txnum));
CREATE TABLE IF NOT EXISTS txs (tx_id TEXT PRIMARY KEY, block INTEGER NOT NULL, txnum INTEGER NOT NULL,
                                code TEXT NOT NULL) WITHOUT ROWID;
"""

DB_NAME = "ledger.sqlite"
#: WAL checkpoints are run by the commit that makes blocks durable, every this many durable
#: commits (``sync()`` or ``append_block(durable=True)``), so that they happen where the fsync
#: happens -- on the 5 Hz loop's background fsync thread (EmbeddedLedger.sync_in_background),
#: not in the middle of a tick's commit. SQLite's automatic checkpoint stays as a backstop at a
#: much larger WAL (pages of 4 KiB).
CHECKPOINT_EVERY = 20
AUTOCHECKPOINT_PAGES = 10_000
_CACHE_LIMIT = 200_000
_MISSING = object()


_TABLES = frozenset({"blocks", "state", "history", "txs"})


class StoreError(UwbledgerError, RuntimeError):
    """A write to the ledger's database failed; the message names the reason (e.g. a full disk)."""


class NotALedgerError(UwbledgerError):
    """The file is not an embedded uwbledger ledger (not SQLite, or without its tables)."""


def sqlite_reason(exc: BaseException) -> str:
    """One line for a SQLite error, naming a full disk or a read-only file in words."""
    text = str(exc)
    code = getattr(exc, "sqlite_errorcode", None)
    if code == sqlite3.SQLITE_FULL or "database or disk is full" in text:
        return "no space left on device (the disk is full)"
    if code == sqlite3.SQLITE_READONLY or "readonly database" in text:
        return "the ledger file is read-only"
    if "file is not a database" in text or code == sqlite3.SQLITE_NOTADB:
        return "not an SQLite database"
    return text


class Store:
    """One SQLite database; a read-through cache of point reads keeps simulation fast.

    ``readonly``: opened with SQLite's ``mode=ro`` (nothing in the file can change).
    ``create``: make the ledger's tables where missing (a new ledger); otherwise a
    database without the ledger's tables raises :class:`NotALedgerError` and is left as it was.
    """

    def __init__(self, path: Path, *, readonly: bool = False, create: bool = False) -> None:
        self.path = Path(path)
        try:
            if readonly:
                uri = self.path.resolve().as_uri() + "?mode=ro"
                self.db = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
            else:
                self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            try:
                self._check_tables(create)
                if not readonly:
                    self._set_up(create)
            except BaseException:
                self.db.close()
                raise
        except sqlite3.DatabaseError as exc:
            reason = sqlite_reason(exc)
            if reason == "not an SQLite database":
                raise NotALedgerError(f"{self.path}: not a uwbledger ledger (not an SQLite database)") from None
            raise NotALedgerError(f"{self.path}: cannot open the ledger: {reason}") from None
        self._sync = "FULL"
        self._durable_commits = 0
        self._cache: dict[tuple[str, str], object] = {}

    def _check_tables(self, create: bool) -> None:
        if create:  # the caller makes a new ledger here: missing tables are created
            return
        names = {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not _TABLES <= names:
            raise NotALedgerError(f"{self.path}: not a uwbledger ledger (an SQLite file without the ledger's "
                                  f"tables {sorted(_TABLES)}); nothing was changed")

    def _set_up(self, create: bool) -> None:
        mode = self.db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise RuntimeError(f"{self.path}: SQLite refused WAL mode (got {mode})")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute(f"PRAGMA wal_autocheckpoint={AUTOCHECKPOINT_PAGES}")
        if create:
            self.db.executescript(_SCHEMA)

    def close(self) -> None:
        self.db.close()

    # -- StateView ------------------------------------------------------
    def get(self, ns: str, key: str) -> tuple[bytes, Version] | None:
        hit = self._cache.get((ns, key), _MISSING)
        if hit is not _MISSING:
            return hit  # type: ignore[return-value]
        row = self.db.execute("SELECT value, block, txnum FROM state WHERE ns=? AND key=?", (ns, key)).fetchone()
        out = None if row is None else (bytes(row[0]), (row[1], row[2]))
        if len(self._cache) >= _CACHE_LIMIT:
            self._cache.clear()
        self._cache[(ns, key)] = out
        return out

    def range(self, ns: str, start: str, end: str) -> Iterator[tuple[str, bytes, Version]]:
        rows = self.db.execute(
            "SELECT key, value, block, txnum FROM state WHERE ns=? AND key>=? AND key<? ORDER BY key",
            (ns, start, end)).fetchall()
        return iter([(k, bytes(v), (b, t)) for k, v, b, t in rows])

    def history(self, ns: str, key: str) -> list[HistoryEntry]:
        rows = self.db.execute(
            "SELECT tx_id, ts_s, ts_ns, value FROM history WHERE ns=? AND key=? ORDER BY block, txnum",
            (ns, key)).fetchall()
        return [HistoryEntry(tx, (s, n), bytes(v)) for tx, s, n, v in rows]

    # -- blocks ----------------------------------------------------------
    def height(self) -> int:
        row = self.db.execute("SELECT MAX(number) FROM blocks").fetchone()
        return 0 if row[0] is None else int(row[0]) + 1

    def block(self, number: int) -> tuple[bytes, bytes, bytes] | None:
        row = self.db.execute("SELECT header, data, metadata FROM blocks WHERE number=?", (number,)).fetchone()
        return None if row is None else (bytes(row[0]), bytes(row[1]), bytes(row[2]))

    def blocks(self) -> Iterator[tuple[int, bytes, bytes, bytes]]:
        cur = self.db.execute("SELECT number, header, data, metadata FROM blocks ORDER BY number")
        for n, h, d, m in cur:
            yield int(n), bytes(h), bytes(d), bytes(m)

    def tx_code(self, tx_id: str) -> tuple[int, int, str] | None:
        row = self.db.execute("SELECT block, txnum, code FROM txs WHERE tx_id=?", (tx_id,)).fetchone()
        return None if row is None else (int(row[0]), int(row[1]), str(row[2]))

    def tx_ids(self) -> list[str]:
        """Every tx id in the tx index."""
        return [str(r[0]) for r in self.db.execute("SELECT tx_id FROM txs")]

    def _set_sync(self, durable: bool) -> None:
        mode = "FULL" if durable else "NORMAL"
        if mode != self._sync:
            self.db.execute(f"PRAGMA synchronous={mode}")
            self._sync = mode

    def sync(self) -> None:
        """Make every earlier commit durable: one fsynced (synchronous=FULL) WAL commit.

        In WAL mode the fsync of a commit covers all frames appended before it,
        including those of commits made with ``durable=False``. The commit is a
        no-op rewrite of the last block row (SQLite still appends its page to
        the WAL and fsyncs it), so no bookkeeping data is added to the ledger.
        """
        try:
            self._set_sync(True)
            self.db.execute("UPDATE blocks SET number = number WHERE number = (SELECT MAX(number) FROM blocks)")
        except sqlite3.OperationalError as exc:
            raise StoreError(sqlite_reason(exc)) from exc
        self._after_durable_commit()

    def _after_durable_commit(self) -> None:
        self._durable_commits += 1
        if self._durable_commits % CHECKPOINT_EVERY == 0:
            # copy the WAL's committed pages into the database file (SQLite fsyncs both); PASSIVE
            # never blocks, and only this connection writes (the ledger's lock file). The commit
            # before it is already durable: a checkpoint that cannot run now (SQLITE_BUSY from a
            # reader) loses nothing -- the pages stay in the WAL for the next one -- so it must not
            # turn a committed block into a reported failure.
            try:
                self.db.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            except sqlite3.OperationalError:
                pass

    def append_block(self, number: int, header: bytes, data: bytes, metadata: bytes,
                     writes: Iterable[tuple[str, str, bytes, int, int, str, int, int]],
                     txs: Iterable[tuple[str, int, str]], *, durable: bool = True) -> None:
        """Write one block and its effects atomically; fsynced before returning if ``durable``.

        ``writes`` rows are (ns, key, value, block, txnum, tx_id, ts_s, ts_ns) in
        commit order; ``txs`` rows are (tx_id, txnum, code). A non-durable
        commit (``synchronous=NORMAL``) is atomic and survives a crash of this
        process (the WAL frames are in the OS), but not a power loss until the
        next durable commit or :meth:`sync`.
        """
        writes = list(writes)
        db = self.db
        self._set_sync(durable)
        db.execute("BEGIN IMMEDIATE")
        try:
            db.execute("INSERT INTO blocks(number, header, data, metadata) VALUES (?,?,?,?)",
                       (number, header, data, metadata))
            if writes:
                db.executemany("INSERT OR REPLACE INTO state(ns, key, value, block, txnum) VALUES (?,?,?,?,?)",
                               [(w[0], w[1], w[2], w[3], w[4]) for w in writes])
                db.executemany("INSERT INTO history(ns, key, block, txnum, tx_id, ts_s, ts_ns, value) "
                               "VALUES (?,?,?,?,?,?,?,?)",
                               [(w[0], w[1], w[3], w[4], w[5], w[6], w[7], w[2]) for w in writes])
            db.executemany("INSERT INTO txs(tx_id, block, txnum, code) VALUES (?,?,?,?)",
                           [(tx, number, num, code) for tx, num, code in txs])
            db.execute("COMMIT")
        except BaseException as exc:
            if db.in_transaction:  # SQLite already rolled back after e.g. SQLITE_FULL at COMMIT
                try:
                    db.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
            self._cache.clear()
            if isinstance(exc, sqlite3.OperationalError):  # disk full, read-only, I/O error
                raise StoreError(sqlite_reason(exc)) from exc
            raise
        if durable:
            self._after_durable_commit()
        for w in writes:
            self._cache[(w[0], w[1])] = (w[2], (w[3], w[4]))

    # -- whole-table reads for verify -----------------------------------
    def all_state(self) -> dict[tuple[str, str], tuple[bytes, Version]]:
        return {(ns, k): (bytes(v), (b, t)) for ns, k, v, b, t in
                self.db.execute("SELECT ns, key, value, block, txnum FROM state")}

    def all_history(self) -> list[tuple]:
        return [(ns, k, b, t, tx, s, n, bytes(v)) for ns, k, b, t, tx, s, n, v in self.db.execute(
            "SELECT ns, key, block, txnum, tx_id, ts_s, ts_ns, value FROM history ORDER BY ns, key, block, txnum")]

    def all_txs(self) -> dict[str, tuple[int, int, str]]:
        return {tx: (int(b), int(t), str(c)) for tx, b, t, c in self.db.execute("SELECT tx_id, block, txnum, code FROM txs")}
