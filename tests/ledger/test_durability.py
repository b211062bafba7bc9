"""An acknowledged commit survives SIGKILL: a writer subprocess is killed mid-stream, then we reopen and verify."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from uwbledger.ledger.embedded import EmbeddedLedger, create_ledger
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import load_scenario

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
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2] / "src"),
                                                      os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, text=True)
    acked: list[str] = []
    deadline = time.monotonic() + 120
    try:
        while len(acked) < 40 and time.monotonic() < deadline:
            line = proc.stdout.readline()  # type: ignore[union-attr]
            if not line:
                break
            acked.extend(line.split())
    finally:
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err
    assert len(acked) >= 40, f"writer acknowledged only {len(acked)} transactions: {err[-2000:]}"

    with EmbeddedLedger(path) as led:
        for tx in acked:
            st = led.status(tx)
            assert st.successful, tx
        height = led.height
    rep = verify_ledger(path)
    assert rep.ok, rep.summary()
    assert rep.blocks == height and rep.valid >= len(acked) + 2
