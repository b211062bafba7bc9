"""End-to-end: `uwbledger run` on a short paper scenario (embedded ledger), outputs and their invariants."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from uwbledger import cli
from uwbledger.report.summary import POSITIONS_HEADER, ROLES_HEADER

DURATION = "12"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "embedded"
    assert cli.main(["run", "--duration", DURATION, "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_summary_fields_present_and_sane(summary):
    s = summary
    for key in ("scenario", "seed", "ticks", "rate_hz", "k", "ledger", "nodes", "rmse_active_m", "rmse_passive_m",
                "passive_outside_hull", "localization_rate_hz", "latency_ms", "wall_s", "simulated_s", "variants"):
        assert key in s, key
    assert s["scenario"] == "paper" and s["ledger"] == "embedded" and s["k"] == 4 and s["rate_hz"] == 5.0
    assert s["ticks"] == int(float(DURATION) * 5) and s["simulated_s"] == pytest.approx(float(DURATION))
    assert sorted(s["nodes"], key=int) == [str(i) for i in range(1, 9)]
    for nid, nd in s["nodes"].items():
        for f in ("active_share_reference", "active_share_uwb", "overlap", "rmse_m"):
            assert 0.0 <= nd[f] <= (1.0 if f != "rmse_m" else 5.0), (nid, f, nd[f])
    # nodes 1 and 2 are always active, in both allocations
    for nid in ("1", "2"):
        assert s["nodes"][nid]["active_share_reference"] == 1.0 == s["nodes"][nid]["active_share_uwb"]
    # k = 4 active per tick: shares over all nodes sum to k
    assert sum(nd["active_share_uwb"] for nd in s["nodes"].values()) == pytest.approx(4.0)
    assert sum(nd["active_share_reference"] for nd in s["nodes"].values()) == pytest.approx(4.0)
    assert 0 < s["rmse_active_m"] < 0.5 and 0 < s["rmse_passive_m"] < 1.0
    assert 0.0 <= s["passive_outside_hull"] <= 1.0
    assert s["localization_rate_hz"]["active"] == pytest.approx(200 / 6, rel=1e-4)  # k(k-1)/2 = 6 exchanges per round
    assert 0 < s["localization_rate_hz"]["published_passive"] <= 5.0
    lat = s["latency_ms"]
    assert lat["allocation_in_process"]["n"] == s["ticks"]
    ledger_labels = [k for k in lat if k.startswith("ledger:")]
    # record, allocate, read back, and (embedded) the wait for the tick's background fsync
    assert len(ledger_labels) == 4 and "ledger: durable ack of the tick (fsync wait)" in ledger_labels
    for k in ledger_labels:
        assert lat[k]["n"] == s["ticks"] and 0 < lat[k]["p50"] <= lat[k]["p99"]
    assert set(s["variants"]) == {"improved", "paper"} and s["primary_variant"] == "improved"
    assert s["variants"]["improved"]["nodes"] == s["nodes"]
    assert s["ledger_check"]["roles_match_ledger"] is True
    assert s["ledger_check"]["assignments_on_ledger"] == s["ticks"]
    assert s["wall_s"] > 0
    cal = s["calibration"]
    assert cal["session_s"] == 2.0 and cal["max_abs_error_m"] < 0.05 and set(cal["offsets_m"]) == set(s["nodes"])


def test_csv_headers_and_shape(run_dir, summary):
    pos = _rows(run_dir / "positions.csv")
    roles = _rows(run_dir / "roles.csv")
    assert tuple(pos[0]) == POSITIONS_HEADER == (
        "tick", "t", "node", "role", "x_true", "y_true", "z_true", "x_est", "y_est", "z_est")
    assert tuple(roles[0]) == ROLES_HEADER == ("tick", "t", "node", "role_reference", "role_uwb")
    assert len(pos) - 1 == len(roles) - 1 == summary["ticks"] * 8
    assert {r[3] for r in pos[1:]} == {"active", "passive"}
    assert {r[3] for r in roles[1:]} | {r[4] for r in roles[1:]} == {"active", "passive"}
    vals = np.array([[float(v) for v in r[4:]] for r in pos[1:]])
    assert np.all(np.isfinite(vals))
    # tick 0: every node ranges actively (Algorithm 1's initialisation)
    assert all(r[3] == "active" for r in pos[1:9])
    # each tick: exactly k = 4 active in both allocations
    for s in range(summary["ticks"]):
        block = roles[1 + 8 * s: 9 + 8 * s]
        assert sum(r[3] == "active" for r in block) == 4 and sum(r[4] == "active" for r in block) == 4


def test_roles_csv_equal_roles_read_back_from_ledger(run_dir, summary):
    from uwbledger.ledger import open_ledger

    ledger = open_ledger("embedded", run_dir / "ledger", create=False)
    try:
        roles = ledger.gateway("Org2/client").get_network("uwbchannel").get_contract("roleallocation")
        stored = json.loads(roles.evaluate_transaction("GetAssignments", "0", str(summary["ticks"] - 1)))
        paths = ledger.gateway("Org3/client").get_network("uwbchannel").get_contract("pathtracking")
        path5 = json.loads(paths.evaluate_transaction("GetPath", "5", "uwb", "0", str(10 ** 9)))
    finally:
        ledger.close()
    by_tick = {a["tick"]: set(a["active"]) for a in stored["assignments"]}
    assert sorted(by_tick) == list(range(summary["ticks"]))
    csv_active: dict[int, set[int]] = {}
    for r in _rows(run_dir / "roles.csv")[1:]:
        if r[4] == "active":
            csv_active.setdefault(int(r[0]), set()).add(int(r[2]))
    assert csv_active == by_tick
    # every tick's position of node 5 is on the ledger and equals positions.csv (mm)
    recs = path5["records"] if isinstance(path5, dict) else path5
    assert len(recs) == summary["ticks"]
    est5 = [(round(float(r[7]) * 1000), round(float(r[8]) * 1000))
            for r in _rows(run_dir / "positions.csv")[1:] if r[2] == "5"]
    assert [(p["x_mm"], p["y_mm"]) for p in recs] == est5


def test_ledger_verify_passes(run_dir):
    proc = subprocess.run([sys.executable, "-m", "uwbledger.cli", "ledger", "verify", str(run_dir / "ledger")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_same_seed_identical_csvs_and_ledger_does_not_change_roles(run_dir, tmp_path):
    out = tmp_path / "none"
    assert cli.main(["run", "--duration", DURATION, "--out", str(out), "--quiet", "--ledger", "none"]) == 0
    for name in ("roles.csv", "positions.csv"):
        assert (out / name).read_bytes() == (run_dir / name).read_bytes(), name
    other = tmp_path / "seed"
    assert cli.main(["run", "--duration", "4", "--out", str(other), "--quiet", "--ledger", "none", "--seed", "99"]) == 0
    a = (other / "positions.csv").read_text().splitlines()
    b = (run_dir / "positions.csv").read_text().splitlines()[: len(a)]
    assert a[0] == b[0] and a[1:] != b[1:]


def test_report_sections_and_self_contained(run_dir):
    html = (run_dir / "report.html").read_text()
    for section in ("Table I analogue", "Estimated vs reference paths", "Role timeline", "Fig. 4 analogue",
                    "RMSE over time", "<svg"):
        assert section in html, section
    assert html.count('aria-label="robot ') == 6  # one path panel per robot, both chains in it
    assert '<a href="summary.json">' in html and "<pre>" not in html
    low = html.lower()
    assert "<script" not in low and "<link" not in low and "<img" not in low and "@import" not in low
    assert "url(" not in low.replace("url(#", "") and "src=" not in low  # url(#id): a clip path in the page
    stripped = low.replace('xmlns="http://www.w3.org/2000/svg"', "")
    assert "http://" not in stripped and "https://" not in stripped


def test_existing_output_is_refused_and_untouched(run_dir, capsys):
    before = (run_dir / "summary.json").read_bytes()
    assert cli.main(["run", "--duration", "2", "--out", str(run_dir), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (run_dir / "summary.json").read_bytes() == before


def test_crlb_variant_as_primary_goes_on_the_ledger_config(tmp_path):
    out = tmp_path / "crlb"
    assert cli.main(["run", "--duration", "3", "--out", str(out), "--quiet", "--variants", "improved-crlb"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["primary_variant"] == "improved-crlb" and list(s["variants"]) == ["improved-crlb"]
    assert s["ledger_check"]["config_on_ledger"]["cost"] == "tdoa-crlb"
    assert s["ledger_check"]["roles_match_ledger"] is True


def test_secondary_chain_in_child_process_gives_identical_results(tmp_path):
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    sc = load_scenario("paper")
    inline = run_experiment(sc, tmp_path / "inline", ledger="none", duration_s=6.0, workers=0)
    child = run_experiment(sc, tmp_path / "child", ledger="none", duration_s=6.0, workers=1)
    for name in ("roles.csv", "positions.csv"):
        assert (tmp_path / "inline" / name).read_bytes() == (tmp_path / "child" / name).read_bytes(), name
    assert inline.summary["solver_stats"] == child.summary["solver_stats"]
    assert list(child.summary["solver_stats"]) == ["improved", "paper"]
    assert inline.summary["secondary_chains"] == "in line"
    assert child.summary["secondary_chains"].startswith("1 in child process")
    for a, b in zip(inline.run.chains, child.run.chains):
        assert a.name == b.name and np.array_equal(a.est, b.est) and np.array_equal(a.alloc, b.alloc)


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_bad_workers_refused_before_anything_is_written(tmp_path, bad):
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    with pytest.raises(ValueError, match="workers"):
        run_experiment(load_scenario("paper"), tmp_path / "out", ledger="none", duration_s=2.0, workers=bad)
    assert not (tmp_path / "out").exists()


def test_failing_chain_worker_raises_with_its_error():
    from uwbledger.session.simulated import _ChainWorker

    w = _ChainWorker("not", "the", "right", "arguments")
    with pytest.raises(RuntimeError, match="(?s)secondary chain worker failed.*TypeError"):
        w.result()


def test_child_started_before_the_ledger_is_killed_when_the_ledger_fails(tmp_path, monkeypatch):
    # the secondary chain's child starts before the ledger is opened (its start-up overlaps the
    # ledger's); if opening the ledger fails, no child may be left running
    import uwbledger.ledger as ledger_pkg
    import uwbledger.session.simulated as run_mod
    from uwbledger.scenario import load_scenario

    started = []

    class Recording(run_mod._ChainWorker):
        def __init__(self, *a):
            super().__init__(*a)
            started.append(self)

    def broken(*a, **k):
        raise RuntimeError("ledger unavailable (test)")

    monkeypatch.setattr(run_mod, "_ChainWorker", Recording)
    monkeypatch.setattr(ledger_pkg, "open_client", broken)
    with pytest.raises(RuntimeError, match="ledger unavailable"):
        run_mod.run_experiment(load_scenario("paper"), tmp_path / "o", ledger="embedded", duration_s=2.0, workers=1)
    assert len(started) == 1 and started[0]._call._proc.poll() is not None


def test_main_waits_for_the_child_only_after_the_last_tick(tmp_path):
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    out = run_experiment(load_scenario("paper"), tmp_path / "w", ledger="none", duration_s=2.0, workers=1)
    w = out.summary["secondary_chains_wait_s"]
    assert isinstance(w, float) and 0.0 <= w <= out.summary["wall_s"]


def test_summary_splits_the_main_threads_cpu_by_stage(tmp_path):
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    out = run_experiment(load_scenario("paper"), tmp_path / "c", ledger="embedded", duration_s=2.0, workers=1)
    mc = out.summary["main_process_cpu"]
    pt = mc["per_tick_ms"]
    assert set(pt) == {"simulate_measurements", "uwb_chains_in_process", "reference_allocation", "ledger_calls",
                       "loop_other"}
    assert all(v >= 0 for v in pt.values()) and mc["setup_s"] > 0
    assert pt["ledger_calls"] > 0 and pt["uwb_chains_in_process"] > 0
    # the non-ledger total is every stage but the ledger calls (rounding aside)
    assert abs(mc["non_ledger_per_tick_ms"] - (sum(pt.values()) - pt["ledger_calls"])) < 1e-3
    none = run_experiment(load_scenario("paper"), tmp_path / "n", ledger="none", duration_s=2.0, workers=1)
    assert none.summary["main_process_cpu"]["per_tick_ms"]["ledger_calls"] == 0.0


def test_tick_time_is_in_the_summary(tmp_path):
    from uwbledger.scenario import load_scenario
    from uwbledger.session.simulated import run_experiment
    from uwbledger.session.sinks import RealtimePacer

    out = run_experiment(load_scenario("paper"), tmp_path / "run", ledger="none", duration_s=2.0, workers=0)
    tt = out.summary["tick_time"]
    assert tt["ticks"] == 10 and tt["period_ms"] == 200.0 and "paced" not in tt
    assert 0 < tt["wall_p50_ms"] <= tt["wall_p99_ms"] <= tt["wall_max_ms"]
    assert 0 <= tt["over_period"] <= 10 and tt["cpu_p50_ms"] > 0
    paced = run_experiment(load_scenario("paper"), tmp_path / "paced", ledger="none", duration_s=1.0, workers=0,
                           sinks=[RealtimePacer(1.0)])
    assert paced.summary["tick_time"]["paced"]["speed"] == 1.0 and paced.summary["wall_s"] >= 0.8
