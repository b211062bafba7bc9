"""ROS 2 bridge over DDS (cyclonedds): publish positions and roles, subscribe to UWB ranges.

No rclpy needed: we speak the ROS 2 rmw conventions directly on DDS, so any
ROS 2 (Iron/Jazzy or newer) node with an rmw on the same domain sees our
topics as ordinary ROS topics:

* DDS topic ``rt/<ros topic without leading slash>`` (e.g. ``/uwbledger/n_3/pose``
  is DDS topic ``rt/uwbledger/n_3/pose``),
* DDS type ``<pkg>::msg::dds_::<Type>_``, final structs encoded as XCDR1 (see
  :mod:`uwbledger.ros2.dds_types`),
* ROS 2 default QoS (reliable, volatile, keep last 10),
* the REP-2016 type hash in the endpoint's user data, ``typehash=RIHS01_<hex>;``.

Published (ROS names): ``/uwbledger/n_<id>/pose`` (UWB estimate,
``geometry_msgs/msg/PoseStamped``, frame ``uwb``: node 1 at origin, node 2 on +x,
metres), ``/uwbledger/n_<id>/reference`` (motion-capture reference, same type),
``/uwbledger/roles`` (``uwbledger_msgs/msg/Roles``). Subscribed:
``/uwb/tof/n_<i>/n_<j>/distance`` (``sensor_msgs/msg/Range``, the TIERS lab
convention), one topic per pair since DDS has no topic wildcards.

Network: :func:`loopback_config` keeps all traffic on 127.0.0.1 (multicast off,
unicast discovery to localhost); pass ``config=None`` to use the environment's
``CYCLONEDDS_URI`` instead.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from uwbledger.ros2 import msgs

try:
    from cyclonedds.core import Listener
    from cyclonedds.domain import Domain, DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
except ImportError as exc:  # pragma: no cover - only on installs without the ros2 extra
    raise ImportError(
        f"uwbledger.ros2.bridge needs cyclonedds (pip install 'uwbledger[ros2]'): {exc}"
    ) from exc


def loopback_config(max_participants: int = 20) -> str:
    """Cyclone DDS XML that confines discovery and data to the loopback interface."""
    return (
        "<CycloneDDS><Domain Id=\"any\"><General>"
        "<Interfaces><NetworkInterface address=\"127.0.0.1\"/></Interfaces>"
        "<AllowMulticast>false</AllowMulticast></General>"
        "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
        f"<MaxAutoParticipantIndex>{max_participants}</MaxAutoParticipantIndex>"
        "<Peers><Peer Address=\"127.0.0.1\"/></Peers></Discovery>"
        "</Domain></CycloneDDS>"
    )


_DOMAINS: dict[int, tuple[str, Any]] = {}
_DOMAINS_LOCK = threading.Lock()


def _domain(domain_id: int, config: str) -> Any:
    """One configured Cyclone domain per id and process (Cyclone refuses a second one while the first lives)."""
    with _DOMAINS_LOCK:
        have = _DOMAINS.get(domain_id)
        if have is not None:
            if have[0] != config:
                raise RuntimeError(f"DDS domain {domain_id} is already configured differently in this process")
            return have[1]
        dom = Domain(domain_id, config)
        _DOMAINS[domain_id] = (config, dom)
        return dom


def dds_topic(ros_topic: str) -> str:
    """ROS topic name -> DDS topic name (``/a/b`` -> ``rt/a/b``)."""
    if not ros_topic.startswith("/"):
        raise ValueError(f"ROS topic names passed here must be absolute, got {ros_topic!r}")
    return "rt" + ros_topic


def ros2_qos(msgtype: str, depth: int = 10) -> Qos:
    """ROS 2 default QoS plus XCDR1 data representation and the type hash in user data."""
    return Qos(
        Policy.Reliability.Reliable(max_blocking_time=100_000_000),
        Policy.Durability.Volatile,
        Policy.History.KeepLast(depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
        Policy.Userdata(data=f"typehash={msgs.type_hash(msgtype)};".encode()),
    )


class RawDataReader(DataReader):
    """DataReader that can also hand out the CDR payload exactly as received."""

    def take_raw(self, n: int = 64) -> list[bytes]:
        from cyclonedds._clayer import ddspy_take  # the binding's own take, without deserialising
        from cyclonedds.sub import InstanceState, SampleState, ViewState

        ret = ddspy_take(self._ref, SampleState.Any | ViewState.Any | InstanceState.Any, n)
        if isinstance(ret, int):
            raise RuntimeError(f"dds take failed with code {ret}")
        return [bytes(data) for data, info in ret if info.valid_data]


@dataclass(frozen=True)
class RangeSample:
    i: int  #: node id (first in the topic name)
    j: int  #: node id (second)
    t_s: float  #: header stamp, seconds
    range_m: float  #: metres


class Ros2Bridge:
    """Publisher of positions/roles and subscriber of ranges on one DDS domain.

    ``config`` is a Cyclone DDS XML string (default: :func:`loopback_config`);
    ``None`` uses ``CYCLONEDDS_URI`` / Cyclone's defaults.
    """

    def __init__(self, domain_id: int = 0, *, config: str | None = "loopback", frame_id: str = "uwb") -> None:
        if config == "loopback":
            config = loopback_config()
        self._domain = _domain(domain_id, config) if config is not None else None
        self.participant = DomainParticipant(domain_id)
        self.frame_id = frame_id
        self._topics: dict[str, Topic] = {}
        self._writers: dict[str, DataWriter] = {}
        self._readers: list[RawDataReader] = []
        self._lock = threading.Lock()
        self._ranges: list[RangeSample] = []
        self._history: list[RangeSample] = []

    # -- publishing ----------------------------------------------------------
    def _topic(self, ros_topic: str, msgtype: str) -> Topic:
        name = dds_topic(ros_topic)
        if name not in self._topics:
            self._topics[name] = Topic(self.participant, name, msgs.dds_types().for_msgtype(msgtype),
                                       qos=ros2_qos(msgtype))
        return self._topics[name]

    def writer(self, ros_topic: str, msgtype: str) -> DataWriter:
        name = dds_topic(ros_topic)
        if name not in self._writers:
            self._writers[name] = DataWriter(self.participant, self._topic(ros_topic, msgtype), qos=ros2_qos(msgtype))
        return self._writers[name]

    def publish(self, ros_topic: str, msgtype: str, msg: Any) -> None:
        """Publish a rosbags message object (from :mod:`uwbledger.ros2.msgs`) on a ROS topic."""
        self.writer(ros_topic, msgtype).write(msgs.to_dds(msg, msgtype))

    def wait_for_subscribers(self, timeout_s: float = 1.0, *, any_writer: bool = False) -> bool:
        """Wait until every writer (or, with ``any_writer``, one) has a matched reader, at most ``timeout_s``."""
        import time

        deadline = time.monotonic() + timeout_s
        check = any if any_writer else all
        while time.monotonic() < deadline:
            if self._writers and check(w.get_matched_subscriptions() for w in self._writers.values()):
                return True
            time.sleep(0.01)
        return False

    def flush(self, timeout_s: float = 2.0) -> None:
        """Block until reliable writers' samples are acknowledged by matched readers (at most ``timeout_s`` each)."""
        for w in self._writers.values():
            if w.get_matched_subscriptions():
                w.wait_for_acks(int(timeout_s * 1e9))

    def publish_positions(self, t_s: float, positions: dict[int, tuple[float, float, float]], *,
                          kind: str = "pose") -> None:
        """Positions (metres, frame ``self.frame_id``) per node id on ``/uwbledger/n_<id>/<kind>``."""
        if kind not in ("pose", "reference"):
            raise ValueError(f"kind must be 'pose' or 'reference', got {kind!r}")
        for nid, xyz in positions.items():
            if not all(map(_finite, xyz)):
                raise ValueError(f"node {nid}: refusing to publish a non-finite position {xyz}")
            self.publish(f"/uwbledger/n_{nid}/{kind}", msgs.POSE_STAMPED, msgs.pose_stamped(t_s, self.frame_id, xyz))

    def publish_roles(self, t_s: float, tick: int, active: dict[int, bool], cost: float, source: str = "uwb",
                      ledger_tx: str = "") -> None:
        ids = sorted(active)
        self.publish("/uwbledger/roles", msgs.ROLES_TYPE,
                     msgs.roles_msg(t_s, self.frame_id, tick, ids, [active[i] for i in ids], cost, source, ledger_tx))

    # -- subscribing ---------------------------------------------------------
    def subscribe_ranges(self, node_ids: Iterable[int], *, both_orders: bool = True,
                         pattern: str = "/uwb/tof/n_{i}/n_{j}/distance",
                         on_range: Callable[[RangeSample], None] | None = None) -> None:
        """Subscribe to ``sensor_msgs/Range`` on every pair topic (``i<j``, and ``j<i`` if ``both_orders``)."""
        ids = sorted(set(int(n) for n in node_ids))
        pairs = list(itertools.combinations(ids, 2))
        if both_orders:
            pairs += [(j, i) for i, j in pairs]
        for i, j in pairs:
            topic = self._topic(pattern.format(i=i, j=j), msgs.RANGE)
            # deeper reader history than ROS's default 10, so bursts are not dropped before the listener runs
            self._readers.append(RawDataReader(self.participant, topic, qos=ros2_qos(msgs.RANGE, depth=200),
                                               listener=Listener(on_data_available=self._make_cb(i, j, on_range))))

    def _make_cb(self, i: int, j: int, on_range: Callable[[RangeSample], None] | None):
        def cb(reader: RawDataReader) -> None:
            for raw in reader.take_raw():
                m = msgs.deserialize(raw, msgs.RANGE)
                t = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                if not _finite(m.range) or m.range < 0:
                    continue  # never let a NaN/negative range through
                s = RangeSample(i, j, t, float(m.range))
                with self._lock:
                    self._ranges.append(s)
                if on_range is not None:
                    on_range(s)
        return cb

    def take_ranges(self) -> list[RangeSample]:
        """Ranges received since the last call (thread-safe)."""
        with self._lock:
            out, self._ranges = self._ranges, []
        self._history.extend(out)
        return out

    def recording(self, keep_s: float = 10.0):
        """Everything received in the last ``keep_s`` seconds (header clock) as a :class:`uwbledger.io.bags.Recording`.

        Feed it to :func:`uwbledger.io.recorded.tick_measurements` to run the
        pipeline on live ranges. Pairs are normalised to ``i < j``.
        """
        import numpy as np

        from uwbledger.io.bags import Recording

        self.take_ranges()
        if self._history:
            newest = max(s.t_s for s in self._history)
            self._history = [s for s in self._history if s.t_s > newest - keep_s]
        by_pair: dict[tuple[int, int], list[tuple[float, float]]] = {}
        for s in self._history:
            by_pair.setdefault((min(s.i, s.j), max(s.i, s.j)), []).append((s.t_s, s.range_m))
        ranges = {}
        for pair, rows in sorted(by_pair.items()):
            a = np.array(sorted(set(rows)), dtype=np.float64)
            ranges[pair] = (a[:, 0].copy(), a[:, 1].copy())
        return Recording("dds", ranges, {})

    def close(self) -> None:
        self._readers.clear()
        self._writers.clear()
        self._topics.clear()
        self.participant = None  # type: ignore[assignment]
        self._domain = None

    def __enter__(self) -> "Ros2Bridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BridgeSink:
    """A session sink (:class:`uwbledger.session.loop.Sink`) publishing each tick through ``bridge``:
    the primary chain's estimates (``pose``), the ground truth (``reference``, when known) and the
    roles allocated for the next tick. The writers are created here, so DDS discovery runs while
    the first tick is computed."""

    def __init__(self, bridge: Ros2Bridge, node_ids: Iterable[int]) -> None:
        self.bridge = bridge
        self.ids = [int(n) for n in node_ids]
        for nid in self.ids:
            bridge.writer(f"/uwbledger/n_{nid}/pose", msgs.POSE_STAMPED)
            bridge.writer(f"/uwbledger/n_{nid}/reference", msgs.POSE_STAMPED)
        bridge.writer("/uwbledger/roles", msgs.ROLES_TYPE)

    def on_tick(self, tick: Any) -> None:
        """``tick``: a :class:`~uwbledger.session.loop.SessionTick` (positions metres, UWB frame)."""
        ct = tick.primary
        t = float(tick.t)
        ids = self.ids
        self.bridge.publish_positions(t, {nid: tuple(float(v) for v in ct.est[a]) for a, nid in enumerate(ids)})
        if tick.truth is not None:
            ref = {nid: tuple(float(v) for v in tick.truth[a]) for a, nid in enumerate(ids)
                   if all(_finite(float(v)) for v in tick.truth[a])}
            self.bridge.publish_positions(t, ref, kind="reference")
        nxt = set(ct.next_active)
        self.bridge.publish_roles(t, int(tick.tick), {nid: nid in nxt for nid in ids}, ct.cost, "uwb",
                                 ct.ledger_tx)

    def finish(self) -> None:
        pass


def _finite(v: float) -> bool:
    return v == v and v not in (float("inf"), float("-inf"))
