"""The same-run MDS baseline: exact ranges give the shape exactly, noise and bias show in its figure."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings, strategies as st

from uwbledger.evaluation.baseline import mds_baseline, pair_bias_matrix
from uwbledger.report.console import relative_lines
from uwbledger.report.relative import relative_section


def _ranges(truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(truth[:, :, None, :] - truth[:, None, :, :], axis=-1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), bias=st.floats(0.0, 0.5))
def test_exact_ranges_with_their_bias_subtracted_give_the_shape(seed: int, bias: float) -> None:
    rng = np.random.default_rng(seed)
    T, ids = 12, (2, 5, 6, 9)
    # a team moving smoothly (5 cm per tick): one handedness over the run is then decidable
    start, vel = rng.uniform(0, 5, (1, 4, 2)), rng.normal(0, 0.05, (1, 4, 2))
    truth = np.concatenate([start + vel * np.arange(T)[:, None, None], np.zeros((T, 4, 1))], axis=-1)
    # ... and a team that is nowhere near a line: a nearly collinear team is nearly its own mirror image,
    # so its handedness is not decidable from the snapshots (a draw 17 mm off a line flipped, 33 mm error)
    spread = [np.linalg.svd(x[:, :2] - x[:, :2].mean(0), compute_uv=False)[-1] for x in truth]
    assume(min(spread) > 0.2)
    R = _ranges(truth) + bias
    B = pair_bias_matrix(ids, lambda i, j: bias)
    out = mds_baseline(R, B, np.zeros(4), truth, ids, np.ones(4, bool), ranges="test", bias_note="test")
    assert out["snapshots_solved"] == T
    assert max(out["per_node_m"].values()) < 1e-6


def test_unsubtracted_bias_and_scored_nodes() -> None:
    rng = np.random.default_rng(3)
    T, ids = 30, (1, 2, 3, 4, 5)
    start = rng.uniform(0, 5, (1, 5, 2))
    truth = np.concatenate([start + 0.03 * np.arange(T)[:, None, None], np.zeros((T, 5, 1))], axis=-1)
    R = _ranges(truth) + 0.3 + rng.normal(0, 0.02, (T, 5, 5))
    R = 0.5 * (R + R.transpose(0, 2, 1))
    out = mds_baseline(R, np.zeros((5, 5)), np.zeros(5), truth, ids, np.array([False, True, True, True, True]),
                       ranges="r", bias_note="none")
    assert set(out["per_node_m"]) == {"2", "3", "4", "5"}  # node 1 (fixed) is not scored
    assert 0.02 < out["overall_m"] < 1.0 and "classical MDS" in out["measures"]
    rel = {"measures": "m", "chains": {}, "baseline_mds": out}
    assert any("classical MDS" in line for line in relative_lines(rel))
    assert "baseline: classical MDS" in relative_section(rel).body_html


def test_pair_bias_matrix_is_symmetric_per_node_sum() -> None:
    offs = {2: 0.1, 5: 0.2, 9: 0.05}
    B = pair_bias_matrix((2, 5, 9), lambda i, j: offs[i] + offs[j])
    assert np.allclose(B, B.T) and B[0, 1] == 0.1 + 0.2 and B[1, 1] == 0.0
