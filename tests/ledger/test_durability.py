"""An acknowledged commit survives SIGKILL: a writer subprocess is killed mid-stream, then we reopen and verify."""

from __future__ import annotations

import textwrap
from pathlib import Path

from uwbledger.ledger.embedded import EmbeddedLedger, create_ledger
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import load_scenario

from ._harness import acks_until_sigkill

WRITER = textwrap.dedent("""
    import sys
    from uwbledger.ledger.embedded import EmbeddedLedger
    from uwbledger.ledger.client import encode_positions
    led = EmbeddedLedger(sys.argv[1])
    c2 = led.gateway("Org2/client").get_network().get_contract("pathtracking")
    c3 = led.gateway("Org3/client").get_network().get_contract("pathtracking")
    tick = 0
    while True:
        # two transactions in flight per block, some blocks committed without fsync first
        a = c2.submit_async("RecordPositions", encode_positions(tick, tick * 0.2, "uwb", {4: (1.0, 2.0, 0.0, 0.5)}))
        b = c3.submit_async("RecordPositions", encode_positions(tick, tick * 0.2, "uwb", {5: (3.0, 1.0, 0.0, 0.5)}))
        durable = tick % 3 != 1
        sa, sb = a.get_status(durable=durable), b.get_status(durable=durable)
        assert sa.successful and sb.successful
        if durable:  # acknowledged: durably committed
            print(sa.transaction_id, sb.transaction_id, flush=True)
        tick += 1
""")


def test_acknowledged_commits_survive_sigkill(tmp_path: Path):
    path = tmp_path / "l"
    create_ledger(path, load_scenario("paper"))
    acked = acks_until_sigkill(path, WRITER)

    with EmbeddedLedger(path) as led:
        for tx in acked:
            st = led.status(tx)
            assert st.successful, tx
        height = led.height
    rep = verify_ledger(path)
    assert rep.ok, rep.summary()
    assert rep.blocks == height and rep.valid >= len(acked) + 2
