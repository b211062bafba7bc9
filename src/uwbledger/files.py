"""Writing files safely: inside a given folder, exclusively, atomically.

Every output and every piece of key material the project writes goes through here:

- :func:`confined` joins path parts below a root and refuses a result whose resolved
  path leaves the resolved root (``..``, absolute parts, symbolic links pointing out);
- :func:`write_exclusive` creates a new file with its mode (``O_CREAT | O_EXCL |
  O_NOFOLLOW``): never through an existing file or link, so a private key is 0600
  from its first byte and never overwrites anything;
- :func:`write_atomic` writes a temporary file beside the target, fsyncs it and
  renames it over the target, so a reader (or a crash, or a full disk) sees the old
  file or the complete new one, never a truncated one.

OS errors are raised as :class:`OutputError` with one line naming the path and the
reason (``describe_os_error``), e.g. "no space left on device (the disk is full)".
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from uwbledger.errors import UwbledgerError, describe_os_error


class OutputError(UwbledgerError, OSError):
    """A file could not be written where it was asked for; the message says where and why."""


def confined(root: str | os.PathLike[str], *parts: str) -> Path:
    """``root / parts...``, refusing a path that resolves outside ``root`` (raises OutputError)."""
    base = Path(root)
    path = base.joinpath(*parts)
    real_base = base.resolve()
    real = path.resolve()
    if real != real_base and real_base not in real.parents:
        raise OutputError(f"{path}: refused, it lies outside {base}")
    return path


def _mkdir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create folder {folder}: {describe_os_error(exc)}") from None


def _fill(fd: int, data: bytes, path: Path, written: str) -> None:
    """Write ``data`` to ``fd`` and fsync it; on failure remove ``written`` and raise OutputError."""
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise _failed(path, exc, written) from None


def _failed(path: Path, exc: OSError, partial: str) -> OutputError:
    """The error for a failed write of ``path``, after removing the ``partial`` file."""
    try:
        os.unlink(partial)
    except OSError:
        pass
    return OutputError(f"cannot write {path}: {describe_os_error(exc)}")


def write_exclusive(path: str | os.PathLike[str], data: bytes, mode: int = 0o644) -> None:
    """Create ``path`` (which must not exist, not even as a link) with ``mode`` and write ``data``."""
    path = Path(path)
    _mkdir(path.parent)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    except FileExistsError:
        raise OutputError(f"{path}: already exists; refusing to write through an existing file") from None
    except OSError as exc:
        raise OutputError(f"cannot create {path}: {describe_os_error(exc)}") from None
    _fill(fd, data, path, str(path))


def write_atomic(path: str | os.PathLike[str], data: bytes | str, mode: int = 0o644) -> None:
    """Replace ``path`` with ``data`` atomically (temporary file in the same folder + rename)."""
    path = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    _mkdir(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {describe_os_error(exc)}") from None
    _fill(fd, raw, path, tmp)
    try:
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as exc:
        raise _failed(path, exc, tmp) from None


LOCK_NAME = ".uwbledger.lock"


class FolderLock:
    """An exclusive claim on an output folder (``flock`` on ``<folder>/.uwbledger.lock``).

    Held while a run writes the folder; a second run on the same folder gets
    :class:`OutputError` at once instead of both writing it. The kernel releases the
    lock when the process ends, however it ends; the file is removed on release, and the
    folder too if this lock created it and it is still empty.
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        import fcntl

        self.folder = Path(folder)
        self._created = not os.path.lexists(self.folder)  #: removed again on release if still empty
        _mkdir(self.folder)
        self.path = self.folder / LOCK_NAME
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise OutputError(f"cannot use {self.folder}: {describe_os_error(exc)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise OutputError(f"{self.folder} is in use by another uwbledger process; choose another folder") from None
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None
        if self._created:  # a session that failed before writing anything leaves no empty folder
            try:
                os.rmdir(self.folder)
            except OSError:
                pass

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
