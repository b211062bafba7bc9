"""The relative frame of a team: which nodes define it, for any node ids and any team.

The active nodes are solved jointly in a relative frame fixed by two *frame
nodes*: the origin node at (0, 0) and the axis node on +x (the rest free, z
the known heights). The frame nodes must range at every tick, so they are
always active. They are either named (``frame_nodes = [origin, axis]``) or,
by rule, the two smallest ids among the always-active nodes. They may be
fixed (the lab's infrastructure: the frame is the room) or moving (a team
without infrastructure: the frame moves with them, and only frame-free,
per-tick rigidly fitted errors mean anything; :mod:`uwbledger.evaluation`).

A node declared fixed must not move in the reference data:
:func:`check_declared_fixed` says which did. Pure; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.errors import UwbledgerError

#: a node declared fixed may wander this much (m, max distance from its median) in the reference
FIXED_TOLERANCE_M = 0.05


class FrameError(UwbledgerError, ValueError):
    """The frame nodes are missing, not always active, or a node declared fixed moves."""


@dataclass(frozen=True)
class Frame:
    """The two frame nodes and how they were chosen."""

    origin: int
    axis: int
    rule: str  #: "named" or "two smallest always-active ids"
    moving: bool  #: at least one frame node is not declared fixed

    def statement(self) -> str:
        """One sentence for the summary: which nodes define the frame and whether it moves."""
        how = "named in the scenario" if self.rule == "named" else f"by rule: the {self.rule}"
        mov = ("it moves with them (no static node defines it: only frame-free errors are meaningful)"
               if self.moving else "both are fixed: the frame is the room's")
        return f"relative frame: node {self.origin} at the origin, node {self.axis} on +x ({how}); {mov}"


def resolve_frame(node_ids: Sequence[int], always_active: Sequence[int], fixed: Mapping[int, bool],
                  frame_nodes: Sequence[int] | None = None) -> Frame:
    """The frame of a team: ``frame_nodes`` (origin, axis) if given, else the two smallest always-active ids.

    Raises :class:`FrameError` naming the problem (unknown or duplicate ids,
    frame nodes that are not always active, fewer than two candidates).
    """
    ids = [int(i) for i in node_ids]
    always = [int(a) for a in always_active]
    if frame_nodes is not None:
        fr = [int(f) for f in frame_nodes]
        if len(fr) != 2 or fr[0] == fr[1]:
            raise FrameError(f"frame_nodes must be two different node ids (origin, +x axis), got {list(frame_nodes)}")
        unknown = [f for f in fr if f not in ids]
        if unknown:
            raise FrameError(f"frame_nodes: node(s) {unknown} are not nodes of the team {ids}")
        passive = [f for f in fr if f not in always]
        if passive:
            raise FrameError(f"frame_nodes {fr}: node(s) {passive} must also be in roles.always_active "
                             f"(the frame nodes range at every tick)")
        rule = "named"
    else:
        if len(always) < 2:
            raise FrameError(f"no frame: name roles.frame_nodes = [origin, axis] or list at least two nodes in "
                             f"roles.always_active (got {always})")
        fr = sorted(always)[:2]
        rule = "two smallest always-active ids"
    return Frame(fr[0], fr[1], rule, not (fixed.get(fr[0], False) and fixed.get(fr[1], False)))


def frame_order(active_ids: Sequence[int], frame: Frame) -> list[int]:
    """The active ids with the origin node first, the axis node second, the rest ascending."""
    act = [int(a) for a in active_ids]
    missing = [f for f in (frame.origin, frame.axis) if f not in act]
    if missing:
        raise FrameError(f"frame node(s) {missing} are not active at this tick (active: {sorted(act)})")
    rest = sorted(a for a in act if a not in (frame.origin, frame.axis))
    return [frame.origin, frame.axis, *rest]


def check_declared_fixed(node_ids: Sequence[int], fixed_ids: Sequence[int], reference_xy: ArrayLike,
                         valid: ArrayLike | None = None, tol_m: float = FIXED_TOLERANCE_M) -> None:
    """Raise :class:`FrameError` if a node declared fixed moves in the reference (T, n, 2) metres.

    Moving: some valid sample farther than ``tol_m`` from the node's median position.
    """
    ids = [int(i) for i in node_ids]
    X = np.asarray(reference_xy, float)[..., :2]
    v = np.isfinite(X).all(-1) if valid is None else np.asarray(valid, bool) & np.isfinite(X).all(-1)
    moving = []
    for f in fixed_ids:
        if int(f) not in ids:
            raise FrameError(f"node {f} declared fixed is not a node of the team {ids}")
        a = ids.index(int(f))
        pts = X[v[:, a], a]
        if len(pts) < 2:
            continue
        dev = float(np.max(np.hypot(*(pts - np.median(pts, axis=0)).T)))
        if dev > tol_m:
            moving.append(f"{f} ({dev:.2f} m)")
    if moving:
        raise FrameError(f"node(s) declared fixed move in the reference data: {', '.join(moving)} farther than "
                         f"{tol_m:g} m from their median position; declare them fixed = false")
