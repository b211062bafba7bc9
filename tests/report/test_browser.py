"""report.html in real headless Chromium: it renders, nothing overflows the viewport, every chart is labelled.

Chromium is Debian's (scripts/install-test-packages, run by scripts/test); a missing
browser fails these tests loudly rather than skipping them.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from tests.report.chromium import inspect
from uwbledger.report.html import MAX_PANELS, render_report
from uwbledger.report.summary import ChainData, RunData, build_summary


def _check(found: dict, png: Path) -> None:
    assert found["overflow"] == [], found["overflow"]
    assert found["scrollWidth"] <= found["viewport"]
    assert found["svgs"] >= 5
    assert found["unlabelled"] == [], found["unlabelled"]
    assert found["textOutside"] == [], found["textOutside"]
    assert found["textOverlap"] == [], found["textOverlap"]
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


@pytest.mark.slow
def test_report_of_a_real_run_renders_in_chromium(tmp_path):
    from uwbledger.session.simulated import run_experiment
    from uwbledger.scenario import load_scenario

    out = tmp_path / "run"
    res = run_experiment(load_scenario("paper"), out, ledger="embedded", duration_s=20.0)
    png = tmp_path / "report.png"
    found = asyncio.run(inspect(out / "report.html", png))
    _check(found, png)
    s = res.summary
    assert found["title"] == f"uwbledger — {s['scenario']}, seed {s['seed']}, embedded ledger"
    # six robots, one path panel each, plus timeline, disagreement count, latency, RMSE and scaling charts
    assert found["svgs"] == 6 + 5


def _swarm(n: int, T: int = 60) -> RunData:
    rng = np.random.default_rng(n)
    truth = np.zeros((T, n, 3))
    truth[:, :, :2] = rng.uniform(0, 30, (1, n, 2)) + np.cumsum(rng.normal(0, 0.05, (T, n, 2)), axis=0)
    truth[:, 0, :2], truth[:, 1, :2] = 0.0, [30.0, 0.0]
    ref = rng.random((T, n)) < 0.1
    ref[:, :2] = True
    est = truth + rng.normal(0, 0.1, truth.shape)
    alloc = ref ^ (rng.random((T, n)) < 0.02)
    ch = ChainData("improved", "synthetic", est, np.ones((T, n), bool), alloc, alloc, [0.004] * T)
    run = RunData("swarm-test", 3, "none", 20, 5.0, tuple(range(1, n + 1)), np.array([False, False] + [True] * (n - 2)),
                  np.arange(1, T + 1) / 5.0, truth, ref, [ch], {"ledger: allocate roles (submit→commit)": [0.003] * T},
                  {"active": 0.5, "passive": 0.5, "all_active": 200 / (n * (n - 1) / 2)})
    return run


def test_a_200_node_report_stays_readable_in_chromium(tmp_path):
    run = _swarm(200)
    html = tmp_path / "report.html"
    html.write_text(render_report(run, build_summary(run)))
    png = tmp_path / "report.png"
    found = asyncio.run(inspect(html, png))
    _check(found, png)
    text = html.read_text()
    # a stated subset of the robots gets panels and rows; aggregates cover all 198
    assert found["svgs"] == MAX_PANELS + 5
    assert f"{MAX_PANELS} of 198 robots: the 6 whose roles agree least" in text
    assert "over all 198 robots" in text
    assert text.count("<tr><td>Node ") == MAX_PANELS
