"""Shared steps of the fault tests: a load around a fault, then the checks that nothing acknowledged
was lost and that every surviving peer holds the same chain and state."""

from __future__ import annotations

import re
import time
from collections import Counter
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
        gen.mark("fault")
        figures = fault(gen)
        time.sleep(after_s)
    finally:
        report = gen.stop()
    # ticks per second before the fault: offered, sent, acknowledged (allocation and every record)
    print(f"load before the fault: {report.rate_before('fault')}")
    kinds = Counter((f.kind, f.error, re.sub(r"[0-9a-f]{64}", "<tx>", f.message)[:200]) for f in report.failures)
    for (kind, error, message), n in kinds.most_common(6):
        print(f"  {n} x {kind} {error}: {message}")
    return report, figures, first_block


def _next_tick(session: Any, hz: float = 5.0) -> int:
    """The first tick a new load may send: after the latest assignment on the ledger and after the
    latest position recorded (a tick's time is ``tick / hz``; records must move forward in time)."""
    import json
    import math

    from uwbledger.ledger.api import CHANNEL, PATH_TRACKING, ROLE_ALLOCATION, GatewayError

    net = session.gateway(f"{session.organisations[0]}/client").get_network(CHANNEL)
    try:
        tick = int(json.loads(net.get_contract(ROLE_ALLOCATION).evaluate_transaction("GetAssignment"))["tick"]) + 1
    except GatewayError:
        tick = 0  # no assignment yet
    try:
        latest = json.loads(net.get_contract(PATH_TRACKING).evaluate_transaction("GetLatestAll", "uwb"))["positions"]
    except GatewayError:
        latest = []  # nothing recorded yet
    t_ms = max((p["record"]["t_ms"] for p in latest if p["record"]), default=-1)
    return max(tick, math.floor(t_ms * hz / 1000.0) + 1)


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


def endorse_named(proposal: Any, timeout_s: float = 60.0) -> Any:
    """``proposal.endorse_with_retry()`` for a proposal naming its endorsing organisations, again
    while the gateway's discovery does not know a peer of one of them yet (a peer that just
    joined, or a gateway that just started, learns the others through gossip within seconds)."""
    from uwbledger.ledger.api import EndorseError

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return proposal.endorse_with_retry()
        except EndorseError as exc:
            if "failed to find any endorsing peers" not in str(exc) or time.monotonic() > deadline:
                raise
        time.sleep(0.5)
