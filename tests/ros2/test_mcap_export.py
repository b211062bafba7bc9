"""MCAP / ROS 2 bag export, read back with the mcap readers (mcap-ros2-support decoder) and rosbags."""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from uwbledger.io.bags import Recording
from uwbledger.ros2.mcap_export import ExportError, export_mcap, export_rosbag2
from uwbledger.ros2 import msgs


def _fake_run(d: Path, replay: bool) -> None:
    """A minimal run folder in the format of uwbledger.report.summary (2 ticks, 3 nodes)."""
    d.mkdir()
    summary = {"scenario": "t", "ticks": 2}
    if replay:
        summary["replay"] = {"t_origin_s": 1000.0}
    (d / "summary.json").write_text(json.dumps(summary))
    with open(d / "positions.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("tick", "t", "node", "role", "x_true", "y_true", "z_true", "x_est", "y_est", "z_est"))
        for s in range(2):
            for nid in (1, 2, 3):
                role = "passive" if nid == 3 and s == 1 else "active"
                w.writerow((s, f"{0.2 * (s + 1):.3f}", nid, role, nid, 0.5 * s, 0.1, nid + 0.01, 0.5 * s, 0.0))
    with open(d / "roles.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("tick", "t", "node", "role_reference", "role_uwb"))
        for s in range(2):
            for nid in (1, 2, 3):
                # the allocation computed at tick 0 makes node 3 passive (it measures passively at tick 1)
                w.writerow((s, f"{0.2 * (s + 1):.3f}", nid, "active", "passive" if nid == 3 and s == 0 else "active"))


def test_mcap_round_trip_with_ros2_decoder(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _fake_run(run, replay=True)
    rec = Recording("x", {(1, 2): (np.array([0.1, 0.3]), np.array([1.5, 1.6]))}, {})
    path = export_mcap(run, ranges_from=rec)
    assert path == run / "run.mcap"
    seen: Counter[str] = Counter()
    poses: dict[str, list] = {}
    roles = []
    ranges = []
    markers = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, m in reader.iter_decoded_messages():
            seen[channel.topic] += 1
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            if schema.name == msgs.POSE_STAMPED:
                poses.setdefault(channel.topic, []).append(m)
                assert m.header.frame_id == "mocap"
            elif schema.name == msgs.ROLES_TYPE:
                roles.append((channel.topic, m))
            elif schema.name == msgs.RANGE:
                ranges.append((message.log_time, m.range))
            elif schema.name == msgs.MARKER_ARRAY:
                markers.append(m)
    assert seen["/uwbledger/n_3/pose"] == 2 and seen["/uwbledger/n_3/reference"] == 2
    est3 = poses["/uwbledger/n_3/pose"][1]
    assert est3.pose.position.x == pytest.approx(3.01) and est3.pose.position.y == pytest.approx(0.5)
    assert est3.header.stamp.sec == 1000 and est3.header.stamp.nanosec == pytest.approx(400_000_000, abs=1)
    uwb = [m for t, m in roles if t == "/uwbledger/roles"]
    assert [list(m.node_ids) for m in uwb] == [[1, 2, 3]] * 2
    assert list(uwb[0].roles) == [1, 1, 0] and list(uwb[1].roles) == [1, 1, 1] and uwb[0].source == "uwb"
    assert [r for _, r in ranges] == pytest.approx([1.5, 1.6])
    assert ranges[0][0] == 1000_100_000_000
    assert len(markers) == 2
    spheres = {mk.id: mk for mk in markers[1].markers if mk.ns == "nodes"}
    labels = {mk.id: mk.text for mk in markers[1].markers if mk.ns == "labels"}
    assert spheres[3].color.b > 0.7 and spheres[1].color.r > 0.8  # node 3 passive at tick 1
    assert spheres[3].pose.position.x == pytest.approx(3.01) and labels[3] == "n3 passive"
    with pytest.raises(ExportError, match="already exists"):
        export_mcap(run)


def test_rosbag2_export_reads_back(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    run = tmp_path / "run"
    _fake_run(run, replay=False)
    bag = export_rosbag2(run)
    with AnyReader([bag], default_typestore=msgs.typestore()) as r:
        topics = {c.topic: c.msgcount for c in r.connections}
        assert topics["/uwbledger/n_1/pose"] == 2 and topics["/uwbledger/roles"] == 2
        got = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages() if c.topic == "/uwbledger/n_2/reference"]
    assert got[0].pose.position.x == pytest.approx(2.0) and got[0].header.frame_id == "uwb"


def test_export_needs_a_run_folder(tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="summary.json"):
        export_mcap(tmp_path)
    assert not (tmp_path / "run.mcap").exists()


def test_a_run_exports_with_its_start_time_and_the_ledgers_cost_and_tx(short_run, tmp_path: Path) -> None:
    import shutil

    from tests.conftest import START_UNIX_S
    from uwbledger.ros2.mcap_export import ledger_assignments
    from uwbledger.roles.costs import set_cost

    run = tmp_path / "run"
    shutil.copytree(short_run, run)
    on_ledger = ledger_assignments(run / "ledger")
    summary = json.loads((run / "summary.json").read_text())
    assert len(on_ledger) == summary["ticks"] and summary["start_time_unix_s"] == START_UNIX_S
    with open(run / "positions.csv", newline="") as fh:
        truth = {(int(r["tick"]), int(r["node"])): (float(r["x_true"]), float(r["y_true"])) for r in csv.DictReader(fh)}
    uwb, ref, first_ns = {}, {}, None
    with open(export_mcap(run), "rb") as fh:
        for schema, channel, message, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            first_ns = message.log_time if first_ns is None else min(first_ns, message.log_time)
            if channel.topic == "/uwbledger/roles":
                uwb[m.tick] = m
            elif channel.topic == "/uwbledger/roles_reference":
                ref[m.tick] = m
    # stamps start at the scenario's start time (+ the first tick at 0.2 s), not at 1970
    assert first_ns == int(round((START_UNIX_S + 0.2) * 1e9))
    assert uwb[0].header.stamp.sec == int(START_UNIX_S)
    for tick, (cost, tx) in on_ledger.items():
        assert uwb[tick].cost == cost and uwb[tick].ledger_tx == tx and len(tx) == 64
    assert len({m.ledger_tx for m in uwb.values()}) == len(uwb)  # one transaction per tick
    # the reference allocation is not on the ledger; its cost is the authors' cost on the reference positions
    m = ref[7]
    p2 = np.array([truth[(7, int(i))] for i in m.node_ids])
    active = tuple(j for j, r in enumerate(m.roles) if r == 1)
    assert m.cost == pytest.approx(set_cost(p2, active, "tiers-triangles")) and m.cost > 0 and m.ledger_tx == ""
