"""ROS 2 DDS bridge on loopback: a second process receives our samples and publishes ranges to us.

Byte-for-byte: the CDR payload that arrives over DDS equals rosbags' serialize_cdr of the same
message, so a ROS 2 node decodes it unchanged. The writer's user data carries the REP-2016 hash.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uwbledger.ros2 import msgs
from uwbledger.ros2.bridge import Ros2Bridge, dds_topic, loopback_config

PEER = Path(__file__).with_name("dds_peer.py")
# Known hashes published by ROS 2 Jazzy (ros2 interface show --hash / rosidl type description)
KNOWN = {
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "sensor_msgs/msg/Range": "RIHS01_b42b62562e93cbfe9d42b82fe5994dfa3d63d7d5c90a317981703f7388adff3a",
}


def _domain() -> int:
    # a domain of our own per test process, so parallel runs on the machine do not cross-talk
    return 100 + os.getpid() % 100


def _peer(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ)
    env.pop("CYCLONEDDS_URI", None)
    return subprocess.Popen([sys.executable, str(PEER), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def test_names_and_hashes() -> None:
    assert msgs.dds_type_name(msgs.POSE_STAMPED) == "geometry_msgs::msg::dds_::PoseStamped_"
    assert dds_topic("/uwbledger/roles") == "rt/uwbledger/roles"
    for t, h in KNOWN.items():
        assert msgs.type_hash(t) == h
    assert msgs.type_hash(msgs.ROLES_TYPE).startswith("RIHS01_") and len(msgs.type_hash(msgs.ROLES_TYPE)) == 71
    assert "127.0.0.1" in loopback_config() and "<AllowMulticast>false" in loopback_config()


@pytest.mark.parametrize("kind", ["pose", "roles"])
def test_publish_reaches_other_process_byte_for_byte(kind: str) -> None:
    dom = _domain()
    if kind == "pose":
        topic, msgtype = "/uwbledger/n_3/pose", msgs.POSE_STAMPED
        expected = [msgs.serialize(msgs.pose_stamped(10.0 + k, "uwb", (1.25, -2.0, 0.5)), msgtype) for k in range(3)]
    else:
        topic, msgtype = "/uwbledger/roles", msgs.ROLES_TYPE
        expected = [msgs.serialize(msgs.roles_msg(10.0 + k, "uwb", k, [1, 2, 3, 5], [True, True, False, True],
                                                  1.5, "uwb", "tx%d" % k), msgtype) for k in range(3)]
    peer = _peer("listen", str(dom), topic, msgtype, "3")
    try:
        assert peer.stdout is not None and peer.stdout.readline().strip() == "READY"
        with Ros2Bridge(dom) as bridge:
            w = bridge.writer(topic, msgtype)
            deadline = time.monotonic() + 15
            while not w.get_matched_subscriptions():
                assert time.monotonic() < deadline, "peer never matched on loopback"
                time.sleep(0.02)
            for k in range(3):
                if kind == "pose":
                    bridge.publish_positions(10.0 + k, {3: (1.25, -2.0, 0.5)})
                else:
                    bridge.publish_roles(10.0 + k, k, {1: True, 2: True, 3: False, 5: True}, 1.5, "uwb", "tx%d" % k)
            out, err = peer.communicate(timeout=30)
    finally:
        if peer.poll() is None:
            peer.kill()
    assert peer.returncode == 0, err
    got = [bytes.fromhex(line.split()[1]) for line in out.splitlines() if line.startswith("DATA")]
    assert got == expected
    ud = [line for line in out.splitlines() if line.startswith("USERDATA")]
    assert ud, out
    assert ud[0].split()[1] == msgs.dds_type_name(msgtype)
    assert ud[0].split()[2] == f"typehash={msgs.type_hash(msgtype)};"


def test_subscribe_ranges_from_other_process() -> None:
    dom = _domain()
    with Ros2Bridge(dom) as bridge:
        bridge.subscribe_ranges([3, 5], both_orders=False)
        peer = _peer("publish", str(dom), "/uwb/tof/n_3/n_5/distance", "2.5", "4")
        try:
            out, err = peer.communicate(timeout=30)
        finally:
            if peer.poll() is None:
                peer.kill()
        assert peer.returncode == 0, err
        deadline = time.monotonic() + 5
        got = []
        while len(got) < 4 and time.monotonic() < deadline:
            got += bridge.take_ranges()
            time.sleep(0.02)
        rec = bridge.recording()
    assert [(s.i, s.j) for s in got] == [(3, 5)] * 4
    assert [s.range_m for s in got] == pytest.approx([2.5, 3.5, 4.5, 5.5])
    assert [s.t_s for s in got] == pytest.approx([100.0, 101.0, 102.0, 103.0])
    # the received ranges feed the replay's measurement builder (live pipeline input)
    from uwbledger.io.recorded import tick_measurements

    assert list(rec.ranges) == [(3, 5)]
    m = tick_measurements(rec, 0, 101.5, 103.0, (3, 5), [3, 5], 0.3)
    assert m.tof_range.tolist() == pytest.approx([4.5, 5.5]) and m.tof_i.tolist() == [3, 3]


def test_refuses_nan_position() -> None:
    with Ros2Bridge(_domain()) as bridge:
        with pytest.raises(ValueError, match="non-finite"):
            bridge.publish_positions(0.0, {4: (float("nan"), 0.0, 0.0)})


def test_run_cli_publishes_to_ros2(tmp_path: Path) -> None:
    from uwbledger import cli

    dom = _domain()
    peer = _peer("listen", str(dom), "/uwbledger/roles", msgs.ROLES_TYPE, "15")
    try:
        assert peer.stdout is not None and peer.stdout.readline().strip() == "READY"
        rc = cli.main(["run", "--ledger", "none", "--duration", "3", "--out", str(tmp_path / "run"), "--quiet",
                       "--ros2", str(dom)])
        out, err = peer.communicate(timeout=30)
    finally:
        if peer.poll() is None:
            peer.kill()
    assert rc == 0
    got = [msgs.deserialize(bytes.fromhex(line.split()[1]), msgs.ROLES_TYPE)
           for line in out.splitlines() if line.startswith("DATA")]
    # discovery on loopback is fast, but a volatile writer may miss the first tick(s) before matching
    assert len(got) >= 10, err
    ticks = [m.tick for m in got]
    assert ticks == sorted(ticks) and ticks[-1] == 14
    for m in got:
        assert list(m.node_ids) == list(range(1, 9)) and int(sum(m.roles)) == 4  # k = 4 active
        assert m.roles[0] == 1 and m.roles[1] == 1  # frame nodes always active
