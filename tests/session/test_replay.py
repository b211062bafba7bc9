"""``uwbledger replay`` on the real TIERS recording, plus mapping validation and TDoA emulation."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from uwbledger import cli
from uwbledger.io.bags import Recording, best_mapping, read_bag
from uwbledger.io.mapping import MappingError, load_mapping, parse_mapping
from uwbledger.io.recorded import tick_measurements
from uwbledger.session.replay import replay

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / ".." / "shared" / "data" / "tiers-shortbag"
MAPPING = ROOT / "examples" / "tiers-shortbag.toml"


def _need_bag() -> None:
    if not (BAG / "metadata.yaml").is_file():
        pytest.fail(f"the real recording is missing: expected it at {BAG} (shared/ beside the clone)")


@pytest.fixture(scope="module")
def recording() -> Recording:
    _need_bag()
    return read_bag(BAG, load_mapping(MAPPING).topics)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory):
    _need_bag()
    out = tmp_path_factory.mktemp("replay") / "run"
    rc = cli.main(["replay", str(BAG), "--mapping", str(MAPPING), "--out", str(out), "--mcap", "--bag-out"])
    assert rc == 0
    return out


def test_shipped_mapping_is_the_best_assignment(recording: Recording) -> None:
    mp = load_mapping(MAPPING)
    rec = recording
    ranked = best_mapping(rec, sorted(mp.bodies), sorted(set(mp.bodies.values())))
    assert ranked[0][1] == mp.bodies == {3: "turtlebot3_cap", 4: "turtlebot4_cap", 5: "turtlebot5_cap",
                                         7: "turtlebot1_cap"}
    assert ranked[1][0] > 3 * ranked[0][0]  # clearly better than the runner-up (0.85 vs 3.99 m)
    assert len(rec.ranges) == 28 and rec.node_ids == tuple(range(1, 9))


def test_replay_writes_run_outputs(replayed: Path) -> None:
    s = json.loads((replayed / "summary.json").read_text())
    for f in ("positions.csv", "roles.csv", "report.html", "run.mcap", "rosbag2", "ledger"):
        assert (replayed / f).exists(), f
    assert s["ledger"] == "embedded"
    ledger_calls = {k: v for k, v in s["latency_ms"].items() if k.startswith("ledger")}
    assert ledger_calls and all(v["n"] == s["ticks"] for v in ledger_calls.values())
    assert 80 <= s["ticks"] <= 86  # 17.2 s at 5 Hz minus the first/last partial windows
    rp = s["replay"]
    assert rp["node_body"] == {"3": "turtlebot3_cap", "4": "turtlebot4_cap", "5": "turtlebot5_cap",
                               "7": "turtlebot1_cap"}
    assert rp["moving_mocap_nodes"] == [3, 7]
    # fixed-node location from median ranges, checked on the two static nodes that do have mocap
    sp = rp["static_positions_mocap_frame_m"]
    assert sorted(sp) == ["1", "2", "4", "5", "6", "8"]
    assert np.hypot(sp["4"][0] - 2.20, sp["4"][1] - 0.23) < 0.25
    assert np.hypot(sp["5"][0] - 5.30, sp["5"][1] - 6.18) < 0.25
    al = rp["alignment"]
    assert al["rms_m"] < 0.3  # UWB estimates of the mocap nodes agree with mocap after alignment
    assert al["rms_other_handedness_m"] > 4 * al["rms_m"]  # the handedness is clearly decided
    # improved chain better than the plain one; both finite and sane
    imp, pap = s["variants"]["improved"], s["variants"]["paper"]
    assert 0 < imp["rmse_active_m"] < 0.3 and 0 < imp["rmse_passive_m"] < 0.3
    assert imp["rmse_active_m"] < pap["rmse_active_m"]
    for nid in rp["node_body"]:
        assert 0.0 <= s["nodes"][nid]["overlap"] <= 1.0
    html = (replayed / "report.html").read_text()
    assert "motion-capture frame" in html and "Kabsch" in html


def test_replay_positions_finite_and_in_mocap_frame(replayed: Path) -> None:
    with open(replayed / "positions.csv") as fh:
        rows = list(csv.DictReader(fh))
    vals = [float(r[c]) for r in rows for c in ("x_est", "y_est", "x_true", "y_true")]
    assert all(math.isfinite(v) for v in vals)
    # node 4 (turtlebot4, static at about (2.2, 0.23) in the mocap frame) is estimated near it
    n4 = np.array([[float(r["x_est"]), float(r["y_est"])] for r in rows if r["node"] == "4"])
    assert np.linalg.norm(np.median(n4, axis=0) - [2.2, 0.23]) < 0.4


def test_replay_refuses_to_overwrite(replayed: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (replayed / "summary.json").read_bytes()
    rc = cli.main(["replay", str(BAG), "--mapping", str(MAPPING), "--out", str(replayed), "--ledger", "none"])
    assert rc == 2 and "already exists" in capsys.readouterr().err
    assert (replayed / "summary.json").read_bytes() == before


def test_mapping_errors(tmp_path: Path) -> None:
    base = {"nodes": [{"id": 1, "fixed": True}, {"id": 2, "fixed": True}, {"id": 3, "body": "b"}],
            "roles": {"k": 3}}
    parse_mapping(base)
    with pytest.raises(MappingError, match="must be fixed"):
        parse_mapping({**base, "nodes": base["nodes"][:2] + [{"id": 3, "fixed": False}]})
    with pytest.raises(MappingError, match="duplicated"):
        parse_mapping({**base, "nodes": base["nodes"] + [{"id": 3, "body": "c"}]})
    with pytest.raises(MappingError, match="mapped to two nodes"):
        parse_mapping({**base, "nodes": base["nodes"] + [{"id": 4, "body": "b"}]})
    with pytest.raises(MappingError, match="roles.k"):
        parse_mapping({**base, "roles": {"k": 9}})
    with pytest.raises(MappingError, match="always_active"):
        parse_mapping({**base, "roles": {"always_active": [7]}})
    with pytest.raises(MappingError, match="mocap_lag_s"):
        parse_mapping({**base, "recording": {"mocap_lag_s": "soon"}})
    with pytest.raises(MappingError, match="range_bias_m"):
        parse_mapping({**base, "estimation": {"range_bias_m": "big"}})
    assert parse_mapping({**base, "recording": {"mocap_lag_s": "estimate"}}).mocap_lag_s is None
    bad = tmp_path / "bad.toml"
    bad.write_text("nodes = [")
    with pytest.raises(MappingError, match="not valid TOML"):
        load_mapping(bad)


def test_unknown_body_is_a_clear_error(tmp_path: Path, recording: Recording) -> None:
    text = MAPPING.read_text().replace('"turtlebot3_cap"', '"turtlebot9_cap"')
    m = tmp_path / "m.toml"
    m.write_text(text)
    out = tmp_path / "out"
    with pytest.raises(MappingError, match="turtlebot9_cap"):
        replay(BAG, load_mapping(m), out, ledger="none", recording=recording)
    assert not out.exists()


def test_tdoa_emulation_from_tof() -> None:
    # nodes 1..4; 4 is passive; ranges constant per pair
    d = {(1, 2): 3.0, (1, 3): 4.0, (2, 3): 5.0, (1, 4): 2.0, (2, 4): 2.5, (3, 4): 3.5}
    t = np.array([0.05, 0.12, 0.19])
    rec = Recording("synthetic", {p: (t + 0.001 * k, np.full(3, v)) for k, (p, v) in enumerate(d.items())}, {})
    m = tick_measurements(rec, 0, 0.0, 0.2, (1, 2, 3), [1, 2, 3, 4], 0.3)
    assert m.passive_ids == (4,)
    assert len(m.tof_t) == 9 and set(zip(m.tof_i.tolist(), m.tof_j.tolist())) == {(1, 2), (1, 3), (2, 3)}
    assert len(m.tdoa_diff) > 0
    for i, j, diff in zip(m.tdoa_i, m.tdoa_j, m.tdoa_diff):
        assert diff == pytest.approx(d[(min(j, 4), 4)] - d[(min(i, 4), 4)])
    assert np.all(m.tdoa_l == 4)


def test_exported_mcap_reads_back_as_a_bag(replayed: Path, recording: Recording) -> None:
    """run.mcap of a replay is itself a valid input: same ranges as the recording (float32 precision)."""
    mp = load_mapping(MAPPING)
    orig = recording
    again = read_bag(replayed / "run.mcap", mp.topics)
    assert list(again.ranges) == list(orig.ranges)
    for pair, (t, r) in orig.ranges.items():
        t2, r2 = again.ranges[pair]
        assert len(t2) == len(t) and np.allclose(r2, r, atol=1e-6) and np.allclose(t2, t, atol=1e-6)
    from rosbags.highlevel import AnyReader

    from uwbledger.ros2 import msgs

    with AnyReader([replayed / "rosbag2"], default_typestore=msgs.typestore()) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    s = json.loads((replayed / "summary.json").read_text())
    assert counts["/uwbledger/roles"] == s["ticks"] and counts["/uwbledger/n_7/reference"] == s["ticks"]


def test_replay_feeds_live_view_every_tick(tmp_path: Path, recording: Recording) -> None:
    from uwbledger.ros2.foxglove_live import LiveView, LiveViewSink
    from uwbledger.session.sinks import CallbackSink

    mp = load_mapping(MAPPING)
    with LiveView(port=0) as view:
        seen = []
        out = replay(BAG, mp, tmp_path / "r", ledger="none", variants=("improved",), recording=recording,
                     sinks=[CallbackSink(lambda tick: seen.append(tick.tick)), LiveViewSink(view, mp.node_ids)])
        assert view.ticks == out.summary["ticks"] == len(seen)
    assert seen == list(range(len(seen)))


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_scalar = st.one_of(st.none(), st.booleans(), st.integers(-3, 12), st.floats(allow_nan=True), st.text(max_size=8))
_node = st.dictionaries(st.sampled_from(["id", "body", "fixed", "owner", "height_m"]), _scalar, max_size=5)


@settings(max_examples=200, deadline=None)
@given(st.lists(_node, max_size=9), st.dictionaries(st.sampled_from(["k", "always_active", "hysteresis"]),
                                                    st.one_of(_scalar, st.lists(st.integers(0, 9), max_size=4))),
       st.dictionaries(st.sampled_from(["mocap_lag_s", "max_range_age_s", "range_topic"]), _scalar))
def test_mapping_validation_only_raises_mapping_error(nodes, roles, recording) -> None:
    try:
        mp = parse_mapping({"nodes": nodes, "roles": roles, "recording": recording})
    except MappingError:
        return
    assert len(mp.nodes) >= 3 and all(n.body is not None or n.fixed for n in mp.nodes)
    assert all(math.isfinite(n.height_m) for n in mp.nodes)
