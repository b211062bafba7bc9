"""SIGINT / SIGTERM during ``uwbledger run`` end the loop at a tick boundary: every output for the ticks done,
a ledger that verifies, one line, exit 128 + signal (a real subprocess, signalled like Ctrl-C or kill)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uwbledger.ledger.embedded.store import DB_NAME, Store


def _height(ledger: Path) -> int:
    if not (ledger / DB_NAME).is_file():
        return 0
    try:
        store = Store(ledger / DB_NAME, readonly=True)
    except Exception:  # the writer is still creating it
        return 0
    try:
        return store.height()
    except Exception:
        return 0
    finally:
        store.close()


def _run_and_signal(out: Path, sig: int, extra: list[str]) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("uwbledger")
    cmd = [str(exe), "run", "--out", str(out), "--duration", "600", "--quiet", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 240
    while _height(out / "ledger") < 25:  # the run is well into its ticks (a few blocks per tick)
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run did not get going"
        time.sleep(0.2)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=240)
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


@pytest.mark.slow
@pytest.mark.parametrize("sig, extra", [(signal.SIGINT, ["--live", "0"]), (signal.SIGTERM, [])])
def test_a_signalled_run_writes_every_output_for_the_ticks_done(tmp_path, sig, extra):
    out = tmp_path / "run"
    res = _run_and_signal(out, sig, extra)
    name = signal.Signals(sig).name
    assert res.returncode == 128 + sig, res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    lines = [ln for ln in res.stderr.splitlines() if not ln.startswith("Foxglove WebSocket on ")]
    assert len(lines) == 1 and lines[0].startswith(f"uwbledger run: stopped by {name} after "), res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped_early"] is True and s["stopped_reason"] == name
    assert 2 <= s["ticks"] < s["ticks_planned"] == 3000
    n = len(s["nodes"])
    for f in ("positions.csv", "positions.paper.csv", "roles.csv"):
        with open(out / f, newline="") as fh:
            assert sum(1 for _ in csv.DictReader(fh)) == s["ticks"] * n, f
    assert s["ledger_check"]["assignments_on_ledger"] == s["ticks"] and s["ledger_check"]["roles_match_ledger"]
    assert "stopped early" in (out / "report.html").read_text()
    verify = subprocess.run([str(Path(sys.executable).with_name("uwbledger")), "ledger", "verify", str(out / "ledger")],
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0, verify.stderr


ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / ".." / "shared" / "data" / "tiers-shortbag"
MAPPING = ROOT / "examples" / "tiers-shortbag.toml"


@pytest.mark.slow
def test_a_replay_paced_at_the_recordings_speed_stops_on_sigint(tmp_path):
    if not BAG.exists():
        pytest.fail(f"the real recording is missing: expected it at {BAG} (shared/ beside the clone)")
    out = tmp_path / "replay"
    exe = Path(sys.executable).with_name("uwbledger")
    proc = subprocess.Popen([str(exe), "replay", str(BAG), "--mapping", str(MAPPING), "--out", str(out), "--realtime",
                             "--ledger", "embedded"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while _height(out / "ledger") < 25:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the replay did not get going"
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and stdout == ""
    assert stderr.strip().startswith("uwbledger replay: stopped by SIGINT after ") and stderr.count("\n") == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped_early"] is True and 2 <= s["ticks"] < s["ticks_planned"]
    verify = subprocess.run([str(exe), "ledger", "verify", str(out / "ledger")], capture_output=True, text=True,
                            timeout=300)
    assert verify.returncode == 0, verify.stderr
