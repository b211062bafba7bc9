"""``uwbledger fabric install``: source verification, the cache, the external builder, clear errors.

Refusals are checked with a stand-in ``go`` on PATH that records every call: a refused
source must stop the install before Go runs and before anything is written. The cache
logic (rebuild when stale, half-built or tampered) is checked with a stand-in ``go`` that
writes tiny programs instead of compiling; the real build is ``test_install_is_cached_and_complete``
and every network test.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from uwbledger.ledger.fabric import install, source

PROJECT = Path(__file__).resolve().parents[3]


def _run_install(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "uwbledger.cli", "fabric", "install", *args], env=env,
                          capture_output=True, text=True, timeout=1800)


def _release_archive() -> Path:
    """The release's source archive: ``$UWBLEDGER_FABRIC_SOURCE`` or beside the project (as scripts/test)."""
    env = os.environ.get(source.SOURCE_ENV)
    candidates = [Path(env)] if env else []
    candidates.append(PROJECT.parent / "shared" / "deps" / "fabric" / source.FABRIC_ARCHIVE_NAME)
    for path in candidates:
        if path.is_file() and path.name.endswith(".tar.gz"):
            return path
    pytest.fail(f"the Fabric release archive {source.FABRIC_ARCHIVE_NAME} is needed for this test: "
                f"set {source.SOURCE_ENV}", pytrace=False)


FAKE_GO = r"""#!/bin/sh
# Stand-in for the Go toolchain: records each call; 'build -o OUT' writes a tiny program.
echo "$*" >> "$FAKE_GO_LOG"
case "$1" in
  version) echo "go version ${FAKE_GO_VERSION:-go1.0-fake} linux/amd64" ;;
  mod) echo '{"Error": "stand-in go: no module downloads"}' ; exit 1 ;;
  build)
    while [ $# -gt 0 ]; do
      if [ "$1" = "-o" ]; then out="$2"; fi
      shift
    done
    printf '#!/bin/sh\necho " Version: 2.5.16"\n' > "$out"
    chmod +x "$out" ;;
esac
"""


@pytest.fixture()
def fake_go(tmp_path: Path) -> dict[str, str]:
    """Environment with the stand-in ``go`` first on PATH and an empty install home."""
    bindir = tmp_path / "fake-go-bin"
    bindir.mkdir()
    (bindir / "go").write_text(FAKE_GO)
    (bindir / "go").chmod(0o755)
    env = dict(os.environ)
    env["PATH"] = f"{bindir}{os.pathsep}{env['PATH']}"
    env["FAKE_GO_LOG"] = str(tmp_path / "go-calls.log")
    env["UWBLEDGER_FABRIC_HOME"] = str(tmp_path / "fabric-home")
    env.pop(source.SOURCE_ENV, None)
    return env


def _assert_refused_before_build(proc: subprocess.CompletedProcess[str], env: dict[str, str], *words: str) -> None:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("uwbledger fabric install: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0]
    assert "--source PATH" in lines[0] and source.FABRIC_ARCHIVE_SHA256 in lines[0]  # says what works
    assert not Path(env["FAKE_GO_LOG"]).exists(), "go ran before the source was refused"
    assert not Path(env["UWBLEDGER_FABRIC_HOME"]).exists(), "something was cached"


def _fake_tree(root: Path, version: str = "2.5.16", module: str = source.FABRIC_MODULE) -> Path:
    (root / "vendor").mkdir(parents=True)
    (root / "vendor" / "modules.txt").write_text("# github.com/x/y v1.0.0\n")
    (root / "go.mod").write_text(f"module {module}\n\ngo 1.26.4\n")
    (root / "Makefile").write_text(f"BASE_VERSION = x\nFABRIC_VER ?= {version}\n")
    (root / "cmd" / "peer").mkdir(parents=True)
    (root / "cmd" / "peer" / "main.go").write_text("package main\n")
    return root


# --------------------------------------------------------------------------
# Refusals: one line, before any build, nothing cached
# --------------------------------------------------------------------------


def test_tampered_archive_is_refused_before_any_build(tmp_path: Path, fake_go: dict[str, str]) -> None:
    tampered = tmp_path / source.FABRIC_ARCHIVE_NAME
    shutil.copyfile(_release_archive(), tampered)
    with open(tampered, "r+b") as f:  # one byte changed, in the middle of the compressed stream
        f.seek(tampered.stat().st_size // 2)
        b = f.read(1)
        f.seek(-1, io.SEEK_CUR)
        f.write(bytes([b[0] ^ 0x01]))
    proc = _run_install(fake_go, "--source", str(tampered))
    _assert_refused_before_build(proc, fake_go, "is not the Fabric 2.5.16 source archive", "sha256")


def test_other_archive_by_environment_variable_is_refused(tmp_path: Path, fake_go: dict[str, str]) -> None:
    tree = _fake_tree(tmp_path / "src" / source.FABRIC_ARCHIVE_PREFIX)
    archive = tmp_path / "fabric-2.5.16-src.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(tree, arcname=source.FABRIC_ARCHIVE_PREFIX)
    fake_go[source.SOURCE_ENV] = str(archive)
    proc = _run_install(fake_go)
    _assert_refused_before_build(proc, fake_go, str(archive), "is not the Fabric 2.5.16 source archive")


@pytest.mark.parametrize("case, expected", [
    ("older-version", "is Fabric 2.5.15 (Makefile FABRIC_VER), not 2.5.16"),
    ("other-module", "go.mod declares 'module github.com/hyperledger/fabric-ca'"),
    ("no-vendor", "has no vendor/modules.txt"),
    ("no-version", "has no FABRIC_VER"),
    ("right-metadata-other-files", "its files differ from the release"),
    ("not-a-go-tree", "has no go.mod"),
    ("missing", "no such file or directory"),
])
def test_wrong_tree_is_refused_before_any_build(tmp_path: Path, fake_go: dict[str, str], case: str,
                                               expected: str) -> None:
    root = tmp_path / "tree"
    if case == "older-version":
        _fake_tree(root, version="2.5.15")
    elif case == "other-module":
        _fake_tree(root, module="github.com/hyperledger/fabric-ca")
    elif case == "no-vendor":
        shutil.rmtree(_fake_tree(root) / "vendor")
    elif case == "no-version":
        (_fake_tree(root) / "Makefile").write_text("all:\n")
    elif case == "right-metadata-other-files":
        _fake_tree(root)
    elif case == "not-a-go-tree":
        root.mkdir()
        (root / "README").write_text("hello\n")
    proc = _run_install(fake_go, "--source", str(root))
    _assert_refused_before_build(proc, fake_go, expected)


def test_checkout_at_another_commit_is_refused(tmp_path: Path, fake_go: dict[str, str]) -> None:
    root = _fake_tree(tmp_path / "checkout")
    git = ["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "x"], check=True)
    proc = _run_install(fake_go, "--source", str(root))
    _assert_refused_before_build(proc, fake_go, "is a git checkout at", "not the release commit f871cf92a026")


def test_release_tree_is_accepted_and_one_changed_byte_is_not(tmp_path: Path) -> None:
    archive = _release_archive()
    assert source.verify(archive) == source.Source("archive", archive, f"sha256:{source.FABRIC_ARCHIVE_SHA256}")
    top = source.unpack(source.verify(archive), tmp_path)
    tree = source.verify(top)
    assert tree.kind == "tree" and tree.checksum == f"tree:{source.FABRIC_TREE_DIGEST}" and tree.offline
    target = top / "common" / "metadata" / "metadata.go"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01
    target.write_bytes(bytes(data))
    with pytest.raises(source.SourceError, match="its files differ from the release"):
        source.verify(top)


def test_tree_digest_sees_content_names_and_exec_bits(tmp_path: Path) -> None:
    root = _fake_tree(tmp_path / "t")
    d0 = source.tree_digest(root)
    (root / ".git").mkdir()
    (root / ".git" / "HEAD").write_text("ref\n")
    assert source.tree_digest(root) == d0  # .git is not content
    (root / "go.mod").chmod(0o755)
    d1 = source.tree_digest(root)
    assert d1 != d0
    (root / "go.mod").chmod(0o644)
    (root / "cmd" / "peer" / "main.go").rename(root / "cmd" / "peer" / "main2.go")
    assert source.tree_digest(root) not in (d0, d1)


# --------------------------------------------------------------------------
# The cache: keyed by commit, Go version, source checksum; manifest last
# --------------------------------------------------------------------------


def _calls(env: dict[str, str]) -> list[str]:
    log = Path(env["FAKE_GO_LOG"])
    return log.read_text().splitlines() if log.exists() else []


def test_cache_is_rebuilt_when_stale_half_built_or_tampered(tmp_path: Path, fake_go: dict[str, str]) -> None:
    tree = source.unpack(source.verify(_release_archive()), tmp_path / "unpacked")
    home = Path(fake_go["UWBLEDGER_FABRIC_HOME"])
    builds = lambda: sum(c.startswith("build ") for c in _calls(fake_go))  # noqa: E731
    n = len(install.BINARIES)

    first = _run_install(fake_go, "--source", str(tree))
    assert first.returncode == 0, first.stderr
    assert builds() == n  # fabric-ca: the stand-in go refuses its module download
    for i, name in enumerate(install.BINARIES, start=1):
        assert f"[{i}/{n}] {name} (" in first.stdout  # which binary, i of n, elapsed
    assert "s elapsed)" in first.stdout
    assert all("-trimpath" in c for c in _calls(fake_go) if c.startswith("build "))
    manifest = json.loads((home / "install.json").read_text())
    assert manifest["source"] == {"kind": "tree", "checksum": f"tree:{source.FABRIC_TREE_DIGEST}"}
    assert manifest["go"] == "go version go1.0-fake linux/amd64" and manifest["commit"] == source.FABRIC_COMMIT
    assert manifest["fabric_ca"]["ok"] is False  # recorded, not hidden

    again = _run_install(fake_go, "--source", str(tree))
    assert again.returncode == 0 and "cached: Fabric 2.5.16" in again.stdout and builds() == n

    fake_go["FAKE_GO_VERSION"] = "go1.0.1-fake"  # another Go: rebuilt
    stale = _run_install(fake_go, "--source", str(tree))
    assert "the Go here is 'go version go1.0.1-fake" in stale.stdout and builds() == 2 * n

    (home / "bin" / "orderer").write_text("#!/bin/sh\necho tampered\n")  # a changed binary: rebuilt
    tampered = _run_install(fake_go, "--source", str(tree))
    assert "bin/orderer is missing or differs" in tampered.stdout and builds() == 3 * n

    (home / "install.json").unlink()  # binaries without a manifest (a build that stopped): rebuilt
    with pytest.raises(install.InstallError, match="not installed"):
        install.installed(home)
    half = _run_install(fake_go, "--source", str(tree))
    assert "no install.json" in half.stdout and builds() == 4 * n

    forced = _run_install(fake_go, "--source", str(tree), "--force")
    assert forced.returncode == 0 and builds() == 5 * n
    assert install.installed(home).bin_dir == home / "bin"
    assert not list(home.glob(".install.json.*.tmp"))


def test_cache_without_configtxlator_gets_it_and_keeps_the_rest(tmp_path: Path, fake_go: dict[str, str]) -> None:
    """A cache built before configtxlator was one of the binaries: only configtxlator is built."""
    tree = source.unpack(source.verify(_release_archive()), tmp_path / "unpacked")
    home = Path(fake_go["UWBLEDGER_FABRIC_HOME"])
    builds = lambda: [c for c in _calls(fake_go) if c.startswith("build ")]  # noqa: E731
    assert "configtxlator" in install.BINARIES
    assert _run_install(fake_go, "--source", str(tree)).returncode == 0
    n = len(install.BINARIES)
    manifest = json.loads((home / "install.json").read_text())  # make it the older cache
    del manifest["files"]["bin/configtxlator"]
    manifest["binaries"].remove("configtxlator")
    (home / "install.json").write_text(json.dumps(manifest))
    (home / "bin" / "configtxlator").unlink()
    kept = {b: (home / "bin" / b).stat().st_mtime_ns for b in install.BINARIES if b != "configtxlator"}
    with pytest.raises(install.InstallError, match="bin/configtxlator is missing"):
        install.installed(home)

    again = _run_install(fake_go, "--source", str(tree))
    assert again.returncode == 0, again.stderr
    assert "the cache has no configtxlator" in again.stdout
    assert len(builds()) == n + 1 and "cmd/configtxlator" in builds()[-1]
    assert {b: (home / "bin" / b).stat().st_mtime_ns for b in kept} == kept  # not rebuilt
    manifest = json.loads((home / "install.json").read_text())
    assert "bin/configtxlator" in manifest["files"] and "configtxlator" in manifest["binaries"]
    assert install.installed(home).binary("configtxlator").is_file()
    assert "cached: Fabric 2.5.16" in _run_install(fake_go, "--source", str(tree)).stdout

    # missing configtxlator and built with another Go: everything is rebuilt
    manifest["files"].pop("bin/configtxlator")
    (home / "install.json").write_text(json.dumps(manifest))
    fake_go["FAKE_GO_VERSION"] = "go1.0.2-fake"
    stale = _run_install(fake_go, "--source", str(tree))
    assert "the Go here is" in stale.stdout and len(builds()) == 2 * n + 1


def test_manifest_is_replaced_atomically(tmp_path: Path) -> None:
    inst = install._installation(tmp_path)
    tmp_path.mkdir(exist_ok=True)
    install._write_manifest(inst, {"a": 1})
    install._write_manifest(inst, {"a": 2})
    assert json.loads((tmp_path / "install.json").read_text()) == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["install.json"]


def test_module_refusal_names_the_source_that_works(tmp_path: Path, fake_go: dict[str, str]) -> None:
    proc = _run_install(fake_go)
    assert proc.returncode == 1
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1 and "the Go module proxy refused github.com/hyperledger/fabric@f871cf92a026" in line[0]
    assert f"--source PATH (or ${source.SOURCE_ENV})" in line[0] and source.FABRIC_ARCHIVE_NAME in line[0]
    assert not (Path(fake_go["UWBLEDGER_FABRIC_HOME"]) / "install.json").exists()


# --------------------------------------------------------------------------
# The real install (built by scripts/test; cached here)
# --------------------------------------------------------------------------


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
    manifest = json.loads((inst.home / "install.json").read_text())
    assert manifest["commit"] == source.FABRIC_COMMIT
    assert manifest["source"]["kind"] in ("archive", "tree", "module")
    assert "fabric_ca" in manifest  # built or not, install recorded the outcome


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
    env.pop(source.SOURCE_ENV, None)
    proc = _run_install(env)
    assert proc.returncode == 1
    assert "'go'" in proc.stderr and "not on PATH" in proc.stderr
    assert not home.exists()


def test_installed_refuses_an_incomplete_home(tmp_path: Path) -> None:
    with pytest.raises(install.InstallError, match="not installed"):
        install.installed(tmp_path)
