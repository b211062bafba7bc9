"""Tests of the per-tick loop (uwbledger.pipeline.loop)."""

import numpy as np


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
