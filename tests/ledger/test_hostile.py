"""The embedded ledger against hostile names, foreign files, garbage keys, a full disk and a live writer."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sqlite3
import threading

import pytest

from uwbledger.cli import main
from uwbledger.ledger.embedded import EmbeddedLedger, LedgerError, create_ledger
from uwbledger.ledger.embedded.store import DB_NAME
from uwbledger.ledger.embedded.verify import verify_ledger
from uwbledger.scenario import OrgSpec, load_scenario


def _tree(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else b"")
            for p in sorted(root.rglob("*"))}


def _with_org(scenario, name):
    orgs = (OrgSpec(name, "EvilMSP"),) + scenario.orgs[1:]
    nodes = tuple(dataclasses.replace(n, owner=name) if n.owner == scenario.orgs[0].name else n
                  for n in scenario.nodes)
    return dataclasses.replace(scenario, orgs=orgs, nodes=nodes)


@pytest.mark.parametrize("name", ["/some/dir", "../../x", "..", "Org1/../../../x"])
def test_an_organisation_name_never_becomes_a_path(tmp_path, name):
    before = _tree(tmp_path)
    with pytest.raises(LedgerError, match="not a safe identifier"):
        create_ledger(tmp_path / "out" / "ledger", _with_org(load_scenario(), name))
    assert _tree(tmp_path) == before  # nothing created, inside or outside


def test_an_existing_key_is_never_overwritten(tmp_path):
    led = tmp_path / "ledger"
    key = led / "crypto" / "Org1" / "ca" / "key.pem"
    key.parent.mkdir(parents=True)
    key.write_bytes(b"old key")
    os.chmod(key, 0o644)
    with pytest.raises(LedgerError, match="already exists"):
        create_ledger(led, load_scenario())
    assert key.read_bytes() == b"old key" and (key.stat().st_mode & 0o777) == 0o644
    assert sorted(p.name for p in led.iterdir()) == ["crypto"]


def test_keys_are_created_0600(tmp_path):
    create_ledger(tmp_path / "l", load_scenario())
    keys = list((tmp_path / "l" / "crypto").rglob("key.pem"))
    assert len(keys) == 6 * 4
    assert {k.stat().st_mode & 0o777 for k in keys} == {0o600}


def test_a_failed_start_removes_what_it_created(tmp_path):
    bad = dataclasses.replace(load_scenario(), cost="no-such-cost")  # past the schema: the contract refuses
    with pytest.raises(Exception, match="no-such-cost"):
        create_ledger(tmp_path / "new", bad)
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "keep.txt").write_text("mine")
    with pytest.raises(Exception, match="no-such-cost"):
        create_ledger(tmp_path / "mine", bad)
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["keep.txt"]
    create_ledger(tmp_path / "mine", load_scenario())  # the folder is usable again


def test_ledger_init_on_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["ledger", "init", str(f)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a folder" in err and f.read_text() == "x"


@pytest.fixture()
def foreign(tmp_path):
    d = tmp_path / "foreign"
    d.mkdir()
    con = sqlite3.connect(d / DB_NAME)
    con.execute("CREATE TABLE notes (t TEXT)")
    con.execute("INSERT INTO notes VALUES ('mine')")
    con.commit()
    con.close()
    return d


@pytest.mark.parametrize("argv", [["show"], ["history", "KEY"], ["verify"],
                                  ["invoke", "--identity", "Org1/client", "--evaluate", "pathtracking", "GetNodes"],
                                  ["invoke", "--identity", "Org1/client", "pathtracking", "GetNodes"]])
def test_a_foreign_sqlite_file_is_named_and_left_unchanged(foreign, capsys, argv):
    before = _tree(foreign)
    assert main(["ledger", argv[0], str(foreign), *argv[1:]]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a uwbledger ledger" in err and "Traceback" not in err
    after = _tree(foreign)
    after.pop("LOCK", None)  # a submit takes the ledger's lock file before it looks
    assert after == before


@pytest.fixture(scope="module")
def ledger_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("l") / "ledger"
    create_ledger(d, load_scenario())
    return d


def _digest(d) -> dict[str, str]:
    # the database and the lock file; a read-only SQLite connection to a WAL database may leave
    # SQLite's own empty -wal and -shm index files beside it (the database bytes stay the same)
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())
            if p.is_file() and not p.name.endswith(("-wal", "-shm"))}


def test_read_only_commands_never_modify_the_ledger(ledger_dir, capsys):
    before = _digest(ledger_dir)
    for argv in (["show"], ["history", "nodes"], ["verify"],
                 ["invoke", "--identity", "Org2/client", "--evaluate", "pathtracking", "GetNodes"]):
        assert main(["ledger", argv[0], str(ledger_dir), *argv[1:]]) == 0, argv
    capsys.readouterr()
    assert _digest(ledger_dir) == before


def test_a_garbage_key_is_one_line(tmp_path, capsys):
    d = tmp_path / "l"
    create_ledger(d, load_scenario())
    (d / "crypto" / "Org2" / "users" / "client" / "key.pem").write_bytes(b"\x00garbage")
    assert main(["ledger", "invoke", str(d), "--identity", "Org2/client", "--evaluate", "pathtracking",
                 "GetNodes"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a readable unencrypted PEM private key" in err


def test_a_full_disk_is_named(tmp_path):
    d = tmp_path / "l"
    create_ledger(d, load_scenario())
    with EmbeddedLedger(d) as led:
        pages = led.store.db.execute("PRAGMA page_count").fetchone()[0]
        led.store.db.execute(f"PRAGMA max_page_count={pages}")  # SQLite's SQLITE_FULL, as on a full disk
        client = led.gateway("Org2/client").get_network().get_contract("pathtracking")
        rec = '{"positions":[{"node":4,"quality_ppm":5,"x_mm":1,"y_mm":2,"z_mm":3}],"source":"uwb","t_ms":100,"tick":0}'
        with pytest.raises(Exception, match=r"no space left on device \(the disk is full\)"):
            for _ in range(50):
                client.submit_transaction("RecordPositions", rec.replace('"t_ms":100', f'"t_ms":{100 + _}'))
        led.store.db.execute("PRAGMA max_page_count=1073741823")
    assert verify_ledger(d).ok


def test_verify_is_correct_beside_a_live_writer(tmp_path):
    d = tmp_path / "l"
    create_ledger(d, load_scenario())
    stop = threading.Event()
    errors: list[BaseException] = []

    def write() -> None:
        try:
            with EmbeddedLedger(d) as led:
                contracts = {o: led.gateway(f"Org{o}/client").get_network().get_contract("pathtracking")
                             for o in range(1, 7)}
                t = 0
                while not stop.is_set():
                    t += 1
                    calls = [(contracts[o], "RecordPositions",
                              [f'{{"positions":[{{"node":{o + 2},"quality_ppm":5,"x_mm":{t},"y_mm":2,"z_mm":3}}],'
                               f'"source":"uwb","t_ms":{t},"tick":{t}}}']) for o in range(1, 7)]
                    for sub in led.submit_batch(calls):
                        sub.get_status()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        reports = [verify_ledger(d)]
        while len(reports) < 5 or (reports[-1].blocks <= reports[0].blocks and writer.is_alive()):
            reports.append(verify_ledger(d))  # until five verifies ran and the ledger grew meanwhile
    finally:
        stop.set()
        writer.join()
    assert not errors
    assert all(r.ok for r in reports), [r.summary() for r in reports if not r.ok]
    assert reports[-1].blocks > reports[0].blocks >= 3  # it verified a ledger that grew meanwhile
