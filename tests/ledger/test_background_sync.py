"""EmbeddedLedger.sync_in_background: the fsync runs on a helper thread, every other call waits for it."""

from __future__ import annotations

import textwrap
import threading
import time
from pathlib import Path

import pytest

from uwbledger.ledger.api import CommitStatusError
from uwbledger.ledger.client import encode_positions
from uwbledger.ledger.embedded import EmbeddedLedger, create_ledger
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import load_scenario

from ._harness import acks_until_sigkill


@pytest.fixture()
def ledger(tmp_path: Path):
    create_ledger(tmp_path / "l", load_scenario("paper"))
    led = EmbeddedLedger(tmp_path / "l")
    yield led
    led.close()


def _record(led: EmbeddedLedger, tick: int):
    c = led.gateway("Org2/client").get_network().get_contract("pathtracking")
    sub = c.submit_async("RecordPositions", encode_positions(tick, tick * 0.2, "uwb", {4: (1.0, 2.0, 0.0, 0.5)}))
    st = sub.get_status(durable=False)
    assert st.successful
    return st


def test_background_sync_makes_committed_blocks_durable(ledger: EmbeddedLedger):
    st = _record(ledger, 1)
    assert ledger._durable_height <= st.block_number  # committed and visible, not yet fsynced
    ledger.sync_in_background()
    assert ledger._pending_sync is not None
    ledger.sync()  # entering the ledger waits for the helper thread; nothing left to do after it
    assert ledger._pending_sync is None and ledger._durable_height == ledger.height
    ledger.sync_in_background()  # nothing to make durable: no thread work queued
    assert ledger._pending_sync is None


def test_every_call_waits_for_the_background_fsync(ledger: EmbeddedLedger, monkeypatch):
    _record(ledger, 1)
    release = threading.Event()
    real_sync = ledger.store.sync
    in_sync = threading.Event()

    def slow_sync() -> None:
        in_sync.set()
        release.wait(10)
        real_sync()

    monkeypatch.setattr(ledger.store, "sync", slow_sync)
    ledger.sync_in_background()
    assert in_sync.wait(10)
    done = threading.Event()

    def caller() -> None:
        _record(ledger, 2)  # must not touch the database before the fsync has finished
        done.set()

    t = threading.Thread(target=caller)
    t.start()
    time.sleep(0.2)
    assert not done.is_set(), "a ledger call ran while the background fsync was still in progress"
    release.set()
    t.join(10)
    assert done.is_set()


def test_a_failed_background_fsync_is_raised_by_the_next_call(ledger: EmbeddedLedger, monkeypatch):
    _record(ledger, 1)
    height = ledger.height

    def broken() -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(ledger.store, "sync", broken)
    ledger.sync_in_background()
    with pytest.raises(CommitStatusError, match="background fsync.*disk gone"):
        ledger.sync()
    assert ledger._durable_height < height  # not acknowledged as durable
    monkeypatch.undo()
    ledger.sync()  # a later fsync succeeds and covers the blocks
    assert ledger._durable_height == ledger.height


WRITER = textwrap.dedent("""
    import sys
    from uwbledger.ledger.embedded import EmbeddedLedger
    from uwbledger.ledger.client import encode_positions
    led = EmbeddedLedger(sys.argv[1])
    c2 = led.gateway("Org2/client").get_network().get_contract("pathtracking")
    tick, last = 0, None
    while True:
        led.sync()  # waits for the previous background fsync: the previous tick is acknowledged now
        if last is not None:
            print(last, flush=True)
        a = c2.submit_async("RecordPositions", encode_positions(tick, tick * 0.2, "uwb", {4: (1.0, 2.0, 0.0, 0.5)}))
        assert a.get_status(durable=False).successful
        led.sync_in_background()
        last = a.transaction_id
        tick += 1
""")


def test_acknowledged_commits_survive_sigkill_with_background_fsync(tmp_path: Path):
    path = tmp_path / "l"
    create_ledger(path, load_scenario("paper"))
    acked = acks_until_sigkill(path, WRITER)
    with EmbeddedLedger(path) as led:
        for tx in acked:
            assert led.status(tx).successful, tx
    rep = verify_ledger(path)
    assert rep.ok, rep.summary()
