"""The typed client wrapper: unit conversion, validation before sending, the per-tick step."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.ledger import open_ledger
from uwbledger.ledger.client import Assignment, LedgerClient, LedgerInputError, encode_positions
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import load_scenario


def test_encode_positions_units_and_canonical_form():
    raw = encode_positions(7, 1.4, "uwb", {5: (1.2345, -0.0004, 0.25, 0.5), 3: (0.0, 3.4, 0.0, 1.0)})
    body = json.loads(raw)
    assert body["t_ms"] == 1400 and body["tick"] == 7
    assert [p["node"] for p in body["positions"]] == [3, 5]
    assert body["positions"][1] == {"node": 5, "x_mm": 1234, "y_mm": 0, "z_mm": 250, "quality_ppm": 500000}
    assert raw == json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
       t_s=st.floats(allow_nan=True, allow_infinity=True))
def test_encode_positions_never_lets_non_finite_through(values, t_s):
    try:
        raw = encode_positions(1, t_s, "uwb", {4: tuple(values)})
    except LedgerInputError as exc:
        assert "t_s" in str(exc) or "node 4" in str(exc)
        return
    body = json.loads(raw)  # strict enough: NaN would appear as a bare token
    assert b"NaN" not in raw and b"Infinity" not in raw
    assert all(math.isfinite(v) for v in values) and math.isfinite(t_s)
    assert 0 <= body["positions"][0]["quality_ppm"] <= 1_000_000


@pytest.mark.parametrize("kwargs,msg", [
    (dict(tick=-1), "tick must be a non-negative integer"),
    (dict(source="gps"), "source must be one of"),
    (dict(positions={}), "no positions"),
    (dict(positions={0: (0, 0, 0, 0)}), "node id must be a positive integer"),
    (dict(positions={1: (0, 0, 0)}), r"expected \(x, y, z, quality\)"),
    (dict(positions={1: (0, 0, 1e9, 0.5)}), "node 1 z = 1000000000.0 is outside"),
])
def test_encode_positions_rejects(kwargs, msg):
    args = dict(tick=1, t_s=0.2, source="uwb", positions={1: (0.0, 0.0, 0.0, 0.5)})
    args.update(kwargs)
    with pytest.raises(LedgerInputError, match=msg):
        encode_positions(args["tick"], args["t_s"], args["source"], args["positions"])


def test_assignment_role_of():
    a = Assignment(3, (1, 2, 7), (3, 4), 1.5, "ab" * 32)
    assert a.role_of(7) == "active" and a.role_of(4) == "passive"
    with pytest.raises(KeyError):
        a.role_of(9)


def test_step_records_and_allocates_durably(tmp_path):
    sc = load_scenario("paper")
    with open_ledger("embedded", tmp_path / "l", sc) as led:
        client = LedgerClient(led, sc)
        pos = {nd.id: (*(nd.position or nd.start)[:2], 0.0, 0.9) for nd in sc.nodes}
        a0 = client.step(0, 0.0, {"uwb": pos})
        assert led._durable_height == led.height  # the tick is acknowledged: fsynced
        moved = {n: (x + 0.05, y, z, q) for n, (x, y, z, q) in pos.items()}
        a1 = client.step(1, 0.2, {"uwb": moved, "reference": pos})
        assert (a0.tick, a1.tick) == (0, 1) and a0.inputs_hash != a1.inputs_hash
        assert client.get_assignment(0) == a0
        assert client.get_latest(3, "reference").t_s == 0.2
        assert len(client.latency.samples["record_tick"]) == 2
    rep = verify_ledger(tmp_path / "l")
    assert rep.ok and rep.valid == 2 + 7 + 13


@settings(max_examples=200, deadline=None)
@given(tick=st.integers(0, 10**12), t_s=st.floats(0, 1e9),
       pos=st.dictionaries(st.integers(1, 10**6), st.tuples(
           st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.floats(0, 1)), min_size=1, max_size=8),
       source=st.sampled_from(["uwb", "reference"]))
def test_encode_positions_equals_canonical_json(tick, t_s, pos, source):
    from uwbledger.ledger.contracts import canonical_json

    body = json.loads(encode_positions(tick, t_s, source, pos))
    assert encode_positions(tick, t_s, source, pos) == canonical_json(body)
    assert [p["node"] for p in body["positions"]] == sorted(pos)
    for p in body["positions"]:
        x, y, z, q = pos[p["node"]]
        assert (p["x_mm"], p["y_mm"], p["z_mm"], p["quality_ppm"]) == (
            int(round(x * 1000)), int(round(y * 1000)), int(round(z * 1000)), int(round(q * 1e6)))
