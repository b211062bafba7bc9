"""Session fixture ``fabric_network``: one real Fabric network for every Fabric test.

It runs ``install`` (cached) and ``up`` into a fresh temporary directory, yields
the :class:`~uwbledger.ledger.fabric.network.NetworkInfo`, and runs
``down --wipe`` at the end. If anything fails the tests that use it FAIL with
the error and the log tails; they are never skipped.

Port block: ``$UWBLEDGER_TEST_FABRIC_PORT_BASE`` if set, else the first free
block of 1000 ports among 20000..39000 (starting at one picked from the pid),
so a developer network on the default 17000 block and other test sessions on
the same machine can keep running.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import pytest



def test_port_base(skip: int = 0) -> int:
    """A free port base for a test network; ``skip`` distinct networks of the same session apart."""
    from uwbledger.ledger.fabric.network import free_port_base

    env = os.environ.get("UWBLEDGER_TEST_FABRIC_PORT_BASE")
    if env:
        return int(env) + 1000 * skip
    # left out: 24000 (ledger bench), 28000 (a developer's second network), 29000 (benchmarks/);
    # free_port_base also skips blocks inside the kernel's ephemeral port range (from 32768 here)
    blocks = [20000 + 1000 * k for k in range(20) if 20000 + 1000 * k not in (24000, 28000, 29000)]
    start = (os.getpid() + skip) % len(blocks)
    return free_port_base(blocks[start:] + blocks[:start])


def _log_tails(directory: Path, lines: int = 25) -> str:
    logs = directory / "logs"
    if not logs.is_dir():
        return f"(no logs in {directory})"
    parts = []
    for log in sorted(logs.glob("*.log")):
        text = log.read_text(errors="replace").splitlines()[-lines:]
        parts.append(f"---- {log.name} (last {len(text)} lines)\n" + "\n".join(text))
    return "\n".join(parts)


@pytest.fixture(scope="session")
def fabric_network(tmp_path_factory: pytest.TempPathFactory) -> Iterator["object"]:
    from uwbledger.ledger.fabric import install, network

    directory = tmp_path_factory.mktemp("fabric") / "net"
    try:
        install.install()
        info = network.up(directory, port_base=test_port_base())
    except Exception as exc:  # noqa: BLE001 - every failure must fail the tests loudly
        tails = _log_tails(directory)
        try:
            network.down(directory, wipe=False)
        except Exception:  # pragma: no cover
            pass
        pytest.fail(f"the Fabric test network could not be brought up: {type(exc).__name__}: {exc}\n{tails}",
                    pytrace=False)
    try:
        yield info
    finally:
        network.down(directory, wipe=True)


def assert_run_equals_embedded(network_dir: Path, out: Path, monkeypatch: pytest.MonkeyPatch) -> dict:
    """``uwbledger run --ledger fabric`` on the network in ``network_dir`` and ``--ledger embedded``
    (paper scenario, 3 s, same seed) write the same roles and positions; returns the Fabric run's summary."""
    import json

    from uwbledger.cli import main as cli_main

    monkeypatch.setenv("UWBLEDGER_FABRIC_DIR", str(network_dir))
    runs = {}
    for backend in ("fabric", "embedded"):
        runs[backend] = out / backend
        assert cli_main(["run", "--ledger", backend, "--duration", "3", "--out", str(runs[backend]), "--quiet"]) == 0
    for name in ("roles.csv", "positions.csv"):
        assert (runs["fabric"] / name).read_bytes() == (runs["embedded"] / name).read_bytes(), name
    summary = json.loads((runs["fabric"] / "summary.json").read_text())
    assert summary["ledger"] == "fabric"
    assert summary["ledger_check"]["roles_match_ledger"] is True
    assert summary["ledger_check"]["assignments_on_ledger"] == 15
    return summary
