import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization import solve_active_frame, tdoa_locate
from uwbledger.pipeline.fastsolve import active_frame_gn, irls_weights, tdoa_batch

coord = st.floats(-3.0, 6.0, allow_nan=False)


def _frame(pts):
    P = np.zeros((len(pts) + 2, 3))
    P[1, 0] = 3.4
    P[2:, :2] = pts
    return P


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 4.0), st.floats(0.5, 4.0)), min_size=2, max_size=4),
       st.floats(-0.08, 0.08), st.floats(-0.08, 0.08))
def test_active_frame_noise_free_recovers_truth_from_nearby_prior(pts, dx, dy):
    P = _frame(np.array(pts))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(d, np.nan)
    prior = P.copy()
    prior[1:, 0] += dx
    prior[2:, 1] += dy
    r = active_frame_gn(d, prior, np.zeros(len(P)))
    sep = np.min(d[np.isfinite(d)])
    if sep > 0.2:
        assert r.ok.all()
        assert np.allclose(r.pos, P, atol=2e-3)
        assert np.all(np.isfinite(r.cov_xy[r.ok]))


def test_active_frame_matches_localization_room_with_noise():
    rng = np.random.default_rng(3)
    P = _frame(np.array([[1.0, 2.0], [2.5, 3.0]]))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + rng.normal(0, 0.05, (4, 4))
    d = (d + d.T) / 2
    np.fill_diagonal(d, np.nan)
    ours = active_frame_gn(d, P, np.zeros(4))
    ref = solve_active_frame([1, 2, 3, 4], d, {i + 1: P[i] for i in range(4)}, dim=2)
    for i in range(4):
        assert np.allclose(ours.pos[i], ref[i + 1].position, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 3.1), st.floats(0.3, 3.5)), min_size=1, max_size=4))
def test_tdoa_batch_noise_free_inside_hull(listeners):
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.4, 3.8, 0], [0, 3.8, 0.0]])
    X = np.array(listeners)
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]]
    r = tdoa_batch(A, pairs, D, X + 0.05, np.zeros(len(X)))
    assert r.ok.all()
    assert np.allclose(r.pos[:, :2], X, atol=1e-3)


def test_tdoa_batch_agrees_with_tdoa_locate_and_handles_missing():
    rng = np.random.default_rng(5)
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0], [0.5, 2.5, 0.0]])
    X = np.array([[1.5, 1.2], [2.2, 1.8]])
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]] + rng.normal(0, 0.03, (2, len(pairs)))
    D[1, 2] = np.nan
    r = tdoa_batch(A, pairs, D, X, np.zeros(2), loss="soft_l1")
    assert r.ok.all()  # a missing difference does not invalidate the fix
    r = tdoa_batch(A, pairs, D, X, np.zeros(2))
    assert r.ok.all()
    for q in range(2):
        m = np.isfinite(D[q])
        e = tdoa_locate(A, pairs[m], D[q, m], np.append(X[q], 0.0), dim=2)
        assert np.allclose(r.pos[q, :2], e.position[:2], atol=2e-3)


def test_tdoa_batch_flags_garbage():
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0.0]])
    pairs = np.array([(0, 1), (0, 2), (1, 2)])
    D = np.array([[5.0, -7.0, 9.0]])  # impossible differences (|d| > baseline)
    r = tdoa_batch(A, pairs, D, np.array([[1.0, 1.0]]), np.zeros(1))
    assert not r.ok[0]
    assert np.all(np.isfinite(r.pos))


def test_irls_weights():
    r = np.array([0.0, 0.1, 1.0])
    assert np.allclose(irls_weights(r, "linear", 0.1), 1)
    w = irls_weights(r, "soft_l1", 0.1)
    assert w[0] == 1 and w[2] < w[1] < 1


def test_pipeline_with_executor_gives_the_same_roles():
    """Running the ledger round trip on a worker thread must not change anything (fake in-memory ledger)."""
    from concurrent.futures import ThreadPoolExecutor

    from uwbledger.pipeline.loop import Pipeline, UwbChain, improved_estimator, paper_estimator
    from uwbledger.radio import RadioParams
    from uwbledger.roles import allocate
    from uwbledger.scenario import load_scenario
    from uwbledger.sim.measurements import MeasurementSimulator
    from uwbledger.sim.robots import simulate_trajectories

    sc = load_scenario("paper")

    class FakeLedger:
        def __init__(self):
            self.calls = []

        def publish(self, tick, t, est, ok, sigma):
            self.calls.append(tick)
            a = allocate(est[:, :2], sc.k, always_active=(0, 1))
            return tuple(sc.node_ids[i] for i in a.active), {"fake": 0.0}

    tr = simulate_trajectories(sc, 6.0, 0.02)
    results = []
    for ex in (None, ThreadPoolExecutor(max_workers=1)):
        fake = FakeLedger()
        chains = [UwbChain(sc, improved_estimator(sc, RadioParams()), fake), UwbChain(sc, paper_estimator(sc))]
        sims = [MeasurementSimulator(tr, RadioParams(), np.random.default_rng(i), 200.0, {}) for i in range(2)]
        pipe = Pipeline(sc, chains, ex)
        seq = []
        for s in range(25):
            meas = {c.cfg.name: sim.measure(s, 0.2 * s, 0.2 * s + 0.2, c.next_active) for c, sim in zip(chains, sims)}
            r = pipe.step(s, 0.2 * s + 0.2, meas, tr.pos[10 * s])
            seq.append((r.chains["improved"].next_active, r.chains["paper"].next_active, r.reference_active))
        assert fake.calls == list(range(25))
        results.append(seq)
        if ex is not None:
            ex.shutdown()
    assert results[0] == results[1]


def test_plausibility_gate_holds_a_teleporting_fix():
    from uwbledger.pipeline.loop import SolveStats, improved_estimator, localize_tick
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
