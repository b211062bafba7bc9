"""Fabric path of ``uwbledger bench ledger --backend fabric``.

Brings up a *fresh* six-organisation network (majority endorsement, the
Python chaincode servers) in a temporary directory -- or uses an already
running fresh one given by ``network_dir`` -- runs the same tick loop as the
embedded backend (:func:`uwbledger.bench.ledger.bench_session`: one record
transaction per owning organisation, then role allocation, paced at 5 Hz),
and returns the same latency rows, tagged with the network's orderer batch
settings. The embedded rows measured in the same run come from
``uwbledger.bench.ledger``; ``--backend both`` prints them side by side.

The session is ``pipelined`` (the default): a tick's record transactions are
endorsed concurrently. ``record_tick_sequential`` / ``allocate_roles_sequential``
/ ``tick_acknowledged_sequential`` rerun the loop (50 ticks) with
``pipelined=False`` on the same network as the baseline;
``record_tick_batch`` (50 ticks) uses ``session.submit_batch`` (all endorsed,
then all submitted together: one block per tick, ``blocks_per_tick_mean``).

Extra Fabric rows: ``endorse`` / ``submit`` / ``commit_status`` -- the three
gateway calls of a lone record transaction, so the submit->commit time can
be read as endorsement (4 of 6 peers execute the chaincode) + ordering
(orderer batch timeout) + validation/commit on the gateway peer.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

#: Port block for the bench's own network (the test fixture uses 27000, a developer network 17000).
BENCH_PORT_BASE = int(os.environ.get("UWBLEDGER_BENCH_FABRIC_PORT_BASE", "24000"))


def _phase_rows(session: Any, scenario: Any, first_tick: int, n: int, hz: float) -> list[dict[str, Any]]:
    from uwbledger.ledger.api import CHANNEL, PATH_TRACKING
    from uwbledger.bench.ledger_session import latency_row, paced, tick_positions
    from uwbledger.ledger.client import encode_positions

    owner = {nd.id: nd.owner for nd in scenario.nodes}
    org = sorted(set(owner.values()))[0]
    contract = session.gateway(f"{org}/client").get_network(CHANNEL).get_contract(PATH_TRACKING)
    endorse, submit, commit, retries = [], [], [], 0
    for j in paced(n, hz):
        tick = first_tick + j
        mine = {k: v for k, v in tick_positions(scenario, tick).items() if owner[k] == org}
        body = encode_positions(tick, tick / (hz or 5.0), "uwb", mine)
        t0 = time.perf_counter()
        tx = contract.new_proposal("RecordPositions", body).endorse_with_retry()
        t1 = time.perf_counter()
        c = tx.submit()
        t2 = time.perf_counter()
        c.require_valid()
        t3 = time.perf_counter()
        endorse.append(t1 - t0)
        submit.append(t2 - t1)
        commit.append(t3 - t2)
        retries += tx.retries
    return [
        latency_row("fabric", "endorse", endorse, note="Gateway.Endorse: 4 of 6 peers run the chaincode"),
        latency_row("fabric", "submit", submit, note="Gateway.Submit: to the orderer"),
        latency_row("fabric", "commit_status", commit, note="Gateway.CommitStatus: ordered, validated, committed"),
        {"backend": "fabric", "op": "re_endorsements", "n": n, "count": retries},
    ]


def _batch_rows(session: Any, scenario: Any, first_tick: int, n: int, hz: float) -> list[dict[str, Any]]:
    """A tick's record transactions through :meth:`FabricLedgerSession.submit_batch` (endorsed
    concurrently, submitted together: one block), then role allocation, like ``bench_session``."""
    from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION
    from uwbledger.bench.ledger_session import latency_row, paced, tick_positions
    from uwbledger.ledger.client import encode_positions

    owner = {nd.id: nd.owner for nd in scenario.nodes}
    orgs = sorted(set(owner.values()))
    path = {o: session.gateway(f"{o}/client").get_network(CHANNEL).get_contract(PATH_TRACKING) for o in orgs}
    roles = session.gateway(f"{scenario.orgs[0].name}/client").get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
    tick_s, alloc_s, blocks = [], [], []
    for j in paced(n, hz):
        tick = first_tick + j
        pos = tick_positions(scenario, tick)
        calls = [(path[o], "RecordPositions",
                  [encode_positions(tick, tick / (hz or 5.0), "uwb", {k: v for k, v in pos.items() if owner[k] == o})])
                 for o in orgs]
        t0 = time.perf_counter()
        statuses = [sub.require_valid() for sub in session.submit_batch(calls)]
        t1 = time.perf_counter()
        roles.submit_transaction("AllocateRoles", str(tick))
        t2 = time.perf_counter()
        tick_s.append(t1 - t0)
        alloc_s.append(t2 - t1)
        blocks.append(len({st.block_number for st in statuses}))
    return [
        latency_row("fabric", "record_tick_batch", tick_s, txs_per_tick=len(orgs),
             blocks_per_tick_mean=round(sum(blocks) / len(blocks), 2),
             note="session.submit_batch: endorsed concurrently, submitted together"),
        latency_row("fabric", "allocate_roles_after_batch", alloc_s),
    ]


def _sequential_rows(network_dir: Any, scenario: Any, first_tick: int, n: int, hz: float) -> list[dict[str, Any]]:
    """``record_tick`` / ``allocate_roles`` again with ``pipelined=False`` (each ``submit_async``
    returns after Gateway.Submit, so a tick's 6 record transactions are endorsed one after
    another): the baseline of the session's concurrent endorsement, same network, same run."""
    from uwbledger.bench.ledger_session import bench_session
    from uwbledger.ledger.fabric.backend import open_fabric_ledger

    session = open_fabric_ledger(network_dir, scenario, require_fresh=False, pipelined=False)
    try:
        rows = bench_session(session, scenario, "fabric", ticks=n, hz=hz, first_tick=first_tick)
    finally:
        session.close()
    out = []
    for r in rows:
        if r["op"] in ("record_tick", "allocate_roles", "tick_acknowledged"):
            out.append({**r, "op": r["op"] + "_sequential",
                        "note": "pipelined=False: the tick's record transactions endorsed one after another"})
    return out


def bench_fabric(*, ticks: int = 150, hz: float = 5.0, scenario: Any = None, network_dir: str | os.PathLike[str] | None = None,
                 port_base: int = BENCH_PORT_BASE, **_: Any) -> list[dict[str, Any]]:
    """Latency rows of the Fabric backend for ``scenario`` (default: paper, 6 organisations)."""
    from uwbledger.bench.ledger_session import bench_session
    from uwbledger.ledger.fabric import network as fabnet
    from uwbledger.ledger.fabric.backend import open_fabric_ledger
    from uwbledger.scenario import load_scenario

    scenario = scenario or load_scenario()
    tmp = None
    if network_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="uwbledger-bench-fabric-")
        network_dir = Path(tmp.name) / "net"
        try:
            fabnet.up(network_dir, port_base=port_base)
        except fabnet.FabricNetworkError as exc:
            fabnet.down(network_dir, wipe=False)
            tmp.cleanup()
            raise RuntimeError(f"cannot bring up a Fabric network for the benchmark: {exc}") from exc
    try:
        session = open_fabric_ledger(network_dir, scenario, require_fresh=True)
        try:
            info = session.info
            rows = bench_session(session, scenario, "fabric", ticks=ticks, hz=hz)
            rows += _phase_rows(session, scenario, first_tick=ticks + min(ticks, 100), n=min(ticks, 100), hz=hz)
            rows += _batch_rows(session, scenario, first_tick=ticks + 2 * min(ticks, 100), n=min(ticks, 50), hz=hz)
            rows += _sequential_rows(network_dir, scenario, first_tick=ticks + 2 * min(ticks, 100) + min(ticks, 50),
                                     n=min(ticks, 50), hz=hz)
            retries = session.endorse_retries
            rows.append({"backend": "fabric", "op": "re_endorsements_total", "count": retries,
                         "note": "re-endorsements after a payload mismatch between peers at different heights"})
            for r in rows:
                r.update({"orgs": len(info.orgs), "policy": info.endorsement_policy,
                          "batch_timeout": info.batch_timeout, "max_message_count": info.max_message_count,
                          "fabric_version": info.fabric_version, "chaincode": "python shim (ccaas)"})
        finally:
            session.close()
    finally:
        if tmp is not None:
            fabnet.down(network_dir, wipe=True)
            tmp.cleanup()
    return rows
