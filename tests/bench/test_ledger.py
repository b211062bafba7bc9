"""``uwbledger bench ledger`` rows: the embedded bench goes through LedgerClient.record_tick (batch path)."""

from __future__ import annotations

from uwbledger.bench.ledger import bench_embedded
from uwbledger.scenario import load_scenario


def test_embedded_bench_rows_count_the_crypto_of_the_batch_path():
    rows = {r["op"]: r for r in bench_embedded(ticks=3, hz=0.0, scenario=load_scenario("paper"))}
    assert set(rows) == {"record_tick", "record_tx", "allocate_roles", "tick_acknowledged",
                         "record_tx_alone", "throughput"}
    assert rows["record_tick"]["txs_per_tick"] == 6 and rows["record_tx"]["n"] == 18
    assert "submit_batch" in rows["record_tx"]["submitted"]
    assert rows["record_tick"]["cpu_p50_ms"] > 0 and rows["allocate_roles"]["cpu_p50_ms"] > 0
    thr = rows["throughput"]
    assert thr["n"] == 3 * 7
    # Counted, per tick: 6 client proposals + one batch signature by each of the 6 peers (each
    # endorses some of the 6 records), then the allocation: 1 client + 4 peers. Own proposals are
    # not verified again and commit does not re-verify what was endorsed here: 0 verifies.
    assert thr["signatures_per_tick"] == 17
    assert thr["verifies_per_tick"] == 0
