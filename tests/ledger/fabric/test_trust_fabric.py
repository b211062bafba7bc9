"""A lying robot on the real Fabric network: the trust chaincode flags it, role allocation keeps it passive.

Uses the session network (tests/ledger/fabric/conftest.py) after the other
Fabric tests: continues the ledger's timeline with whatever nodes are
registered, switches trust on in the role configuration for its ticks and off
again at the end.
"""

from __future__ import annotations

import json
import math

import pytest

from uwbledger.ledger.api import PATH_TRACKING, ROLE_ALLOCATION, TRUST, EvaluateError
from uwbledger.ledger.client import LedgerClient, config_body, team_decision
from uwbledger.ledger.contracts import canonical_json
from uwbledger.ledger.contracts.trust import DEFAULTS
from uwbledger.ledger.fabric.backend import open_fabric_ledger
from uwbledger.ledger.fabric.gateway import Timeouts
from uwbledger.scenario import parse_scenario

pytestmark = pytest.mark.fabric
FAST = Timeouts(evaluate_s=5, endorse_s=10, submit_s=10, commit_status_s=20)
BIAS_M = DEFAULTS["bias_mm"] / 1000


def test_offset_liar_is_suspect_and_never_active_on_fabric(fabric_network):
    session = open_fabric_ledger(fabric_network.dir, None, create=False, timeouts=FAST)
    try:
        admin = session.gateway("Org1/admin").get_network()
        path, roles = admin.get_contract(PATH_TRACKING), admin.get_contract(ROLE_ALLOCATION)
        owners = {int(k): v for k, v in json.loads(path.evaluate_transaction("GetNodes"))["nodes"].items()}
        if not owners:  # run alone: register a team
            owners = {1: "Org1MSP", 2: "Org1MSP", 3: "Org2MSP", 4: "Org3MSP", 5: "Org4MSP", 6: "Org5MSP"}
            path.submit_transaction("SetNodes", canonical_json({"nodes": {str(k): v for k, v in owners.items()}}))
        ids = sorted(owners)
        # a fixed layout on a 2 m grid (x: 0, 2, 4, ...; rows of four), frame nodes first
        layout = {n: (2.0 * (i % 4), 2.0 * (i // 4) + (0.0 if i < 2 else 1.5)) for i, n in enumerate(ids)}
        sc = parse_scenario({
            "name": "fabric-trust", "roles": {"k": 4, "always_active": ids[:2]},
            "orgs": [{"name": f"Org{i}"} for i in range(1, 7)],
            "nodes": [{"id": n, "owner": owners[n][:-3], "start": [*layout[n], 0.0]} for n in ids]})
        liar = next(n for n in ids[2:] if owners[n] not in (owners[ids[0]],))
        try:
            tick = json.loads(roles.evaluate_transaction("GetAssignment"))["tick"] + 1
        except EvaluateError:
            tick = 0
        voters = sorted({m[:-3] for m in owners.values()})
        want = config_body(k=4, always_active=ids[:2], cost="tiers-triangles", trust=True)
        try:
            before = json.loads(roles.evaluate_transaction("GetConfig"))
        except EvaluateError:  # run alone on a fresh network: the deployment's first configuration
            before = config_body(k=4, always_active=ids[:2], cost="tiers-triangles")
            roles.submit_transaction("SetConfig", canonical_json(want))
        else:
            team_decision(session, voters, ROLE_ALLOCATION, "SetConfig", want)
        # the check's parameters as a run sets them: per-node offsets (half the bias each) and the frame
        team_decision(session, voters, TRUST, "SetConfig", {
            "offsets_mm": {str(n): DEFAULTS["bias_mm"] // 2 for n in ids}, "frame_nodes": ids[:2]})
        cfg = json.loads(admin.get_contract(TRUST).evaluate_transaction("GetConfig"))
        assert cfg["frame_nodes"] == ids[:2] and len(cfg["offsets_mm"]) == len(ids)
        client = LedgerClient(session, sc)
        became = None
        try:
            for step in range(12):
                t_s = 10_000.0 + 0.2 * (tick + step)  # after anything earlier tests recorded
                pos = {n: (layout[n][0], layout[n][1] + (1.0 if n == liar else 0.0), 0.0, 0.9) for n in ids}
                # every node ranges with every other (evidence beyond the active set is allowed)
                ranges = [(a, b, math.dist(layout[a], layout[b]) + BIAS_M) for a in ids for b in ids if a != b]
                # the nodes beyond the first four listen to the exchanges among those four (true TDoA)
                heard = [(x, a, b, math.dist(layout[x], layout[b]) - math.dist(layout[x], layout[a]))
                         for x in ids[4:] for a in ids[:4] for b in ids[:4] if a != b]
                statuses = client.record_tick(tick + step, t_s, {"uwb": pos}, ranges=ranges, tdoa=heard)
                assert all(s.successful for s in statuses)
                a = client.allocate_roles(tick + step)
                if became is not None:
                    assert liar not in a.active, (step, a)
                sus = json.loads(admin.get_contract(TRUST).evaluate_transaction("GetSuspects"))["suspects"]
                if became is None and str(liar) in sus:
                    became = step
                    assert liar not in a.active
                assert set(sus) <= {str(liar)}, sus
            # a 1 m lie is more than strong_factor x the tolerance: suspect on its first flag or soon after
            assert became is not None and became <= DEFAULTS["min_ticks"] + DEFAULTS["flags_to_suspect"], became
            flags = json.loads(admin.get_contract(TRUST).evaluate_transaction(
                "GetFlags", str(liar), str(tick), str(tick + 11)))["flags"]
            assert flags and len(flags[0]["contra"]) >= 2
            # the listeners' TDoA was stored with its owner's ranges and confirmed the lie on every endorser
            stored = json.loads(admin.get_contract(TRUST).evaluate_transaction("GetRanges", str(tick)))
            assert any(r.get("tdoa") for r in stored["records"]), stored
            assert any("listener" in p and p["org"] != owners[liar] for p in flags[-1]["pairs"]), flags[-1]
        finally:
            team_decision(session, voters, ROLE_ALLOCATION, "SetConfig",  # as it was: trust off again
                          {k: v for k, v in before.items() if k != "n"})
    finally:
        session.close()
