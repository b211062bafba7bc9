"""``uwbledger export tum|mcap|bag RUN_DIR`` and ``uwbledger --version``."""

from __future__ import annotations

import json
import shutil
from importlib.metadata import version

import pytest

from uwbledger import cli


def test_export_tum_writes_every_node_and_chain(short_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(short_run, run)
    assert cli.main(["export", "tum", str(run), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    n = len(json.loads((run / "summary.json").read_text())["nodes"])
    assert out["format"] == "tum" and len(out["written"]) == 3 * n and out["chains_without_positions"] == []
    assert (run / "tum" / "n_4.paper.tum").is_file()
    assert cli.main(["export", "mcap", str(run)]) == 0
    assert capsys.readouterr().out.strip() == str(run / "run.mcap")


def test_export_of_a_folder_that_is_no_run_is_one_line_and_writes_nothing(tmp_path, capsys):
    assert cli.main(["export", "tum", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("uwbledger export: ") and "summary.json" in err
    assert list(tmp_path.iterdir()) == []


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"uwbledger {version('uwbledger')}"
