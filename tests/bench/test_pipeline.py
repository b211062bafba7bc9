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
