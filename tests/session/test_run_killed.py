"""``uwbledger run`` killed with SIGKILL: its chain worker child ends too, no temporary folder is left."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time


def _workers(pid: int) -> list[int]:
    """The child processes of ``pid`` that are uwbledger.proc children (chain workers)."""
    out = []
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            kids = [int(c) for c in fh.read().split()]
        for kid in kids:
            with open(f"/proc/{kid}/cmdline", "rb") as fh:
                if b"_child_main" in fh.read():
                    out.append(kid)
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_sigkill_of_run_ends_its_worker_and_leaves_no_temp_folder(tmp_path):
    before = {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("uwbledger-chain-")}
    run = subprocess.Popen([sys.executable, "-m", "uwbledger.cli", "run", "--duration", "120", "--ledger", "none",
                            "--quiet", "--out", str(tmp_path / "o")], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while not workers and time.monotonic() < deadline and run.poll() is None:
        time.sleep(0.1)
        workers = _workers(run.pid)
    assert workers, "the run started no chain worker"
    time.sleep(1.0)  # well into the run
    run.send_signal(signal.SIGKILL)
    run.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)
    after = {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("uwbledger-chain-")}
    assert after <= before
