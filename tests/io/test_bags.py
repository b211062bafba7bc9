"""Bag reading (sqlite3 and MCAP storage), time alignment and rigid alignment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.io.bags import (
    BagError,
    TopicPatterns,
    mean_ranges,
    mocap_at,
    ranges_at,
    read_bag,
    rigid_align,
)
from uwbledger.ros2 import msgs


def _write_bag(path: Path, storage: str) -> None:
    """A tiny bag: ranges 1-2 (one topic spelled n_2/n_1, one duplicate, one NaN) and one mocap body."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = msgs.typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=8, storage_plugin=plugin) as w:
        c12 = w.add_connection("/uwb/tof/n_2/n_1/distance", msgs.RANGE, typestore=ts)
        cm = w.add_connection("/vrpn_client_node/bot/pose", msgs.POSE_STAMPED, typestore=ts)
        cx = w.add_connection("/other/topic", msgs.RANGE, typestore=ts)
        for k, r in enumerate([3.0, 3.1, 3.1, float("nan"), 3.3]):
            t = 100.0 + 0.1 * (k if k != 2 else 1)  # k=2 duplicates k=1
            w.write(c12, int(t * 1e9), msgs.serialize(msgs.range_msg(t, "", r), msgs.RANGE))
        for k in range(10):
            t = 100.0 + 0.05 * k
            w.write(cm, int(t * 1e9), msgs.serialize(msgs.pose_stamped(t, "world", (k * 0.1, 1.0, 0.2)),
                                                     msgs.POSE_STAMPED))
        w.write(cx, int(100e9), msgs.serialize(msgs.range_msg(100.0, "", 9.0), msgs.RANGE))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_read_bag_both_storages(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag"
    _write_bag(bag, storage)
    rec = read_bag(bag)
    assert list(rec.ranges) == [(1, 2)]  # n_2/n_1 normalised, /other/topic ignored
    t, r = rec.ranges[(1, 2)]
    assert r.tolist() == pytest.approx([3.0, 3.1, 3.3])
    assert rec.duplicates_dropped == 1
    assert rec.rejected == {"non-finite or negative range": 1}
    tm, xyz = rec.mocap["bot"]
    assert len(tm) == 10 and xyz[3].tolist() == pytest.approx([0.3, 1.0, 0.2])
    assert t[0] == pytest.approx(100.0)


def test_read_bag_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such bag"):
        read_bag(tmp_path / "nope")
    bag = tmp_path / "bag"
    _write_bag(bag, "sqlite3")
    with pytest.raises(BagError, match="no range topics"):
        read_bag(bag, TopicPatterns(ranges=r"^/nothing/(?P<i>\d+)/(?P<j>\d+)$"))
    with pytest.raises(BagError, match="named groups"):
        TopicPatterns(ranges=r"^/uwb/(\d+)$")
    with pytest.raises(BagError, match="expected sensor_msgs/msg/Range"):
        read_bag(bag, TopicPatterns(ranges=r"^/vrpn_client_node/(?P<i>b)(?P<j>o)t/pose$"))


def test_ranges_at_causal_hold() -> None:
    rr = {(1, 2): (np.array([0.0, 0.15, 0.3]), np.array([1.0, 2.0, 3.0]))}
    times = np.array([-0.1, 0.0, 0.1, 0.2, 0.29, 0.31, 0.7])
    R = ranges_at(rr, [1, 2, 3], times, max_age_s=0.3)
    assert R.shape == (7, 3, 3)
    got = R[:, 0, 1]
    assert np.isnan(got[0])
    assert got[1:6].tolist() == [1.0, 1.0, 2.0, 2.0, 3.0]
    assert np.isnan(got[6])  # 0.4 s old
    assert np.array_equal(R[:, 1, 0], R[:, 0, 1], equal_nan=True)
    assert np.all(np.isnan(R[:, 2]))


def test_mocap_at_and_mean_ranges() -> None:
    t = np.array([0.0, 1.0, 2.0])
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 2, 0]])
    out = mocap_at(t, xyz, np.array([0.5, 1.5, 5.0]), max_gap_s=0.6)
    assert out[0].tolist() == [0.5, 0.0, 0.0] and out[1].tolist() == [1.5, 1.0, 0.0]
    assert np.isnan(out[2]).all()
    assert np.isnan(mocap_at(t, xyz, np.array([0.5]))).all()  # 0.5 s from the nearest sample > 0.1 s
    M = mean_ranges({(1, 3): (t, np.array([1.0, 9.0, 1.2]))}, [1, 2, 3])
    assert M[0, 2] == M[2, 0] == pytest.approx(1.2) and np.isnan(M[0, 1])


angles = st.floats(-np.pi, np.pi, allow_nan=False)
offs = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(angles, offs, offs, offs, st.integers(0, 2**31 - 1))
def test_rigid_align_recovers_transform(yaw: float, tx: float, ty: float, tz: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-5, 5, (12, 3))
    src[:, 2] = 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    dst = src @ R.T + np.array([tx, ty, tz])
    al = rigid_align(src, dst, dim=2)
    assert al.rms_m < 1e-9
    assert np.allclose(al.R, R, atol=1e-9) and np.allclose(al.t, [tx, ty, tz], atol=1e-9)
    assert np.linalg.det(al.R) == pytest.approx(1.0)
    # a mirrored source cannot be fitted by a proper rotation; the reflection RMS shows it
    mir = rigid_align(src * [1, -1, 1], dst, dim=2)
    assert mir.rms_reflected_m < 1e-9 < mir.rms_m


def test_rigid_align_3d_and_nan_rows() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(10, 3))
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    dst = src @ R.T + [1, 2, 3]
    src[4] = np.nan
    al = rigid_align(src, dst, dim=3)
    assert al.n_points == 9 and np.allclose(al.R, R) and al.rms_m < 1e-9
    with pytest.raises(ValueError, match="at least"):
        rigid_align(np.full((3, 3), np.nan), dst[:3])


def test_estimate_lag_recovers_synthetic_lag() -> None:
    from uwbledger.io.bags import Recording, estimate_lag

    rng = np.random.default_rng(3)
    tm = np.arange(0.0, 20.0, 1 / 60)
    a = np.stack([2 * np.cos(0.8 * tm), 2 * np.sin(0.5 * tm), np.zeros_like(tm)], axis=1)
    b = np.zeros_like(a)
    b[:, 0] = 4.0
    tr = np.sort(rng.uniform(1.0, 19.0, 150))
    lag = 0.15
    d = np.linalg.norm(mocap_at(tm, a, tr - lag) - mocap_at(tm, b, tr - lag), axis=1)
    rec = Recording("syn", {(1, 2): (tr, d + 0.3 + rng.normal(0, 0.02, len(tr)))}, {"A": (tm, a), "B": (tm, b)})
    got, sp_lag, sp0 = estimate_lag(rec, {1: "A", 2: "B"})
    assert abs(got - lag) <= 0.03 and sp_lag < sp0
    with pytest.raises(BagError, match="cannot be estimated"):
        estimate_lag(Recording("s", {(1, 2): (tr, d)}, {"A": (tm, b), "B": (tm, b + 1)}), {1: "A", 2: "B"})


def test_custom_topic_patterns(tmp_path: Path) -> None:
    """Another lab's naming: /ranges/<i>_<j> and /mocap/<body>; the defaults find nothing there."""
    from rosbags.rosbag2 import Writer

    ts = msgs.typestore()
    bag = tmp_path / "bag"
    with Writer(bag, version=8) as w:
        cr = w.add_connection("/ranges/4_2", msgs.RANGE, typestore=ts)
        cm = w.add_connection("/mocap/robot_a", msgs.POSE_STAMPED, typestore=ts)
        for k in range(3):
            t = 5.0 + 0.1 * k
            w.write(cr, int(t * 1e9), msgs.serialize(msgs.range_msg(t, "", 2.0 + k), msgs.RANGE))
            w.write(cm, int(t * 1e9), msgs.serialize(msgs.pose_stamped(t, "w", (1.0, 2.0, 0.0)), msgs.POSE_STAMPED))
    with pytest.raises(BagError, match="no range topics"):
        read_bag(bag)
    rec = read_bag(bag, TopicPatterns(ranges=r"^/ranges/(?P<i>\d+)_(?P<j>\d+)$", mocap=r"^/mocap/(?P<body>\w+)$"))
    assert list(rec.ranges) == [(2, 4)] and rec.ranges[(2, 4)][1].tolist() == [2.0, 3.0, 4.0]
    assert list(rec.mocap) == ["robot_a"]
    # receive-time clock instead of header stamps
    rec2 = read_bag(bag, TopicPatterns(ranges=r"^/ranges/(?P<i>\d+)_(?P<j>\d+)$"), time_source="receive")
    assert rec2.ranges[(2, 4)][0] == pytest.approx([5.0, 5.1, 5.2])
    with pytest.raises(BagError, match="time_source"):
        read_bag(bag, time_source="wall")


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0, 10, allow_nan=False), min_size=1, max_size=30, unique=True),
       st.lists(st.floats(-1, 11, allow_nan=False), min_size=1, max_size=20), st.floats(0.01, 2.0))
def test_ranges_at_matches_brute_force(stamps: list[float], ticks: list[float], age: float) -> None:
    t = np.array(sorted(stamps))
    r = np.arange(len(t), dtype=float) + 1.0
    got = ranges_at({(1, 2): (t, r)}, [1, 2], np.array(ticks), max_age_s=age)[:, 0, 1]
    for k, tk in enumerate(ticks):
        ok = (t <= tk) & (tk - t < age)
        want = r[ok][-1] if ok.any() and t[t <= tk][-1] == t[ok][-1] else np.nan
        assert (np.isnan(got[k]) and np.isnan(want)) or got[k] == want
