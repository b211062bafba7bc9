"""Live Foxglove view: a WebSocket server (foxglove-sdk) on 127.0.0.1 with a 3-D scene of the nodes.

Channels (Foxglove schemas, JSON-free protobuf encoding chosen by the SDK):

* ``/uwbledger/scene`` -- ``foxglove.SceneUpdate``: per node a sphere at its UWB
  estimate coloured by role (active: red, passive: blue, unknown: grey), a
  small translucent green sphere at its reference (mocap / ground truth) when
  known, and a text label ``n<id> active|passive``;
* ``/uwbledger/estimates`` and ``/uwbledger/references`` -- ``foxglove.PosesInFrame``.

Positions are metres in the frame named ``frame_id`` (``"uwb"``: node 1 at the
origin, node 2 on +x). Call :meth:`LiveView.update` once per tick (5 Hz); it
refuses non-finite positions. Only the loopback interface is served.
"""

from __future__ import annotations

import contextlib
import math
from typing import Callable, Iterator, Mapping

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

    def on_tick(self, node_ids: tuple[int, ...], frame_id: str | None = None):
        """A callback for the pipeline: ``cb(result, truth=None)`` with a :class:`~uwbledger.pipeline.loop.TickResult`.

        Publishes the primary chain's estimates and the roles it measured with.
        """
        def cb(result, truth=None) -> None:
            ct = next(iter(result.chains.values()))
            est = {nid: tuple(float(v) for v in ct.est[a]) for a, nid in enumerate(node_ids)}
            act = {nid: nid in set(ct.used_active) for nid in node_ids}
            ref = None
            if truth is not None:
                ref = {nid: tuple(float(v) for v in truth[a]) for a, nid in enumerate(node_ids)
                       if all(math.isfinite(float(v)) for v in truth[a])}
            self.update(float(result.t), est, act, ref)
        return cb

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def live_pipeline(view: LiveView, node_ids: tuple[int, ...], speed: float | None = None
                  ) -> Iterator[Callable[..., None]]:
    """Make ``uwbledger.pipeline.run.run_experiment`` report every tick to ``view`` while in the block
    (see :mod:`uwbledger.ros2.hooks`). ``speed``: pace the run at ``speed`` x real time (None: as fast as it computes)."""
    from uwbledger.ros2.hooks import realtime_pacer, tick_hook

    cb = view.on_tick(node_ids)
    cbs = [cb] if speed is None else [realtime_pacer(speed), cb]
    with tick_hook(*cbs):
        yield cb
