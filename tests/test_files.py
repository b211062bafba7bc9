"""uwbledger.files: confined, exclusive and atomic writes; uwbledger.errors: names and OS errors."""

from __future__ import annotations

import errno
import os

import pytest
from hypothesis import given, strategies as st

from uwbledger.errors import describe_os_error, is_safe_name
from uwbledger.files import OutputError, confined, write_atomic, write_exclusive


@pytest.mark.parametrize("name", ["/some/dir", "../../x", "..", ".", "", "a/b", ".hidden", "-x", "a" * 65,
                                  "ä", "a b", "a\x00", "a\n"])
def test_unsafe_names_are_refused(name):
    assert not is_safe_name(name)


@pytest.mark.parametrize("name", ["Org1", "Org1MSP", "a", "tiers.lab-1_x", "9", "a" * 64])
def test_safe_names_pass(name):
    assert is_safe_name(name)


@given(st.text(max_size=80))
def test_a_safe_name_is_one_plain_path_component(name):
    if is_safe_name(name):
        assert "/" not in name and name not in (".", "..") and not name.startswith((".", "-"))


def test_confined_refuses_paths_that_leave_the_root(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    assert confined(root, "a", "b") == root / "a" / "b"
    for parts in (("/some/dir",), ("..", "x"), ("a", "..", "..", "x")):
        with pytest.raises(OutputError, match="outside"):
            confined(root, *parts)
    (root / "link").symlink_to(tmp_path)
    with pytest.raises(OutputError, match="outside"):
        confined(root, "link", "key.pem")


def test_write_exclusive_never_writes_through_an_existing_file_or_link(tmp_path):
    target = tmp_path / "key.pem"
    write_exclusive(target, b"secret", 0o600)
    assert target.read_bytes() == b"secret" and (target.stat().st_mode & 0o777) == 0o600
    with pytest.raises(OutputError, match="already exists"):
        write_exclusive(target, b"other", 0o600)
    assert target.read_bytes() == b"secret"
    victim = tmp_path / "victim"
    victim.write_bytes(b"keep")
    os.chmod(victim, 0o644)
    (tmp_path / "link.pem").symlink_to(victim)
    with pytest.raises(OutputError):
        write_exclusive(tmp_path / "link.pem", b"x", 0o600)
    assert victim.read_bytes() == b"keep" and (victim.stat().st_mode & 0o777) == 0o644


def test_write_atomic_replaces_whole_or_not_at_all(tmp_path, monkeypatch):
    target = tmp_path / "report.html"
    write_atomic(target, "old")
    write_atomic(target, "new")
    assert target.read_text() == "new"

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match="no space left on device"):
        write_atomic(target, "truncated?")
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]  # no temporary file left


def test_write_atomic_below_a_file_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder|a file"):
        write_atomic(tmp_path / "file" / "out" / "summary.json", "{}")


def test_describe_os_error_names_the_reason():
    assert describe_os_error(OSError(errno.ENOSPC, "x", "/d/f")) == "/d/f: no space left on device (the disk is full)"
    assert "read-only" in describe_os_error(OSError(errno.EROFS, "x"))


def test_a_folder_lock_refuses_a_second_user_and_is_released(tmp_path):
    from uwbledger.files import FolderLock

    with FolderLock(tmp_path / "out") as lock:
        assert lock.path.exists()
        with pytest.raises(OutputError, match="in use by another uwbledger process"):
            FolderLock(tmp_path / "out")
    assert not (tmp_path / "out").exists()  # created by the lock, still empty: removed again
    (tmp_path / "out").mkdir()
    with FolderLock(tmp_path / "out"):
        (tmp_path / "out" / "summary.json").write_text("{}")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["summary.json"]  # outputs stay
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder|a file"):
        FolderLock(tmp_path / "file" / "out")
