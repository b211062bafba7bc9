"""TUM export, and evo's APE (the real ``evo`` package and its ``evo_ape`` command) equal to summary.json's RMSE."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import START_UNIX_S
from uwbledger.report.tum import ExportError, export_tum
from uwbledger.ros2.mcap_export import export_mcap, export_rosbag2

#: positions.csv keeps the reference at 0.1 mm and estimates at 1 mm: evo's RMSE on the exported files
#: differs from summary.json's (computed in memory) by less than this (m)
RESOLUTION_M = 1e-4


def _evo_rmse(ref: Path, est: Path) -> float:
    from evo.core import metrics, sync
    from evo.core.trajectory import Plane
    from evo.tools import file_interface

    r = file_interface.read_tum_trajectory_file(str(ref))
    e = file_interface.read_tum_trajectory_file(str(est))
    r, e = sync.associate_trajectories(r, e)
    r.project(Plane.XY)
    e.project(Plane.XY)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def _evo_ape_cli(*args: str) -> float:
    """Run the ``evo_ape`` command and read the RMSE it prints."""
    exe = Path(sys.executable).with_name("evo_ape")
    res = subprocess.run([str(exe), *args, "--project_to_plane", "xy", "--no_warnings"], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)\s*$", res.stdout, re.M)
    assert m, res.stdout
    return float(m.group(1))


def test_one_tum_file_per_node_and_chain_with_the_reference(short_run, tmp_path):
    summary = json.loads((short_run / "summary.json").read_text())
    files, missing = export_tum(short_run, tmp_path / "tum")
    assert missing == []
    names = {p.name for p in files}
    nodes = summary["variants"]["improved"]["nodes"]
    for nid in nodes:
        assert {f"n_{nid}.reference.tum", f"n_{nid}.improved.tum", f"n_{nid}.paper.tum"} <= names
    assert len(names) == 3 * len(nodes)
    first = (tmp_path / "tum" / "n_3.reference.tum").read_text().splitlines()
    assert len(first) == summary["ticks"]
    t, *xyzq = map(float, first[0].split())
    assert t == pytest.approx(START_UNIX_S + 0.2, abs=1e-6) and xyzq[3:] == [0, 0, 0, 1]
    with pytest.raises(ExportError, match="already exists"):
        export_tum(short_run, tmp_path / "tum")


def test_evo_ape_equals_the_summary_rmse_for_every_node_and_chain(short_run, tmp_path):
    summary = json.loads((short_run / "summary.json").read_text())
    export_tum(short_run, tmp_path / "tum")
    checked = 0
    for chain, var in summary["variants"].items():
        for nid, nd in var["nodes"].items():
            got = _evo_rmse(tmp_path / "tum" / f"n_{nid}.reference.tum", tmp_path / "tum" / f"n_{nid}.{chain}.tum")
            assert got == pytest.approx(nd["rmse_m"], abs=RESOLUTION_M), (chain, nid)
            checked += 1
    assert checked == 2 * len(summary["nodes"])
    # the two chains differ by far more than the tolerance: the comparison can fail
    assert abs(summary["variants"]["paper"]["nodes"]["4"]["rmse_m"]
               - summary["variants"]["improved"]["nodes"]["4"]["rmse_m"]) > 100 * RESOLUTION_M


@pytest.mark.slow
def test_the_evo_ape_command_on_tum_bag_and_mcap(short_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(short_run, run)
    want = json.loads((run / "summary.json").read_text())["nodes"]["5"]["rmse_m"]
    export_tum(run)
    mcap = export_mcap(run)
    bag = export_rosbag2(run)
    got_tum = _evo_ape_cli("tum", str(run / "tum" / "n_5.reference.tum"), str(run / "tum" / "n_5.improved.tum"))
    got_mcap = _evo_ape_cli("mcap", str(mcap), "/uwbledger/n_5/reference", "/uwbledger/n_5/pose")
    got_bag = _evo_ape_cli("bag2", str(bag), "/uwbledger/n_5/reference", "/uwbledger/n_5/pose")
    for got in (got_tum, got_mcap, got_bag):
        assert got == pytest.approx(want, abs=RESOLUTION_M)
    assert np.isfinite([got_tum, got_mcap, got_bag]).all()


def test_export_tum_refuses_a_folder_that_is_no_run(tmp_path):
    with pytest.raises(ExportError, match="summary.json"):
        export_tum(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_a_run_without_secondary_positions_exports_its_primary_chain(short_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(short_run, run)
    (run / "positions.paper.csv").unlink()
    files, missing = export_tum(run)
    assert missing == ["paper"]
    assert {p.name.split(".")[1] for p in files} == {"reference", "improved"}
