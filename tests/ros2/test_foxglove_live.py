"""Foxglove live view: a websocket client on loopback sees the channels and decodes the scene."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
from pathlib import Path

import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from uwbledger import cli
from uwbledger.ros2.foxglove_live import EST_TOPIC, REF_TOPIC, SCENE_TOPIC, LiveView, LiveViewSink


def _decoder(channel: dict):
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _connect(port: int):
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
    chans = {}
    while not chans:
        m = json.loads(await asyncio.wait_for(ws.recv(), 5))
        if m["op"] == "advertise":
            chans = {c["topic"]: c for c in m["channels"]}
    return ws, chans


async def _next_binary(ws) -> bytes:
    while True:
        m = await asyncio.wait_for(ws.recv(), 5)
        if isinstance(m, bytes):
            return m


def test_scene_coloured_by_role() -> None:
    async def main() -> None:
        with LiveView(port=0) as view:
            ws, chans = await _connect(view.port)
            assert {SCENE_TOPIC, EST_TOPIC, REF_TOPIC} <= set(chans)
            assert chans[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": chans[SCENE_TOPIC]["id"]}]}))
            await asyncio.sleep(0.3)
            view.update(12.5, {1: (0.0, 0.0, 0.0), 2: (3.4, 0.0, 0.0), 3: (1.0, 2.0, 0.1)},
                        {1: True, 2: True, 3: False}, {3: (1.1, 2.1, 0.1)})
            raw = await _next_binary(ws)
            await ws.close()
        op, sub, log_ns = struct.unpack_from("<BIQ", raw)
        assert (op, sub, log_ns) == (1, 7, 12_500_000_000)
        scene = _decoder(chans[SCENE_TOPIC]).FromString(raw[13:])
        ents = {e.id: e for e in scene.entities}
        assert set(ents) == {"node1", "node2", "node3"}
        assert ents["node1"].spheres[0].color.r > 0.8 and ents["node3"].spheres[0].color.b > 0.7
        assert ents["node3"].texts[0].text == "n3 passive" and ents["node1"].texts[0].text == "n1 active"
        assert len(ents["node3"].spheres) == 2 and ents["node3"].spheres[1].pose.position.x == pytest.approx(1.1)
        assert ents["node2"].spheres[0].pose.position.x == pytest.approx(3.4)
        assert ents["node1"].frame_id == "uwb"

    asyncio.run(main())


def test_refuses_nan() -> None:
    with LiveView(port=0) as view:
        with pytest.raises(ValueError, match="non-finite"):
            view.update(0.0, {1: (float("nan"), 0.0, 0.0)})
        assert view.ticks == 0


def test_run_live_streams_every_tick(tmp_path: Path) -> None:
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    sc = load_scenario("paper")

    async def main() -> int:
        with LiveView(port=0) as view:
            ws, chans = await _connect(view.port)
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": chans[SCENE_TOPIC]["id"]}]}))
            await asyncio.sleep(0.3)
            await asyncio.to_thread(run_experiment, sc, tmp_path / "run", ledger="none", duration_s=3.0,
                                    sinks=[LiveViewSink(view, sc.node_ids)])
            got = 0
            try:
                while got < 15:
                    await _next_binary(ws)
                    got += 1
            except asyncio.TimeoutError:
                pass
            await ws.close()
            assert view.ticks == 15
            return got

    assert asyncio.run(main()) == 15


def test_run_cli_writes_mcap(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path / "run"
    assert cli.main(["run", "--ledger", "none", "--duration", "3", "--out", str(out), "--mcap", "--bag-out",
                     "--quiet"]) == 0
    counts: dict[str, int] = {}
    ranges = []
    with open(out / "run.mcap", "rb") as fh:
        for schema, channel, msg, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[schema.name] = counts.get(schema.name, 0) + 1
            if schema.name == "geometry_msgs/msg/PoseStamped":
                assert m.header.frame_id == "uwb"
            if schema.name == "sensor_msgs/msg/Range":
                ranges.append((channel.topic, msg.log_time, m.range))
    n_ranges = counts.pop("sensor_msgs/msg/Range")
    assert counts == {"geometry_msgs/msg/PoseStamped": 15 * 8 * 2, "uwbledger_msgs/msg/Roles": 15 * 2,
                      "visualization_msgs/msg/MarkerArray": 15}
    # the simulated exchanges: f_uwb_max_hz = 200 exchanges/s over 3 s, between active pairs only
    assert 540 <= n_ranges <= 615
    assert {t for t, _, _ in ranges} <= {f"/uwb/tof/n_{i}/n_{j}/distance" for i in range(1, 9) for j in range(i + 1, 9)}
    assert all(0.0 < r < 15.0 for _, _, r in ranges)
    assert (out / "rosbag2" / "metadata.yaml").is_file()


def test_realtime_pacer_sleeps_to_the_run_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    """The pacer asks to sleep the run time not yet elapsed (a fake clock; no wall-clock assertion)."""
    import time as _time
    from types import SimpleNamespace

    from uwbledger.session.sinks import RealtimePacer

    now = [100.0]
    slept: list[float] = []
    monkeypatch.setattr(_time, "monotonic", lambda: now[0])
    monkeypatch.setattr(_time, "sleep", lambda s: slept.append(s))
    pace = RealtimePacer(2.0)
    pace.on_tick(SimpleNamespace(t=0.2))  # first tick sets the origin
    now[0] = 100.05
    pace.on_tick(SimpleNamespace(t=0.4))  # 0.2 s of run at 2x = 0.1 s wall; 0.05 elapsed
    now[0] = 100.5
    pace.on_tick(SimpleNamespace(t=0.6))  # behind schedule: no sleep
    assert slept == [pytest.approx(0.05)]
    with pytest.raises(ValueError):
        RealtimePacer(0.0)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_run_cli_live_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = _free_port()
    rc = cli.main(["run", "--ledger", "none", "--duration", "3", "--out", str(tmp_path / "r"), "--quiet",
                   "--live", str(port), "--live-speed", "1000"])
    err = capsys.readouterr().err
    assert rc == 0 and f"Foxglove WebSocket on ws://127.0.0.1:{port}" in err
    assert cli.main(["run", "--ledger", "none", "--duration", "3", "--out", str(tmp_path / "s"), "--quiet",
                     "--live", str(port), "--live-speed", "0"]) == 2
    assert "--live-speed" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
