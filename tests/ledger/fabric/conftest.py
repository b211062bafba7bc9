"""Session fixture ``fabric_network``: one real Fabric network for every Fabric test.

It runs ``install`` (cached) and ``up`` into a fresh temporary directory, yields
the :class:`~uwbledger.ledger.fabric.network.NetworkInfo`, and runs
``down --wipe`` at the end. If anything fails the tests that use it FAIL with
the error and the log tails; they are never skipped.

Port block: ``$UWBLEDGER_TEST_FABRIC_PORT_BASE`` (default 27000, so a developer
network on the default 17000 block can keep running).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import pytest

TEST_PORT_BASE = int(os.environ.get("UWBLEDGER_TEST_FABRIC_PORT_BASE", "27000"))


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
        info = network.up(directory, port_base=TEST_PORT_BASE)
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
