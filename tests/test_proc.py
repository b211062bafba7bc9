"""uwbledger.proc: a child dies with its parent (SIGKILL) and leaves no temporary files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from uwbledger.proc import ChildCall

PARENT = """
import sys, time
from uwbledger.proc import ChildCall
call = ChildCall("time:sleep", 120)
print(call.pid, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is dead
        return fh.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_result_and_failure():
    assert ChildCall("math:hypot", 3.0, 4.0).result() == 5.0
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        ChildCall("operator:truediv", 1, 0).result()


def test_a_child_dies_with_its_killed_parent():
    before = set(os.listdir(tempfile.gettempdir()))
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)
    assert not [n for n in set(os.listdir(tempfile.gettempdir())) - before if n.startswith("uwbledger-chain-")]
