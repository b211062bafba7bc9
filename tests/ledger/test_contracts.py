"""The two contracts on an in-memory stub: functions, access control, bad input, determinism."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uwbledger.ledger.api import ContractError
from uwbledger.ledger.contracts import canonical_json

from tests.ledger._harness import Harness, make_identities

ORGS = ("Org1", "Org2", "Org3")
OWNERS = {1: "Org1MSP", 2: "Org1MSP", 3: "Org1MSP", 4: "Org2MSP", 5: "Org3MSP"}
XY = {1: (0, 0), 2: (3400, 0), 3: (1700, 1500), 4: (0, 3000), 5: (3400, 3000)}


@pytest.fixture(scope="module")
def ids():
    return make_identities(ORGS)


def record_payload(tick, t_ms, nodes, source="uwb", dx=0):
    return json.dumps({"tick": tick, "t_ms": t_ms, "source": source, "positions": [
        {"node": n, "x_mm": XY[n][0] + dx, "y_mm": XY[n][1], "z_mm": 0, "quality_ppm": 900000} for n in nodes]})


def setup_ledger(ids, with_positions=True) -> Harness:
    h = Harness(ids)
    h.call("Org1/admin", "pathtracking", "SetNodes",
           json.dumps({"nodes": {str(k): v for k, v in OWNERS.items()}}))
    h.call("Org1/admin", "roleallocation", "SetConfig",
           json.dumps({"k": 3, "always_active": [1, 2], "cost": "tiers-triangles", "solver": "exhaustive"}))
    if with_positions:
        record_tick(h, 0, 1000)
    return h


def record_tick(h, tick, t_ms, dx=0):
    h.call("Org1/client", "pathtracking", "RecordPositions", record_payload(tick, t_ms, [1, 2, 3], dx=dx))
    h.call("Org2/client", "pathtracking", "RecordPositions", record_payload(tick, t_ms, [4], dx=dx))
    h.call("Org3/client", "pathtracking", "RecordPositions", record_payload(tick, t_ms, [5], dx=dx))


def test_record_latest_and_path(ids):
    h = setup_ledger(ids)
    record_tick(h, 1, 1200, dx=10)
    record_tick(h, 2, 1400, dx=20)
    latest = json.loads(h.call("Org2/client", "pathtracking", "GetLatest", "3", "uwb"))
    assert (latest["x_mm"], latest["t_ms"], latest["tick"], latest["msp"]) == (1720, 1400, 2, "Org1MSP")
    path = json.loads(h.call("Org2/client", "pathtracking", "GetPath", "4", "uwb", "1100", "1400"))
    assert [r["t_ms"] for r in path["records"]] == [1200, 1400]
    assert [r["x_mm"] for r in path["records"]] == [10, 20]
    hist = json.loads(h.call("Org1/client", "pathtracking", "GetLatestHistory", "5", "uwb"))
    assert [e["value"]["t_ms"] for e in hist["history"]] == [1000, 1200, 1400]
    with pytest.raises(ContractError, match="no reference position recorded for node 3"):
        h.call("Org1/client", "pathtracking", "GetLatest", "3", "reference")


def test_allocate_and_read_assignments(ids):
    h = setup_ledger(ids)
    a0 = json.loads(h.call("Org2/client", "roleallocation", "AllocateRoles", "0"))
    assert a0["tick"] == 0 and len(a0["active"]) == 3 and {1, 2} <= set(a0["active"])
    assert sorted(a0["active"] + a0["passive"]) == [1, 2, 3, 4, 5]
    assert len(a0["inputs_hash"]) == 64 and math.isfinite(a0["cost"])
    # The centre node 3 is the natural listener: it must be passive.
    assert 3 in a0["passive"]
    record_tick(h, 1, 1200, dx=5)
    a1 = json.loads(h.call("Org3/admin", "roleallocation", "AllocateRoles", "1"))
    assert a1["inputs_hash"] != a0["inputs_hash"]
    assert json.loads(h.call("Org1/client", "roleallocation", "GetAssignment")) == a1
    assert json.loads(h.call("Org1/client", "roleallocation", "GetAssignment", "0")) == a0
    hist = json.loads(h.call("Org1/client", "roleallocation", "GetAssignmentHistory"))
    assert [a["tick"] for a in hist["assignments"]] == [0, 1]
    rng = json.loads(h.call("Org1/client", "roleallocation", "GetAssignments", "0", "5"))
    assert [a["tick"] for a in rng["assignments"]] == [0, 1]
    with pytest.raises(ContractError, match="tick 1 is not after the latest assignment"):
        h.call("Org1/client", "roleallocation", "AllocateRoles", "1")
    with pytest.raises(ContractError, match="no assignment for tick 7"):
        h.call("Org1/client", "roleallocation", "GetAssignment", "7")


def test_allocate_needs_every_position_and_config(ids):
    h = setup_ledger(ids, with_positions=False)
    h.call("Org1/client", "pathtracking", "RecordPositions", record_payload(0, 1000, [1, 2, 3]))
    with pytest.raises(ContractError, match=r"no uwb position recorded yet for node\(s\) \[4, 5\]"):
        h.call("Org1/client", "roleallocation", "AllocateRoles", "0")
    h2 = Harness(ids)
    with pytest.raises(ContractError, match="no configuration has been set"):
        h2.call("Org1/client", "roleallocation", "AllocateRoles", "0")
    with pytest.raises(ContractError, match="no nodes are registered"):
        h2.call("Org1/admin", "roleallocation", "SetConfig", json.dumps({"k": 2, "always_active": [], "cost": "tiers-triangles"}))


def test_access_control(ids):
    h = setup_ledger(ids)
    before = h.snapshot()
    cases = [
        ("Org2/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]), "node 3 is owned by Org1MSP"),
        ("Org1/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3, 4]), "node 4 is owned by Org2MSP"),
        ("Org1/admin", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]), "requires client"),
        ("Org1/peer0", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]), "requires client"),
        ("Org1/client", "roleallocation", "SetConfig", json.dumps({"k": 3, "always_active": [], "cost": "tiers-triangles"}), "requires admin"),
        ("Org2/client", "pathtracking", "SetNodes", json.dumps({"nodes": {"9": "Org2MSP"}}), "requires admin"),
        ("Org2/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {"3": "Org2MSP"}}), "already set; a change needs"),
        ("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {"9": "Org1MSP"}}), "already set; a change needs"),
        ("Org1/admin", "roleallocation", "SetConfig", json.dumps({"k": 4, "always_active": [], "cost": "tiers-triangles"}),
         r"already set; a change needs Propose\('SetConfig', argument\) and Approve by the admins of a majority of "
         r"the node-owning organisations \(2 of 3\)"),
        ("Org1/peer0", "roleallocation", "AllocateRoles", "1", "requires admin or client"),
    ]
    for label, cc, fn, arg, msg in cases:
        with pytest.raises(ContractError, match=msg):
            h.call(label, cc, fn, arg)
    assert h.snapshot() == before
    # Handing a node over is a team decision: proposed by one admin, approved by another (2 of 3)
    prop = json.loads(h.call("Org1/admin", "pathtracking", "Propose", "SetNodes", json.dumps({"nodes": {"3": "Org2MSP"}})))
    assert prop["status"] == "open" and prop["approvals"] == ["Org1MSP"] and prop["need"] == 2
    with pytest.raises(ContractError, match="node 3 is owned by Org1MSP"):
        h.call("Org2/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]))
    done = json.loads(h.call("Org3/admin", "pathtracking", "Approve", prop["id"]))
    assert done["status"] == "applied" and done["approvals"] == ["Org1MSP", "Org3MSP"]
    h.call("Org2/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]))


def test_team_wide_changes_need_a_majority_of_organisation_admins(ids):
    h = setup_ledger(ids)
    cfg = {"k": 4, "always_active": [1, 2], "cost": "tiers-triangles", "hysteresis": 0.1}
    before = h.snapshot()
    for label, args, msg in [
        ("Org1/client", ("SetConfig", json.dumps(cfg)), "requires admin"),
        ("Org1/admin", ("AllocateRoles", "5"), "'AllocateRoles' is not a team-wide function"),
        ("Org1/admin", ("SetConfig", json.dumps({**cfg, "hysteresis": 5.0})), "hysteresis: 5.0 must be"),
        ("Org1/admin", ("SetConfig", json.dumps({**cfg, "k": 9})), "k: 9 must be between"),
    ]:
        with pytest.raises(ContractError, match=msg):  # checked when proposed: nothing stored
            h.call(label, "roleallocation", "Propose", *args)
    assert h.snapshot() == before
    prop = json.loads(h.call("Org2/admin", "roleallocation", "Propose", "SetConfig", json.dumps(cfg)))
    with pytest.raises(ContractError, match="Org2MSP has approved proposal .* already"):
        h.call("Org2/admin", "roleallocation", "Approve", prop["id"])
    with pytest.raises(ContractError, match="requires admin"):
        h.call("Org3/client", "roleallocation", "Approve", prop["id"])
    with pytest.raises(ContractError, match="no proposal nope"):
        h.call("Org3/admin", "roleallocation", "Approve", "nope")
    assert json.loads(h.call("Org1/admin", "roleallocation", "GetConfig"))["k"] == 3  # one vote of 2 needed
    assert json.loads(h.call("Org3/admin", "roleallocation", "Approve", prop["id"]))["status"] == "applied"
    got = json.loads(h.call("Org1/admin", "roleallocation", "GetConfig"))
    assert (got["k"], got["hysteresis"]) == (4, 0.1)
    with pytest.raises(ContractError, match="is applied"):
        h.call("Org1/admin", "roleallocation", "Approve", prop["id"])
    assert json.loads(h.call("Org1/admin", "roleallocation", "GetProposal", prop["id"]))["applied_by"]
    assert json.loads(h.call("Org1/client", "roleallocation", "GetProposals"))["proposals"][0]["id"] == prop["id"]
    assert json.loads(h.call("Org1/client", "roleallocation", "GetProposals", "open"))["proposals"] == []
    json.loads(h.call("Org1/client", "roleallocation", "AllocateRoles", "1"))  # the new configuration allocates


BAD_RECORDS = [
    (b"{", "not valid JSON"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":NaN,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "NaN"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":Infinity,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "Infinity"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":1e999,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "non-finite"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":1.5,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', r"x_mm must be an integer"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":true,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', r"x_mm must be an integer"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":9,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "unknown node 9"),
    (b'{"tick":1,"t_ms":500,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "not later than its latest record"),
    (b'{"tick":1,"t_ms":1000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "not later than its latest record"),
    (b'{"tick":1,"t_ms":2000,"source":"gps","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "source must be one of"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1000001}]}', "quality_ppm = 1000001 is outside"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1},{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "appears twice"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0}]}', r"missing field\(s\) \['quality_ppm'\]"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1,"w":2}]}', r"unknown field\(s\) \['w'\]"),
    (b'{"tick":1,"tick":2,"t_ms":2000,"source":"uwb","positions":[]}', "duplicate key"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[]}', "non-empty list"),
    (b'{"tick":-1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":0,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "tick = -1 is outside"),
    (b'{"tick":1,"t_ms":2000,"source":"uwb","positions":[{"node":3,"x_mm":1000000000,"y_mm":0,"z_mm":0,"quality_ppm":1}]}', "x_mm = 1000000000 is outside"),
    (b"\xff\xfe", "not valid JSON"),
    (b"[1,2]", "must be a JSON object"),
    (b"x" * (64 * 1024 + 1), "over the limit of 65536"),
]


@pytest.mark.parametrize("payload,msg", BAD_RECORDS)
def test_bad_record_rejected_without_change(ids, payload, msg):
    h = setup_ledger(ids)
    before = h.snapshot()
    with pytest.raises(ContractError, match=msg):
        h.call("Org1/client", "pathtracking", "RecordPositions", payload)
    assert h.snapshot() == before


def test_arity_and_unknown_function(ids):
    h = setup_ledger(ids)
    before = h.snapshot()
    with pytest.raises(ContractError, match=r"RecordPositions: expected 1 argument\(s\), got 2"):
        h.call("Org1/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]), "extra")
    with pytest.raises(ContractError, match=r"GetLatest: expected 2 argument\(s\), got 1"):
        h.call("Org1/client", "pathtracking", "GetLatest", "3")
    with pytest.raises(ContractError, match=r"AllocateRoles: expected 1 argument\(s\), got 0"):
        h.call("Org1/client", "roleallocation", "AllocateRoles")
    with pytest.raises(ContractError, match="tick must be a decimal integer"):
        h.call("Org1/client", "roleallocation", "AllocateRoles", "1.0")
    with pytest.raises(ContractError, match="unknown function 'Nope'"):
        h.call("Org1/client", "pathtracking", "Nope")
    with pytest.raises(ContractError, match="unknown function '__init__'"):
        h.call("Org1/client", "pathtracking", "__init__")
    with pytest.raises(ContractError, match="unknown node 42"):
        h.call("Org1/client", "pathtracking", "GetLatest", "42", "uwb")
    with pytest.raises(ContractError, match="k: 9 must be between 1 and the number of nodes n = 5"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig", json.dumps({"k": 9, "always_active": [], "cost": "tiers-triangles"}))
    with pytest.raises(ContractError, match="always_active: node 7 is not one of the nodes"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig", json.dumps({"k": 3, "always_active": [7], "cost": "tiers-triangles"}))
    with pytest.raises(ContractError, match="hysteresis"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig",
               b'{"k":3,"always_active":[],"cost":"tiers-triangles","hysteresis":-1}')
    with pytest.raises(ContractError, match="unknown cost 'nope'"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig", b'{"k":3,"always_active":[],"cost":"nope"}')
    with pytest.raises(ContractError, match="unknown solver 'magic'"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig",
               b'{"k":3,"always_active":[],"cost":"tiers-triangles","solver":"magic"}')
    # what AllocateRoles' engine refuses never commits: hysteresis 5.0, a node twice, k = 0, k = 3.0
    for body, why in (('"hysteresis":5.0', "hysteresis: 5.0 must be a finite relative margin in"),
                      ('"hysteresis":1', "hysteresis: 1 must be"), ('"always_active":[1,1]', "node 1 is listed twice"),
                      ('"k":0', "k: 0 must be between 1"), ('"k":3.0', "k: must be an integer, got 3.0"),
                      ('"k":true', "k: must be an integer, got True"), ('"always_active":"12"', "must be a list")):
        cfg = {"k": 3, "always_active": [], "cost": "tiers-triangles"}
        cfg.update(json.loads("{" + body + "}"))
        with pytest.raises(ContractError, match=why):
            h.call("Org1/admin", "roleallocation", "Propose", "SetConfig", json.dumps(cfg))
    assert h.snapshot() == before


def test_deterministic_bytes_independent_of_key_order(ids):
    a, b = setup_ledger(ids), setup_ledger(ids)
    p1 = {"tick": 1, "t_ms": 2000, "source": "uwb",
          "positions": [{"node": 3, "x_mm": 5, "y_mm": 6, "z_mm": 7, "quality_ppm": 10}]}
    p2 = {"positions": [{"quality_ppm": 10, "z_mm": 7, "y_mm": 6, "x_mm": 5, "node": 3}],
          "source": "uwb", "t_ms": 2000, "tick": 1}
    ra = a.call("Org1/client", "pathtracking", "RecordPositions", json.dumps(p1))
    rb = b.call("Org1/client", "pathtracking", "RecordPositions", json.dumps(p2, indent=3))
    assert ra == rb
    assert a.state.get("pathtracking", "latest/uwb/0000000003")[0] == b.state.get("pathtracking", "latest/uwb/0000000003")[0]
    stored = a.state.get("pathtracking", "latest/uwb/0000000003")[0]
    assert stored == canonical_json(json.loads(stored))
    # Same inputs, same assignment bytes (tx id/timestamp aside, which the harness keeps in step).
    assert a.call("Org1/client", "roleallocation", "AllocateRoles", "1") == \
        b.call("Org1/client", "roleallocation", "AllocateRoles", "1")


# -- property tests ------------------------------------------------------------

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**17, 10**17),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                          max_leaves=8)
FIELDS = ["node", "x_mm", "y_mm", "z_mm", "quality_ppm"]


@st.composite
def mutated_payload(draw):
    """A valid record payload with a few fields replaced, dropped or added."""
    p = {"tick": 1, "t_ms": 2000, "source": "uwb",
         "positions": [{"node": 3, "x_mm": 1, "y_mm": 2, "z_mm": 3, "quality_ppm": 4}]}
    item = p["positions"][0]
    for _ in range(draw(st.integers(1, 3))):
        where = draw(st.sampled_from(["top", "pos"]))
        target = p if where == "top" else item
        keys = ["tick", "t_ms", "source", "positions"] if where == "top" else FIELDS
        action = draw(st.sampled_from(["replace", "drop", "add"]))
        key = draw(st.sampled_from(keys))
        if action == "replace":
            target[key] = draw(json_value)
        elif action == "drop":
            target.pop(key, None)
        else:
            target[draw(st.text(min_size=1, max_size=5))] = draw(json_value)
    return json.dumps(p).encode()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.one_of(mutated_payload(), st.binary(max_size=200)))
def test_property_record_positions_rejects_cleanly(ids, payload):
    h = setup_ledger(ids)
    before = h.snapshot()
    try:
        h.call("Org1/client", "pathtracking", "RecordPositions", payload)
    except ContractError as exc:
        assert str(exc).startswith("RecordPositions:") or "JSON" in str(exc)
        assert h.snapshot() == before
        return
    # Accepted: everything stored is canonical, finite integer millimetres in range.
    body = json.loads(payload)
    for (ns, key), (value, _) in h.state.values.items():
        if key.startswith("latest/") and value not in (v for v, _ in before.values()):
            rec = json.loads(value)
            assert value == canonical_json(rec)
            for f in ("x_mm", "y_mm", "z_mm", "quality_ppm", "t_ms", "tick"):
                assert isinstance(rec[f], int) and not isinstance(rec[f], bool)
            assert rec["t_ms"] == body["t_ms"] > 1000


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fn=st.sampled_from(["SetConfig", "AllocateRoles", "GetAssignment", "GetAssignments"]),
       args=st.lists(st.one_of(st.binary(max_size=30), json_value.map(lambda v: json.dumps(v).encode())), max_size=3))
def test_property_roleallocation_rejects_cleanly(ids, fn, args):
    h = setup_ledger(ids)
    before = h.snapshot()
    label = "Org1/admin"
    try:
        h.call(label, "roleallocation", fn, *args)
    except ContractError as exc:
        assert str(exc).startswith(fn + ":") or "JSON" in str(exc)
        assert h.snapshot() == before


@settings(max_examples=200, deadline=None)
@given(rec=st.fixed_dictionaries({
    "msp": st.text(min_size=1, max_size=12), "node": st.integers(1, 10**6),
    "quality_ppm": st.integers(0, 10**6), "source": st.sampled_from(["uwb", "reference"]),
    "t_ms": st.integers(0, 10**15 - 1), "tick": st.integers(0, 10**15 - 1), "tx_id": st.text(max_size=70),
    "tx_ts": st.lists(st.integers(0, 2**40), min_size=2, max_size=2),
    "x_mm": st.integers(-10**8, 10**8), "y_mm": st.integers(-10**8, 10**8), "z_mm": st.integers(-10**8, 10**8)}))
def test_record_encoder_equals_canonical_json(rec):
    from uwbledger.ledger.contracts.pathtracking import encode_record

    assert encode_record(rec) == canonical_json(rec)


# -- hand-assembled outputs equal the generic canonical encoder (speed paths) ------

@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=20))
def test_json_str_equals_json_dumps(text):
    from uwbledger.ledger.contracts._common import json_str

    assert json_str(text) == json.dumps(text)


def test_get_latest_all_bytes_equal_canonical_json(ids):
    h = setup_ledger(ids, with_positions=False)
    record_tick(h, 0, 1000)
    h.call("Org1/client", "pathtracking", "RecordPositions", record_payload(1, 1200, [1, 3], dx=-7))
    for source in ("uwb", "reference"):  # reference: every record is null
        got = h.call("Org2/client", "pathtracking", "GetLatestAll", source, commit=False)
        want = []
        for node in sorted(OWNERS):
            hit = h.state.get("pathtracking", f"latest/{source}/{node:010d}")
            want.append({"node": node, "record": None if hit is None else json.loads(hit[0])})
        assert got == canonical_json({"source": source, "positions": want})


def test_record_result_bytes_equal_canonical_json(ids):
    h = setup_ledger(ids, with_positions=False)
    got = h.call("Org1/client", "pathtracking", "RecordPositions", record_payload(12, 3400, [3, 1, 2]))
    assert got == canonical_json({"tick": 12, "t_ms": 3400, "source": "uwb", "nodes": [1, 2, 3]})


@pytest.mark.parametrize("raw, msg", [
    (b'{"a":1,"a":2}', "duplicate key 'a'"),
    (b'{"a":{"b":1,"c":2,"b":3}}', "duplicate key 'b'"),
    ("\ufeff{}".encode(), "Unexpected UTF-8 BOM"),
    (b'{"a":NaN}', "non-finite number NaN"),
    (b'{"a":1e999}', "non-finite number 1e999"),
])
def test_parse_json_stays_strict(raw, msg):
    from uwbledger.ledger.contracts._common import parse_json

    with pytest.raises(ContractError, match=msg):
        parse_json("F", "argument", raw)
    assert parse_json("F", "argument", b'{"a":[1,{"b":2.5}],"c":null}') == {"a": [1, {"b": 2.5}], "c": None}


def test_allocation_reads_positions_after_each_new_record(ids):
    """The memoised decoding of GetLatestAll must follow the state: new positions, new inputs hash."""
    h = setup_ledger(ids)
    a0 = json.loads(h.call("Org1/client", "roleallocation", "AllocateRoles", "0"))
    record_tick(h, 1, 1200, dx=400)
    a1 = json.loads(h.call("Org1/client", "roleallocation", "AllocateRoles", "1"))
    assert a0["inputs_hash"] != a1["inputs_hash"]


@settings(max_examples=200, deadline=None)
@given(rec=st.fixed_dictionaries({
    "msp": st.text(min_size=1, max_size=12), "node": st.integers(1, 10**6),
    "quality_ppm": st.integers(0, 10**6), "source": st.sampled_from(["uwb", "reference"]),
    "t_ms": st.integers(0, 10**15 - 1), "tick": st.integers(0, 10**15 - 1), "tx_id": st.text(max_size=70),
    "tx_ts": st.lists(st.integers(0, 2**40), min_size=2, max_size=2),
    "x_mm": st.integers(-10**8, 10**8), "y_mm": st.integers(-10**8, 10**8), "z_mm": st.integers(-10**8, 10**8)}),
    spaced=st.booleans())
def test_record_t_ms_equals_json(rec, spaced):
    """The anchored read of a stored record's t_ms equals json.loads(...)["t_ms"], any record."""
    from uwbledger.ledger.contracts.pathtracking import encode_record, record_t_ms

    raw = json.dumps(rec, indent=1).encode() if spaced else encode_record(rec)
    assert record_t_ms(raw) == json.loads(raw)["t_ms"] == rec["t_ms"]


def test_record_t_ms_of_non_json_raises():
    from uwbledger.ledger.contracts.pathtracking import record_t_ms

    with pytest.raises(ValueError):
        record_t_ms(b"not json")


def _record_outcome(ids, payload, fast: bool, monkeypatch) -> tuple:
    """RecordPositions on a fresh ledger with the payload fast path on or off: (result or error, state)."""
    from uwbledger.ledger.contracts import pathtracking as P

    h = setup_ledger(ids)
    with monkeypatch.context() as m:
        if not fast:
            m.setattr(P, "_parse_payload", lambda raw: None)
        try:
            out = ("ok", h.call("Org1/client", "pathtracking", "RecordPositions", payload))
        except ContractError as exc:
            out = ("err", str(exc))
    return out, h.snapshot()


edge_int = st.one_of(st.integers(-3, 3), st.sampled_from([10**6, 10**6 + 1, 10**8, 10**8 + 1, -10**8, -10**8 - 1,
                                                          10**15 - 1, 10**15, 10**16, -1]),
                     st.integers(-10**17, 10**17))


@st.composite
def canonical_payload(draw):
    """Canonical all-integer RecordPositions arguments, mostly valid, often at or past a limit."""
    def pick(valid, *edges):  # mostly from the valid range
        return draw(valid if draw(st.integers(0, 9)) else st.one_of(*edges))

    n = draw(st.integers(1, 4))
    coord = st.integers(-5000, 5000)
    items = [{"node": pick(st.sampled_from([1, 2, 3]), st.sampled_from([3, 4, 9, 0]), edge_int),
              "x_mm": pick(coord, edge_int), "y_mm": pick(coord, edge_int), "z_mm": pick(coord, edge_int),
              "quality_ppm": pick(st.integers(0, 10**6), edge_int)} for _ in range(n)]
    body = {"tick": pick(st.integers(0, 50), edge_int),
            "t_ms": pick(st.integers(1001, 3000), st.integers(0, 1000), edge_int),
            "source": pick(st.just("uwb"), st.sampled_from(["reference", "gps"])), "positions": items}
    raw = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    if draw(st.integers(0, 4)) == 0:  # a small textual deviation: leading zero, "-0", space
        i = draw(st.integers(0, len(raw) - 1))
        raw = raw[:i] + draw(st.sampled_from([b"0", b"-0", b" ", b"-"])) + raw[i:]
    return raw


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=canonical_payload())
def test_record_positions_fast_path_equals_generic_path(ids, payload, monkeypatch):
    """Same result bytes or same error message, and the same state, with the payload pattern on or off."""
    assert _record_outcome(ids, payload, True, monkeypatch) == _record_outcome(ids, payload, False, monkeypatch)


@settings(max_examples=200, deadline=None)
@given(payload=canonical_payload())
def test_payload_pattern_accepts_only_canonical_in_range_input(payload):
    from uwbledger.ledger.contracts import pathtracking as P

    fast = P._parse_payload(payload)
    if fast is None:
        return
    body = json.loads(payload)
    assert canonical_json(body) == payload
    tick, t_ms, source, items = fast
    assert (tick, t_ms, source) == (body["tick"], body["t_ms"], body["source"])
    assert 0 <= tick <= P.MAX_INT and 0 <= t_ms <= P.MAX_T_MS
    assert len(items) == len(body["positions"])
    for (node, q, x, y, z), p in zip(items, body["positions"]):
        assert (node, int(q), int(x), int(y), int(z)) == (p["node"], p["quality_ppm"], p["x_mm"], p["y_mm"], p["z_mm"])
        assert (q, x, y, z) == tuple(b"%d" % p[f] for f in ("quality_ppm", "x_mm", "y_mm", "z_mm"))
        assert 1 <= node <= P.MAX_NODE_ID and 0 <= p["quality_ppm"] <= 10**6
        assert all(abs(p[f]) <= P.MAX_ABS_MM for f in ("x_mm", "y_mm", "z_mm"))


def test_payload_pattern_limits():
    from uwbledger.ledger.contracts import pathtracking as P

    def item(**kw):
        p = {"node": 3, "quality_ppm": 1, "x_mm": 0, "y_mm": 0, "z_mm": 0} | kw
        return canonical_json({"positions": [p], "source": "uwb", "t_ms": 5, "tick": 1})
    for ok in (dict(node=1), dict(node=10**6), dict(x_mm=10**8), dict(y_mm=-10**8), dict(quality_ppm=10**6),
               dict(quality_ppm=0)):
        assert P._parse_payload(item(**ok)) is not None, ok
    for bad in (dict(node=0), dict(node=10**6 + 1), dict(x_mm=10**8 + 1), dict(z_mm=-10**8 - 1),
                dict(quality_ppm=10**6 + 1), dict(quality_ppm=-1)):
        assert P._parse_payload(item(**bad)) is None, bad
    many = canonical_json({"positions": [{"node": 3, "quality_ppm": 1, "x_mm": 0, "y_mm": 0, "z_mm": 0}] * 257,
                           "source": "uwb", "t_ms": 5, "tick": 1})
    assert P._parse_payload(many) is None  # over MAX_POSITIONS_PER_TX: the generic path names the limit
    assert P._parse_payload(canonical_json(
        {"positions": [{"node": 3, "quality_ppm": 1, "x_mm": 0, "y_mm": 0, "z_mm": 0}] * 256,
         "source": "uwb", "t_ms": 5, "tick": 1})) is not None


def test_too_many_positions_rejected(ids):
    h = setup_ledger(ids)
    payload = canonical_json({"positions": [{"node": 3, "quality_ppm": 1, "x_mm": 0, "y_mm": 0, "z_mm": 0}] * 257,
                              "source": "uwb", "t_ms": 5000, "tick": 1})
    with pytest.raises(ContractError, match="257 positions exceed the limit of 256"):
        h.call("Org1/client", "pathtracking", "RecordPositions", payload)


json_text = st.text(max_size=12)


@st.composite
def latest_all_doc(draw):
    """A GetLatestAll document: stored-layout records (or null), sometimes with unusual strings or spacing."""
    from uwbledger.ledger.contracts.pathtracking import encode_record

    source = draw(st.sampled_from(["uwb", "reference"]))
    entries = []
    for node in sorted(draw(st.sets(st.integers(1, 10**6), max_size=6))):
        if draw(st.integers(0, 4)) == 0:
            entries.append({"node": node, "record": None})
            continue
        usual = draw(st.integers(0, 5)) > 0  # mostly the strings a ledger writes; else any text
        rec = {"msp": draw(st.sampled_from(["Org1MSP", "Org6MSP", "x.y-z_1"]) if usual else json_text), "node": node,
               "quality_ppm": draw(st.integers(0, 10**6)), "source": source,
               "t_ms": draw(st.integers(0, 10**15 - 1)), "tick": draw(st.integers(0, 10**15 - 1)),
               "tx_id": draw(st.text("0123456789abcdef", min_size=64, max_size=64) if usual else json_text),
               "tx_ts": [draw(st.integers(0, 2**40)), draw(st.integers(0, 10**9))],
               "x_mm": draw(st.integers(-10**8, 10**8)), "y_mm": draw(st.integers(-10**8, 10**8)),
               "z_mm": draw(st.integers(-10**8, 10**8))}
        entries.append({"node": node, "record": rec})
    doc = {"positions": entries, "source": source}
    if draw(st.integers(0, 3)):
        raw = canonical_json(doc)
        assert all(e["record"] is None or encode_record(e["record"]) in raw for e in entries)
    else:
        raw = json.dumps(doc, indent=draw(st.sampled_from([None, 1]))).encode()
    return raw, source


@settings(max_examples=150, deadline=None)
@given(doc=latest_all_doc())
def test_latest_positions_fast_read_equals_json(doc):
    from uwbledger.ledger.contracts import roleallocation as R

    raw, source = doc
    fast, slow = R.latest_positions(raw, source), R._latest_positions_json(raw)
    assert fast == slow
    entries = json.loads(raw)["positions"]
    assert fast.ids == [e["node"] for e in entries]
    assert json.loads(fast.rows_json) == fast.rows
    assert fast.rows_json == canonical_json(fast.rows)


def test_latest_positions_unreadable_document():
    from uwbledger.ledger.contracts import roleallocation as R

    for raw in (b"nope", b'{"positions":[{"node":1}],"source":"uwb"}', b'{"source":"uwb"}'):
        with pytest.raises(ContractError, match="GetLatestAll returned an unreadable document"):
            R.latest_positions(raw, "uwb")


@settings(max_examples=200, deadline=None)
@given(a=st.fixed_dictionaries({
    "tick": st.integers(0, 10**15 - 1), "active": st.lists(st.integers(1, 10**6), max_size=5),
    "passive": st.lists(st.integers(1, 10**6), max_size=5),
    "cost": st.floats(allow_nan=False, allow_infinity=False).map(lambda c: round(c, 9)),
    "inputs_hash": st.text("0123456789abcdef", min_size=64, max_size=64),
    "n": st.integers(1, 4096), "k": st.integers(1, 4096), "tx_id": st.text(max_size=70),
    "tx_ts": st.lists(st.integers(0, 2**40), min_size=2, max_size=2)}),
    other=st.sampled_from([None, True, 1.5, "x"]), field=st.sampled_from(["tick", "k", "cost", "active"]))
def test_encode_assignment_equals_canonical_json(a, other, field):
    from uwbledger.ledger.contracts.roleallocation import encode_assignment

    assert encode_assignment(a) == canonical_json(a)
    assert encode_assignment(a, ids_are_ints=True) == canonical_json(a)
    odd = dict(a)
    odd[field] = [other] if field == "active" else other
    try:
        want = canonical_json(odd)
    except ContractError:
        return
    assert encode_assignment(odd) == want


@settings(max_examples=200, deadline=None)
@given(cfg=st.fixed_dictionaries({
    "n": st.integers(1, 4096), "k": st.integers(1, 4096), "always_active": st.lists(st.integers(1, 10**6), max_size=3),
    "cost": st.sampled_from(["tiers-triangles", "centroid-squared"]), "solver": st.sampled_from(["exhaustive", "auto"]),
    "hysteresis": st.floats(0.0, 1e6, allow_nan=False), "source": st.sampled_from(["uwb", "reference"])}),
    rows=st.lists(st.lists(st.integers(-10**15, 10**15), min_size=5, max_size=5), max_size=6),
    prev=st.one_of(st.none(), st.lists(st.integers(1, 10**6), max_size=4)))
def test_inputs_json_equals_canonical_json(cfg, rows, prev):
    """The allocation's hashed inputs, assembled from the stored config bytes, equal the generic encoding."""
    from uwbledger.ledger.contracts.roleallocation import inputs_json

    cfg_raw = canonical_json(cfg)  # as SetConfig stores it
    assert canonical_json(json.loads(cfg_raw)) == cfg_raw  # canonical JSON re-encodes to itself
    got = inputs_json(cfg_raw, canonical_json(rows), prev)
    assert got == canonical_json({"config": json.loads(cfg_raw), "positions": rows, "previous_active": prev})


def test_allocation_bytes_and_inputs_hash_follow_their_definition(ids):
    """The stored assignment is canonical JSON and inputs_hash is SHA-256 of the canonical inputs, computed here
    from the state with the generic encoder."""
    import hashlib

    h = setup_ledger(ids)
    prev = None
    for tick, dx in ((0, 0), (1, 400), (2, -250)):
        if tick:
            record_tick(h, tick, 1000 + 200 * tick, dx=dx)
        raw = h.call("Org2/client", "roleallocation", "AllocateRoles", str(tick))
        a = json.loads(raw)
        assert raw == canonical_json(a) == h.state.get("roleallocation", "assign/latest")[0]
        cfg = json.loads(h.state.get("roleallocation", "config")[0])
        rows = []
        for node in sorted(OWNERS):
            rec = json.loads(h.state.get("pathtracking", f"latest/uwb/{node:010d}")[0])
            rows.append([node, rec["t_ms"], rec["x_mm"], rec["y_mm"], rec["z_mm"]])
        want = hashlib.sha256(canonical_json({"config": cfg, "positions": rows,
                                              "previous_active": prev})).hexdigest()
        assert a["inputs_hash"] == want
        assert (a["tx_id"], a["tx_ts"]) == (f"tx{h.n:06d}", [1_700_000_000 + h.n, 0])
        prev = a["active"]


def test_allocation_refuses_unregistered_always_active_node(ids):
    """A configuration naming a node the registry no longer lists is refused by name (not a KeyError)."""
    h = setup_ledger(ids)
    h.state.values[("roleallocation", "config")] = (canonical_json(
        {"n": 5, "k": 3, "always_active": [1, 77], "cost": "tiers-triangles", "solver": "exhaustive",
         "hysteresis": 0.0, "source": "uwb"}), (99, 0))
    before = h.snapshot()
    with pytest.raises(ContractError, match=r"always-active node\(s\) \[77\] of the configuration are not registered"):
        h.call("Org1/client", "roleallocation", "AllocateRoles", "0")
    assert h.snapshot() == before


def _parse_outcome(fn, raw):
    try:
        return "ok", fn("F", "argument", raw)
    except ContractError as exc:
        return "err", str(exc)


@settings(max_examples=300, deadline=None)
@given(value=json_value, form=st.sampled_from(["canonical", "spaced", "unsorted", "dupe", "raw"]),
       junk=st.binary(max_size=40))
def test_parse_json_fast_path_agrees_with_strict_decoder(value, form, junk):
    from uwbledger.ledger.contracts._common import _parse_strict, parse_json

    if form == "canonical":
        try:
            raw = canonical_json({"v": value})
        except ContractError:  # NaN/inf: feed the non-canonical text instead
            raw = json.dumps({"v": value}).encode()
    elif form == "spaced":
        raw = json.dumps([value], indent=1).encode()
    elif form == "unsorted":
        raw = ('{"z":1,"a":' + json.dumps(value) + "}").encode()
    elif form == "dupe":
        raw = ('{"a":' + json.dumps(value) + ',"a":1}').encode()
    else:
        raw = b"{" + junk
    fast, strict = _parse_outcome(parse_json, raw), _parse_outcome(_parse_strict, raw)
    if fast[0] == "ok" and strict[0] == "ok":
        assert json.dumps(fast[1]) == json.dumps(strict[1])  # equal, NaN included
    else:
        assert fast == strict


def test_get_latest_all_orders_nodes_numerically(ids):
    """Node ids sort as numbers (2 < 10 < 100), not as the registry's JSON keys ("10" < "100" < "2")."""
    h = Harness(ids)
    h.call("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {"100": "Org1MSP", "2": "Org1MSP",
                                                                           "10": "Org1MSP"}}))
    h.call("Org1/client", "pathtracking", "RecordPositions", json.dumps({"tick": 0, "t_ms": 5, "source": "uwb", "positions": [
        {"node": n, "x_mm": n, "y_mm": 0, "z_mm": 0, "quality_ppm": 1} for n in (10, 2)]}))
    got = h.call("Org2/client", "pathtracking", "GetLatestAll", "uwb", commit=False)
    assert [e["node"] for e in json.loads(got)["positions"]] == [2, 10, 100]
    assert [e["record"] and e["record"]["x_mm"] for e in json.loads(got)["positions"]] == [2, 10, None]
    assert json.loads(h.call("Org2/client", "pathtracking", "GetNodes"))["nodes"] == {"10": "Org1MSP", "100": "Org1MSP",
                                                                                      "2": "Org1MSP"}


@pytest.mark.parametrize("active, cost, msg", [
    ((0, 1, 7), 1.0, "invalid result"),        # index 7 of 5 nodes
    ((0, 1, 1), 1.0, "invalid result"),        # repeated
    ((0, 2, 3), 1.0, "invalid result"),        # lacks always-active node 2 (index 1)
    ((0, 1, 2), float("nan"), "invalid result"),
    ((-1, 0, 1), 1.0, "invalid result"),
    (ValueError("boom"), 0.0, "role allocation failed: boom"),
])
def test_allocation_engine_result_is_checked(ids, monkeypatch, active, cost, msg):
    """Whatever the engine returns is checked before anything is written."""
    from types import SimpleNamespace

    import uwbledger.ledger.contracts.roleallocation as contract

    h = setup_ledger(ids)
    before = h.snapshot()

    def fake(*args, **kwargs):
        if isinstance(active, Exception):
            raise active
        return SimpleNamespace(active=active, cost=cost)

    monkeypatch.setattr(contract, "allocate", fake)
    with pytest.raises(ContractError, match=msg):
        h.call("Org1/client", "roleallocation", "AllocateRoles", "0")
    assert h.snapshot() == before


def test_state_digest_covers_every_key_and_value_of_the_contract(ids):
    h = setup_ledger(ids)
    digest = lambda cc: json.loads(h.call("Org2/client", cc, "StateDigest", commit=False))  # noqa: E731
    before = {cc: digest(cc) for cc in ("pathtracking", "roleallocation", "trust")}
    keys = [k for (ns, k) in h.snapshot() if ns == "pathtracking"]
    assert before["pathtracking"]["keys"] == len(keys) > 0
    twin = setup_ledger(ids)  # same transactions in another state: same digest
    assert json.loads(twin.call("Org3/client", "pathtracking", "StateDigest", commit=False)) == before["pathtracking"]
    record_tick(h, 1, 1200, dx=10)
    after = digest("pathtracking")
    assert after["keys"] > before["pathtracking"]["keys"] and after["sha256"] != before["pathtracking"]["sha256"]
    assert digest("roleallocation") == before["roleallocation"]  # another namespace is untouched
    with pytest.raises(ContractError, match="expected 0 argument"):
        h.call("Org1/client", "pathtracking", "StateDigest", "x")
