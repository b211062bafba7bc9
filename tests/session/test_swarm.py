"""The pipeline on the swarm scenario (n = 50, k = 8, 11.2 m square) with default options.

Before the fix, tick 0 (all 50 nodes active, 40 exchanges for 1225 pairs)
produced positions tens of metres off that became the next ticks' priors:
active RMSE 24-29 m. The chains now start from the surveyed start layout and
the default calibration session is long enough for every pair.
"""

from __future__ import annotations

import numpy as np
import pytest

from uwbledger.pipeline.calibration import CalibrationError
from uwbledger.session.simulated import run_experiment
from uwbledger.scenario import load_scenario


@pytest.fixture(scope="module")
def swarm50(tmp_path_factory):
    sc = load_scenario("swarm-50")
    return run_experiment(sc, tmp_path_factory.mktemp("s50") / "run", ledger="none", duration_s=3.0,
                          variants=("improved", "improved-crlb", "paper"))


def test_swarm50_default_run_is_accurate(swarm50):
    s = swarm50.summary
    assert s["ticks"] == 15
    for v in ("improved", "improved-crlb"):  # both allocation costs
        assert s["variants"][v]["rmse_active_m"] < 0.3, v
        assert s["variants"][v]["rmse_passive_m"] < 0.3, v
    # the plain chain (no calibration, plain LS) is worse but no longer tens of metres off
    assert s["variants"]["paper"]["rmse_active_m"] < 1.5
    # every tick of every chain: no position wildly off (the old failure was 20-100 m at tick 0)
    run = swarm50.run
    for ch in run.chains:
        err = np.hypot(*(ch.est[:, :, :2] - run.truth[:, :, :2]).transpose(2, 0, 1))
        assert err.max() < 3.0, ch.name
        assert np.isfinite(ch.est).all()


def test_swarm50_summary_states_calibration_and_prior(swarm50):
    cal = swarm50.summary["calibration"]
    assert cal["method"].startswith("static all-pairs session")
    assert cal["session_s"] == pytest.approx(18.375) and cal["pairs"] == 1225
    assert cal["rounds"] == pytest.approx(3.0, abs=0.01)
    assert cal["max_abs_error_m"] < 0.05
    assert "start layout" in swarm50.summary["initial_prior"]
    html = (swarm50.out_dir / "report.html").read_text()
    assert "18.4 s" in html or "18.38 s" in html or "18.375 s" in html


def test_swarm50_without_calibration_says_so(tmp_path):
    out = run_experiment(load_scenario("swarm-50"), tmp_path / "run", ledger="none", duration_s=1.0,
                         variants=("improved",), calibration_s=0.0)
    assert out.summary["calibration"]["method"].startswith("none")
    assert out.summary["rmse_active_m"] < 0.5
    assert "No calibration session" in (tmp_path / "run" / "report.html").read_text()


def test_too_short_calibration_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(CalibrationError, match="cannot range all 1225 pairs"):
        run_experiment(load_scenario("swarm-50"), tmp_path / "run", ledger="none", duration_s=1.0,
                       calibration_s=2.0)
    assert not (tmp_path / "run").exists()


def test_many_rejected_listeners_are_solved_together(tmp_path):
    """The plain chain (no bias calibration) has its warm fixes rejected by the residual test at
    scale; the batch fallback then fixes them in one call, and the fixes are good."""
    from uwbledger.localization.tick import MANY_FALLBACK_MIN

    out = run_experiment(load_scenario("swarm-200"), tmp_path / "run", ledger="none", duration_s=2.0,
                         variants=("paper",), calibration_s=0, workers=0)
    st = out.summary["solver_stats"]["paper"]
    assert st["passive_many"] >= MANY_FALLBACK_MIN
    assert out.summary["rmse_passive_m"] < 0.5
    assert np.isfinite(out.run.chains[0].est).all()
