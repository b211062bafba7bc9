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
        ("Org2/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {"3": "Org2MSP"}}), "node 3 is owned by Org1MSP"),
        ("Org1/peer0", "roleallocation", "AllocateRoles", "1", "requires admin or client"),
    ]
    for label, cc, fn, arg, msg in cases:
        with pytest.raises(ContractError, match=msg):
            h.call(label, cc, fn, arg)
    assert h.snapshot() == before
    # The owner's admin may hand its node over; afterwards the new owner records it.
    h.call("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {"3": "Org2MSP"}}))
    h.call("Org2/client", "pathtracking", "RecordPositions", record_payload(1, 2000, [3]))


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
    with pytest.raises(ContractError, match="k = 9 is outside"):
        h.call("Org1/admin", "roleallocation", "SetConfig", json.dumps({"k": 9, "always_active": [], "cost": "tiers-triangles"}))
    with pytest.raises(ContractError, match="always_active: unknown node 7"):
        h.call("Org1/admin", "roleallocation", "SetConfig", json.dumps({"k": 3, "always_active": [7], "cost": "tiers-triangles"}))
    with pytest.raises(ContractError, match="hysteresis"):
        h.call("Org1/admin", "roleallocation", "SetConfig",
               b'{"k":3,"always_active":[],"cost":"tiers-triangles","hysteresis":-1}')
    with pytest.raises(ContractError, match="unknown cost 'nope'"):
        h.call("Org1/admin", "roleallocation", "SetConfig", b'{"k":3,"always_active":[],"cost":"nope"}')
    with pytest.raises(ContractError, match="unknown solver 'magic'"):
        h.call("Org1/admin", "roleallocation", "SetConfig",
               b'{"k":3,"always_active":[],"cost":"tiers-triangles","solver":"magic"}')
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


def test_record_memos_hold_the_functions_they_stand_for(ids):
    """The seeded memos of stored record bytes equal json.loads / canonical_json of those bytes."""
    from uwbledger.ledger.contracts import pathtracking as P

    h = setup_ledger(ids)
    record_tick(h, 1, 1400, dx=3)
    values = [v for (ns, k), (v, _) in h.state.values.items() if k.startswith("latest/")]
    assert values
    for v in values:
        assert P._T_MS[v] == json.loads(v)["t_ms"]
        assert P._CANON[v] == canonical_json(json.loads(v)).decode()
    P._T_MS.clear(), P._CANON.clear()  # misses compute the same
    assert [P._record_t_ms(v) for v in values] == [json.loads(v)["t_ms"] for v in values]
    assert [P._canonical_record(v) for v in values] == [canonical_json(json.loads(v)).decode() for v in values]
    with pytest.raises(ValueError):
        P._record_t_ms(b"not json")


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
