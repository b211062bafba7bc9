"""``uwbledger demo [SCENARIO] [--seed N]``: the core in a few lines of output.

A static layout (the scenario's start positions) is localized from one
simulated all-nodes ranging round (Algorithm 1, t = 0), roles are allocated
from the estimates and from ground truth, and one more tick localizes the
passive nodes by TDoA against the active ones. No ledger, no files.
Positions are metres in the relative UWB frame (node 1 at the origin, node 2 on +x).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper", help="scenario file or shipped name (default: paper)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")


def main(args: argparse.Namespace) -> int:
    from uwbledger.pipeline.loop import UwbChain, improved_estimator, reference_allocation
    from uwbledger.radio import RadioParams
    from uwbledger.scenario import ScenarioError, load_scenario
    from uwbledger.sim.measurements import MeasurementSimulator
    from uwbledger.sim.robots import simulate_trajectories

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"uwbledger demo: {exc}", file=sys.stderr)
        return 2
    seed = sc.seed if args.seed is None else args.seed
    radio = RadioParams.from_mapping(sc.radio)
    static = sc.__class__(**{**sc.__dict__, "nodes": tuple(
        nd if nd.fixed else nd.__class__(**{**nd.__dict__, "waypoints": ()}) for nd in sc.nodes)})
    dt = 1.0 / sc.loop_hz
    traj = simulate_trajectories(static, 2 * dt, min(dt, 0.02))
    sim = MeasurementSimulator(traj, radio, np.random.default_rng(seed), sc.f_uwb_max_hz)
    chain = UwbChain(static, improved_estimator(static, radio))
    truth = traj.pos[0]
    print(f"{sc.name}: {sc.n} nodes, k = {sc.k}, always active {list(sc.always_active)}; radio bias "
          f"{radio.tof_bias_m} m, sigma {radio.tof_sigma_m} m (calibrated out by the improved estimator)")
    for tick in range(2):
        m = sim.measure(tick, tick * dt, (tick + 1) * dt, chain.next_active)
        used = set(m.active_ids)
        res = chain.step(tick, (tick + 1) * dt, m)
        ref = set(reference_allocation(static, truth))
        print(f"\ntick {tick}: {len(m.tof_t)} two-way ranges among {sorted(used)}, {len(m.tdoa_t)} TDoA at listeners")
        print(" node  role     x_true  y_true   x_est   y_est   err_m  next(uwb)  next(truth)")
        for a, nid in enumerate(sc.node_ids):
            e = float(np.hypot(*(res.est[a, :2] - truth[a, :2])))
            print(f" {nid:4d}  {'active ' if nid in used else 'passive'}  {truth[a, 0]:6.2f}  {truth[a, 1]:6.2f}  "
                  f"{res.est[a, 0]:6.2f}  {res.est[a, 1]:6.2f}  {e:6.3f}  "
                  f"{'active' if nid in res.next_active else 'passive':9s}  {'active' if nid in ref else 'passive'}")
    return 0
