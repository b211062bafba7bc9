"""Hostile command lines and files: exit 0 or one line on stderr, nothing outside --out, ledgers verify.

Hypothesis drives the real dispatcher in-process (``uwbledger.cli.main``): mutated scenario
and mapping files, hostile option values, hostile output folders, random ledger invocations.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings, strategies as st

from uwbledger import cli
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import scenario_dir

from tests._fuzz import edits, hostile_values, mutate, paths

PAPER = tomllib.loads((scenario_dir() / "paper.toml").read_text())
PAPER_PATHS = [p for p in paths(PAPER) if p]
#: examples per fuzz test (each run example is a real short run: about a second)
RUN_EXAMPLES = 40
LEDGER_EXAMPLES = 80
MAPPING_EXAMPLES = 100
_SLOW = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]


def _toml(data) -> str:
    """A TOML text of ``data`` (what a user could have written), or None if TOML cannot say it."""
    import tomli_w

    try:
        return tomli_w.dumps(data)
    except (TypeError, ValueError):
        return None


def _tree(root: Path, skip: Path | None = None) -> set[str]:
    out = set()
    for dirpath, dirnames, filenames in os.walk(root):
        if skip is not None and Path(dirpath) == skip.parent:
            dirnames[:] = [d for d in dirnames if Path(dirpath, d) != skip]
        out.update(str(Path(dirpath, f).relative_to(root)) for f in filenames)
    return out


def _check_outcome(rc: int, err: str, out_dir: Path | None) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    if rc != 0:
        assert len(lines) == 1, err
        assert "internal error" not in err, err
    if out_dir is not None and (out_dir / "ledger" / "ledger.sqlite").exists():
        rep = verify_ledger(out_dir / "ledger")
        assert rep.ok, rep.summary()


_NUMBERS = st.one_of(st.integers(-2**70, 2**70).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.sampled_from(["1e9", "inf", "-inf", "nan", "1e12", "4294967303", "-1", "0", "0.5", "1.5",
                                      "x", "", "\udcff"]))
_OPTIONS = st.lists(st.tuples(st.sampled_from(["--seed", "--duration", "--calibration-s", "--hysteresis",
                                               "--motion-prior", "--variants", "--ledger"]), _NUMBERS),
                    max_size=3)


@settings(max_examples=RUN_EXAMPLES, deadline=None, suppress_health_check=_SLOW)
@given(changes=st.none() | edits(PAPER_PATHS, hostile_values("Org1", "tiers-triangles", "auto")), options=_OPTIONS,
       ledger=st.sampled_from(["embedded", "none"]))
def test_fuzz_run(tmp_path_factory, capsys, changes, options, ledger):
    base = tmp_path_factory.mktemp("run")
    data = PAPER if changes is None else mutate(PAPER, changes)
    text = _toml(data)
    if text is None:
        return
    scenario = base / "s.toml"
    scenario.write_text(text)
    out = base / "out"
    argv = ["run", str(scenario), "--out", str(out), "--quiet", "--ledger", ledger]
    for flag, value in options:
        argv += [flag, value]
    argv += ["--duration", "0.6"]  # last wins: every run stays short
    before = _tree(base)
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse: usage errors
        rc = int(exc.code or 0)
    err = capsys.readouterr().err
    event(f"run exit {rc}")
    _check_outcome(rc, err, out)
    assert _tree(base, skip=out) == before  # nothing written outside --out


def _in_small_mount(tmp_path: Path, options: str, command: str) -> subprocess.CompletedProcess:
    """``command`` (shell, ``$M`` = the mount point) in a mount namespace of its own with a tmpfs
    mounted ``options`` (e.g. ``size=3m`` or ``ro``); the namespace ends with the command."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    script = f'mount -t tmpfs -o {options} tmpfs "$M" && {command}'
    return subprocess.run(["unshare", "-m", "sh", "-c", script], env={**os.environ, "M": str(mnt)},
                          capture_output=True, text=True, timeout=600)


def _can_mount(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    return _in_small_mount(tmp_path / "probe", "size=1m", "true").returncode == 0


UWB = f"{sys.executable} -m uwbledger.cli"


def test_a_full_disk_is_named_and_leaves_no_partial_output(tmp_path):
    """A real 3 MB tmpfs: the ledger names the full disk and verifies; --ledger none leaves no
    truncated report beside a complete-looking summary."""
    (tmp_path / "probe").mkdir()
    if not _can_mount(tmp_path):
        pytest.skip("cannot create a mount namespace here (needs unshare and CAP_SYS_ADMIN)")
    got = _in_small_mount(tmp_path, "size=3m", f'{UWB} run --duration 60 --quiet --out "$M/o"; echo "rc=$?"; '
                                               f'{UWB} ledger verify "$M/o/ledger"; echo "rc=$?"; '
                                               f'{UWB} run --duration 300 --quiet --ledger none --out "$M/n"; '
                                               f'echo "rc=$?"; ls -a "$M/n" 2>/dev/null || echo "(no folder)"')
    out, err = got.stdout, got.stderr
    assert "Traceback" not in err, err
    assert err.count("\n") == 2 and err.count("no space left on device (the disk is full)") == 2, err
    assert "rc=1\nOK:" in out and "\nrc=0\n" in out, out
    listing = out.rsplit("rc=1", 1)[1].split()
    assert "summary.json" not in listing and "report.html" not in listing, out  # nothing half-written
    assert not [n for n in listing if n.endswith(".tmp")], out


def test_a_read_only_file_system_is_one_line(tmp_path):
    (tmp_path / "probe").mkdir()
    if not _can_mount(tmp_path):
        pytest.skip("cannot create a mount namespace here (needs unshare and CAP_SYS_ADMIN)")
    got = _in_small_mount(tmp_path, "ro", f'{UWB} run --duration 2 --quiet --out "$M/o"; echo "rc=$?"; '
                                         f'{UWB} ledger init "$M/l"; echo "rc=$?"')
    assert "Traceback" not in got.stderr and got.stderr.count("\n") == 2, got.stderr
    assert got.stderr.count("read-only file system") == 2, got.stderr
    assert got.stdout.split() == ["rc=1", "rc=1"], got.stdout


@pytest.mark.parametrize("kind", ["read-only", "below a file", "a file", "in use"])
def test_hostile_output_folders(tmp_path, capsys, kind):
    out = tmp_path / "out"
    if kind == "read-only":
        out.mkdir()
        os.chmod(out, 0o555)
        if os.access(out, os.W_OK):  # root ignores the mode: a read-only bind is not ours to make
            pytest.skip("running as root: a 0555 folder stays writable")
    elif kind == "below a file":
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "out"
    elif kind == "a file":
        out.write_text("x")
    lock = None
    if kind == "in use":
        from uwbledger.files import FolderLock

        lock = FolderLock(out)
    try:
        rc = cli.main(["run", "--out", str(out), "--quiet", "--duration", "0.6", "--ledger", "none"])
    finally:
        if lock is not None:
            lock.release()
    err = capsys.readouterr().err
    assert rc != 0
    _check_outcome(rc, err, None)


def test_non_utf8_arguments_are_one_line(tmp_path, capsys):
    bad = os.fsdecode(b"\xff\xfe-scenario.toml")
    rc = cli.main(["run", bad, "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "not valid UTF-8" in err
    _check_outcome(rc, err, None)


@pytest.fixture(scope="module")
def ledger_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzzledger") / "l"
    assert cli.main(["ledger", "init", str(d)]) == 0
    return d


_WORDS = st.sampled_from(["pathtracking", "roleallocation", "trust", "SetNodes", "SetConfig", "Propose", "Approve",
                          "RecordPositions", "AllocateRoles", "GetNodes", "GetLatest", "Org1/admin", "Org2/client",
                          "../x", "/abs", "", "{}", '{"nodes":{"9":"Org1MSP"}}', "uwb", "1", "-1", "\udcff"])


@settings(max_examples=LEDGER_EXAMPLES, deadline=None, suppress_health_check=_SLOW)
@given(action=st.sampled_from(["invoke", "show", "history", "verify"]),
       words=st.lists(_WORDS | st.text(max_size=20), max_size=5), evaluate=st.booleans(),
       identity=st.sampled_from(["Org1/admin", "Org2/client", "Org3/peer0", "Org9/client", "x", "../../x"]))
def test_fuzz_ledger_commands(ledger_dir, capsys, action, words, evaluate, identity):
    argv = ["ledger", action, str(ledger_dir)]
    if action == "invoke":
        argv += ["--identity", identity] + (["--evaluate"] if evaluate else []) + words
    else:
        argv += words[:1] if action == "history" else []
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    captured = capsys.readouterr()
    event(f"ledger {action} exit {rc}")
    _check_outcome(rc, captured.err if rc else "", ledger_dir)


MAPPING = tomllib.loads((Path(__file__).resolve().parents[1] / "examples" / "tiers-shortbag.toml").read_text())
MAPPING_PATHS = [p for p in paths(MAPPING) if p]


@settings(max_examples=MAPPING_EXAMPLES, deadline=None, suppress_health_check=_SLOW)
@given(changes=edits(MAPPING_PATHS, hostile_values("TIERS", "estimate", "mocap", "header")),
       options=st.lists(st.tuples(st.sampled_from(["--motion-prior", "--ledger", "--variants"]),
                                  _NUMBERS), max_size=2))
def test_fuzz_replay_mapping_files(tmp_path_factory, capsys, changes, options):
    """Mutated mapping files and options through ``uwbledger replay`` (on a bag that is not there, so
    every example stops at the mapping, an option or the missing bag: one line each)."""
    base = tmp_path_factory.mktemp("replay")
    text = _toml(mutate(MAPPING, changes))
    if text is None:
        return
    (base / "m.toml").write_text(text)
    out = base / "out"
    argv = ["replay", str(base / "no-bag"), "--mapping", str(base / "m.toml"), "--out", str(out)]
    for flag, value in options:
        argv += [flag, value]
    before = _tree(base)
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    err = capsys.readouterr().err
    event(f"replay exit {rc}")
    assert rc != 0
    _check_outcome(rc, err, out)
    assert _tree(base, skip=out) == before
