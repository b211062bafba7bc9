"""Tests of the per-tick loop (uwbledger.pipeline.loop)."""

import numpy as np


def test_pipeline_with_executor_gives_the_same_roles():
    """Running the ledger round trip on a worker thread must not change anything (fake in-memory ledger)."""
    from concurrent.futures import ThreadPoolExecutor

    from uwbledger.ledger.client import Assignment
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
            self.suspects = ()
            self.last_assignment = None

        def publish(self, tick, t, est, ok, sigma):
            self.calls.append(tick)
            a = allocate(est[:, :2], sc.k, always_active=(0, 1))
            self.last_assignment = Assignment(tick, tuple(sc.node_ids[i] for i in a.active), (), a.cost, "h",
                                              f"tx{tick}")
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
            # the published roles carry their transaction and the allocation's cost
            assert r.chains["improved"].ledger_tx == f"tx{s}" and r.chains["paper"].ledger_tx == ""
            assert r.chains["improved"].cost == fake.last_assignment.cost > 0 and np.isfinite(r.chains["paper"].cost)
        assert fake.calls == list(range(25))
        results.append(seq)
        if ex is not None:
            ex.shutdown()
    assert results[0] == results[1]
