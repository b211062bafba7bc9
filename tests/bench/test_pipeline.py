import argparse
import json

from uwbledger.bench import pipeline as bench


def test_bench_pipeline_prints_rows_stage_split_and_checks_roles(capsys):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--duration", "2", "--ledgers", "none,embedded", "--workers", "1"])
    assert bench.main(args) == 0
    out = capsys.readouterr().out
    assert "roles.csv identical across runs: True" in out
    assert "main-thread CPU per tick by stage" in out
    doc = json.loads(out.strip().splitlines()[-1])
    runs = {r["run"]: r for r in doc["rows"]}
    assert set(runs) == {"none/w1", "embedded/w1"}
    assert runs["none/w1"]["main_process_cpu"]["per_tick_ms"]["ledger_calls"] == 0.0
    assert runs["embedded/w1"]["main_process_cpu"]["per_tick_ms"]["ledger_calls"] > 0.0


def test_bench_pipeline_rejects_bad_workers(capsys):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    assert bench.main(p.parse_args(["--workers", "x"])) == 2
    assert "--workers" in capsys.readouterr().out


def test_bench_pipeline_scale_rows_json(capsys):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    assert bench.main(p.parse_args(["--json", "--sizes", "8,50", "--scale-duration", "1"])) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = doc["rows"]
    # the paper scenario with its own cost; swarm-50 with its default (tdoa-crlb) and the paper's side by side
    assert [(r["n"], r["cost"], r["scenario_default_cost"]) for r in rows] == [
        (8, "tiers-triangles", True), (50, "tdoa-crlb", True), (50, "tiers-triangles", False)]
    for r in rows:
        assert r["ticks"] == 5 and r["x_real_time"] > 0 and r["x_real_time_loop_cpu"] > 0
        assert set(r["main_thread_cpu_per_tick_ms"]) >= {"simulate_measurements", "ledger_calls"}
        assert 0 < r["tick_wall_p50_ms"] <= r["tick_wall_p99_ms"]
        assert 0.0 <= r["passive_outside_hull"] <= 1.0 and r["relative_rmse_passive_m"] >= 0.0


def test_bench_pipeline_scale_rejects_unknown_size(capsys):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    assert bench.main(p.parse_args(["--sizes", "7"])) == 2
    assert "--sizes" in capsys.readouterr().err
