#!/usr/bin/env python
"""Fit the SS-TWR range error model of ``uwbledger.radio`` to the real TIERS recording.

Usage (from the project root)::

    .venv/bin/python benchmarks/fit_radio_to_tiers.py [BAG_DIR] [--json] [--max-lag 0.3]

``BAG_DIR`` defaults to ``../shared/data/tiers-shortbag`` relative to the
project root (a ROS 2 bag: sqlite3 storage, CDR). Read with ``rosbags``.

Method (also in docs/radio.md):

1. Read every ``/uwb/tof/n_i/n_j/distance`` (sensor_msgs/Range, metres) and
   every ``/vrpn_client_node/<body>/pose`` (OptiTrack, metres). Times: the
   message header stamps (they differ from the bag clock by one constant).
2. Which UWB node rides on which motion-capture body is not recorded. For every
   node pair (i, j) and body pair (A, B) compute the robust spread (1.4826 *
   MAD) and the median of ``range_ij(t) - |p_A(t) - p_B(t)|``; then search all
   injective maps body -> node (exhaustive: 8P4 = 1680 maps) for the one that
   is best explained by one common bias plus noise (cost: sum of spreads plus
   sum of |pair median - common median|). The gap to the runner-up map says
   how clear the answer is.
3. Time alignment: the mocap distance is interpolated at each range's stamp,
   shifted by a common lag chosen in [-max_lag, max_lag] to minimise the spread
   on the pairs that change length (robots moving).
4. On the identified pairs: error e = range - mocap distance. Per pair: bias =
   median(e), robust sigma; static samples (|d(distance)/dt| < 0.05 m/s) and
   moving samples separately (static: both bodies slower than 0.05 m/s, from
   the mocap track). Gross outliers: |e - pair bias| > max(1 m, 6
   robust sigma of the pair); with none observed the rule of three gives the
   95 % upper bound 3 / n. Per-node bias spread: the pair biases are b_0 +
   b_i + b_j, so sigma_node = std(pair biases) / sqrt(2).
5. Defaults for ``RadioParams``: ``tof_bias_m`` = median of the pair biases;
   ``tof_sigma_m`` = pooled robust sigma of the moving samples (the error the
   pipeline sees on moving robots); ``node_bias_sigma_m`` as above;
   ``outlier_prob`` = pooled outlier rate (with a floor of one outlier in the
   sample, reported as an upper bound when none was seen).
6. The moving samples have a heavy, one-sided (positive) tail: beyond 3 robust
   sigma, 6 % of them lie above and under 1 % below. It is modelled as the
   NLOS term of ``RadioParams`` (exponential excess, memoryless): the mean
   excess beyond the threshold gives ``nlos_bias_mean_m``, and the tail
   fraction divided by P(Exp > threshold) gives ``nlos_prob``.

The recording holds only two-way ranges, no TDoA: the TDoA default (5 cm)
comes from the paper's authors, not from this fit.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BAG = Path("..") / "shared" / "data" / "tiers-shortbag"
TOF_RE = re.compile(r"^/uwb/tof/n_(\d+)/n_(\d+)/distance$")
POSE_RE = re.compile(r"^/vrpn_client_node/([^/]+)/pose$")


def robust_sigma(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    if len(x) == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def read_bag(path: Path) -> tuple[dict[tuple[int, int], np.ndarray], dict[str, np.ndarray]]:
    """Ranges {(i, j) sorted: (N, 2) [t, r]} and poses {body: (N, 4) [t, x, y, z]}."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:  # loud: the analysis cannot run without the reader
        raise SystemExit(f"rosbags is required to read the recording ({exc}); install uwbledger[io]") from exc
    ranges: dict[tuple[int, int], list[tuple[float, float]]] = {}
    poses: dict[str, list[tuple[float, float, float, float]]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if TOF_RE.match(c.topic) or POSE_RE.match(c.topic)]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            m = TOF_RE.match(conn.topic)
            if m:
                i, j = sorted((int(m.group(1)), int(m.group(2))))
                ranges.setdefault((i, j), []).append((t, float(msg.range)))
            else:
                body = POSE_RE.match(conn.topic).group(1)  # type: ignore[union-attr]
                p = msg.pose.position
                poses.setdefault(body, []).append((t, p.x, p.y, p.z))
    r_out = {k: np.array(sorted(v)) for k, v in ranges.items()}
    p_out = {k: np.array(sorted(v)) for k, v in poses.items()}
    return r_out, p_out


def mocap_distance(poses: dict[str, np.ndarray], a: str, b: str, t: np.ndarray) -> np.ndarray:
    pa, pb = poses[a], poses[b]
    qa = np.column_stack([np.interp(t, pa[:, 0], pa[:, c]) for c in (1, 2, 3)])
    qb = np.column_stack([np.interp(t, pb[:, 0], pb[:, c]) for c in (1, 2, 3)])
    return np.linalg.norm(qa - qb, axis=1)


def body_speed(poses: dict[str, np.ndarray], a: str, t: np.ndarray, half_window_s: float = 0.1) -> np.ndarray:
    """Speed of a body at times t (m/s), central difference over +-half_window_s."""
    pa = poses[a]
    q1 = np.column_stack([np.interp(t + half_window_s, pa[:, 0], pa[:, c]) for c in (1, 2, 3)])
    q0 = np.column_stack([np.interp(t - half_window_s, pa[:, 0], pa[:, c]) for c in (1, 2, 3)])
    return np.linalg.norm(q1 - q0, axis=1) / (2 * half_window_s)


def in_span(poses: dict[str, np.ndarray], a: str, b: str, t: np.ndarray) -> np.ndarray:
    lo = max(poses[a][0, 0], poses[b][0, 0])
    hi = min(poses[a][-1, 0], poses[b][-1, 0])
    return (t >= lo) & (t <= hi)


def identify(ranges, poses, bodies, lag=0.0):
    """Best injective map body -> node.

    Cost of a map: over its body pairs, the robust spread of range - mocap
    distance plus the distance of that pair's median error from the map's
    common bias (median of the pair medians). A right map explains every pair
    by one constant bias plus noise; a wrong one needs a different offset per
    pair (metres of mismatch), even when a static node happens to sit close to
    a static robot.
    """
    nodes = sorted({i for p in ranges for i in p})
    stats: dict[tuple[tuple[int, int], frozenset], tuple[float, float]] = {}
    for (i, j), rr in ranges.items():
        for a, b in itertools.combinations(bodies, 2):
            m = in_span(poses, a, b, rr[:, 0] - lag)
            if m.sum() < 10:
                continue
            e = rr[m, 1] - mocap_distance(poses, a, b, rr[m, 0] - lag)
            stats[((i, j), frozenset((a, b)))] = (robust_sigma(e), float(np.median(e)))
    scored = []
    for assign in itertools.permutations(nodes, len(bodies)):
        sig, med = [], []
        for (a, na), (b, nb) in itertools.combinations(zip(bodies, assign), 2):
            s_m = stats.get((tuple(sorted((na, nb))), frozenset((a, b))), (10.0, 10.0))  # type: ignore[arg-type]
            sig.append(s_m[0])
            med.append(s_m[1])
        c = float(np.median(med))
        scored.append((float(np.sum(sig) + np.sum(np.abs(np.array(med) - c))), assign))
    scored.sort()
    return scored[0], scored[1]


def analyse(path: Path, max_lag: float = 0.3, speed_static: float = 0.05) -> dict:
    ranges, poses = read_bag(path)
    bodies = sorted(b for b in poses if b.startswith("turtlebot"))
    (best_cost, best), (second_cost, second) = identify(ranges, poses, bodies)
    mapping = {b: n for b, n in zip(bodies, best)}
    node_pairs = {}
    for a, b in itertools.combinations(bodies, 2):
        node_pairs[tuple(sorted((mapping[a], mapping[b])))] = (a, b) if mapping[a] < mapping[b] else (b, a)

    # which bodies move: path length of the body during the recording
    moved = {b: float(np.sum(np.linalg.norm(np.diff(poses[b][:, 1:4], axis=0), axis=1))) for b in bodies}

    def errors(lag: float):
        out = {}
        for (i, j), (a, b) in node_pairs.items():
            rr = ranges[(i, j)]
            t = rr[:, 0] - lag
            m = in_span(poses, a, b, t)
            d = mocap_distance(poses, a, b, t[m])
            speed = np.maximum(body_speed(poses, a, t[m]), body_speed(poses, b, t[m]))
            out[(i, j)] = (rr[m, 1] - d, speed, d)
        return out

    # common lag: minimise the pooled spread on pairs whose length changes
    lags = np.round(np.arange(-max_lag, max_lag + 1e-9, 0.01), 3)
    best_lag, best_spread = 0.0, np.inf
    for lag in lags:
        es = errors(float(lag))
        moving = [e for e, v, _ in es.values() if np.ptp(_) > 0.2]
        if not moving:
            break
        s = float(np.mean([robust_sigma(e) for e in moving]))
        if s < best_spread:
            best_lag, best_spread = float(lag), s
    es = errors(best_lag)

    pairs_out = []
    all_static, all_moving, n_out, n_tot, biases = [], [], 0, 0, []
    for (i, j), (e, speed, d) in sorted(es.items()):
        bias = float(np.median(e))
        rs = robust_sigma(e)
        thr = max(1.0, 6.0 * rs)
        out = np.abs(e - bias) > thr
        st = speed < speed_static
        n_out += int(out.sum())
        n_tot += len(e)
        biases.append(bias)
        all_static.append(e[st & ~out] - bias)
        all_moving.append(e[~st & ~out] - bias)
        pairs_out.append({
            "pair": [i, j], "bodies": list(node_pairs[(i, j)]), "n": int(len(e)),
            "distance_range_m": [float(d.min()), float(d.max())],
            "bias_m": bias, "robust_sigma_m": rs, "std_m": float(np.std(e[~out])),
            "static_n": int(st.sum()), "static_sigma_m": robust_sigma(e[st]) if st.sum() >= 5 else None,
            "moving_n": int((~st).sum()), "moving_sigma_m": robust_sigma(e[~st]) if (~st).sum() >= 5 else None,
            "outliers": int(out.sum()),
        })
    st_all = np.concatenate(all_static) if all_static else np.zeros(0)
    mv_all = np.concatenate(all_moving) if all_moving else np.zeros(0)
    biases_a = np.array(biases)
    outlier_rate = n_out / n_tot if n_tot else float("nan")
    # positive tail of the moving samples -> NLOS-like excess (exponential, memoryless:
    # the mean excess beyond a threshold estimates its mean; the tail fraction, scaled by
    # P(Exp > thr), estimates how often it occurs)
    sig_mv = robust_sigma(mv_all) if len(mv_all) >= 10 else float("nan")
    thr = 3.0 * sig_mv
    pos = mv_all[mv_all > thr] - thr if len(mv_all) else np.zeros(0)
    neg_frac = float(np.mean(mv_all < -thr)) if len(mv_all) else float("nan")
    pos_frac = float(len(pos) / len(mv_all)) if len(mv_all) else float("nan")
    if len(pos) >= 5:
        nlos_mean = float(np.mean(pos))
        nlos_prob = float(min(1.0, pos_frac / np.exp(-thr / nlos_mean)))
    else:
        nlos_mean, nlos_prob = float("nan"), 0.0
    fitted = {
        "tof_bias_m": round(float(np.median(biases_a)), 3),
        "tof_sigma_m": round(robust_sigma(mv_all), 3) if len(mv_all) >= 10 else None,
        "tof_sigma_static_m": round(robust_sigma(st_all), 3) if len(st_all) >= 10 else None,
        "node_bias_sigma_m": round(float(np.std(biases_a, ddof=1) / np.sqrt(2)), 3) if len(biases_a) > 1 else None,
        "nlos_prob": round(nlos_prob, 3),
        "nlos_bias_mean_m": round(nlos_mean, 3) if np.isfinite(nlos_mean) else None,
        "tail_moving": {"threshold_m": thr, "positive_fraction": pos_frac, "negative_fraction": neg_frac,
                        "std_m": float(np.std(mv_all)) if len(mv_all) else None,
                        "abs_percentiles_50_90_99_m": [float(v) for v in np.percentile(np.abs(mv_all), [50, 90, 99])]
                        if len(mv_all) else None},
        "outlier_prob": outlier_rate if n_out else 0.0,
        "outlier_prob_95_upper_bound": ((n_out + 3) / n_tot) if n_tot else None,
        # what a single constant bias + white noise would need to match all pairs at once
        "tof_sigma_about_common_bias_m": round(robust_sigma(np.concatenate([e for e, _, _ in es.values()])
                                                            - float(np.median(biases_a))), 3),
    }
    return {
        "bag": path.name,
        "n_range_msgs": int(sum(len(v) for v in ranges.values())),
        "duration_s": float(max(v[-1, 0] for v in ranges.values()) - min(v[0, 0] for v in ranges.values())),
        "bodies": bodies,
        "body_path_length_m": moved,
        "node_of_body": mapping,
        "identification_cost_best_m": best_cost,
        "identification_cost_runner_up_m": second_cost,
        "runner_up_node_of_body": {b: n for b, n in zip(bodies, second)},
        "lag_s": best_lag,
        "static_speed_threshold_mps": speed_static,
        "pairs": pairs_out,
        "pair_bias_range_m": [float(biases_a.min()), float(biases_a.max())],
        "n_samples": n_tot, "n_outliers": n_out,
        "fitted": fitted,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", nargs="?", default=str(DEFAULT_BAG),
                    help="ROS 2 bag directory (default: ../shared/data/tiers-shortbag, relative to the project root)")
    ap.add_argument("--json", action="store_true", help="print the full result as JSON")
    ap.add_argument("--max-lag", type=float, default=0.3, help="largest mocap/UWB time lag searched, seconds")
    args = ap.parse_args(argv)
    path = Path(args.bag)
    if not path.is_absolute() and not path.exists():
        path = ROOT / path
    if not path.exists():
        print(f"fit_radio_to_tiers: no recording at {args.bag}", file=sys.stderr)
        return 2
    res = analyse(path, max_lag=args.max_lag)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['bag']}: {res['n_range_msgs']} ranges over {res['duration_s']:.1f} s")
    print("node of body:", res["node_of_body"], f"(cost {res['identification_cost_best_m']:.3f} m; "
          f"runner-up {res['runner_up_node_of_body']} {res['identification_cost_runner_up_m']:.3f} m)")
    print("body path length (m):", {k: round(v, 2) for k, v in res["body_path_length_m"].items()})
    print(f"mocap->UWB lag: {res['lag_s']:+.2f} s")
    print(f"{'pair':>6} {'bodies':>30} {'n':>4} {'d [m]':>12} {'bias':>7} {'rsig':>6} {'static':>12} {'moving':>12} out")
    for p in res["pairs"]:
        st = f"{p['static_sigma_m']:.3f}({p['static_n']})" if p["static_sigma_m"] is not None else f"-({p['static_n']})"
        mv = f"{p['moving_sigma_m']:.3f}({p['moving_n']})" if p["moving_sigma_m"] is not None else f"-({p['moving_n']})"
        print(f"{p['pair'][0]}-{p['pair'][1]:<4} {'/'.join(p['bodies']):>30} {p['n']:>4} "
              f"{p['distance_range_m'][0]:5.2f}-{p['distance_range_m'][1]:5.2f} {p['bias_m']:+.3f} "
              f"{p['robust_sigma_m']:.3f} {st:>12} {mv:>12} {p['outliers']}")
    print("fitted:", json.dumps(res["fitted"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
