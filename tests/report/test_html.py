"""The HTML report renders for runs of any length, including runs shorter than the RMSE window."""

from __future__ import annotations

import re

import numpy as np
import pytest

from uwbledger.report.html import render_report
from uwbledger.report.summary import ChainData, RunData, build_summary


def _run(T: int, n: int = 6, rate_hz: float = 5.0, err_m: float = 0.2) -> RunData:
    rng = np.random.default_rng(T)
    truth = np.zeros((T, n, 3))
    truth[:, :, :2] = rng.uniform(0, 5, size=(1, n, 2)) + 0.05 * np.arange(T)[:, None, None]
    truth[:, 0, :2] = 0.0
    truth[:, 1, :2] = [5.0, 0.0]
    ref = np.zeros((T, n), bool)
    ref[:, :4] = True
    est = truth.copy()
    est[:, 2:, 0] += err_m  # every robot err_m off along x
    ch = ChainData("improved", "test chain", est, np.ones((T, n), bool), ref.copy(), ref.copy(), [0.001] * T)
    return RunData("short", 1, "none", 4, rate_hz, tuple(range(1, n + 1)),
                   np.array([False, False] + [True] * (n - 2)), np.arange(1, T + 1) / rate_hz, truth, ref,
                   [ch], {})


@pytest.mark.parametrize("T", [1, 3, 9, 10, 11, 40])
def test_report_renders_for_short_runs(T):
    run = _run(T)
    html = render_report(run, build_summary(run))
    assert html.startswith("<!DOCTYPE html>") and html.endswith("</html>")
    assert "RMSE over time" in html
    assert "nan" not in html.lower().replace("nano", "")


@pytest.mark.parametrize("T", [1, 3, 25])
def test_rmse_over_time_plots_the_true_constant_error(T):
    # every robot is 0.2 m off at every tick: the moving-window RMSE is 0.2 m everywhere, also at the
    # edges of the run and when the run is shorter than the window (no zero padding pulling it down)
    from uwbledger.report.html import _rmse_over_time

    run = _run(T, err_m=0.2)
    svg = _rmse_over_time(run)
    # the y axis goes to 1.1 * 0.2 m; every plotted point then sits at the same pixel height
    ys = [float(y) for y in re.findall(r"[ ,\"M](?:[-\d.]+),([-\d.]+)", svg.split("<polyline", 1)[-1].split("/>")[0])]
    if T >= 2:
        assert len(ys) == T and max(ys) - min(ys) < 1e-6


def test_scaling_section_plots_both_schemes_with_the_run_marked():
    from uwbledger.report.html import _scaling
    from uwbledger.roles.scaling import scaling_rows

    run = _run(20, n=50)
    run.k = 8
    run.localization_rate_hz = {"active": 200 / 28, "passive": 200 / 28, "all_active": 200 / 1225}
    html = _scaling(run, build_summary(run))
    assert html.count("<polyline") == 2  # role allocation and all-active curves
    assert "this run: n = 50" in html
    row = scaling_rows([50], 200.0, 25.0)[0]
    assert f"{row['min_rate_allocated_hz']:.3g} Hz with role allocation" in html
    assert f"vs {row['all_active_hz']:.3g} Hz with all nodes active" in html
    # the curves span n = 4 .. 500 on a log rate axis: 500 nodes all active is ~0.0016 Hz
    assert ">0.001<" in html and ">10<" in html


def test_scaling_section_without_rates_says_so():
    from uwbledger.report.html import _scaling

    run = _run(3)
    html = _scaling(run, {"radio": {}})
    assert "nothing to plot" in html


def test_report_states_its_encodings_and_links_the_summary_instead_of_dumping_it():
    from uwbledger.report.html import OVERLAP_GOOD, ReportSection

    run = _run(40)
    s = build_summary(run)
    html = render_report(run, s, sections=[ReportSection("Extra <checks>", "<p id=extra>body</p>")],
                         duration_label="of recording replayed")
    assert "(8 s of recording replayed)" in html
    assert "<title>uwbledger — short, seed 1, none ledger</title>" in html
    assert f"≥ {100 * OVERLAP_GOOD:g} %" in html  # the overlap colour threshold is stated
    assert '<a href="summary.json">summary.json</a>' in html
    assert '"rmse_active_m"' not in html and "<pre>" not in html  # no raw JSON
    assert html.index("</h1>") < html.index("<h2>Extra &lt;checks&gt;</h2><p id=extra>body</p>") < html.index(
        "Role agreement")
    assert "issue" not in html.lower()
    # every chart is labelled on both axes
    assert html.count("<svg") == html.count('class="xlabel"') == html.count('class="ylabel"')
    # the latency numbers appear once (the list under the box plot), not in a second table
    assert html.count("allocate() in-process") == 1


@pytest.mark.parametrize("err", [0.013, 0.2, 0.77, 3.0])
def test_rmse_axis_is_labelled_at_zero_and_at_its_top(err):
    from uwbledger.report.html import _rmse_over_time

    svg = _rmse_over_time(_run(30, err_m=err))
    labels = re.findall(r'text-anchor="end">([^<]+)</text>', svg)
    vals = [float(v) for v in labels]
    assert vals[0] == 0.0 and vals[-1] >= err  # both ends of the y axis carry a tick
    assert vals[-1] <= max(0.05, 2.5 * err * 1.1)  # the axis floor is 5 cm


def test_a_replay_is_titled_by_its_recording_not_a_seed():
    from uwbledger.report.html import report_title

    s = {"scenario": "tiers-shortbag", "seed": 0, "ledger": "embedded", "replay": {"bag": "data/tiers-shortbag"}}
    assert report_title(s) == "uwbledger — tiers-shortbag, replay of tiers-shortbag, embedded ledger"
    assert report_title({**s, "replay": None}) == "uwbledger — tiers-shortbag, seed 0, embedded ledger"
