"""``uwbledger fabric install``: build Hyperledger Fabric v2.5 LTS from source.

What it produces, all outside the checkout, under :func:`fabric_home`
(default ``~/.cache/uwbledger/fabric/2.5.16``, override with the environment
variable ``UWBLEDGER_FABRIC_HOME``)::

    bin/peer, bin/orderer, bin/configtxgen, bin/osnadmin, bin/cryptogen, bin/configtxlator
    bin/fabric-ca-server, bin/fabric-ca-client   (fabric-ca v1.5.21, cgo; if it builds)
    config/           Fabric's sampleconfig (core.yaml, orderer.yaml, configtx.yaml)
    builders/ccaas/   the chaincode-as-a-service external builder (detect/build/release)
    install.json      the manifest: what was built, from which source, with which Go

The source (:mod:`.source`) is the release's source archive or an unpacked tree
(``--source PATH`` or ``$UWBLEDGER_FABRIC_SOURCE``), verified against the pinned
release before anything is written and built offline from its ``vendor/``; or,
with no source named, Fabric's Go module at the release commit from the Go
module proxy. fabric-ca always comes from its Go module (a tagged release).

The cache is keyed by the release commit, the Go version and the source's
checksum, and trusted only when the manifest -- written last, atomically --
matches all three and every file it lists is intact; anything else (stale,
half-built, tampered) is rebuilt. A cached run only checks (about a second).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from uwbledger.errors import UwbledgerError

from . import source as _source
from .source import FABRIC_COMMIT, FABRIC_MODULE, FABRIC_TAG, FABRIC_VERSION, Source, SourceError

#: The binaries ``uwbledger fabric up`` needs, and their main packages.
BINARIES: dict[str, str] = {
    "peer": "./cmd/peer",
    "orderer": "./cmd/orderer",
    "configtxgen": "./cmd/configtxgen",
    "osnadmin": "./cmd/osnadmin",
    "cryptogen": "./cmd/cryptogen",
    "configtxlator": "./cmd/configtxlator",  # decodes/encodes configs, computes a channel config update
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
LDFLAGS = (f"-s -w -X {FABRIC_MODULE}/common/metadata.Version={FABRIC_VERSION} "
           f"-X {FABRIC_MODULE}/common/metadata.CommitSHA={FABRIC_COMMIT[:7]}")
MANIFEST = "install.json"
#: Seconds between "still building" lines while one binary compiles.
PROGRESS_EVERY_S = 30.0


class InstallError(UwbledgerError, RuntimeError):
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
        return _ca_ok(self, _read_manifest(self))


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
# Go
# --------------------------------------------------------------------------


def _go() -> str:
    go = shutil.which("go")
    if go is None:
        raise InstallError(
            "the Go toolchain ('go') is not on PATH; Fabric is built from its Go source. "
            "Install Go >= 1.26.4 and run 'uwbledger fabric install' again."
        )
    return go


def _go_version(go: str) -> str:
    proc = subprocess.run([go, "version"], capture_output=True, text=True)
    if proc.returncode != 0 or not proc.stdout.startswith("go version "):
        raise InstallError(f"'{go} version' failed: {(proc.stderr or proc.stdout).strip()[:200]}")
    return proc.stdout.strip()


def _go_env(modflag: str, *, offline: bool = False, cgo: bool = False) -> dict[str, str]:
    """The environment for ``go``: ``-mod=`` flag, no VCS stamping; offline = no proxy at all."""
    env = dict(os.environ)
    flags = [f for f in env.get("GOFLAGS", "").split() if not f.startswith("-mod=")]
    if "-buildvcs=false" not in flags:
        flags.append("-buildvcs=false")
    flags.append(modflag)
    env["GOFLAGS"] = " ".join(flags)
    env["CGO_ENABLED"] = "1" if cgo else "0"
    if offline:
        env["GOPROXY"] = "off"
    return env


def _run_with_progress(cmd: list[str], cwd: Path | str, env: dict[str, str], what: str, t_start: float) -> None:
    """Run one ``go build``; its output goes to the terminal, a line every 30 s says it is alive."""
    proc = subprocess.Popen(cmd, cwd=cwd, env=env)
    t0 = time.monotonic()
    while True:
        try:
            rc = proc.wait(timeout=PROGRESS_EVERY_S)
            break
        except subprocess.TimeoutExpired:
            _log(f"  still building {what}: {time.monotonic() - t0:.0f} s on it, "
                 f"{time.monotonic() - t_start:.0f} s elapsed")
    if rc != 0:
        raise InstallError(f"'go build' of {what} failed (exit {rc}); see the compiler output above")


def _build_fabric(go: str, src_dir: Path, inst: Installation, source: Source,
                  names: tuple[str, ...] = tuple(BINARIES)) -> None:
    """Build ``names`` (default: all :data:`BINARIES`) one by one (progress: which, i of n, elapsed)."""
    if source.offline:
        env = _go_env("-mod=vendor", offline=True)
    else:
        env = _go_env("-mod=mod")
    n = len(names)
    t_start = time.monotonic()
    mode = "offline from vendor/" if source.offline else "from the Go module (-mod=mod)"
    _log(f"building {n} Fabric binaries {mode}; minutes on 2 cores from a cold Go build cache")
    for i, (name, pkg) in enumerate(((b, BINARIES[b]) for b in names), start=1):
        _log(f"[{i}/{n}] {name} ({time.monotonic() - t_start:.0f} s elapsed)")
        t0 = time.monotonic()
        cmd = [go, "build", "-trimpath", "-ldflags", LDFLAGS, "-o", str(inst.binary(name)), pkg]
        _run_with_progress(cmd, src_dir, env, f"{name} ({i} of {n})", t_start)
        _log(f"[{i}/{n}] {name} built in {time.monotonic() - t0:.0f} s")
    _log(f"Fabric binaries built in {time.monotonic() - t_start:.0f} s")


# --------------------------------------------------------------------------
# fabric-ca
# --------------------------------------------------------------------------


def _ca_ok(inst: Installation, manifest: dict) -> bool:
    ca = manifest.get("fabric_ca", {})
    return bool(ca.get("ok")) and ca.get("version") == FABRIC_CA_VERSION and all(
        _file_matches(inst.binary(b), ca.get("sha256", {}).get(b), full=False) for b in CA_BINARIES)


def _install_ca(inst: Installation, go: str) -> dict:
    """Build fabric-ca-server/-client v1.5.21 from its Go module (tagged release, cgo).

    Never raises: a failure is recorded in the manifest and reported, and the network
    falls back to cryptogen (``network.json`` field ``crypto`` says which).
    """
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        _log("fabric-ca NOT built: it needs cgo and no C compiler (gcc) is on PATH; the network will use cryptogen")
        return {"ok": False, "version": FABRIC_CA_VERSION, "error": "no C compiler for cgo"}
    # 'go install ...@v1.5.21' would be the one-liner, but it also asks the proxy for the
    # module's version list (deprecation check), which some proxies refuse; downloading
    # the tagged release and building in its module-cache directory needs only the tag.
    env = _go_env("-mod=mod", cgo=True)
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
    t_start = time.monotonic()
    n = len(CA_BINARIES)
    for i, (name, module_pkg) in enumerate(CA_BINARIES.items(), start=1):
        _log(f"[{i}/{n}] fabric-ca {FABRIC_CA_VERSION} {name} (cgo; {time.monotonic() - t_start:.0f} s elapsed)")
        cmd = [go, "build", "-trimpath", "-ldflags", CA_LDFLAGS, "-o", str(inst.binary(name)),
               "./" + module_pkg.removeprefix(FABRIC_CA_MODULE + "/")]
        try:
            _run_with_progress(cmd, src, env, f"fabric-ca {name} ({i} of {n})", t_start)
        except InstallError as exc:
            _log(f"fabric-ca NOT built ({exc}); the network will use cryptogen instead")
            return {"ok": False, "version": FABRIC_CA_VERSION, "error": str(exc)}
    _log(f"fabric-ca built in {time.monotonic() - t_start:.0f} s")
    return {"ok": True, "version": FABRIC_CA_VERSION, "sha256": {b: _sha256(inst.binary(b)) for b in CA_BINARIES}}


# --------------------------------------------------------------------------
# The manifest (cache key)
# --------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _file_matches(path: Path, digest: str | None, *, full: bool) -> bool:
    """``path`` exists (executable if in bin/) and, with ``full``, has the recorded sha256."""
    if not digest or not path.is_file():
        return False
    if path.parent.name == "bin" and not os.access(path, os.X_OK):
        return False
    return not full or _sha256(path) == digest


def _read_manifest(inst: Installation) -> dict:
    try:
        data = json.loads((inst.home / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _write_manifest(inst: Installation, data: dict) -> None:
    """Write the manifest atomically (temp file, fsync, rename): it is either whole or absent."""
    tmp = inst.home / f".{MANIFEST}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, inst.home / MANIFEST)
    dir_fd = os.open(inst.home, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _cache_problem(inst: Installation, manifest: dict, *, go_version: str | None,
                   source: Source | None, full: bool, binaries: tuple[str, ...] = tuple(BINARIES)) -> str | None:
    """Why the cache cannot be trusted, or None if it can.

    ``go_version`` / ``source`` None: not compared (a cache built from any verified
    source of the release, with any Go, is used). ``full``: re-hash every file.
    """
    if not manifest:
        return f"no {MANIFEST} (nothing built yet, or a build that did not finish)"
    if manifest.get("commit") != FABRIC_COMMIT:
        return f"built from commit {str(manifest.get('commit'))[:12]}, not {FABRIC_COMMIT[:12]}"
    if go_version is not None and manifest.get("go") != go_version:
        return f"built with '{manifest.get('go')}', the Go here is '{go_version}'"
    if source is not None and manifest.get("source", {}).get("checksum") != source.checksum:
        return f"built from another source ({manifest.get('source', {}).get('checksum', '?')[:19]}...)"
    files = manifest.get("files", {})
    expected = [f"bin/{b}" for b in binaries] + [f"config/{c}" for c in SAMPLECONFIG_FILES]
    for rel in expected:
        if not _file_matches(inst.home / rel, files.get(rel), full=full):
            return f"{rel} is missing or differs from what was built"
    return None


def _record(source: Source, go_version: str, inst: Installation, fabric_ca: dict) -> dict:
    files = {f"bin/{b}": _sha256(inst.binary(b)) for b in BINARIES}
    files.update({f"config/{c}": _sha256(inst.config_dir / c) for c in SAMPLECONFIG_FILES})
    return {
        "version": FABRIC_VERSION, "tag": FABRIC_TAG, "commit": FABRIC_COMMIT, "go": go_version,
        "source": {"kind": source.kind, "checksum": source.checksum},
        "binaries": list(BINARIES), "files": files,
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "fabric_ca": fabric_ca,
    }


# --------------------------------------------------------------------------
# Install
# --------------------------------------------------------------------------


def installed(home: Path | None = None) -> Installation:
    """The installation under ``home``; raises :class:`InstallError` if incomplete."""
    inst = _installation(home or fabric_home())
    problem = _cache_problem(inst, _read_manifest(inst), go_version=None, source=None, full=False)
    if problem is not None:
        raise InstallError(f"Fabric {FABRIC_VERSION} is not installed under {inst.home} ({problem}): "
                           "run 'uwbledger fabric install'")
    _write_builder(inst.builder_dir)
    return inst


def install(home: Path | None = None, force: bool = False,
            source: str | os.PathLike[str] | None = None) -> Installation:
    """Build (or find cached) Fabric binaries; idempotent. Raises :class:`InstallError`.

    ``source``: a release archive or tree (default ``$UWBLEDGER_FABRIC_SOURCE``;
    neither: the Go module). A source that is not the pinned release is refused
    before anything is written. Concurrent installs into one home wait for each
    other (a file lock).
    """
    import fcntl

    path = _source.requested_path(source)
    try:
        verified = _source.verify(path) if path is not None else None
    except SourceError as exc:
        raise InstallError(str(exc)) from None
    go = _go()  # a clear error before anything is created
    go_version = _go_version(go)
    h = home or fabric_home()
    h.mkdir(parents=True, exist_ok=True)
    with open(h / ".install.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _install_locked(_installation(h), go, go_version, verified, force)


def _install_locked(inst: Installation, go: str, go_version: str, source: Source | None,
                    force: bool) -> Installation:
    manifest = _read_manifest(inst)
    problem = "--force" if force else _cache_problem(inst, manifest, go_version=go_version, source=source,
                                                     full=True)
    if problem is None:
        _write_builder(inst.builder_dir)
        built_from = manifest.get("source", {})
        _log(f"cached: Fabric {FABRIC_VERSION} ({FABRIC_COMMIT[:12]}, {go_version.removeprefix('go version ')}, "
             f"from {built_from.get('kind')} {built_from.get('checksum', '')[:19]}...) in {inst.bin_dir}: "
             f"{', '.join(BINARIES)}")
        _ensure_ca(inst, go, manifest)
        return inst
    added = () if force else _added_binaries(inst, manifest, go_version, source)
    if added:
        return _build_added(inst, go, manifest, source, added)
    _log(f"building: {problem}")
    (inst.home / MANIFEST).unlink(missing_ok=True)  # a build that does not finish leaves no manifest
    with tempfile.TemporaryDirectory(prefix="uwbledger-fabric-src-") as tmp:
        src_dir, source = _prepare(go, source, Path(tmp))
        _log(f"source: {source.describe()}")
        inst.bin_dir.mkdir(parents=True, exist_ok=True)
        _build_fabric(go, src_dir, inst, source)
        inst.config_dir.mkdir(parents=True, exist_ok=True)
        for name in SAMPLECONFIG_FILES:
            shutil.copyfile(src_dir / "sampleconfig" / name, inst.config_dir / name)
    _write_builder(inst.builder_dir)
    ver = subprocess.run([str(inst.binary("peer")), "version"], capture_output=True, text=True)
    if f"Version: {FABRIC_VERSION}" not in ver.stdout:
        raise InstallError(f"built peer does not report version {FABRIC_VERSION}: {ver.stdout}{ver.stderr}")
    ca = _install_ca(inst, go)
    _write_manifest(inst, _record(source, go_version, inst, ca))
    _log(f"installed Fabric {FABRIC_VERSION} in {inst.bin_dir}")
    return inst


def _added_binaries(inst: Installation, manifest: dict, go_version: str, source: Source | None) -> tuple[str, ...]:
    """Binaries of :data:`BINARIES` that an otherwise intact cache was built without (a tool added
    since), or ``()`` if the cache has another problem (then everything is rebuilt)."""
    have = manifest.get("files", {})
    added = tuple(b for b in BINARIES if f"bin/{b}" not in have)
    if not added or len(added) == len(BINARIES) or (source is None and manifest.get("source", {}).get("kind") != "module"):
        return ()
    kept = tuple(b for b in BINARIES if b not in added)
    ok = _cache_problem(inst, manifest, go_version=go_version, source=source, full=True, binaries=kept) is None
    return added if ok else ()


def _build_added(inst: Installation, go: str, manifest: dict, source: Source | None,
                 added: tuple[str, ...]) -> Installation:
    """Build only ``added`` from the cache's own source; the manifest (still true of the binaries it
    lists meanwhile) is replaced, atomically, once they are built."""
    _log(f"building: the cache has no {', '.join(added)} (the other binaries are intact and kept)")
    with tempfile.TemporaryDirectory(prefix="uwbledger-fabric-src-") as tmp:
        src_dir, source = _prepare(go, source, Path(tmp))
        _build_fabric(go, src_dir, inst, source, added)
    manifest = dict(manifest, binaries=list(BINARIES))
    manifest["files"] = dict(manifest.get("files", {}), **{f"bin/{b}": _sha256(inst.binary(b)) for b in added})
    _write_manifest(inst, manifest)
    _write_builder(inst.builder_dir)
    _log(f"installed {', '.join(added)} in {inst.bin_dir}")
    return inst


def _prepare(go: str, source: Source | None, tmp: Path) -> tuple[Path, Source]:
    """The directory to build in, and its source (the Go module if none was named)."""
    if source is not None:
        if source.kind == "archive":
            _log(f"unpacking {source.path}")
        return _source.unpack(source, tmp), source
    _log(f"source: go mod download {FABRIC_MODULE}@{FABRIC_COMMIT} ({FABRIC_TAG})")
    try:
        module, directory = _source.download_module(go, _go_env("-mod=mod"))
    except SourceError as exc:
        raise InstallError(f"cannot get Fabric {FABRIC_TAG}: {exc}") from None
    return directory, module


def _ensure_ca(inst: Installation, go: str, manifest: dict) -> None:
    """A cached Fabric: build fabric-ca if this manifest has no outcome for its version yet."""
    ca = manifest.get("fabric_ca", {})
    if ca.get("version") != FABRIC_CA_VERSION or (ca.get("ok") and not _ca_ok(inst, manifest)):
        manifest["fabric_ca"] = _install_ca(inst, go)
        _write_manifest(inst, manifest)
    elif _ca_ok(inst, manifest):
        _log(f"cached: fabric-ca {FABRIC_CA_VERSION}: {', '.join(CA_BINARIES)}")
    else:
        _log(f"fabric-ca {FABRIC_CA_VERSION} did not build earlier (the network uses cryptogen); "
             "'uwbledger fabric install --force' retries")
