"""The trust contract on an in-memory stub: evidence, the consistency check, suspects, clearing, bad input."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uwbledger.ledger.api import ContractError
from uwbledger.ledger.client import encode_positions, encode_ranges
from uwbledger.ledger.contracts.trust import DEFAULTS, _explain_away, judge, lie_vectors, tdoa_tests, tick_residuals

from tests.ledger._harness import Harness, make_identities

ORGS = ("Org1", "Org2", "Org3", "Org4", "Org5")
OWNERS = {1: "Org1MSP", 2: "Org2MSP", 3: "Org3MSP", 4: "Org4MSP", 5: "Org5MSP", 6: "Org5MSP"}
TRUTH = {1: (0.0, 0.0), 2: (3.4, 0.0), 3: (1.7, 2.5), 4: (0.0, 3.0), 5: (3.4, 3.0), 6: (1.7, 4.5)}
BIAS_M = DEFAULTS["bias_mm"] / 1000.0
ACTIVE = (1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def ids():
    return make_identities(ORGS)


def setup(ids, trust=True) -> Harness:
    h = Harness(ids)
    h.call("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {str(k): v for k, v in OWNERS.items()}}))
    h.call("Org1/admin", "roleallocation", "SetConfig", json.dumps(
        {"k": 4, "always_active": [1, 2], "cost": "tiers-triangles", "solver": "exhaustive", "trust": trust}))
    return h


def team_decision(h: Harness, chaincode: str, function: str, argument: dict) -> dict:
    """Propose a team-wide change and approve it by the admins of a majority of the node owners."""
    voters = sorted(set(OWNERS.values()))
    prop = json.loads(h.call(f"{voters[0][:-3]}/admin", chaincode, "Propose", function, json.dumps(argument)))
    for msp in voters[1:]:
        if prop["status"] == "applied":
            break
        prop = json.loads(h.call(f"{msp[:-3]}/admin", chaincode, "Approve", prop["id"]))
    assert prop["status"] == "applied" and len(prop["approvals"]) == len(voters) // 2 + 1
    return prop


def org_of(node: int) -> str:
    return OWNERS[node][:-3]


def tick_calls(tick, lies=None, inflate=None, noise=None, order=None):
    """Every organisation's RecordTick for one tick: true ranges among ACTIVE (+ bias), positions
    as recorded (``lies``: node -> (dx, dy) m added to its recorded position; ``inflate``: node ->
    m added to the ranges it records; ``noise``: (from, to) -> m)."""
    lies, inflate, noise = lies or {}, inflate or {}, noise or {}
    t = tick * 0.2
    calls = []
    for org in order or ORGS:
        mine = [n for n in OWNERS if org_of(n) == org]
        pos = {}
        for n in mine:
            x, y = TRUTH[n]
            dx, dy = lies.get(n, (0.0, 0.0))
            pos[n] = (x + dx, y + dy, 0.0, 0.9)
        ranges = [(a, b, math.dist(TRUTH[a], TRUTH[b]) + BIAS_M + inflate.get(a, 0.0) + noise.get((a, b), 0.0))
                  for a in mine if a in ACTIVE for b in ACTIVE if b != a]
        calls.append((f"{org}/client", encode_positions(tick, t, "uwb", pos), encode_ranges(tick, t, ranges)))
    return calls


def run_tick(h, tick, **kw):
    for label, pos, rng in tick_calls(tick, **kw):
        h.call(label, "trust", "RecordTick", pos, rng)
    return json.loads(h.call("Org1/client", "roleallocation", "AllocateRoles", str(tick)))


def suspects(h):
    return json.loads(h.call("Org2/client", "trust", "GetSuspects"))


def test_honest_ticks_flag_nobody_and_write_no_status(ids):
    h = setup(ids)
    for tick in range(10):
        a = run_tick(h, tick, noise={(1, 3): 0.1 * (-1) ** tick, (4, 5): 0.05})
    s = suspects(h)
    assert s == {"status": {}, "suspects": {}}
    assert a["tick"] == 9 and len(a["active"]) == 4
    ranges = json.loads(h.call("Org3/client", "trust", "GetRanges", "3"))
    assert [r["msp"] for r in ranges["records"]] == ["Org1MSP", "Org2MSP", "Org3MSP", "Org4MSP", "Org5MSP"]
    assert ranges["records"][2]["ranges"][0][:2] == [3, 1]
    assert "status" not in {k for (ns, k) in h.state.values if ns == "trust"}


def test_offset_liar_becomes_suspect_and_is_never_active(ids):
    h = setup(ids)
    for tick in range(4):
        run_tick(h, tick)
    need = DEFAULTS["flags_to_suspect"]
    seen = []
    for tick in range(4, 20):
        a = run_tick(h, tick, lies={3: (0.0, 1.0)})
        seen.append((tick, a["active"]))
        if "3" in suspects(h)["suspects"]:
            break
    s = suspects(h)
    assert list(s["suspects"]) == ["3"]
    since = s["suspects"]["3"]
    # window mean over 5 ticks passes the 0.3 m tolerance on the 2nd lying tick (|e| ~0.87 m)
    assert since <= 4 + DEFAULTS["min_ticks"] - 1 + need
    assert 3 not in a["active"]  # the allocation of the tick it became suspect already excludes it
    for tick in range(since + 1, since + 6):
        a = run_tick(h, tick, lies={3: (0.0, 1.0)})
        assert 3 not in a["active"] and 3 in a["passive"]
    flags = json.loads(h.call("Org4/client", "trust", "GetFlags", "3", "0", "100"))["flags"]
    # nodes 4 and 5 see (almost) the true distance to the lie: only the frame nodes' organisations contradict
    assert flags and flags[0]["contra"] == ["Org1MSP", "Org2MSP"]
    assert flags[0]["tested"] == ["Org1MSP", "Org2MSP", "Org4MSP", "Org5MSP"]
    assert flags[0]["pairs"][0]["pos_sum_mm"] < 0
    for honest in (1, 2, 4, 5):  # every honest node contradicts only the liar's organisation
        assert json.loads(h.call("Org4/client", "trust", "GetFlags", str(honest), "0", "100"))["flags"] == []
    hist = json.loads(h.call("Org4/client", "trust", "GetSuspectHistory"))
    assert hist["log"][0]["value"]["events"][0]["event"] == "suspect"


def test_inflated_recorded_ranges_contradict_the_reverse_measurement(ids):
    h = setup(ids)
    for tick in range(12):
        run_tick(h, tick, inflate={4: 0.5})
    assert list(suspects(h)["suspects"]) == ["4"]
    flag = json.loads(h.call("Org1/client", "trust", "GetFlags", "4", "0", "100"))["flags"][0]
    assert all(p["rev_sum_mm"] > DEFAULTS["rev_tol_mm"] * p["rev_n"] for p in flag["pairs"])


def test_trust_off_records_evidence_but_allocates_as_before(ids):
    h = setup(ids, trust=False)
    for tick in range(12):
        run_tick(h, tick, lies={3: (0.0, 1.0)})
    assert suspects(h)["suspects"] == {}  # nothing assessed: AllocateRoles does not call the check
    assert json.loads(h.call("Org1/client", "trust", "Assess", "11"))["suspects"] == []


def test_cleared_by_majority_of_admins_only(ids):
    h = setup(ids)
    for tick in range(12):
        run_tick(h, tick, lies={3: (0.0, 1.0)})
    assert "3" in suspects(h)["suspects"]
    with pytest.raises(ContractError, match="access denied"):
        h.call("Org1/client", "trust", "ApproveClear", "3")
    with pytest.raises(ContractError, match="node 4 is not suspect"):
        h.call("Org1/admin", "trust", "ApproveClear", "4")
    votes = [json.loads(h.call(f"{o}/admin", "trust", "ApproveClear", "3")) for o in ("Org1", "Org2")]
    assert [v["cleared"] for v in votes] == [False, False] and votes[-1]["need"] == 3
    assert "3" in suspects(h)["suspects"]
    assert json.loads(h.call("Org2/admin", "trust", "ApproveClear", "3"))["votes"] == ["Org1MSP", "Org2MSP"]
    assert json.loads(h.call("Org4/admin", "trust", "ApproveClear", "3"))["cleared"] is True
    assert suspects(h)["suspects"] == {}
    log = json.loads(h.call("Org4/client", "trust", "GetSuspectHistory"))["log"]
    assert log[-1]["value"]["events"][0] == {"by": ["Org1MSP", "Org2MSP", "Org4MSP"], "event": "cleared",
                                            "node": 3, "suspect_since": log[0]["value"]["tick"]}


def test_cleared_by_consistent_data_after_clean_to_clear_ticks(ids):
    h = setup(ids)
    team_decision(h, "trust", "SetConfig", {"clean_to_clear": 8})
    for tick in range(10):
        run_tick(h, tick, inflate={1: 0.6})  # node 1 is always active, so it keeps being tested
    assert list(suspects(h)["suspects"]) == ["1"]
    tick = 10
    while "1" in suspects(h)["suspects"]:
        run_tick(h, tick)
        tick += 1
        assert tick < 30
    # window (5) must drain before the ticks count as clean, then 8 clean ticks
    assert 10 + 8 <= tick <= 10 + DEFAULTS["window"] + 8
    assert json.loads(h.call("Org4/client", "trust", "GetSuspectHistory"))["log"][-1]["value"]["events"][0][
        "by"] == "data"


@pytest.mark.parametrize("ranges, msg", [
    ('{"tick":0,"t_ms":0,"ranges":[[2,1,3777]]}', "node 2 is not one of the nodes"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,9,3777]]}', "unknown node 9"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,1,3777]]}', "to itself"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,2,3777],[1,2,3700]]}', "appears twice"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,2,-1]]}', r"range_mm = -1 is outside"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,2,3777.5]]}', "range_mm must be an integer"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,2]]}', r"ranges\[0\] must be \[from, to, range_mm\]"),
    ('{"tick":1,"t_ms":200,"ranges":[]}', "ranges are of tick 1"),
    ('{"tick":0,"t_ms":0}', "missing field"),
    ('{"tick":0,"t_ms":0,"ranges":[[1,2,NaN]]}', "not valid JSON"),
    ('[1,2', "not valid JSON"),
])
def test_malformed_evidence_rejected_and_nothing_written(ids, ranges, msg):
    _rejected_and_nothing_written(ids, ranges, msg)


def _rejected_and_nothing_written(ids, evidence: str, msg: str) -> None:
    """Org1's RecordTick of node 1's position with ``evidence`` fails with ``msg`` and writes nothing."""
    h = setup(ids)
    before = h.snapshot()
    pos = encode_positions(0, 0.0, "uwb", {1: (0.0, 0.0, 0.0, 0.9)})
    with pytest.raises(ContractError, match=msg):
        h.call("Org1/client", "trust", "RecordTick", pos, evidence)
    assert h.snapshot() == before  # not even the positions the call forwarded


def test_recording_rules(ids):
    h = setup(ids)
    pos = encode_positions(0, 0.0, "uwb", {1: (0.0, 0.0, 0.0, 0.9)})
    with pytest.raises(ContractError, match="owned by Org1MSP, caller is Org2MSP"):
        h.call("Org2/client", "trust", "RecordTick", pos, encode_ranges(0, 0.0, []))
    with pytest.raises(ContractError, match="source 'uwb'"):
        h.call("Org1/client", "trust", "RecordTick", encode_positions(0, 0.0, "reference", {1: (0, 0, 0, 1)}),
               encode_ranges(0, 0.0, []))
    with pytest.raises(ContractError, match="access denied"):
        h.call("Org1/admin", "trust", "RecordTick", pos, encode_ranges(0, 0.0, [(1, 2, 3.7)]))
    h.call("Org1/client", "trust", "RecordTick", pos, encode_ranges(0, 0.0, [(1, 2, 3.7)]))
    with pytest.raises(ContractError, match="not later than its latest record"):  # written once
        h.call("Org1/client", "trust", "RecordTick", pos, encode_ranges(0, 0.0, [(1, 2, 3.8)]))
    for label, p, r in tick_calls(1)[1:]:
        h.call(label, "trust", "RecordTick", p, r)
    h.call("Org2/client", "trust", "Assess", "1")  # before Org1 recorded: Org1's evidence is then refused
    with pytest.raises(ContractError, match="tick 1 has already been assessed"):
        h.call(*tick_calls(1)[0][:1], "trust", "RecordTick", *tick_calls(1)[0][1:])
    with pytest.raises(ContractError, match="min_ticks = 9 exceeds window"):
        h.call("Org1/admin", "trust", "Propose", "SetConfig", '{"min_ticks":9}')
    with pytest.raises(ContractError, match="unknown field"):
        h.call("Org1/admin", "trust", "Propose", "SetConfig", '{"tolerance":9}')
    with pytest.raises(ContractError, match="already set; a change needs Propose"):
        h.call("Org1/admin", "trust", "SetConfig", '{"min_ticks":3}')
    with pytest.raises(ContractError, match="trust must be true or false"):
        h.call("Org1/admin", "roleallocation", "Propose", "SetConfig", json.dumps(
            {"k": 4, "always_active": [1, 2], "cost": "tiers-triangles", "trust": 1}))


@st.composite
def mutated_ranges(draw):
    rows = draw(st.lists(st.tuples(st.integers(-3, 8), st.integers(-3, 8), st.integers(-5, 10**6 + 5)
                                   | st.floats(allow_nan=True) | st.none() | st.text(max_size=3)), max_size=6))
    body = {"tick": draw(st.sampled_from([0, 0, 1, -1, "0", 0.0])), "t_ms": draw(st.sampled_from([0, 0, 5, None])),
            "ranges": [list(r) for r in rows]}
    if draw(st.booleans()):
        body[draw(st.sampled_from(["extra", "tick", "ranges"]))] = draw(st.sampled_from([1, [], {}]))
    raw = json.dumps(body, allow_nan=True).encode()
    if draw(st.booleans()):
        raw = raw[:draw(st.integers(0, len(raw)))]
    return raw


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=mutated_ranges())
def test_property_record_tick_accepts_or_rejects_cleanly(ids, raw):
    _accepted_as_sent_or_rejected_cleanly(ids, raw, "ranges")


def _accepted_as_sent_or_rejected_cleanly(ids, raw: bytes, field: str) -> None:
    """Org1 records node 1's position with ``raw`` as its evidence: a rejection is one clear error
    and writes nothing; an acceptance stores exactly the argument's ``field`` rows, sorted."""
    h = setup(ids)
    before = h.snapshot()
    pos = encode_positions(0, 0.0, "uwb", {1: (0.0, 0.0, 0.0, 0.9)})
    try:
        h.call("Org1/client", "trust", "RecordTick", pos, raw)
    except ContractError as exc:
        assert str(exc) and "Traceback" not in str(exc)
        assert h.snapshot() == before
    else:  # accepted: exactly what it says was written
        body = json.loads(raw)
        stored = h.state.values.get(("trust", "rng/000000000000000/Org1MSP"))
        assert (stored is None) == (not body["ranges"] and not body.get("tdoa"))
        if body[field]:
            assert json.loads(stored[0])[field] == sorted(body[field])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(noise=st.lists(st.integers(-900, 900), min_size=20, max_size=20),
       lie=st.sampled_from([None, 3, 4, 5]), perm=st.permutations(ORGS),
       offsets=st.none() | st.dictionaries(st.sampled_from([str(n) for n in OWNERS]), st.integers(-300, 500)))
def test_property_check_is_the_same_on_every_endorser(ids, noise, lie, perm, offsets):
    """Two endorsers: same evidence committed in different orders, each assesses independently;
    their write sets are identical bytes (and so is a second run on the same state). With or
    without per-node offsets in the configuration."""
    pairs = [(a, b) for a in ACTIVE for b in ACTIVE if a != b]
    noise_m = {p: noise[i] / 1000.0 for i, p in enumerate(pairs)}
    lies = {lie: (0.7, -0.4)} if lie else None
    peers = [setup(ids), setup(ids)]
    if offsets is not None:
        for h in peers:
            team_decision(h, "trust", "SetConfig", {"offsets_mm": offsets})
    for tick in range(6):
        _same_on_every_endorser(peers, [tick_calls(tick, lies=lies, noise=noise_m, order=o) for o in (ORGS, perm)],
                                tick)


def _same_on_every_endorser(peers, calls, tick: int) -> None:
    """Each endorser records its own list of ``calls`` (the same evidence in its own order), then
    assesses ``tick`` with the same transaction id and timestamp: the dry run gives what the commit
    gives, and the result and the trust state (evidence aside) are the same bytes on every endorser."""
    for h, cs in zip(peers, calls):
        for label, pos, rng in cs:
            h.call(label, "trust", "RecordTick", pos, rng)
    outs = []
    for h in peers:
        h.n = 10_000 * (tick + 1)  # same tx id and timestamp on all
        dry = h.call("Org1/client", "trust", "Assess", str(tick), commit=False)
        res = h.call("Org1/client", "trust", "Assess", str(tick))
        assert dry == res
        outs.append((res, {k: v[0] for k, v in h.state.values.items() if k[0] == "trust" and
                           not k[1].startswith("rng/")}))
    assert all(o == outs[0] for o in outs[1:])


def test_residuals_and_judge_are_integer_exact():
    rows = tick_residuals([[1, 2, 3777], [2, 1, 3777], [1, 3, 500]], {1: (0, 0, 0), 2: (3400, 0, 0)}, 377)
    assert rows == [[1, 2, 0, 0]]
    rows = tick_residuals([[1, 2, 3778]], {1: (0, 0, 0), 2: (1, 1, 0)}, 0)  # isqrt(2) = 1
    assert rows == [[1, 2, 3777, None]]
    owners = {1: "A", 2: "B", 3: "C"}
    cfg = dict(DEFAULTS)
    window = [[[1, 2, 0, 400], [1, 3, 0, -400], [2, 3, 0, 0]]] * 3
    v = judge(window, owners, cfg)
    assert v[1]["contra"] == ["B", "C"] and v[2]["contra"] == ["A"] and v[3]["contra"] == ["A"]
    assert judge(window[:2], owners, cfg) == {}  # fewer than min_ticks ticks of evidence: untested


def test_per_node_offsets_of_the_calibration_are_the_check_bias(ids):
    """A node whose antenna delay is 0.2 m short (every range of it reads 0.2 m short) contradicts all its
    peers under one constant bias; with the calibration's per-node offsets (a team decision) it does not,
    and a lie is still caught."""
    half = DEFAULTS["bias_mm"] // 2
    plain = setup(ids)
    for tick in range(12):
        run_tick(plain, tick, inflate={1: -0.2}, noise={(a, 1): -0.2 for a in ACTIVE})
    assert list(suspects(plain)["suspects"]) == ["1"]
    h = setup(ids)
    offsets = {str(n): half for n in OWNERS}
    offsets["1"] = half - 200
    team_decision(h, "trust", "SetConfig", {"offsets_mm": offsets})
    assert json.loads(h.call("Org3/client", "trust", "GetConfig"))["offsets_mm"] == offsets
    for tick in range(12):
        run_tick(h, tick, inflate={1: -0.2}, noise={(a, 1): -0.2 for a in ACTIVE})
    assert suspects(h) == {"status": {}, "suspects": {}}
    for tick in range(12, 24):
        run_tick(h, tick, inflate={1: -0.2}, noise={(a, 1): -0.2 for a in ACTIVE}, lies={3: (0.0, 1.0)})
    assert list(suspects(h)["suspects"]) == ["3"]


@pytest.mark.parametrize("key, value, msg", [
    ("offsets_mm", [1, 2], "'offsets_mm' must be an object"),
    ("offsets_mm", {"9": 10}, "'9' is not a registered node id"),
    ("offsets_mm", {"01": 10}, "'01' is not a registered node id"),
    ("offsets_mm", {"x": 10}, "'x' is not a registered node id"),
    ("offsets_mm", {"1": 10.5}, r"offsets_mm\[1\] must be an integer"),
    ("offsets_mm", {"1": 10**6}, r"offsets_mm\[1\] = 1000000 is outside"),
    ("frame_nodes", 1, "'frame_nodes' must be a list"),
    ("frame_nodes", [1, 9], "9 is not a registered node id"),
    ("frame_nodes", [1, 1], "appears twice"),
    ("frame_nodes", ["1"], r"frame_nodes\[0\] must be an integer"),
    ("strong_factor", 0, "strong_factor = 0 is outside"),
])
def test_malformed_check_parameters_rejected_and_nothing_written(ids, key, value, msg):
    h = setup(ids)
    before = h.snapshot()
    with pytest.raises(ContractError, match=msg):
        h.call("Org1/admin", "trust", "Propose", "SetConfig", json.dumps({key: value}))
    assert h.snapshot() == before


def test_residuals_use_both_ends_offsets_or_the_constant_bias():
    pos = {1: (0, 0, 0), 2: (3400, 0, 0), 3: (0, 1000, 0)}
    rows = tick_residuals([[1, 2, 3777], [1, 3, 1377]], pos, 377, {"1": 100, "2": 250})
    assert rows == [[1, 2, 27, None], [1, 3, 0, None]]  # 3 has no offset: the constant bias


def test_a_gross_lie_is_suspect_on_its_first_flag_a_moderate_one_after_three(ids):
    """Two organisations each contradicting by more than strong_factor x the tolerance: suspect at once."""
    gross, moderate = setup(ids), setup(ids)
    for tick in range(4):
        run_tick(gross, tick)
        run_tick(moderate, tick)
    first = {}
    for tick in range(4, 20):
        for h, name, lie in ((gross, "gross", (0.0, 2.0)), (moderate, "moderate", (0.0, 0.5))):
            run_tick(h, tick, lies={3: lie})
            if "3" in suspects(h)["suspects"] and name not in first:
                first[name] = tick
    flags = {name: json.loads(h.call("Org4/client", "trust", "GetFlags", "3", "0", "100"))["flags"]
             for h, name in ((gross, "gross"), (moderate, "moderate"))}
    strong = [f for f in flags["gross"] if "strong" in f]
    # the window mean passes 3 x 150 mm on the lie's second tick: suspect there, not three flags later
    assert first["gross"] == strong[0]["tick"] == 5 and strong[0]["strong"] == ["Org1MSP", "Org2MSP"]
    assert first["moderate"] == flags["moderate"][DEFAULTS["flags_to_suspect"] - 1]["tick"]
    assert all("strong" not in f for f in flags["moderate"])
    team_decision(gross, "trust", "SetConfig", {"strong_factor": 10**6})  # off: three flags again
    assert json.loads(gross.call("Org1/client", "trust", "GetConfig"))["strong_factor"] == 10**6


def test_an_organisation_owning_a_suspect_robot_is_no_witness(ids):
    """Two liars (3, 4) in different directions contradict every honest node; once both are suspect their
    organisations' contradictions are discounted, so no honest node is flagged afterwards."""
    h = setup(ids)
    team_decision(h, "trust", "SetConfig", {"frame_nodes": [1, 2]})
    lies = {3: (0.0, 1.0), 4: (1.0, 0.0)}
    tick = 0
    while not {"3", "4"} <= set(suspects(h)["suspects"]):
        run_tick(h, tick, lies=lies)
        tick += 1
        assert tick < 30
    caught = tick - 1
    for t in range(tick, tick + 8):
        run_tick(h, t, lies=lies)
    for honest in (1, 2, 5):
        late = [f for f in json.loads(h.call("Org1/client", "trust", "GetFlags", str(honest), str(caught + 1),
                                             "100"))["flags"]]
        assert late == [], (honest, late)
    assert {"3", "4"} <= set(suspects(h)["suspects"])  # the liars stay suspect on the others' evidence
    liar = json.loads(h.call("Org1/client", "trust", "GetFlags", "3", str(tick + 7), str(tick + 7)))["flags"]
    assert liar and liar[0]["discounted"] == ["Org4MSP"] and "Org4MSP" not in liar[0]["contra"]



# -- the passive listeners' TDoA ---------------------------------------------------------------------
# Frame nodes 1, 2 of one organisation, robots 3, 4 active (their line horizontal), listeners 5, 6 of
# two more organisations: a lie of 4 along +y is seen by the frame's ranges only (one organisation).
L_OWNERS = {1: "Org1MSP", 2: "Org1MSP", 3: "Org2MSP", 4: "Org3MSP", 5: "Org4MSP", 6: "Org5MSP"}
L_TRUTH = {1: (0.0, 0.0), 2: (3.4, 0.0), 3: (0.2, 3.0), 4: (3.2, 3.0), 5: (1.2, 1.4), 6: (2.6, 4.4)}
L_ACTIVE = (1, 2, 3, 4)
L_LISTENERS = (5, 6)


def l_setup(ids) -> Harness:
    h = Harness(ids)
    h.call("Org1/admin", "pathtracking", "SetNodes", json.dumps({"nodes": {str(k): v for k, v in L_OWNERS.items()}}))
    h.call("Org1/admin", "roleallocation", "SetConfig", json.dumps(
        {"k": 4, "always_active": [1, 2], "cost": "tiers-triangles", "solver": "exhaustive", "trust": True}))
    voters = sorted(set(L_OWNERS.values()))
    prop = json.loads(h.call(f"{voters[0][:-3]}/admin", "trust", "Propose", "SetConfig",
                             json.dumps({"frame_nodes": [1, 2]})))
    for msp in voters[1:]:
        if prop["status"] == "applied":
            break
        prop = json.loads(h.call(f"{msp[:-3]}/admin", "trust", "Approve", prop["id"]))
    return h


def l_calls(tick, lies=None, tdoa=True, noise=None, order=None, listener_error=None):
    """Every organisation's RecordTick: true ranges among L_ACTIVE (+ bias), positions as recorded
    (``lies``: node -> (dx, dy) m), and with ``tdoa`` the listeners' true range differences of every
    active pair (``noise``: mm values, one per listener and pair; ``listener_error``: (dx, dy) m added to
    the listeners' recorded positions, as a fix that absorbed the lie)."""
    lies, noise = lies or {}, list(noise or [])
    pairs = [(i, j) for i in L_ACTIVE for j in L_ACTIVE if i < j]
    t = tick * 0.2
    out = []
    for org in order or sorted(set(v[:-3] for v in L_OWNERS.values())):
        mine = [n for n in L_OWNERS if L_OWNERS[n][:-3] == org]
        pos = {}
        for n in mine:
            dx, dy = lies.get(n, (0.0, 0.0))
            if n in L_LISTENERS and listener_error:
                dx, dy = dx + listener_error[0], dy + listener_error[1]
            pos[n] = (L_TRUTH[n][0] + dx, L_TRUTH[n][1] + dy, 0.0, 0.9)
        ranges = [(a, b, math.dist(L_TRUTH[a], L_TRUTH[b]) + BIAS_M) for a in mine if a in L_ACTIVE
                  for b in L_ACTIVE if b != a]
        heard = []
        if tdoa:
            for lst in (n for n in mine if n in L_LISTENERS):
                for k, (i, j) in enumerate(pairs):  # the same noise per row whatever the order
                    e = noise[(L_LISTENERS.index(lst) * len(pairs) + k) % len(noise)] / 1000.0 if noise else 0.0
                    heard.append((lst, i, j, math.dist(L_TRUTH[lst], L_TRUTH[j])
                                  - math.dist(L_TRUTH[lst], L_TRUTH[i]) + e))
        out.append((f"{org}/client", encode_positions(tick, t, "uwb", pos), encode_ranges(tick, t, ranges, heard)))
    return out


def l_run(h, ticks, **kw):
    for tick in ticks:
        for label, pos, rng in l_calls(tick, **kw):
            h.call(label, "trust", "RecordTick", pos, rng)
        h.call("Org1/client", "trust", "Assess", str(tick))
    return suspects(h)


def test_listeners_are_the_second_witness_of_a_lie_the_robots_range_does_not_see(ids):
    """4 lies 0.5 m along +y: the frame's ranges contradict it (Org1), 3's range across does not; without
    the listeners' TDoA it is never flagged, with it the listeners' organisations corroborate: suspect
    after three flags, and no honest node is flagged."""
    lie = {4: (0.0, 0.5)}
    without = l_setup(ids)
    assert l_run(without, range(12), lies=lie, tdoa=False)["suspects"] == {}
    h = l_setup(ids)
    l_run(h, range(3))
    s = l_run(h, range(3, 12), lies=lie, listener_error=(0.05, -0.12))
    assert list(s["suspects"]) == ["4"]
    flags = json.loads(h.call("Org2/client", "trust", "GetFlags", "4", "0", "100"))["flags"]
    assert s["suspects"]["4"] == flags[DEFAULTS["flags_to_suspect"] - 1]["tick"]
    listeners = [p for p in flags[0]["pairs"] if "listener" in p]
    assert {p["org"] for p in listeners} <= {"Org4MSP", "Org5MSP"} and listeners
    assert "Org1MSP" in flags[0]["contra"] and "Org2MSP" not in flags[0]["contra"]
    for p in listeners:  # the listener heard what the lie vector predicts
        assert 2 * abs(p["spare_obs_sum_mm"] - p["spare_pred_sum_mm"]) <= p["spare_pred_sum_mm"]
    for honest in (1, 2, 3, 5, 6):
        assert json.loads(h.call("Org1/client", "trust", "GetFlags", str(honest), "0", "100"))["flags"] == []


def test_a_listener_never_flags_alone_and_a_frame_node_is_not_indicted_by_positions(ids):
    """The frame's organisation lies about frame node 1 (0.5 m along +y): the others' ranges and the
    listeners disagree with that record, but the frame's records define the frame: no position evidence
    is held against a frame node, and no robot is flagged by the frame's lie (one organisation)."""
    h = l_setup(ids)
    s = l_run(h, range(12), lies={1: (0.0, 0.5)})
    assert s == {"status": {}, "suspects": {}}
    assert [k for (ns, k) in h.state.values if ns == "trust" and k.startswith("flag/")] == []


def test_tdoa_test_is_invariant_to_the_listeners_own_fix():
    """s_obs does not depend (to first order) on where the listener recorded itself; it equals s_pred for
    the anchor that lies by its lie vector."""
    pos_mm = {n: (round(x * 1000), round(y * 1000), 0) for n, (x, y) in L_TRUTH.items()}
    tdoa = [[5, i, j, round(1000 * (math.dist(L_TRUTH[5], L_TRUTH[j]) - math.dist(L_TRUTH[5], L_TRUTH[i])))]
            for i in L_ACTIVE for j in L_ACTIVE if i < j]
    lie = (0, 500)
    rec = dict(pos_mm)
    rec[4] = (pos_mm[4][0] + lie[0], pos_mm[4][1] + lie[1], 0)
    got = []
    for err in ((0, 0), (80, -150), (-200, 60)):
        rec[5] = (pos_mm[5][0] + err[0], pos_mm[5][1] + err[1], 0)
        rows = tdoa_tests(tdoa, rec, {4: lie, 3: (0, 0)}, L_OWNERS)
        got.append({r[0]: r[2:] for r in rows})
    for g in got:
        so, sp = g[4]
        assert sp > 100 and abs(so - sp) <= 0.2 * sp  # second order in the listener error
        # an honest anchor: nothing predicted, but the one spare consistency hears 4's lie: a mismatch
        assert g[3][1] == 0 and abs(g[3][0]) > 100
    assert max(g[4][0] for g in got) - min(g[4][0] for g in got) < 0.2 * got[0][4][1]


def test_lie_vectors_recover_a_shift_from_the_other_organisations_ranges():
    pos = {1: (0, 0, 0), 2: (3400, 0, 0), 3: (200, 3000, 0), 4: (3200, 3500, 0)}  # 4 recorded 0.5 m off
    truth4 = (3200, 3000, 0)
    ranges = [[a, 4, math.isqrt((pos[a][0] - truth4[0]) ** 2 + (pos[a][1] - truth4[1]) ** 2)] for a in (1, 2, 3)]
    rows = tick_residuals(ranges, pos, 0)
    v = lie_vectors(rows, pos, L_OWNERS)
    assert abs(v[4][0]) < 60 and abs(v[4][1] - 500) < 60
    assert 3 not in lie_vectors([r for r in rows if r[0] == 3], pos, L_OWNERS)  # one peer: not determined


@pytest.mark.parametrize("tdoa, msg", [
    ('[[2,1,3,10]]', "listener 2 is not one of the nodes"),
    ('[[1,1,3,10]]', "three different nodes"),
    ('[[1,2,9,10]]', "unknown node 9"),
    ('[[1,2,3,10],[1,2,3,11]]', "appears twice"),
    ('[[1,2,3,10.5]]', "diff_mm must be an integer"),
    ('[[1,2,3,2000000]]', "diff_mm = 2000000 is outside"),
    ('[[1,2,3]]', r"tdoa\[0\] must be \[listener, i, j, diff_mm\]"),
    ('{"a":1}', "'tdoa' must be a list"),
])
def test_malformed_tdoa_rejected_and_nothing_written(ids, tdoa, msg):
    _rejected_and_nothing_written(ids, '{"tick":0,"t_ms":0,"ranges":[],"tdoa":%s}' % tdoa, msg)


@st.composite
def mutated_tdoa(draw):
    rows = draw(st.lists(st.tuples(st.integers(-1, 7), st.integers(-1, 7), st.integers(-1, 7),
                                   st.integers(-10**6 - 5, 10**6 + 5) | st.floats(allow_nan=True) | st.none()),
                         max_size=6))
    body = {"tick": 0, "t_ms": 0, "ranges": [], "tdoa": [list(r) for r in rows]}
    if draw(st.booleans()):
        body["tdoa"] = draw(st.sampled_from([1, {}, None, "x", [[1]]]))
    return json.dumps(body, allow_nan=True).encode()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=mutated_tdoa())
def test_property_tdoa_evidence_accepted_or_rejected_cleanly(ids, raw):
    _accepted_as_sent_or_rejected_cleanly(ids, raw, "tdoa")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(noise=st.lists(st.integers(-120, 120), min_size=12, max_size=12),
       lie=st.sampled_from([None, 3, 4]), direction=st.sampled_from([(0.0, 0.6), (0.6, 0.0), (-0.4, 0.4)]),
       perm=st.permutations(["Org1", "Org2", "Org3", "Org4", "Org5"]))
def test_property_tdoa_check_is_the_same_on_every_endorser(ids, noise, lie, direction, perm):
    """Two endorsers, the evidence (with TDoA) committed in different orders: identical write sets."""
    lies = {lie: direction} if lie else None
    peers = [l_setup(ids), l_setup(ids)]
    for tick in range(6):
        _same_on_every_endorser(peers, [l_calls(tick, lies=lies, noise=noise, order=o) for o in (None, perm)], tick)
    if lie is None:
        assert suspects(peers[0])["suspects"] == {}


def _verdict(pairs):
    return {"pairs": [{"peer": j, "org": o} for j, o in pairs]}


def test_a_flag_outweighs_a_neighbour_it_contradicts_and_a_tie_flags_neither():
    """Two flagged nodes of different organisations that contradict each other through their pair:
    the one contradicted by more organisations stands, the other is not flagged; on a tie neither."""
    owners = {1: "A", 2: "B", 3: "C", 4: "D", 5: "E"}
    # node 1 contradicted by B, C, D (its pair with 2 among them); node 2 by A, E (its pair with 1 among them)
    verdicts = {1: _verdict([(2, "B"), (3, "C"), (4, "D")]), 2: _verdict([(1, "A"), (5, "E")])}
    contras = {1: ["B", "C", "D"], 2: ["A", "E"]}
    kept, outweighs = _explain_away(verdicts, contras, owners)
    assert kept == {1} and outweighs == {1: [2]}
    # a tie: neither stands
    contras = {1: ["B", "C"], 2: ["A", "E"]}
    verdicts = {1: _verdict([(2, "B"), (3, "C")]), 2: _verdict([(1, "A"), (5, "E")])}
    assert _explain_away(verdicts, contras, owners) == (set(), {})
    # not mutual (2's contradiction does not come from 1's organisation): both stand
    verdicts = {1: _verdict([(2, "B"), (3, "C")]), 2: _verdict([(4, "D"), (5, "E")])}
    contras = {1: ["B", "C"], 2: ["D", "E"]}
    assert _explain_away(verdicts, contras, owners) == ({1, 2}, {})
    # one organisation short of a flag is not a flag at all
    assert _explain_away({1: _verdict([(2, "B")])}, {1: ["B"]}, owners) == (set(), {})


@given(n=st.integers(2, 7), data=st.data())
def test_property_explain_away_keeps_only_flags_and_is_order_free(n, data):
    """Only nodes contradicted by two organisations or more stand, and the result does not depend
    on the order the verdicts arrive in (every endorser gets the same)."""
    ids = list(range(1, n + 1))
    owners = {i: f"O{i}" for i in ids}
    verdicts, contras = {}, {}
    for i in ids:
        peers = data.draw(st.lists(st.sampled_from([j for j in ids if j != i]), unique=True, max_size=n - 1))
        verdicts[i] = _verdict([(j, owners[j]) for j in peers])
        contras[i] = sorted(owners[j] for j in peers)
    kept, outweighs = _explain_away(verdicts, contras, owners)
    assert all(len(contras[i]) >= 2 for i in kept)
    assert set(outweighs) <= kept
    order = data.draw(st.permutations(ids))
    again = _explain_away({i: verdicts[i] for i in order}, {i: contras[i] for i in order}, owners)
    assert again == (kept, outweighs)
