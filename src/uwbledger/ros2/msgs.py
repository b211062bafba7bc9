"""ROS 2 message definitions used by uwbledger, for DDS (cyclonedds) and for rosbags/MCAP.

Standard types: ``builtin_interfaces/msg/Time``, ``std_msgs/msg/Header``,
``geometry_msgs/msg/{Point,Quaternion,Pose,PoseStamped}``,
``sensor_msgs/msg/Range``. Our own: ``uwbledger_msgs/msg/Roles`` (definition in
:data:`ROLES_MSG`, documented in ``docs/ecosystem.md``).

The DDS side follows the ROS 2 rmw conventions so an ``rclpy`` node on the same
DDS domain interoperates: type names ``<pkg>::msg::dds_::<Type>_``, plain
*final* structs encoded as XCDR1 (classic CDR, little endian), which is exactly
what ``rosbags``' ``serialize_cdr`` produces. Type hashes (REP-2016 ``RIHS01``)
are computed by ``rosbags`` (``Typestore.hash_rihs01``) from the same
definitions; for the standard types they equal the hashes published by ROS 2
Jazzy.

This module imports cyclonedds lazily (:func:`dds_types`) so the ``io`` room can
use the message definitions without the ``ros2`` extra installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

#: ROS 2 .msg definition of the role allocation message (one per 5 Hz tick).
ROLES_MSG = """\
# Active/passive UWB role allocation of one tick of the 5 Hz loop (uwbledger).
# node_ids[i] has role roles[i]; the arrays have the same length.
uint8 ROLE_PASSIVE=0
uint8 ROLE_ACTIVE=1

std_msgs/Header header   # stamp: tick time; frame_id: frame of the positions used
uint32 tick              # tick index since the start of the run
uint16[] node_ids        # 1-based UWB node ids, as on the ledger
uint8[] roles            # ROLE_ACTIVE (two-way ranging) or ROLE_PASSIVE (TDoA listener)
float64 cost             # value of the allocation's cost function (cost's own units)
string source            # positions the allocation was computed from: "uwb" or "mocap"
string ledger_tx         # ledger transaction id that recorded it ("" if not recorded)
"""

ROLES_TYPE = "uwbledger_msgs/msg/Roles"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
RANGE = "sensor_msgs/msg/Range"

ROLE_PASSIVE = 0
ROLE_ACTIVE = 1
#: sensor_msgs/Range.radiation_type: ROS defines only ULTRASOUND (0) and INFRARED (1), no UWB;
#: the TIERS recording stores 0, and so do we (documented in docs/ecosystem.md).
RADIATION_TYPE_UWB = 0


@lru_cache(maxsize=1)
def typestore():
    """A rosbags typestore (ROS 2 Jazzy message layouts, the target distro) with ``uwbledger_msgs/msg/Roles`` registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(ROLES_MSG, ROLES_TYPE))
    return ts


def type_hash(msgtype: str) -> str:
    """REP-2016 type description hash, e.g. ``RIHS01_10f3...`` for ``geometry_msgs/msg/PoseStamped``."""
    return typestore().hash_rihs01(msgtype)


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_`` (rmw naming)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def msgdef_text(msgtype: str) -> str:
    """Concatenated ros2msg definition text (with dependencies), as MCAP ``ros2msg`` schemas carry."""
    ts = typestore()
    text, _ = ts.generate_msgdef(msgtype, ros_version=2)
    return text


# --- rosbags message constructors (seconds/metres in, ROS messages out) ---------


def _stamp(t_s: float):
    ts = typestore()
    Time = ts.types["builtin_interfaces/msg/Time"]
    sec = int(t_s // 1)
    nsec = int(round((t_s - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return Time(sec=sec, nanosec=nsec)


def header(t_s: float, frame_id: str):
    ts = typestore()
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(t_s), frame_id=frame_id)


def pose_stamped(t_s: float, frame_id: str, xyz: tuple[float, float, float]):
    """PoseStamped at time ``t_s`` (s) with position ``xyz`` (m) and identity orientation."""
    ts = typestore()
    T = ts.types
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return T[POSE_STAMPED](header=header(t_s, frame_id), pose=pose)


def range_msg(t_s: float, frame_id: str, range_m: float, *, min_range: float = 0.0, max_range: float = 100.0,
              field_of_view: float = 0.0, variance: float = 0.0):
    """sensor_msgs/Range (ROS 2 Jazzy layout, with ``variance`` in m^2; 0 = unknown) for one UWB range (m)."""
    ts = typestore()
    return ts.types[RANGE](
        header=header(t_s, frame_id), radiation_type=RADIATION_TYPE_UWB, field_of_view=float(field_of_view),
        min_range=float(min_range), max_range=float(max_range), range=float(range_m), variance=float(variance),
    )


def roles_msg(t_s: float, frame_id: str, tick: int, node_ids: list[int], active: list[bool], cost: float,
              source: str, ledger_tx: str = ""):
    import numpy as np

    ts = typestore()
    return ts.types[ROLES_TYPE](
        header=header(t_s, frame_id), tick=int(tick), node_ids=np.asarray(node_ids, dtype=np.uint16),
        roles=np.asarray([ROLE_ACTIVE if a else ROLE_PASSIVE for a in active], dtype=np.uint8),
        cost=float(cost), source=str(source), ledger_tx=str(ledger_tx),
    )


def serialize(msg: Any, msgtype: str) -> bytes:
    """CDR (little endian, with the 4-byte encapsulation header) via rosbags."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str) -> Any:
    return typestore().deserialize_cdr(data, msgtype)


# --- cyclonedds IDL equivalents ---------------------------------------------------


@dataclass(frozen=True)
class DdsTypes:
    Time: type
    Header: type
    Point: type
    Quaternion: type
    Pose: type
    PoseStamped: type
    Range: type
    Roles: type

    def for_msgtype(self, msgtype: str) -> type:
        return {POSE_STAMPED: self.PoseStamped, RANGE: self.Range, ROLES_TYPE: self.Roles}[msgtype]


@lru_cache(maxsize=1)
def dds_types() -> DdsTypes:
    """cyclonedds IdlStruct classes equivalent to the ROS 2 IDL of each message.

    Defined in :mod:`uwbledger.ros2.dds_types` (needs the ``ros2`` extra).
    """
    from uwbledger.ros2 import dds_types as m

    return DdsTypes(m.Time, m.Header, m.Point, m.Quaternion, m.Pose, m.PoseStamped, m.Range, m.Roles)


def to_dds(msg: Any, msgtype: str) -> Any:
    """Convert a rosbags message object into the equivalent cyclonedds object."""
    D = dds_types()

    def hdr(h):
        return D.Header(stamp=D.Time(sec=int(h.stamp.sec), nanosec=int(h.stamp.nanosec)), frame_id=h.frame_id)

    if msgtype == POSE_STAMPED:
        p, o = msg.pose.position, msg.pose.orientation
        return D.PoseStamped(header=hdr(msg.header), pose=D.Pose(
            position=D.Point(x=p.x, y=p.y, z=p.z), orientation=D.Quaternion(x=o.x, y=o.y, z=o.z, w=o.w)))
    if msgtype == RANGE:
        return D.Range(header=hdr(msg.header), radiation_type=int(msg.radiation_type),
                       field_of_view=float(msg.field_of_view), min_range=float(msg.min_range),
                       max_range=float(msg.max_range), range=float(msg.range),
                       variance=float(getattr(msg, 'variance', 0.0)))
    if msgtype == ROLES_TYPE:
        return D.Roles(header=hdr(msg.header), tick=int(msg.tick), node_ids=[int(v) for v in msg.node_ids],
                       roles=[int(v) for v in msg.roles], cost=float(msg.cost), source=msg.source,
                       ledger_tx=msg.ledger_tx)
    raise ValueError(f"no DDS mapping for message type {msgtype!r}")


def from_dds(obj: Any, msgtype: str) -> Any:
    """Convert a cyclonedds object back into a rosbags message (via its CDR bytes)."""
    return deserialize(obj.serialize(), msgtype)


MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
#: RGBA of a node's sphere by role (active red, passive blue), as in the report and the live view
ROLE_RGBA = {True: (0.84, 0.15, 0.16, 1.0), False: (0.12, 0.47, 0.71, 1.0)}


def role_markers(t_s: float, frame_id: str, positions: dict[int, tuple[float, float, float]],
                 active: dict[int, bool], *, lifetime_s: float = 0.5):
    """``visualization_msgs/MarkerArray``: per node a sphere (0.25 m) coloured by role and a text label.

    Marker ids: ``node id`` for the sphere (namespace ``nodes``), the same id in
    namespace ``labels`` for the text. Positions metres in ``frame_id``.
    """
    import numpy as np

    ts = typestore()
    T = ts.types
    Marker = T["visualization_msgs/msg/Marker"]
    hdr = header(t_s, frame_id)
    life = T["builtin_interfaces/msg/Duration"](sec=int(lifetime_s), nanosec=int(round((lifetime_s % 1) * 1e9)))
    empty_img = T["sensor_msgs/msg/CompressedImage"](header=header(0.0, ""), format="", data=np.zeros(0, np.uint8))
    mesh = T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8))
    out = []
    for nid in sorted(positions):
        x, y, z = (float(v) for v in positions[nid])
        role = bool(active.get(nid, False))
        r, g, b, a = ROLE_RGBA[role]
        color = T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a)
        for ns, typ, dz, scale, text in (("nodes", 2, 0.0, 0.25, ""),
                                         ("labels", 9, 0.3, 0.2, f"n{nid} {'active' if role else 'passive'}")):
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z + dz),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            out.append(Marker(
                header=hdr, ns=ns, id=int(nid), type=typ, action=0, pose=pose,
                scale=T["geometry_msgs/msg/Vector3"](x=scale, y=scale, z=scale), color=color, lifetime=life,
                frame_locked=False, points=[], colors=[], texture_resource="", texture=empty_img,
                uv_coordinates=[], text=text, mesh_resource="", mesh_file=mesh, mesh_use_embedded_materials=False))
    return T[MARKER_ARRAY](markers=out)
