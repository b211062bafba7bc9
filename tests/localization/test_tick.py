"""Tests of the per-tick localization strategy (uwbledger.localization.tick)."""

import numpy as np
from hypothesis import given, settings, strategies as st


def test_plausibility_gate_holds_a_teleporting_fix():
    from uwbledger.localization import SolveStats, localize_tick
    from uwbledger.pipeline.loop import improved_estimator
    from uwbledger.radio import RadioParams
    from uwbledger.scenario import load_scenario
    from uwbledger.sim.measurements import MeasurementSimulator
    from uwbledger.sim.robots import simulate_trajectories

    sc = load_scenario("paper")
    tr = simulate_trajectories(sc, 1.0, 0.02)
    cfg = improved_estimator(sc, RadioParams.noise_free())
    m = MeasurementSimulator(tr, RadioParams.noise_free(), np.random.default_rng(0), 200.0, {}).measure(
        0, 0.0, 0.2, [1, 2, 3, 6])
    truth = tr.at(0.1)
    prev = truth.copy()
    prev[4, :2] += [1.5, 0.0]  # node 5 (passive) was believed 1.5 m away
    st = SolveStats()
    est, ok, _ = localize_tick(m, sc.node_ids, np.zeros(8), prev, cfg, st, prev_ok=np.ones(8, bool))
    assert not ok[4] and np.allclose(est[4, :2], prev[4, :2])  # rejected: held
    assert ok[[0, 1, 2, 3, 5, 6, 7]].all()
    assert st.gated >= 1
    # a stale previous fix is not a reason to reject: the fresh fix is accepted
    prev_ok = np.ones(8, bool)
    prev_ok[4] = False
    est, ok, _ = localize_tick(m, sc.node_ids, np.zeros(8), prev, cfg, SolveStats(), prev_ok=prev_ok)
    assert ok[4] and np.hypot(*(est[4, :2] - truth[4, :2])) < 0.05


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["last", "median"]), st.booleans())
def test_range_matrix_equals_a_plain_per_pair_reduction(seed, how, offsets):
    # oracle: group the exchanges by unordered pair in a dict, take the latest / the median
    from uwbledger.localization.tick import range_matrix
    from uwbledger.radio.measurements import TickMeasurements

    rng = np.random.default_rng(seed)
    ids = sorted(rng.choice(np.arange(1, 12), size=int(rng.integers(2, 7)), replace=False).tolist())
    E = int(rng.integers(0, 60))
    pool = np.array(ids + [-3, 0, 40])  # ids the matrix does not know are dropped
    ti = rng.choice(pool, E)
    tj = rng.choice(pool, E)
    r = rng.uniform(0, 6, E)
    r[rng.random(E) < 0.1] = np.nan
    t = rng.permutation(E).astype(float)
    off = {nid: float(rng.uniform(0, 0.3)) for nid in ids[:-1]} if offsets else None
    m = TickMeasurements(0, 0.2, tuple(ids), (), t, ti, tj, r, np.zeros(0), np.zeros(0, int), np.zeros(0, int),
                         np.zeros(0, int), np.zeros(0))
    got = range_matrix(m, ids, how, 0.37, off)
    pos = {nid: a for a, nid in enumerate(ids)}
    groups: dict = {}
    for e in range(E):
        a, b = pos.get(int(ti[e]), -1), pos.get(int(tj[e]), -1)
        if a < 0 or b < 0 or not np.isfinite(r[e]):
            continue
        groups.setdefault((min(a, b), max(a, b)), []).append((t[e], r[e]))
    want = np.full((len(ids), len(ids)), np.nan)
    for (a, b), xs in groups.items():
        v = max(xs)[1] if how == "last" else float(np.median([x[1] for x in xs]))
        sub = (off.get(ids[a], 0.0) + off.get(ids[b], 0.0)) if off is not None else 0.37
        want[a, b] = want[b, a] = max(v - sub, 0.0)
    assert np.allclose(got, want, equal_nan=True, rtol=0, atol=1e-12)
