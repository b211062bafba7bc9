"""``uwbledger fabric install``: cached runs, the external builder, clear errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from uwbledger.ledger.fabric import install


def _run_install(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "uwbledger.cli", "fabric", "install"], env=env,
                          capture_output=True, text=True, timeout=1800)


@pytest.mark.fabric
def test_install_is_cached_and_complete() -> None:
    inst = install.install()  # builds on the first run, cached afterwards
    again = _run_install(dict(os.environ))
    assert again.returncode == 0, again.stderr
    assert "cached: Fabric 2.5.16" in again.stdout
    for name in install.BINARIES:
        assert os.access(inst.binary(name), os.X_OK)
    out = subprocess.run([str(inst.binary("peer")), "version"], capture_output=True, text=True).stdout
    assert "Version: 2.5.16" in out
    for f in install.SAMPLECONFIG_FILES:
        assert (inst.config_dir / f).is_file()
    stamp = json.loads((inst.home / "install.json").read_text())
    assert stamp["commit"] == install.FABRIC_COMMIT
    assert "fabric_ca" in stamp  # built or not, install recorded the outcome


def test_ccaas_builder_detect_build_release(tmp_path: Path) -> None:
    builder = tmp_path / "builder"
    install._write_builder(builder)
    src, meta, out, rel = (tmp_path / n for n in ("src", "meta", "out", "rel"))
    for p in (src, meta, out, rel):
        p.mkdir()
    (meta / "metadata.json").write_text('{"type": "golang", "label": "x"}')
    assert subprocess.run([builder / "bin" / "detect", src, meta]).returncode != 0
    (meta / "metadata.json").write_text('{"label":"x_1.0", "type" : "ccaas"}')
    assert subprocess.run([builder / "bin" / "detect", src, meta]).returncode == 0
    # build without connection.json fails with a message
    proc = subprocess.run([builder / "bin" / "build", src, meta, out], capture_output=True, text=True)
    assert proc.returncode != 0 and "connection.json" in proc.stderr
    (src / "connection.json").write_text('{"address": "127.0.0.1:1"}')
    assert subprocess.run([builder / "bin" / "build", src, meta, out]).returncode == 0
    assert subprocess.run([builder / "bin" / "release", out, rel]).returncode == 0
    assert json.loads((rel / "chaincode" / "server" / "connection.json").read_text()) == {"address": "127.0.0.1:1"}


def test_missing_go_is_a_clear_error_and_changes_nothing(tmp_path: Path) -> None:
    home = tmp_path / "fabric-home"
    env = dict(os.environ)
    env["UWBLEDGER_FABRIC_HOME"] = str(home)
    env["PATH"] = str(tmp_path / "empty-bin")  # no go here
    proc = _run_install(env)
    assert proc.returncode == 1
    assert "'go'" in proc.stderr and "not on PATH" in proc.stderr
    assert not home.exists() or not any(home.rglob("*"))


def test_installed_refuses_an_incomplete_home(tmp_path: Path) -> None:
    with pytest.raises(install.InstallError, match="not installed"):
        install.installed(tmp_path)
