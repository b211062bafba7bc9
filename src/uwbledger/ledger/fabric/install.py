"""``uwbledger fabric install``: build Hyperledger Fabric v2.5 LTS from source.

What it produces, all outside the checkout, under :func:`fabric_home`
(default ``~/.cache/uwbledger/fabric/2.5.16``, override with the environment
variable ``UWBLEDGER_FABRIC_HOME``)::

    bin/peer, bin/orderer, bin/configtxgen, bin/osnadmin, bin/cryptogen
    bin/fabric-ca-server, bin/fabric-ca-client   (fabric-ca v1.5.21, cgo; if it builds)
    config/           Fabric's sampleconfig (core.yaml, orderer.yaml, configtx.yaml)
    builders/ccaas/   the chaincode-as-a-service external builder (detect/build/release)
    install.json      what was built, from which commit, with which Go

The source is Fabric's Go module at the release commit,
``go mod download -json github.com/hyperledger/fabric@<release commit>``
(Fabric's module path has no ``/v2`` suffix, so ``@v2.5.16`` is refused and
the release commit is pinned instead); a module-cache copy omits ``vendor/``
and builds with ``-mod=mod``. If the Go module proxy refuses the module, the
install fails loudly and names the refusal.

The command is idempotent: when ``install.json`` matches the pinned release and
every binary is present it only prints what is cached (well under a second).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

FABRIC_MODULE = "github.com/hyperledger/fabric"
FABRIC_VERSION = "2.5.16"
FABRIC_TAG = "v2.5.16"
#: The v2.5.16 release commit (the module has no /v2 suffix: pin the commit).
FABRIC_COMMIT = "f871cf92a026aba7b12e6f06d71ded3e6e659d71"
#: The binaries ``uwbledger fabric up`` needs, and their main packages.
BINARIES: dict[str, str] = {
    "peer": "./cmd/peer",
    "orderer": "./cmd/orderer",
    "configtxgen": "./cmd/configtxgen",
    "osnadmin": "./cmd/osnadmin",
    "cryptogen": "./cmd/cryptogen",
}
SAMPLECONFIG_FILES = ("core.yaml", "orderer.yaml", "configtx.yaml")
FABRIC_CA_MODULE = "github.com/hyperledger/fabric-ca"
FABRIC_CA_VERSION = "1.5.21"
#: One CA server per organisation (needs cgo: gcc), and the client to enroll identities.
CA_BINARIES: dict[str, str] = {
    "fabric-ca-server": f"{FABRIC_CA_MODULE}/cmd/fabric-ca-server",
    "fabric-ca-client": f"{FABRIC_CA_MODULE}/cmd/fabric-ca-client",
}
CA_LDFLAGS = f"-X {FABRIC_CA_MODULE}/lib/metadata.Version={FABRIC_CA_VERSION}"
LDFLAGS = f"-X {FABRIC_MODULE}/common/metadata.Version={FABRIC_VERSION}"


class InstallError(RuntimeError):
    """Fabric could not be installed; the message says why and what to do."""


def fabric_home() -> Path:
    """Cache directory for the Fabric binaries (outside the checkout)."""
    env = os.environ.get("UWBLEDGER_FABRIC_HOME")
    if env:
        return Path(env).expanduser().resolve()
    return Path.home() / ".cache" / "uwbledger" / "fabric" / FABRIC_VERSION


@dataclass(frozen=True)
class Installation:
    """Where an installed Fabric lives."""

    home: Path
    bin_dir: Path
    config_dir: Path  #: sampleconfig: core.yaml, orderer.yaml, configtx.yaml
    builder_dir: Path  #: external builder root (contains bin/detect, bin/build, bin/release)
    version: str

    def binary(self, name: str) -> Path:
        return self.bin_dir / name

    @property
    def has_fabric_ca(self) -> bool:
        """True if fabric-ca-server and fabric-ca-client were built (see install.json)."""
        return _ca_ok(self)


def _installation(home: Path) -> Installation:
    return Installation(
        home=home,
        bin_dir=home / "bin",
        config_dir=home / "config",
        builder_dir=home / "builders" / "ccaas",
        version=FABRIC_VERSION,
    )


def _log(msg: str) -> None:
    print(f"[fabric install] {msg}", flush=True)


# --------------------------------------------------------------------------
# External builder for chaincode as a service
# --------------------------------------------------------------------------
# The peer runs these three programs (Fabric's external builder protocol). They
# are tiny enough that writing them beats building Fabric's separate
# ccaas_builder module (which would need more downloads); POSIX sh only.

_DETECT = """#!/bin/sh
# detect CHAINCODE_SOURCE_DIR CHAINCODE_METADATA_DIR: accept packages of type "ccaas".
[ -f "$2/metadata.json" ] || exit 1
tr -d ' \\t\\r\\n' < "$2/metadata.json" | grep -q '"type":"ccaas"'
"""

_BUILD = """#!/bin/sh
# build CHAINCODE_SOURCE_DIR CHAINCODE_METADATA_DIR BUILD_OUTPUT_DIR:
# a ccaas package carries only connection.json (and optional META-INF); copy them.
set -e
if [ ! -f "$1/connection.json" ]; then
  echo "ccaas build: $1/connection.json missing from the chaincode package" >&2
  exit 1
fi
cp "$1/connection.json" "$3/connection.json"
if [ -d "$1/metadata" ]; then cp -R "$1/metadata" "$3/metadata"; fi
"""

_RELEASE = """#!/bin/sh
# release BUILD_OUTPUT_DIR RELEASE_OUTPUT_DIR: tell the peer where the chaincode server listens.
set -e
mkdir -p "$2/chaincode/server"
cp "$1/connection.json" "$2/chaincode/server/connection.json"
if [ -d "$1/metadata" ]; then
  mkdir -p "$2/statedb"
  cp -R "$1/metadata/." "$2/statedb/" 2>/dev/null || true
fi
"""


def _write_builder(builder_dir: Path) -> None:
    bin_dir = builder_dir / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    for name, text in (("detect", _DETECT), ("build", _BUILD), ("release", _RELEASE)):
        path = bin_dir / name
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
        path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)


# --------------------------------------------------------------------------
# Source
# --------------------------------------------------------------------------


def _go() -> str:
    go = shutil.which("go")
    if go is None:
        raise InstallError(
            "the Go toolchain ('go') is not on PATH; Fabric is built from its Go source. "
            "Install Go >= 1.26.4 and run 'uwbledger fabric install' again."
        )
    return go


def _go_env(extra_flags: str) -> dict[str, str]:
    env = dict(os.environ)
    flags = env.get("GOFLAGS", "").split()
    flags = [f for f in flags if not f.startswith("-mod=")]
    if "-buildvcs=false" not in flags:
        flags.append("-buildvcs=false")
    flags.append(extra_flags)
    env["GOFLAGS"] = " ".join(flags)
    return env


def _is_fabric_tree(path: Path) -> bool:
    gomod = path / "go.mod"
    return gomod.is_file() and gomod.read_text().startswith(f"module {FABRIC_MODULE}\n") and (path / "cmd" / "peer").is_dir()


def _from_module_cache(go: str) -> tuple[Path | None, str]:
    """``go mod download`` the release commit; returns (dir, reason-if-not)."""
    proc = subprocess.run(
        [go, "mod", "download", "-json", f"{FABRIC_MODULE}@{FABRIC_COMMIT}"],
        capture_output=True, text=True, env=_go_env("-mod=mod"), cwd=tempfile.gettempdir(),
    )
    try:
        info = json.loads(proc.stdout) if proc.stdout.strip() else {}
    except json.JSONDecodeError:
        info = {}
    if info.get("Dir") and _is_fabric_tree(Path(info["Dir"])):
        return Path(info["Dir"]), ""
    reason = info.get("Error") or proc.stderr.strip() or f"exit {proc.returncode}"
    return None, reason


def _find_source(go: str) -> tuple[Path, str]:
    """Return (source dir, -mod flag): Fabric's Go module at the pinned release commit.

    This is the only source the installer uses. Where the Go module proxy does
    not serve the module (some closed networks refuse it), the install fails
    loudly; it never falls back to another source.
    """
    _log(f"source: go mod download {FABRIC_MODULE}@{FABRIC_COMMIT} ({FABRIC_TAG})")
    cached, reason = _from_module_cache(go)
    if cached is not None:
        return cached, "-mod=mod"
    raise InstallError(
        f"cannot get Fabric {FABRIC_TAG}: the Go module proxy refused "
        f"{FABRIC_MODULE}@{FABRIC_COMMIT} ({reason.splitlines()[0] if reason else 'no reason given'}). "
        "The Fabric backend needs the binaries this builds; on a network whose Go proxy serves "
        "the module, run 'uwbledger fabric install' again."
    )


# --------------------------------------------------------------------------
# Install
# --------------------------------------------------------------------------


def _stamp_ok(inst: Installation) -> bool:
    stamp = inst.home / "install.json"
    if not stamp.is_file():
        return False
    try:
        data = json.loads(stamp.read_text())
    except json.JSONDecodeError:
        return False
    if data.get("commit") != FABRIC_COMMIT or sorted(data.get("binaries", [])) != sorted(BINARIES):
        return False
    if not all(os.access(inst.binary(b), os.X_OK) for b in BINARIES):
        return False
    return all((inst.config_dir / f).is_file() for f in SAMPLECONFIG_FILES)


def _read_stamp(inst: Installation) -> dict:
    try:
        return json.loads((inst.home / "install.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _ca_ok(inst: Installation) -> bool:
    ca = _read_stamp(inst).get("fabric_ca", {})
    return bool(ca.get("ok")) and ca.get("version") == FABRIC_CA_VERSION and all(
        os.access(inst.binary(b), os.X_OK) for b in CA_BINARIES)


def _install_ca(inst: Installation, go: str) -> dict:
    """``go install`` fabric-ca-server/-client @v1.5.21 (tagged release, cgo). Never raises:
    a failure is recorded and reported, and the network falls back to cryptogen."""
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        _log("fabric-ca NOT built: it needs cgo and no C compiler (gcc) is on PATH; the network will use cryptogen")
        return {"ok": False, "version": FABRIC_CA_VERSION, "error": "no C compiler for cgo"}
    # 'go install ...@v1.5.21' would be the one-liner, but it also asks the proxy for the
    # module's version list (deprecation check), which some proxies refuse; downloading
    # the tagged release and building in its module-cache directory needs only the tag.
    env = _go_env("-mod=mod")
    env["CGO_ENABLED"] = "1"
    dl = subprocess.run([go, "mod", "download", "-json", f"{FABRIC_CA_MODULE}@v{FABRIC_CA_VERSION}"],
                        env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True)
    try:
        src = json.loads(dl.stdout).get("Dir") if dl.stdout.strip() else None
    except json.JSONDecodeError:
        src = None
    if not src:
        err = (dl.stdout + dl.stderr).strip()
        _log(f"fabric-ca NOT built: go mod download of v{FABRIC_CA_VERSION} failed; the network will use "
             f"cryptogen instead:\n{err[-2000:]}")
        return {"ok": False, "version": FABRIC_CA_VERSION, "error": err[-2000:]}
    _log(f"building fabric-ca {FABRIC_CA_VERSION} ({', '.join(CA_BINARIES)}, cgo); minutes on 2 cores")
    t0 = time.monotonic()
    pkgs = ["./" + m.removeprefix(FABRIC_CA_MODULE + "/") for m in CA_BINARIES.values()]
    cmd = [go, "build", "-ldflags", CA_LDFLAGS, "-o", str(inst.bin_dir) + os.sep, *pkgs]
    proc = subprocess.run(cmd, env=env, cwd=src, capture_output=True, text=True)
    if proc.returncode != 0:
        err = (proc.stderr or proc.stdout).strip()
        _log(f"fabric-ca NOT built (exit {proc.returncode}); the network will use cryptogen instead:\n{err[-2000:]}")
        return {"ok": False, "version": FABRIC_CA_VERSION, "error": err[-2000:]}
    _log(f"fabric-ca built in {time.monotonic() - t0:.0f} s")
    return {"ok": True, "version": FABRIC_CA_VERSION,
            "sha256": {b: hashlib.sha256(inst.binary(b).read_bytes()).hexdigest() for b in CA_BINARIES}}


def installed(home: Path | None = None) -> Installation:
    """The installation under ``home``; raises :class:`InstallError` if incomplete."""
    inst = _installation(home or fabric_home())
    if not _stamp_ok(inst):
        raise InstallError(
            f"Fabric {FABRIC_VERSION} is not installed under {inst.home}: run 'uwbledger fabric install'"
        )
    _write_builder(inst.builder_dir)
    return inst


def install(home: Path | None = None, force: bool = False) -> Installation:
    """Build (or find cached) Fabric binaries; idempotent. Raises :class:`InstallError`.

    Concurrent installs into the same home wait for each other (a file lock).
    """
    import fcntl

    h = home or fabric_home()
    if shutil.which("go") is None and not _stamp_ok(_installation(h)):
        _go()  # raises the clear error before anything is created
    h.mkdir(parents=True, exist_ok=True)
    with open(h / ".install.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _install_locked(h, force)


def _install_locked(home: Path, force: bool) -> Installation:
    inst = _installation(home)
    if not force and _stamp_ok(inst):
        _write_builder(inst.builder_dir)
        _log(f"cached: Fabric {FABRIC_VERSION} ({FABRIC_COMMIT[:12]}) in {inst.bin_dir}: {', '.join(BINARIES)}")
        stamp = _read_stamp(inst)
        ca = stamp.get("fabric_ca", {})
        if ca.get("version") != FABRIC_CA_VERSION:
            stamp["fabric_ca"] = _install_ca(inst, _go())
            (inst.home / "install.json").write_text(json.dumps(stamp, indent=2))
        elif _ca_ok(inst):
            _log(f"cached: fabric-ca {FABRIC_CA_VERSION}: {', '.join(CA_BINARIES)}")
        else:
            _log(f"fabric-ca {FABRIC_CA_VERSION} did not build earlier (the network uses cryptogen); "
                 "'uwbledger fabric install --force' retries")
        return inst
    go = _go()
    inst.home.mkdir(parents=True, exist_ok=True)
    src, modflag = _find_source(go)
    inst.bin_dir.mkdir(parents=True, exist_ok=True)
    go_version = subprocess.run([go, "version"], capture_output=True, text=True).stdout.strip()
    _log(f"building {', '.join(BINARIES)} with {go_version} ({modflag}); this takes minutes on 2 cores")
    t0 = time.monotonic()
    cmd = [go, "build", "-ldflags", LDFLAGS, "-o", str(inst.bin_dir) + os.sep, *BINARIES.values()]
    proc = subprocess.run(cmd, cwd=src, env=_go_env(modflag))
    if proc.returncode != 0:
        raise InstallError(f"'go build' of Fabric failed (exit {proc.returncode}); see the compiler output above")
    _log(f"built in {time.monotonic() - t0:.0f} s")
    inst.config_dir.mkdir(parents=True, exist_ok=True)
    for name in SAMPLECONFIG_FILES:
        shutil.copyfile(src / "sampleconfig" / name, inst.config_dir / name)
    _write_builder(inst.builder_dir)
    ver = subprocess.run([str(inst.binary("peer")), "version"], capture_output=True, text=True)
    if f"Version: {FABRIC_VERSION}" not in ver.stdout:
        raise InstallError(f"built peer does not report version {FABRIC_VERSION}: {ver.stdout}{ver.stderr}")
    digest = {b: hashlib.sha256(inst.binary(b).read_bytes()).hexdigest() for b in BINARIES}
    ca = _install_ca(inst, go)
    (inst.home / "install.json").write_text(json.dumps({
        "version": FABRIC_VERSION, "tag": FABRIC_TAG, "commit": FABRIC_COMMIT,
        "go": go_version, "binaries": list(BINARIES), "sha256": digest,
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "fabric_ca": ca,
    }, indent=2))
    _log(f"installed Fabric {FABRIC_VERSION} in {inst.bin_dir}")
    return inst


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true", help="rebuild even if cached")


def main(args: argparse.Namespace) -> int:
    try:
        install(force=getattr(args, "force", False))
    except InstallError as exc:
        print(f"uwbledger fabric install: error: {exc}", file=sys.stderr)
        return 1
    return 0
