"""Shared steps of the fault tests: a load around a fault, then the checks that nothing acknowledged
was lost and that every surviving peer holds the same chain and state."""

from __future__ import annotations

import time
from typing import Any, Callable

from uwbledger.ledger.fabric import digest
from uwbledger.ledger.fabric.gateway import Timeouts
from uwbledger.bench.fabric_load import LoadGenerator, LoadReport

#: short deadlines: under a fault a call fails (typed) within seconds instead of hanging a tick
FAULT_TIMEOUTS = Timeouts(evaluate_s=5, endorse_s=5, submit_s=5, commit_status_s=15)


def run_fault(session: Any, scenario: Any, fault: Callable[[LoadGenerator], dict[str, float]], *,
              warm_s: float = 6.0, after_s: float = 8.0, log_path: Any = None) -> tuple[LoadReport, dict[str, Any], int]:
    """Load for ``warm_s``, run ``fault(generator)`` (it marks its moments and returns figures),
    load ``after_s`` more, stop. Returns the report, the fault's figures and the first block height."""
    first_block = digest.chain_info(session, session.organisations[0])[0]
    gen = LoadGenerator(session, scenario, first_tick=_next_tick(session), log_path=log_path).start()
    try:
        time.sleep(warm_s)
        figures = fault(gen)
        time.sleep(after_s)
    finally:
        report = gen.stop()
    return report, figures, first_block


def _next_tick(session: Any) -> int:
    """One past the latest tick with an assignment on the ledger (0 on a fresh one)."""
    import json

    from uwbledger.ledger.api import CHANNEL, ROLE_ALLOCATION, GatewayError

    roles = session.gateway(f"{session.organisations[0]}/client").get_network(CHANNEL).get_contract(ROLE_ALLOCATION)
    try:
        return int(json.loads(roles.evaluate_transaction("GetAssignment"))["tick"]) + 1
    except GatewayError:
        return 0


def assert_nothing_lost(session: Any, report: LoadReport, first_block: int, orgs: list[str]) -> list[digest.PeerDigest]:
    """Every acknowledged transaction is VALID on every peer of ``orgs``; all of them end at one
    height with one last-block hash and one state digest. Returns the digests."""
    assert report.acks, f"nothing was acknowledged: {report.summary()}"
    peers = digest.settle(session, orgs)
    heights = {p.org: (p.height, p.block_hash[:16]) for p in peers}
    assert len(set(heights.values())) == 1, f"peers differ in height or last block: {heights}"
    states = {p.org: p.state for p in peers}
    assert all(s == peers[0].state for s in states.values()), f"peers' states differ: {states}"
    for org in orgs:
        codes = digest.validation_codes(session, org, first_block, peers[0].height)
        lost = digest.lost_transactions(codes, report.acked_ids)
        assert not lost, f"{len(lost)} acknowledged transaction(s) not VALID on {org}'s peer: {dict(list(lost.items())[:5])}"
    return peers
