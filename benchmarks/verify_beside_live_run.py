#!/usr/bin/env python
"""``uwbledger ledger verify`` repeated beside a live ``uwbledger run`` that writes the same ledger.

Usage (from the project root)::

    .venv/bin/python benchmarks/verify_beside_live_run.py [--duration 300] [--times 20]

Starts ``uwbledger run --duration S --out TMP`` (the paper scenario on the embedded ledger)
in a child process, waits for its ledger to exist, then runs ``uwbledger ledger verify
TMP/ledger`` (a separate process each time, read-only; up to ``--parallel`` at once) ``--times``
times, each started while the run is still writing, and once more after the run ended. Prints, per verify, the wall time, the
blocks it saw and its first output line; exits 1 unless every verify said OK and all of
them started while the run was live.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _verify(ledger: Path) -> tuple[int, str, float]:
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "uwbledger.cli", "ledger", "verify", str(ledger)],
                       capture_output=True, text=True)
    line = (p.stdout or p.stderr).strip().splitlines()[0] if (p.stdout or p.stderr).strip() else ""
    return p.returncode, line, time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0, help="simulated seconds of the run (default 300)")
    ap.add_argument("--times", type=int, default=20, help="verifies while the run is live (default 20)")
    ap.add_argument("--parallel", type=int, default=3, help="verifies at once (default 3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="uwbledger-verify-live-") as tmp:
        out = Path(tmp) / "run"
        ledger = out / "ledger"
        t_start = time.monotonic()
        run = subprocess.Popen([sys.executable, "-m", "uwbledger.cli", "run", "--duration", str(args.duration),
                                "--quiet", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        while not (ledger / "ledger.sqlite").exists() and run.poll() is None:
            time.sleep(0.05)
        results: list[tuple[int, str, float, float]] = []  # (rc, first line, wall s, started at s)
        lock = threading.Lock()

        def one() -> None:
            started = time.monotonic() - t_start
            rc, line, wall = _verify(ledger)
            with lock:
                results.append((rc, line, wall, started))
                blocks = re.search(r"OK: (\d+) blocks", line)
                print(f"verify started at {started:6.1f} s: rc {rc}, {wall:.2f} s, "
                      f"{blocks.group(1) + ' blocks' if blocks else line}", flush=True)

        threads: list[threading.Thread] = []
        while len(threads) < args.times and run.poll() is None:  # every verify starts while the run writes
            if sum(t.is_alive() for t in threads) < args.parallel:
                threads.append(threading.Thread(target=one))
                threads[-1].start()
            time.sleep(0.2)
        for t in threads:
            t.join()
        run_out, run_err = run.communicate()
        run_wall = time.monotonic() - t_start
        rc, line, wall = _verify(ledger)
        print(f"after the run (exit {run.returncode}): rc {rc}: {line}")
        ok = (len(results) == args.times and all(r == 0 and ln.startswith("OK") for r, ln, _, _ in results)
              and rc == 0 and run.returncode == 0)
        if run.returncode != 0:
            print(run_err[-2000:], file=sys.stderr)
        print(f"{sum(1 for r, ln, _, _ in results if r == 0 and ln.startswith('OK'))} of {len(results)} verifies OK, "
              f"all started while the run was writing ({args.times} wanted); run {args.duration:g} s simulated in "
              f"{run_wall:.1f} s wall, exit {run.returncode}; "
              f"load {os.getloadavg()[0]:.1f}: {'PASS' if ok else 'FAIL'}")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
