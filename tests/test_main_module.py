"""``python -m uwbledger`` is the ``uwbledger`` command."""

from __future__ import annotations

import subprocess
import sys


def test_python_dash_m_runs_the_command_line():
    res = subprocess.run([sys.executable, "-m", "uwbledger", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage: uwbledger ") and " run " in res.stdout and "ledger" in res.stdout
    bad = subprocess.run([sys.executable, "-m", "uwbledger", "no-such-command"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr and "Traceback" not in bad.stderr
