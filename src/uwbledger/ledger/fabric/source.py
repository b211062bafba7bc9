"""Where Fabric's source comes from, and the proof that it is the pinned release.

Three kinds of source, each identified by a checksum that keys the install cache:

- ``archive``: a ``.tar.gz`` made by ``git archive --prefix=fabric-2.5.16/`` of the
  release commit. Proof: its sha256 equals :data:`FABRIC_ARCHIVE_SHA256`.
- ``tree``: an unpacked archive or a checkout. Proof: ``go.mod`` names Fabric's
  module, the Makefile's ``FABRIC_VER`` is the release, a ``.git`` checkout (if
  any) is at the release commit with no local changes, and the content digest of
  its files (:func:`tree_digest`, ``.git`` left out) equals
  :data:`FABRIC_TREE_DIGEST`, the digest of the release archive's files.
- ``module``: Fabric's Go module at the release commit from the Go module proxy
  (``go mod download``); the Go toolchain checks it against the checksum database.

Archives and trees carry Fabric's ``vendor/`` folder, so they build with no network.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

from uwbledger.errors import UwbledgerError

FABRIC_MODULE = "github.com/hyperledger/fabric"
FABRIC_VERSION = "2.5.16"
FABRIC_TAG = "v2.5.16"
#: The v2.5.16 release commit (the module has no /v2 suffix: pin the commit).
FABRIC_COMMIT = "f871cf92a026aba7b12e6f06d71ded3e6e659d71"
FABRIC_ARCHIVE_NAME = f"fabric-{FABRIC_VERSION}-src.tar.gz"
#: Top folder of the archive (``git archive --prefix``).
FABRIC_ARCHIVE_PREFIX = f"fabric-{FABRIC_VERSION}"
#: sha256 of ``git archive --format=tar.gz --prefix=fabric-2.5.16/ <release commit>``.
FABRIC_ARCHIVE_SHA256 = "c9413cd0b483ae52a1e7a5be029510228cd62d3e5c3e2b80df05de1fb3ebc4a6"
#: :func:`tree_digest` of that archive's unpacked top folder.
FABRIC_TREE_DIGEST = "546b837fc3147f1459a9588def01a5f83b6eeacbef32ad14640297a6f5579290"
#: Environment variable naming the source when ``--source`` is not given.
SOURCE_ENV = "UWBLEDGER_FABRIC_SOURCE"

_CHUNK = 1 << 20


class SourceError(UwbledgerError, RuntimeError):
    """The named source is not the pinned Fabric release (one line: what and why)."""


@dataclass(frozen=True)
class Source:
    """A verified Fabric source: what kind, where, and its checksum (the cache key)."""

    kind: str  #: "archive", "tree" or "module"
    path: Path | None  #: the archive or tree as named; None for the module
    checksum: str  #: "sha256:<hex>" (archive), "tree:<hex>" (tree), "h1:<base64>" (module)

    @property
    def offline(self) -> bool:
        """True if the source carries ``vendor/`` and builds with ``GOPROXY=off``."""
        return self.kind in ("archive", "tree")

    def describe(self) -> str:
        where = f" {self.path}" if self.path else f" {FABRIC_MODULE}@{FABRIC_COMMIT[:12]}"
        return f"{self.kind}{where} ({self.checksum[:19]}...)"


def requested_path(arg: str | os.PathLike[str] | None) -> Path | None:
    """The source path asked for: ``--source``, else ``$UWBLEDGER_FABRIC_SOURCE``, else None."""
    value = os.fspath(arg) if arg else os.environ.get(SOURCE_ENV, "")
    return Path(value).expanduser().resolve() if value else None


def how_to_get_source() -> str:
    """The sentence every refusal ends with: which ``--source`` works."""
    return (f"use --source PATH (or ${SOURCE_ENV}) with PATH the release archive {FABRIC_ARCHIVE_NAME} "
            f"(sha256 {FABRIC_ARCHIVE_SHA256}; git archive --format=tar.gz --prefix={FABRIC_ARCHIVE_PREFIX}/ "
            f"{FABRIC_COMMIT}) or that archive unpacked")


def verify(path: Path) -> Source:
    """Check that ``path`` is the pinned release (archive or tree); raise :class:`SourceError` if not.

    Reads the source only; nothing is written anywhere.
    """
    if not path.exists():
        raise SourceError(f"{path}: no such file or directory; {how_to_get_source()}")
    if path.is_dir():
        return _verify_tree(path)
    return _verify_archive(path)


def _verify_archive(path: Path) -> Source:
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                digest.update(chunk)
    except OSError as exc:
        raise SourceError(f"{path}: cannot read: {exc.strerror}") from None
    got = digest.hexdigest()
    if got != FABRIC_ARCHIVE_SHA256:
        raise SourceError(f"{path} is not the Fabric {FABRIC_VERSION} source archive (sha256 {got}, "
                          f"expected {FABRIC_ARCHIVE_SHA256}); {how_to_get_source()}")
    return Source("archive", path, f"sha256:{got}")


def _tree_release_problem(path: Path) -> str | None:
    """Why the tree's metadata is not the release (None if it is)."""
    gomod = path / "go.mod"
    if not gomod.is_file():
        return "has no go.mod: not a Go module tree"
    first = gomod.read_text(errors="replace").splitlines()[:1]
    if first != [f"module {FABRIC_MODULE}"]:
        return f"go.mod declares {first[0] if first else 'nothing'!r}, not 'module {FABRIC_MODULE}'"
    makefile = path / "Makefile"
    m = re.search(r"^FABRIC_VER\s*\?=\s*(\S+)", makefile.read_text(errors="replace") if makefile.is_file() else "",
                  re.MULTILINE)
    if m is None:
        return "has no FABRIC_VER in its Makefile: cannot tell its version"
    if m.group(1).removeprefix("v") != FABRIC_VERSION:
        return f"is Fabric {m.group(1)} (Makefile FABRIC_VER), not {FABRIC_VERSION}"
    if not (path / "vendor" / "modules.txt").is_file():
        return "has no vendor/modules.txt: it cannot build offline"
    return _git_problem(path)


def _git_problem(path: Path) -> str | None:
    """For a git checkout: not at the release commit, or with local changes."""
    if not (path / ".git").exists() or shutil.which("git") is None:
        return None
    head = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        return f"is an unreadable git checkout ({head.stderr.strip().splitlines()[-1:]})"
    if head.stdout.strip() != FABRIC_COMMIT:
        return f"is a git checkout at {head.stdout.strip()[:12]}, not the release commit {FABRIC_COMMIT[:12]}"
    dirty = subprocess.run(["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True)
    if dirty.stdout.strip():
        return f"is a git checkout of the release commit with local changes ({len(dirty.stdout.splitlines())} files)"
    return None


def tree_digest(root: Path) -> str:
    """sha256 over every file below ``root`` (``.git`` left out), in sorted path order.

    Each entry is ``relative path NUL kind NUL content-sha256 LF`` with kind ``x``
    (executable file), ``f`` (file) or ``l`` (symlink, its target hashed), so a
    changed byte, a renamed, added or removed file, or a changed executable bit
    all change the digest. Directories themselves are not hashed.
    """
    outer = hashlib.sha256()
    entries: list[tuple[str, Path]] = []
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath) == root and ".git" in dirnames:
            dirnames.remove(".git")
        rel = Path(dirpath).relative_to(root)
        entries.extend(((rel / n).as_posix(), Path(dirpath) / n) for n in filenames)
        entries.extend(((rel / n).as_posix(), Path(dirpath) / n) for n in dirnames if (Path(dirpath) / n).is_symlink())
    for rel, full in sorted(entries):
        st = full.lstat()
        if stat.S_ISLNK(st.st_mode):
            kind, content = "l", hashlib.sha256(os.readlink(full).encode()).hexdigest()
        else:
            kind = "x" if st.st_mode & stat.S_IXUSR else "f"
            inner = hashlib.sha256()
            with open(full, "rb") as f:
                while chunk := f.read(_CHUNK):
                    inner.update(chunk)
            content = inner.hexdigest()
        outer.update(f"{rel}\0{kind}\0{content}\n".encode())
    return outer.hexdigest()


def _verify_tree(path: Path) -> Source:
    problem = _tree_release_problem(path)
    if problem is None:
        digest = tree_digest(path)
        if digest != FABRIC_TREE_DIGEST:
            problem = (f"has the release's metadata but its files differ from the release "
                       f"(content digest {digest[:16]}..., expected {FABRIC_TREE_DIGEST[:16]}...)")
    if problem is not None:
        raise SourceError(f"{path} is not the Fabric {FABRIC_VERSION} source tree: it {problem}; "
                          f"{how_to_get_source()}")
    return Source("tree", path, f"tree:{digest}")


def unpack(source: Source, into: Path) -> Path:
    """The directory to build in: the tree itself, or the archive unpacked below ``into``."""
    if source.kind != "archive":
        assert source.path is not None
        return source.path
    assert source.path is not None
    with tarfile.open(source.path, "r:gz") as tar:
        # The sha256 pins the archive, so its members are known; the "data" filter
        # still refuses absolute paths, links out of the tree and device files.
        tar.extractall(into, filter="data")
    top = into / FABRIC_ARCHIVE_PREFIX
    if not (top / "go.mod").is_file():  # pragma: no cover - the checksum rules this out
        raise SourceError(f"{source.path}: no {FABRIC_ARCHIVE_PREFIX}/go.mod inside")
    return top


def download_module(go: str, env: dict[str, str]) -> tuple[Source, Path]:
    """``go mod download`` the release commit; raise :class:`SourceError` naming the refusal."""
    proc = subprocess.run([go, "mod", "download", "-json", f"{FABRIC_MODULE}@{FABRIC_COMMIT}"],
                          capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    try:
        info = json.loads(proc.stdout) if proc.stdout.strip() else {}
    except json.JSONDecodeError:
        info = {}
    directory = Path(info["Dir"]) if info.get("Dir") else None
    if directory is not None and (directory / "go.mod").is_file() and info.get("Sum"):
        return Source("module", None, str(info["Sum"])), directory
    reason = (info.get("Error") or proc.stderr.strip() or f"exit {proc.returncode}").splitlines()
    raise SourceError(f"the Go module proxy refused {FABRIC_MODULE}@{FABRIC_COMMIT[:12]} "
                      f"({reason[-1] if reason else 'no reason given'}); {how_to_get_source()}")
