"""Test helpers: identities, an in-memory contract harness, a writer killed by SIGKILL."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uwbledger.ledger.api import CHANNEL, Creator
from uwbledger.ledger.contracts import all_contracts
from uwbledger.ledger.embedded.stub import MemoryState, simulate
from uwbledger.ledger.identity import Identity, create_ca, issue_identity


def make_identities(orgs: Sequence[str]) -> dict[str, Identity]:
    out: dict[str, Identity] = {}
    for org in orgs:
        ca = create_ca(org, f"{org}MSP")
        for user in ("admin", "client", "peer0"):
            role = "peer" if user.startswith("peer") else user
            out[f"{org}/{user}"] = issue_identity(ca, user, role)
    return out


class Harness:
    """Runs contract calls against a MemoryState, committing writes when asked."""

    def __init__(self, identities: dict[str, Identity]) -> None:
        self.ids = identities
        self.state = MemoryState()
        self.contracts = all_contracts()
        self.n = 0

    def call(self, label: str, cc: str, fn: str, *args: str | bytes, commit: bool = True) -> bytes:
        ident = self.ids[label]
        self.n += 1
        tx_id, ts = f"tx{self.n:06d}", (1_700_000_000 + self.n, 0)
        raw = [a if isinstance(a, bytes) else a.encode() for a in args]
        result, rw = simulate(self.state, self.contracts, cc, fn, raw,
                              Creator(ident.msp_id, ident.cert_pem), tx_id, ts, CHANNEL)
        if commit and rw.writes:
            self.state.apply(rw, (self.n, 0), tx_id, ts)
        return result

    def snapshot(self) -> dict:
        return {k: v for k, v in self.state.values.items()}


# Kept for tests/ledger/fabric (they import it); the ledger tests use the real uwbledger.roles.
@dataclass(frozen=True)
class _Alloc:
    active: tuple[int, ...]
    passive: tuple[int, ...]
    cost: float


def standin_allocate(positions, k, *, cost="tiers-triangles", always_active=(), solver="exhaustive",
                     previous=None, hysteresis=0.0):
    """Exhaustive stand-in: minimise the squared distance of passive nodes to the active centroid."""
    p = np.asarray(positions, dtype=float)
    n = len(p)
    fixed = sorted(always_active)
    free = [i for i in range(n) if i not in fixed]
    best = None
    for combo in itertools.combinations(free, k - len(fixed)):
        act = sorted(fixed + list(combo))
        pas = [i for i in range(n) if i not in act]
        c = float(((p[pas] - p[act].mean(axis=0)) ** 2).sum())
        if best is None or c < best[0] - 1e-12:
            best = (c, act, pas)
    assert best is not None
    return _Alloc(tuple(best[1]), tuple(best[2]), best[0])


def acks_until_sigkill(ledger_path: Path, writer: str, want: int = 40, timeout_s: float = 120.0) -> list[str]:
    """Run ``writer`` (Python source; argv[1] = the ledger directory; prints the tx ids it saw
    acknowledged) in a subprocess, collect at least ``want`` ids, SIGKILL it; return the ids."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2] / "src"),
                                                      os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", writer, str(ledger_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, text=True)
    acked: list[str] = []
    deadline = time.monotonic() + timeout_s
    try:
        while len(acked) < want and time.monotonic() < deadline:
            line = proc.stdout.readline()  # type: ignore[union-attr]
            if not line:
                break
            acked.extend(line.split())
    finally:
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err
    assert len(acked) >= want, f"writer acknowledged only {len(acked)} transactions: {err[-2000:]}"
    return acked
