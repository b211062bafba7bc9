"""SQLite store: both history layouts (rowid table now, WITHOUT ROWID in older ledgers) answer the same."""

from __future__ import annotations

import sqlite3

import pytest

from uwbledger.ledger.embedded import blocks as B
from uwbledger.ledger.embedded.store import _SCHEMA, Store

_OLD_HISTORY = """CREATE TABLE history (ns TEXT NOT NULL, key TEXT NOT NULL, block INTEGER NOT NULL,
    txnum INTEGER NOT NULL, tx_id TEXT NOT NULL, ts_s INTEGER NOT NULL, ts_ns INTEGER NOT NULL,
    value BLOB NOT NULL, PRIMARY KEY (ns, key, block, txnum)) WITHOUT ROWID;"""


def _fill(store: Store) -> None:
    for number in range(1, 4):
        data = B.pack_data([b"{}"])
        writes = [("cc", "a", f"a{number}".encode(), number, 0, f"tx{number}", number, 7),
                  ("cc", f"p/{number}", b"p", number, 0, f"tx{number}", number, 7)]
        store.append_block(number, B.make_header(number, B.ZERO_HASH, data), data, B.make_metadata([B.VALID]),
                           writes, [(f"tx{number}", 0, B.VALID)], durable=number == 3)


@pytest.mark.parametrize("layout", ["current", "before 2026-12-13"])
def test_history_layouts_answer_alike(tmp_path, layout):
    db = tmp_path / "s.sqlite"
    if layout != "current":
        con = sqlite3.connect(db)
        con.executescript(_OLD_HISTORY)
        con.close()
    store = Store(db, create=True)
    try:
        _fill(store)
        assert [(h.tx_id, h.value) for h in store.history("cc", "a")] == [("tx1", b"a1"), ("tx2", b"a2"),
                                                                           ("tx3", b"a3")]
        assert store.history("cc", "p/2")[0].timestamp == (2, 7) and store.history("cc", "zz") == []
        assert [r[:4] for r in store.all_history()][:3] == [("cc", "a", 1, 0), ("cc", "a", 2, 0), ("cc", "a", 3, 0)]
        with pytest.raises(sqlite3.IntegrityError):  # a (key, block, txnum) is written once, either layout
            store.append_block(4, b"h", b"", b"m", [("cc", "a", b"x", 3, 0, "tx9", 1, 1)], [])
        assert store.height() == 4 and store.tx_code("tx9") is None  # the failed block left nothing
        sql = store.db.execute("SELECT sql FROM sqlite_master WHERE name='history'").fetchone()[0]
        assert ("WITHOUT ROWID" in sql) == (layout != "current")
    finally:
        store.close()
    assert "UNIQUE (ns, key, block, txnum)" in _SCHEMA
