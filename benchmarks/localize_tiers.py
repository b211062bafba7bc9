#!/usr/bin/env python
"""Localization on the real TIERS recording vs motion capture: all-range LS vs the released two-anchor method.

Usage (from the project root)::

    .venv/bin/python benchmarks/localize_tiers.py [BAG_DIR] [--window 0.5] [--json]

Method:

* Ranges and mocap are read as in ``benchmarks/fit_radio_to_tiers.py`` (same
  node -> body map: turtlebot1/3/4/5 carry nodes 7/3/4/5; the mocap pose is
  taken 0.2 s before the range stamp, the fitted latency).
* Every ``--window`` seconds, the median range of each pair over the last
  window, minus the calibrated bias ``RadioParams().tof_bias_m``, goes into
  :func:`uwbledger.localization.solve_active_frame` over all 8 nodes (2-D,
  heights unknown and taken as 0; prior = the previous window's solution).
* Baseline, as in the released code: a node's position from its ranges to
  nodes 1 and 2 only, with y from ``acos`` (so y >= 0), raw and bias-corrected.
* The UWB frame (node 1 at the origin, node 2 on +x) is not the mocap frame:
  each method gets its own best 2-D rigid transform (Kabsch; mirrored too,
  the better kept) onto the mocap positions of nodes 3, 4, 5, 7 over all
  windows -- the same generous treatment for every method. Then the RMSE of
  the aligned positions per node.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from uwbledger.localization import solve_active_frame  # noqa: E402
from uwbledger.radio import RadioParams  # noqa: E402

_spec = importlib.util.spec_from_file_location("fit_radio_to_tiers", Path(__file__).with_name("fit_radio_to_tiers.py"))
fit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fit)  # type: ignore[union-attr]

NODE_OF_BODY = {"turtlebot1_cap": 7, "turtlebot3_cap": 3, "turtlebot4_cap": 4, "turtlebot5_cap": 5}
LAG_S = 0.2
IDS = list(range(1, 9))


def kabsch_2d(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Best rotation R, translation t with R src + t ~ dst (2-D); returns (R, t, rms)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cd - R @ cs
    rms = float(np.sqrt(np.mean(np.sum((src @ R.T + t - dst) ** 2, axis=1))))
    return R, t, rms


def align(est: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, bool]:
    """Aligned copy of est (N, 2) onto truth, trying the mirror image too."""
    best = None
    for mirror in (False, True):
        src = est * ([1.0, -1.0] if mirror else [1.0, 1.0])
        R, t, rms = kabsch_2d(src, truth)
        if best is None or rms < best[0]:
            best = (rms, src @ R.T + t, mirror)
    assert best is not None
    return best[1], best[2]


def two_anchor_acos(r1: float, r2: float, d12: float) -> np.ndarray:
    c = np.clip((r1 ** 2 + d12 ** 2 - r2 ** 2) / (2 * r1 * d12), -1.0, 1.0)
    a = np.arccos(c)
    return np.array([r1 * np.cos(a), r1 * np.sin(a)])


def run(path: Path, window_s: float = 0.5) -> dict:
    ranges, poses = fit.read_bag(path)
    body_of = {n: b for b, n in NODE_OF_BODY.items()}
    bias = RadioParams().tof_bias_m
    t_lo = max(v[0, 0] for v in ranges.values()) + window_s
    t_hi = min(v[-1, 0] for v in ranges.values())
    mocap_ids = sorted(body_of)
    est = {name: [] for name in ("ls", "soft_l1", "acos_raw", "acos_bias")}
    truth = []
    prior = None
    prior_r = None
    n_flagged = 0
    for t in np.arange(t_lo, t_hi, window_s):
        R = np.full((8, 8), np.nan)
        for (i, j), rr in ranges.items():
            m = (rr[:, 0] > t - window_s) & (rr[:, 0] <= t)
            if m.any():
                R[i - 1, j - 1] = R[j - 1, i - 1] = float(np.median(rr[m, 1]))
        tm = np.array([t - window_s / 2 - LAG_S])
        gt = []
        for n in mocap_ids:
            pb = poses[body_of[n]]
            gt.append([float(np.interp(tm, pb[:, 0], pb[:, c])[0]) for c in (1, 2)])
        truth.append(gt)
        sol = solve_active_frame(IDS, R, prior, bias_m=bias, sigma_m=0.1)
        n_flagged += sum(not sol[n].ok for n in mocap_ids)
        prior = {n: e.position for n, e in sol.items()}
        est["ls"].append([sol[n].position[:2] for n in mocap_ids])
        sol_r = solve_active_frame(IDS, R, prior_r, bias_m=bias, sigma_m=0.1, loss="soft_l1", f_scale=0.1)
        prior_r = {n: e.position for n, e in sol_r.items()}
        est["soft_l1"].append([sol_r[n].position[:2] for n in mocap_ids])
        d12 = R[0, 1]
        est["acos_raw"].append([two_anchor_acos(R[0, n - 1], R[1, n - 1], d12) for n in mocap_ids])
        est["acos_bias"].append([two_anchor_acos(R[0, n - 1] - bias, R[1, n - 1] - bias, d12 - bias)
                                 for n in mocap_ids])
    T = np.array(truth)  # (W, 4, 2)
    out = {"windows": int(len(T)), "window_s": window_s, "bias_m": bias, "nodes": mocap_ids,
           "ls_nodes_flagged_not_ok": n_flagged, "methods": {}}
    for name, e in est.items():
        E = np.array(e)
        aligned, mirrored = align(E.reshape(-1, 2), T.reshape(-1, 2))
        err = np.linalg.norm(aligned.reshape(E.shape) - T, axis=2)  # (W, 4)
        out["methods"][name] = {
            "rmse_m": float(np.sqrt(np.mean(err ** 2))),
            "median_err_m": float(np.median(err)),
            "rmse_per_node_m": {str(n): float(np.sqrt(np.mean(err[:, q] ** 2))) for q, n in enumerate(mocap_ids)},
            "mirrored_to_fit": bool(mirrored),
        }
    out["ratio_acos_bias_over_ls_rmse"] = out["methods"]["acos_bias"]["rmse_m"] / out["methods"]["ls"]["rmse_m"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", nargs="?", default=str(fit.DEFAULT_BAG),
                    help="ROS 2 bag directory (default: ../shared/data/tiers-shortbag, relative to the project root)")
    ap.add_argument("--window", type=float, default=0.5, help="window length, seconds (default 0.5)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    path = Path(args.bag)
    if not path.is_absolute() and not path.exists():
        path = ROOT / path
    if not path.exists():
        print(f"localize_tiers: no recording at {args.bag}", file=sys.stderr)
        return 2
    res = run(path, args.window)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['windows']} windows of {res['window_s']} s; bias {res['bias_m']} m subtracted where noted; "
          f"LS nodes flagged not ok: {res['ls_nodes_flagged_not_ok']}")
    print(f"{'method':<12}{'RMSE m':>8}{'median m':>10}  per node (3, 4, 5, 7)")
    for name, r in res["methods"].items():
        per = ", ".join(f"{v:.3f}" for v in r["rmse_per_node_m"].values())
        print(f"{name:<12}{r['rmse_m']:>8.3f}{r['median_err_m']:>10.3f}  {per}"
              + ("  (mirrored to fit)" if r["mirrored_to_fit"] else ""))
    print(f"two-anchor acos (bias-corrected) / all-range LS RMSE: {res['ratio_acos_bias_over_ls_rmse']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
