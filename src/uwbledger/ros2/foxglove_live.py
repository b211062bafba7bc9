"""Live Foxglove view: a WebSocket server (foxglove-sdk) on 127.0.0.1 with a 3-D scene of the nodes.

Channels (Foxglove schemas, JSON-free protobuf encoding chosen by the SDK):

* ``/uwbledger/scene`` -- ``foxglove.SceneUpdate``: per node a sphere at its UWB
  estimate coloured by role (active: red, passive: blue, unknown: grey), a
  small translucent green sphere at its reference (mocap / ground truth) when
  known, and a text label ``n<id> active|passive``;
* ``/uwbledger/estimates`` and ``/uwbledger/references`` -- ``foxglove.PosesInFrame``.

Positions are metres in the frame named ``frame_id`` (``"uwb"``: node 1 at the
origin, node 2 on +x). Call :meth:`LiveView.update` once per tick (5 Hz), or
add a :class:`LiveViewSink` to a session; it refuses non-finite positions. Only
the loopback interface is served.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import foxglove
from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

ACTIVE = Color(r=0.84, g=0.15, b=0.16, a=1.0)
PASSIVE = Color(r=0.12, g=0.47, b=0.71, a=1.0)
UNKNOWN = Color(r=0.5, g=0.5, b=0.5, a=1.0)
REFERENCE = Color(r=0.17, g=0.63, b=0.17, a=0.5)
SCENE_TOPIC = "/uwbledger/scene"
EST_TOPIC = "/uwbledger/estimates"
REF_TOPIC = "/uwbledger/references"


def _pose(xyz: tuple[float, float, float]) -> Pose:
    return Pose(position=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _stamp(t_s: float) -> Timestamp:
    sec = int(math.floor(t_s))
    return Timestamp(sec, int(round((t_s - sec) * 1e9)) % 1_000_000_000)


def _check(name: str, pos: Mapping[int, tuple[float, float, float]]) -> None:
    for nid, xyz in pos.items():
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            raise ValueError(f"{name}: node {nid} has a non-finite or malformed position {xyz!r}; nothing published")


class LiveView:
    """Foxglove WebSocket server plus the scene channels. ``port=0`` picks a free port."""

    def __init__(self, port: int = 8765, *, frame_id: str = "uwb", name: str = "uwbledger") -> None:
        self.ctx = foxglove.Context()
        self.frame_id = frame_id
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.ctx)
        self.estimates = PosesInFrameChannel(EST_TOPIC, context=self.ctx)
        self.references = PosesInFrameChannel(REF_TOPIC, context=self.ctx)
        self.server = foxglove.start_server(name=name, host="127.0.0.1", port=port, context=self.ctx)
        self.ticks = 0

    @property
    def port(self) -> int:
        return int(self.server.port)

    def update(self, t_s: float, estimates: Mapping[int, tuple[float, float, float]],
               active: Mapping[int, bool] | None = None,
               references: Mapping[int, tuple[float, float, float]] | None = None) -> None:
        """Publish one tick: estimates (m), roles (node id -> active) and optional references (m)."""
        _check("estimates", estimates)
        if references:
            _check("references", references)
        ts = _stamp(t_s)
        log_ns = int(round(t_s * 1e9))
        ents = []
        for nid in sorted(estimates):
            xyz = estimates[nid]
            role = None if active is None or nid not in active else bool(active[nid])
            color = UNKNOWN if role is None else (ACTIVE if role else PASSIVE)
            spheres = [SpherePrimitive(pose=_pose(xyz), size=Vector3(x=0.25, y=0.25, z=0.25), color=color)]
            if references and nid in references:
                spheres.append(SpherePrimitive(pose=_pose(references[nid]), size=Vector3(x=0.15, y=0.15, z=0.15),
                                               color=REFERENCE))
            label = f"n{nid} " + ("?" if role is None else ("active" if role else "passive"))
            text = TextPrimitive(pose=_pose((xyz[0], xyz[1], xyz[2] + 0.3)), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=color, text=label)
            ents.append(SceneEntity(timestamp=ts, frame_id=self.frame_id, id=f"node{nid}", spheres=spheres,
                                    texts=[text]))
        self.scene.log(SceneUpdate(entities=ents), log_time=log_ns)
        self.estimates.log(PosesInFrame(timestamp=ts, frame_id=self.frame_id,
                                        poses=[_pose(estimates[n]) for n in sorted(estimates)]), log_time=log_ns)
        if references:
            self.references.log(PosesInFrame(timestamp=ts, frame_id=self.frame_id,
                                             poses=[_pose(references[n]) for n in sorted(references)]),
                                log_time=log_ns)
        self.ticks += 1

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LiveViewSink:
    """A session sink (:class:`uwbledger.session.loop.Sink`) showing each tick in ``view``: the primary
    chain's estimates, the roles it measured with, and the ground truth when known (metres)."""

    def __init__(self, view: LiveView, node_ids: Sequence[int]) -> None:
        self.view = view
        self.node_ids = tuple(node_ids)

    def on_tick(self, tick: Any) -> None:
        """``tick``: a :class:`~uwbledger.session.loop.SessionTick`."""
        ct = tick.primary
        est = {nid: tuple(float(v) for v in ct.est[a]) for a, nid in enumerate(self.node_ids)}
        used = set(ct.used_active)
        act = {nid: nid in used for nid in self.node_ids}
        ref = None
        if tick.truth is not None:
            ref = {nid: tuple(float(v) for v in tick.truth[a]) for a, nid in enumerate(self.node_ids)
                   if all(math.isfinite(float(v)) for v in tick.truth[a])}
        self.view.update(float(tick.t), est, act, ref)

    def finish(self) -> None:
        pass
