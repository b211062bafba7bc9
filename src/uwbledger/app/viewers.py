"""What ``run`` and ``replay`` share on the command line: the default output folder and the viewer sinks."""

from __future__ import annotations

import contextlib
import datetime as _dt
import sys
from pathlib import Path
from typing import Callable, Sequence


def default_out_dir(name: str) -> Path:
    """``runs/<name>-<UTC time>`` under the current folder."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{name}-{stamp}"


def viewer_sinks(stack: contextlib.ExitStack, node_ids: Sequence[int], *, live_port: int | None,
                 ros2_domain: int | None, pace: float | None = None, ros2_wait_s: float = 0.0,
                 warn: Callable[[str], None] | None = None) -> list:
    """The session sinks of ``--live [PORT]`` (Foxglove WebSocket on 127.0.0.1), ``--ros2 DOMAIN`` (DDS,
    loopback) and pacing at ``pace`` x real time (``warn`` gets one line if it cannot keep up); their
    servers are closed by ``stack``."""
    from uwbledger.session.sinks import RealtimePacer

    sinks: list = [RealtimePacer(pace, warn=warn)] if pace is not None else []
    if live_port is not None:
        from uwbledger.ros2.foxglove_live import LiveView, LiveViewSink

        view = stack.enter_context(LiveView(port=live_port))
        print(f"Foxglove WebSocket on ws://127.0.0.1:{view.port}", file=sys.stderr, flush=True)
        sinks.append(LiveViewSink(view, node_ids))
    if ros2_domain is not None:
        from uwbledger.ros2.bridge import BridgeSink, Ros2Bridge

        bridge = stack.enter_context(Ros2Bridge(ros2_domain))
        sinks.append(BridgeSink(bridge, node_ids))  # creates the writers
        if ros2_wait_s > 0:
            bridge.wait_for_subscribers(ros2_wait_s, any_writer=True)  # DDS discovery before tick 0
    return sinks
