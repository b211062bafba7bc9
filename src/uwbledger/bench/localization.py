"""``uwbledger bench localization``: solver latency and accuracy on random layouts.

Layouts like the paper's: node 1 at the origin, node 2 at (3.4, 0), two more
active nodes at random in the 5 m x 4 m arena (k = 4 active), listeners at
random inside or outside the active nodes' convex hull. The listener's
``x0`` (the previous tick's estimate) is the truth plus 10 cm noise per axis;
``tdoa_ls_prior_*`` also use it as a 0.3 m Gaussian prior (MAP). Measurements come from
:mod:`uwbledger.radio` with its default (fitted) parameters, including the
per-node biases; the ToF solvers subtract the calibrated constant bias.

Printed per solver: median and 90th-percentile latency (microseconds, one call
each, measured in this run), RMSE (metres) against the truth, and the fraction
of estimates flagged ok. Ratios compare against baselines measured in the
same run: the authors' 5 cm TDoA grid search, and the released code's
two-anchor multilateration (ranges to nodes 1 and 2 only, y from acos, so
y >= 0 always).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Callable

import numpy as np

from uwbledger.localization import inside_hull, multilaterate, solve_active_frame, tdoa_grid_search, tdoa_locate
from uwbledger.radio import RadioParams, draw_node_biases, pair_bias, round_pairs, simulate_tdoa, simulate_tof


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=200, help="random layouts per solver (default 200)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--grid-step", type=float, default=0.05, help="grid-search step, metres (default 0.05)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")


def _two_anchor_acos(r1: float, r2: float, d12: float) -> np.ndarray:
    """The released code's approach: position from the ranges to nodes 1 and 2 only, y >= 0."""
    c = np.clip((r1 ** 2 + d12 ** 2 - r2 ** 2) / (2 * r1 * d12), -1.0, 1.0)
    a = np.arccos(c)
    return np.array([r1 * np.cos(a), r1 * np.sin(a), 0.0])


def _layout(rng: np.random.Generator) -> np.ndarray:
    A = np.zeros((4, 3))
    A[1, 0] = 3.4
    while True:
        A[2:, 0] = rng.uniform(-0.5, 4.5, 2)
        A[2:, 1] = rng.uniform(1.0, 4.5, 2)
        d = np.linalg.norm(A[:, None, :2] - A[None, :, :2], axis=2)[np.triu_indices(4, 1)]
        if d.min() > 0.8:
            return A


def _stats(times_ns: list[int], errs: list[float], oks: list[bool]) -> dict[str, Any]:
    t = np.array(times_ns, dtype=float) / 1e3
    e = np.array(errs)
    ok = np.array(oks, bool)
    return {"n": len(errs), "median_us": float(np.median(t)), "p90_us": float(np.percentile(t, 90)),
            "rmse_m": float(np.sqrt(np.mean(e ** 2))), "median_err_m": float(np.median(e)),
            "ok_rate": float(np.mean(ok)),
            # accuracy of the estimates flagged ok only (a failed estimate returns its fallback,
            # here the listener's x0 = truth + 10 cm, which would flatter the overall RMSE)
            "rmse_ok_m": float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")}


def _timed(f: Callable[[], Any]) -> tuple[Any, int]:
    t0 = time.perf_counter_ns()
    out = f()
    return out, time.perf_counter_ns() - t0


def run(n: int = 200, seed: int = 1, grid_step: float = 0.05, params: RadioParams | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the result dictionary (also used by the tests, with small n)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    p = params or RadioParams()
    rng = np.random.default_rng(seed)
    acc: dict[str, tuple[list[int], list[float], list[bool]]] = {}

    def rec(name: str, est, dt: int, truth: np.ndarray) -> None:
        ts, es, oks = acc.setdefault(name, ([], [], []))
        ts.append(dt)
        es.append(float(np.linalg.norm(est.position[:2] - truth[:2])))
        oks.append(bool(est.ok))

    ids = [1, 2, 3, 4]
    pairs_ids = round_pairs(ids)
    pairs = np.array([(ids.index(i), ids.index(j)) for i, j in pairs_ids])
    for _ in range(n):
        A = _layout(rng)
        biases = draw_node_biases(ids + [9], rng, p)
        # --- one node against the 4 active nodes, inside the arena
        x = np.array([rng.uniform(0.0, 4.0), rng.uniform(0.5, 4.0), 0.0])
        r = simulate_tof(A, x[None, :], rng, p, extra_bias_m=pair_bias(ids, [9] * 4, biases))
        est, dt = _timed(lambda: multilaterate(A, r, bias_m=p.tof_bias_m, sigma_m=p.tof_sigma_m))
        rec("multilaterate_ls", est, dt, x)
        est, dt = _timed(lambda: multilaterate(A, r, bias_m=p.tof_bias_m, loss="soft_l1", f_scale=0.1,
                                               sigma_m=p.tof_sigma_m))
        rec("multilaterate_soft_l1", est, dt, x)
        t0 = time.perf_counter_ns()
        rc = r - p.tof_bias_m
        pos = _two_anchor_acos(rc[0], rc[1], 3.4)
        dt = time.perf_counter_ns() - t0
        ts, es, oks = acc.setdefault("released_two_anchor_acos", ([], [], []))
        ts.append(dt)
        es.append(float(np.linalg.norm(pos[:2] - x[:2])))
        oks.append(True)
        # --- the active frame, jointly (k = 4), prior = truth + 10 cm
        ii, jj = np.triu_indices(4, 1)
        R = np.full((4, 4), np.nan)
        R[ii, jj] = simulate_tof(A[ii], A[jj], rng, p,
                                 extra_bias_m=pair_bias(np.array(ids)[ii], np.array(ids)[jj], biases))
        prior = {i: A[q] + np.append(rng.normal(0, 0.1, 2), 0.0) for q, i in enumerate(ids)}
        t0 = time.perf_counter_ns()
        sol = solve_active_frame(ids, R, prior, bias_m=p.tof_bias_m, sigma_m=p.tof_sigma_m)
        dt = time.perf_counter_ns() - t0
        for q in (1, 2, 3):  # node 1 is the origin by definition
            rec("solve_active_frame_k4", sol[ids[q]], dt, A[q])
        t0 = time.perf_counter_ns()
        sol = solve_active_frame(ids, R, prior, bias_m=p.tof_bias_m, sigma_m=p.tof_sigma_m,
                                 loss="soft_l1", f_scale=0.1)
        dt = time.perf_counter_ns() - t0
        for q in (1, 2, 3):
            rec("solve_active_frame_k4_soft_l1", sol[ids[q]], dt, A[q])
        # --- TDoA listeners: one inside, one outside the hull
        for where in ("inside", "outside"):
            while True:
                if where == "inside":
                    w = rng.dirichlet(np.ones(4))
                    xl = np.append(w @ A[:, :2], 0.0)
                else:
                    xl = np.array([rng.uniform(-2.0, 6.0), rng.uniform(-1.5, 6.0), 0.0])
                if inside_hull(A, xl) == (where == "inside") and np.min(np.linalg.norm(A - xl, axis=1)) > 0.3:
                    break
            d = simulate_tdoa(xl, A[pairs[:, 0]], A[pairs[:, 1]], rng, p)
            x0 = xl + np.append(rng.normal(0, 0.1, 2), 0.0)  # the previous tick's estimate
            est, dt = _timed(lambda: tdoa_locate(A, pairs, d, x0, sigma_m=p.tdoa_sigma_m))
            rec(f"tdoa_ls_{where}", est, dt, xl)
            est, dt = _timed(lambda: tdoa_locate(A, pairs, d, x0, sigma_m=p.tdoa_sigma_m, prior_sigma_m=0.3))
            rec(f"tdoa_ls_prior_{where}", est, dt, xl)
            est, dt = _timed(lambda: tdoa_grid_search(A, pairs, d, step=grid_step, margin_m=2.5,
                                                      sigma_m=p.tdoa_sigma_m))
            rec(f"tdoa_grid_{where}", est, dt, xl)
    results = {k: _stats(*v) for k, v in acc.items()}
    # load gauge measured in the same run: one small numpy call (np.linalg.solve, 2x2);
    # on an idle modern core it takes a few microseconds, so latencies above scale with it
    M, b = np.eye(2) + 0.1, np.ones(2)
    ref = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        np.linalg.solve(M, b)
        ref.append(time.perf_counter_ns() - t0)
    ratios = {
        "tdoa_grid_over_ls_time_inside": results["tdoa_grid_inside"]["median_us"] / results["tdoa_ls_inside"]["median_us"],
        "tdoa_grid_over_ls_rmse_inside": results["tdoa_grid_inside"]["rmse_m"] / results["tdoa_ls_inside"]["rmse_m"],
        "tdoa_ls_rmse_outside_over_inside": results["tdoa_ls_outside"]["rmse_m"] / results["tdoa_ls_inside"]["rmse_m"],
        "tdoa_ls_prior_over_ls_rmse_ok_outside": results["tdoa_ls_prior_outside"]["rmse_ok_m"] / results["tdoa_ls_outside"]["rmse_ok_m"],
        "released_two_anchor_over_ls_rmse": results["released_two_anchor_acos"]["rmse_m"] / results["multilaterate_ls"]["rmse_m"],
    }
    return {
        "reference_numpy_solve_2x2_us": float(np.median(ref) / 1e3),
        "config": {"n": n, "seed": seed, "grid_step_m": grid_step, "k": 4,
                   "radio": {"tof_bias_m": p.tof_bias_m, "tof_sigma_m": p.tof_sigma_m,
                             "node_bias_sigma_m": p.node_bias_sigma_m, "tdoa_sigma_m": p.tdoa_sigma_m,
                             "outlier_prob": p.outlier_prob}},
        "results": results,
        "ratios": ratios,
    }


def main(args: argparse.Namespace) -> int:
    res = run(n=args.n, seed=args.seed, grid_step=args.grid_step)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    c = res["config"]
    print(f"localization bench: {c['n']} random k=4 layouts, seed {c['seed']}, radio defaults {c['radio']}")
    print(f"{'solver':<30} {'median us':>10} {'p90 us':>10} {'RMSE m':>9} {'median m':>9} {'ok':>5} {'RMSE(ok) m':>10}")
    for name, r in res["results"].items():
        print(f"{name:<30} {r['median_us']:>10.0f} {r['p90_us']:>10.0f} {r['rmse_m']:>9.3f} "
              f"{r['median_err_m']:>9.3f} {r['ok_rate']:>5.2f} {r['rmse_ok_m']:>10.3f}")
    for k, v in res["ratios"].items():
        print(f"{k}: {v:.2f}")
    print(f"load gauge: np.linalg.solve(2x2) median {res['reference_numpy_solve_2x2_us']:.1f} us in this run "
          f"(a few us on an idle core; latencies above scale with it)")
    return 0
