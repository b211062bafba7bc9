"""Live loop on ranges arriving over DDS equals the offline replay on the same ranges."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from uwbledger.io.bags import mapping_residuals, read_bag
from uwbledger.io.mapping import load_mapping
from uwbledger.ros2 import msgs
from uwbledger.ros2.bridge import Ros2Bridge
from uwbledger.session.live import LiveLoop
from uwbledger.session.replay import replay
from uwbledger.session.sinks import CallbackSink

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / ".." / "shared" / "data" / "tiers-shortbag"
MAPPING = ROOT / "examples" / "tiers-shortbag.toml"


def test_live_loop_matches_replay(tmp_path: Path) -> None:
    if not (BAG / "metadata.yaml").is_file():
        pytest.fail(f"the real recording is missing: expected it at {BAG}")
    from dataclasses import replace

    mp = replace(load_mapping(MAPPING), range_bias_from_uwb=False, range_bias_from_mocap=True)  # in-sample bias
    rec = read_bag(BAG, mp.topics)
    # offline: replay the first 6 s, keeping the UWB-frame estimates of each tick
    t0 = rec.t_start
    cut = {p: (t[t < t0 + 6.0], r[t < t0 + 6.0]) for p, (t, r) in rec.ranges.items()}
    short = type(rec)(rec.source, cut, {b: (t[t < t0 + 6.5], x[t < t0 + 6.5]) for b, (t, x) in rec.mocap.items()})
    offline: list[np.ndarray] = []
    replay(BAG, mp, tmp_path / "r", ledger="none", variants=("improved",), recording=short,
           sinks=[CallbackSink(lambda tick: offline.append(tick.chains["improved"].est.copy()))])
    # live: the same ranges published over DDS, the loop fed by a subscriber (fixed bias: no mocap live)
    bias = float(np.median([m for m, _ in mapping_residuals(short, mp.bodies).values()]))  # as the replay did
    mp_live = replace(mp, range_bias_m=bias, range_bias_from_mocap=False, range_bias_from_uwb=False)
    dom = 100 + (os.getpid() + 71) % 100
    with Ros2Bridge(dom) as pub, Ros2Bridge(dom) as sub:
        loop = LiveLoop(mp_live, sub, publish=False)
        samples = sorted((float(t), i, j, float(r)) for (i, j), (ts, rs) in cut.items() for t, r in zip(ts, rs))
        for (i, j) in cut:
            pub.writer(f"/uwb/tof/n_{i}/n_{j}/distance", msgs.RANGE)
        assert pub.wait_for_subscribers(5.0)
        for k, (t, i, j, r) in enumerate(samples):
            pub.publish(f"/uwb/tof/n_{i}/n_{j}/distance", msgs.RANGE, msgs.range_msg(t, f"n_{i}", r))
            if k % 100 == 99:
                loop.poll()
        pub.flush()
        deadline = time.monotonic() + 10
        while len(loop.results) < len(offline) - 2 and time.monotonic() < deadline:
            loop.poll()
            time.sleep(0.02)
    live = loop.estimates()
    n = min(len(live), len(offline))
    assert n >= len(offline) - 2 >= 20  # the live loop holds back the last ticks until later ranges arrive
    assert np.allclose(live[:n], np.array(offline[:n]), atol=1e-6)
    assert np.all(np.isfinite(live))


def test_ros2_live_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from uwbledger import cli

    # the shipped mapping calibrates its bias from the whole recording: a live run must be told the bias
    assert cli.main(["ros2", "live", "--mapping", str(MAPPING), "--duration", "0.1"]) == 2
    assert "--range-bias" in capsys.readouterr().err
    dom = 100 + (os.getpid() + 13) % 100
    assert cli.main(["ros2", "live", "--mapping", str(MAPPING), "--domain", str(dom), "--duration", "0.3",
                     "--range-bias", "0.36"]) == 0
    err = capsys.readouterr().err
    assert "listening for ranges of nodes [1, 2, 3, 4, 5, 6, 7, 8]" in err and "0 ticks" in err


def test_ros2_live_cli_on_ranges_from_another_process(capsys: pytest.CaptureFixture[str]) -> None:
    import subprocess
    import sys

    from uwbledger import cli

    if not (BAG / "metadata.yaml").is_file():
        pytest.fail(f"the real recording is missing: expected it at {BAG}")
    dom = 100 + (os.getpid() + 29) % 100
    env = {k: v for k, v in os.environ.items() if k != "CYCLONEDDS_URI"}
    peer = subprocess.Popen([sys.executable, str(Path(__file__).parents[1] / "ros2" / "dds_peer.py"), "tiers", str(dom),
                             str(BAG), "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        rc = cli.main(["ros2", "live", "--mapping", str(MAPPING), "--domain", str(dom), "--duration", "60",
                       "--ticks", "12", "--range-bias", "0.36"])
        out_peer, err_peer = peer.communicate(timeout=90)
    finally:
        if peer.poll() is None:
            peer.kill()
    assert rc == 0 and peer.returncode == 0, err_peer
    out = capsys.readouterr().out
    ticks = [ln for ln in out.splitlines() if ln.startswith("tick ")]
    # 4 s of ranges at 5 Hz, minus the start-up (every pair heard) and the held-back last window
    assert len(ticks) >= 12, out
    assert [int(ln.split()[1]) for ln in ticks] == list(range(len(ticks)))  # every tick printed once, in order
    assert all("active [1, 2," in ln for ln in ticks)  # frame nodes always active, k = 4


def test_ros2_live_serves_foxglove_and_stops_on_sigterm() -> None:
    import asyncio
    import json
    import re
    import signal
    import subprocess
    import sys

    import websockets

    dom = 100 + (os.getpid() + 41) % 100
    exe = Path(sys.executable).with_name("uwbledger")
    proc = subprocess.Popen([str(exe), "ros2", "live", "--mapping", str(MAPPING), "--domain", str(dom),
                             "--range-bias", "0.36", "--foxglove", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()
        m = re.fullmatch(r"Foxglove WebSocket on ws://127\.0\.0\.1:(\d+)\n", first)
        assert m, first
        assert proc.stderr.readline().startswith("listening for ranges of nodes [1, 2, 3, 4, 5, 6, 7, 8]")

        async def server_info() -> dict:
            async with websockets.connect(f"ws://127.0.0.1:{m.group(1)}", subprotocols=["foxglove.sdk.v1"]) as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 10))

        info = asyncio.run(server_info())
        assert info["op"] == "serverInfo" and info["name"] == "uwbledger"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert err.strip() == "uwbledger ros2: stopped by SIGTERM after 0 ticks" and out == ""
