"""A short real run (paper scenario, embedded ledger, both chains) shared by the export tests."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

#: 2025-03-04T05:06:07Z: a start time that is not the default, to see it reach every stamp
START_UNIX_S = 1741064767.0


@pytest.fixture(scope="session")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    scen = dataclasses.replace(load_scenario("paper"), start_time_unix_s=START_UNIX_S)
    out = tmp_path_factory.mktemp("short-run") / "run"
    run_experiment(scen, out, ledger="embedded", duration_s=12.0, workers=0)
    return out
