"""team-4-moving: the moving-team chain against the same-run classical-MDS baseline, frame-free.

For seeds 1-5 and k = 4, 3: simulate the scenario (random lock-step waypoints of the seed, radio
model with per-node biases), calibrate the range bias from UWB alone (all-pairs stream, no
mocap), run the team localizer (named frame, held ranges, adaptive tracker, passive-fix
validity) with the authors' role allocation, and score per robot the relative RMSE (per-tick
rigid fit; mirror once per run) beside classical MDS of the bias-corrected ranges among all
nodes (as if every node were active), and the largest error of a published fix.

    .venv/bin/python benchmarks/team_moving.py [--seeds 1 2 3 4 5] [--k 4 3] [--duration 300] [--ablation] [--json]

``--ablation`` also runs every seed without the near-line passage smoother (the baseline of the
same run for what the smoother is worth).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from uwbledger.evaluation import align_per_tick, max_published_error, minority_mirror_share, relative_errors
from uwbledger.localization.frames import resolve_frame
from uwbledger.localization.mds import mds_series
from uwbledger.localization.selfcal import calibrate
from uwbledger.localization.team import RangeHold, TeamLocalizer
from uwbledger.radio import RadioParams, draw_node_biases
from uwbledger.roles import allocate
from uwbledger.scenario import load_scenario
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.robots import simulate_trajectories


def _rng(seed: int, *labels: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, *labels]))


def all_pairs_snapshots(sim: MeasurementSimulator, ids: list[int], ticks: int, dt: float,
                        max_age_s: float) -> np.ndarray:
    """(T, n, n) raw ranges per tick among all nodes (every node ranging), newest per pair held."""
    hold = RangeHold(max_age_s)
    n = len(ids)
    out = np.full((ticks, n, n), np.nan)
    for s in range(ticks):
        m = sim.measure(s, s * dt, (s + 1) * dt, ids)
        for t, i, j, r in zip(m.tof_t, m.tof_i, m.tof_j, m.tof_range):
            hold.put(tuple(sorted((int(i), int(j)))), float(t), float(r))
        for a in range(n):
            for b in range(a + 1, n):
                out[s, a, b] = out[s, b, a] = hold.get((ids[a], ids[b]), (s + 1) * dt)
    return out


def per_tick_mirror_rmse(est: np.ndarray, ref: np.ndarray, ids: list[int], valid: np.ndarray | None = None
                         ) -> dict[int, float]:
    """Diagnostic: relative RMSE per node with the mirror chosen per tick against the reference (a
    whole-team mirror flip then costs nothing: what remains is the error of the shape)."""
    A0, s0, _ = align_per_tick(est, ref, valid, mirror=False)
    A1, _, _ = align_per_tick(est, ref, valid, mirror=True)
    e0 = ((A0 - ref[..., :2]) ** 2).sum(-1)
    e1 = ((A1 - ref[..., :2]) ** 2).sum(-1)
    v = np.ones(e0.shape, bool) if valid is None else np.asarray(valid, bool)
    pick = np.where((np.where(v, e0, 0).sum(1) <= np.where(v, e1, 0).sum(1))[:, None], e0, e1)
    m = v & s0[:, None]
    return {nid: float(np.sqrt(pick[m[:, a], a].mean())) for a, nid in enumerate(ids)}


def run_one(seed: int, k: int, duration: float, smooth: bool = True) -> dict:
    sc = load_scenario("team-4-moving")
    radio = RadioParams.from_mapping(sc.radio)
    ids = list(sc.node_ids)
    n = len(ids)
    dt = 1.0 / sc.loop_hz
    ticks = int(round(duration * sc.loop_hz))
    traj = simulate_trajectories(sc, ticks * dt + dt, 0.02, waypoint_seed=seed)
    biases = draw_node_biases(ids, _rng(seed, 2), radio)
    heights = np.array([nd.height_m for nd in sc.nodes])
    # UWB-only calibration and the MDS baseline from the all-pairs stream (no mocap)
    allp = all_pairs_snapshots(MeasurementSimulator(traj, radio, _rng(seed, 5), sc.f_uwb_max_hz, biases),
                               ids, ticks, dt, 0.6)
    cal = calibrate(allp[::5], ids, heights, prior_bias_m=radio.tof_bias_m, node_sigma_m=radio.node_bias_sigma_m)
    a_, b_ = np.triu_indices(n, 1)
    B = np.zeros((n, n))
    B[a_, b_] = B[b_, a_] = [cal.pair_bias(ids[i], ids[j]) for i, j in zip(a_, b_)]
    mds, good = mds_series(allp - B[None], heights)
    mds_ok = np.repeat(good[:, None], n, axis=1)
    frame = resolve_frame(ids, sc.always_active, {nd.id: nd.fixed for nd in sc.nodes}, sc.frame_nodes)
    loc = TeamLocalizer(ids, heights, frame, cal.pair_bias, sigma_tof_m=radio.tof_sigma_m,
                        sigma_tdoa_m=radio.tdoa_sigma_m)
    loc.smooth_passages = smooth
    sim = MeasurementSimulator(traj, radio, _rng(seed, 3), sc.f_uwb_max_hz, biases)
    always = tuple(ids.index(a) for a in sc.always_active)
    active = tuple(ids)
    est = np.zeros((ticks, n, 3)); ok = np.zeros((ticks, n), bool); used = np.zeros((ticks, n), bool)
    truth = np.zeros((ticks, n, 3)); flagged = 0
    cpu0 = time.process_time()
    for s in range(ticks):
        t1 = (s + 1) * dt
        meas = sim.measure(s, s * dt, t1, active)
        tk = loc.step(meas, t1)
        est[s], ok[s], truth[s] = tk.est, tk.ok, traj.at(t1)
        used[s] = [i in active for i in ids]
        flagged += len(tk.flags)
        alloc = allocate(tk.est[:, :2], k, cost=sc.cost, always_active=always, solver=sc.solver)
        active = tuple(sorted(ids[a] for a in alloc.active))
    cpu = time.process_time() - cpu0
    skip = 5  # the first second: the trackers start
    chain = relative_errors(est[skip:], truth[skip:], ids, roles=used[skip:])
    base = relative_errors(mds[skip:], truth[skip:], ids, valid=mds_ok[skip:])
    max_pub = max_published_error(est[skip:], truth[skip:], ids, ok[skip:], mirror=chain.mirrored)
    # diagnostic: the same with the mirror chosen per tick (what is left once whole-team flips are forgiven)
    A, scored, _ = align_per_tick(est[skip:], truth[skip:], mirror=chain.mirrored)
    err = np.hypot(*(A - truth[skip:, :, :2]).transpose(2, 0, 1))
    pub = ok[skip:] & scored[:, None]
    A1, _, _ = align_per_tick(est[skip:], truth[skip:], mirror=not chain.mirrored)
    err1 = np.hypot(*(A1 - truth[skip:, :, :2]).transpose(2, 0, 1))
    err_pt = np.where(((err1 ** 2).sum(1) < (err ** 2).sum(1))[:, None], err1, err)
    max_pub_pt = {ids[a]: float(err_pt[pub[:, a], a].max()) if pub[:, a].any() else float("nan") for a in range(n)}
    return {"seed": seed, "k": k, "ticks": ticks, "cpu_s": round(cpu, 2),
            "chain_m": chain.per_node, "mds_m": base.per_node, "chain_role_m": chain.per_role,
            "passive_share": {ids[a]: float(1 - used[skip:, a].mean()) for a in range(n)},
            "max_published_error_m": max_pub, "max_published_error_mirror_per_tick_m": max_pub_pt,
            "chain_mirror_per_tick_m": per_tick_mirror_rmse(est[skip:], truth[skip:], ids),
            "mds_mirror_per_tick_m": per_tick_mirror_rmse(np.concatenate([mds[skip:], np.zeros_like(mds[skip:, :, :1])], -1),
                                                          truth[skip:], ids, mds_ok[skip:]), "published_share": float(pub.mean()), "flagged_fixes": flagged,
            "calibration": cal.as_dict(), "frame": frame.statement(), "mirrored": chain.mirrored,
            "minority_mirror_share": {"chain": minority_mirror_share(est[skip:], truth[skip:]),
                                      "mds": minority_mirror_share(np.concatenate([mds[skip:], np.zeros_like(mds[skip:, :, :1])], -1),
                                                                   truth[skip:], mds_ok[skip:])},
            "passages": {"decided": len(loc.passages), "mirrored": sum(v.flip for v in loc.passages)}}


def shortbag(bag: str, mapping_path: str) -> dict:
    """The TIERS recording: relative RMSE per mocap robot, UWB-only calibration vs the in-sample mocap bias."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from uwbledger.io.bags import read_bag
    from uwbledger.localization.selfcal import snapshots_from_ranges
    from uwbledger.io.mapping import load_mapping
    from uwbledger.session.replay import replay

    mp = load_mapping(mapping_path)
    rec = read_bag(bag, mp.topics, time_source=mp.time_source)
    ids = list(mp.node_ids)
    n = len(ids)
    t0 = min(float(t[0]) for t, _ in rec.ranges.values())
    t1 = max(float(t[-1]) for t, _ in rec.ranges.values())
    ticks = np.arange(t0 + 1.0 / mp.loop_hz, t1, 1.0 / mp.loop_hz)
    snaps = snapshots_from_ranges(rec.ranges, ids, ticks, mp.max_range_age_s)
    heights = np.array([nd.height_m for nd in mp.nodes])
    cal = calibrate(snaps, ids, heights, prior_bias_m=RadioParams().tof_bias_m,
                    node_sigma_m=RadioParams().node_bias_sigma_m, order=("node", "common"))
    out = {"calibration": cal.as_dict()}
    common = cal.offsets["all"] if cal.model == "common" and cal.used == "common" else None
    if cal.used == "node":  # the replay subtracts one constant: the mean pair bias of the per-node fit
        common = float(np.mean([cal.pair_bias(ids[a], ids[b]) for a in range(n) for b in range(a + 1, n)]))
    runs = {"uwb-only": replace(mp, range_bias_m=cal.prior_bias_m if common is None else common,
                                range_bias_from_mocap=False, range_bias_from_uwb=False,
                                range_bias_note="UWB-only calibration")}
    runs["mocap (in-sample)"] = replace(mp, range_bias_from_mocap=True, range_bias_from_uwb=False)
    for label, m in runs.items():
        with tempfile.TemporaryDirectory() as d:
            o = replay(bag, m, Path(d) / "out", recording=rec)
        robots = o.run.robot_mask
        per = {}
        for ch in o.run.chains:
            valid = np.tile(robots, (len(o.run.t), 1))
            err = relative_errors(ch.est, o.run.truth, o.run.node_ids, valid=valid & ch.est_ok, roles=ch.used)
            per[ch.name] = {"per_node_m": {k: v for k, v in err.per_node.items() if robots[o.run.node_ids.index(k)]},
                            "per_role_m": err.per_role, "mirrored": err.mirrored}
        out[label] = {"range_bias_m": m.range_bias_m if not m.range_bias_from_mocap
                      else o.summary.get("replay", {}).get("range_bias_m"), "chains": per}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--k", type=int, nargs="+", default=[4, 3])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--ablation", action="store_true",
                    help="also run every seed without the passage smoother and print its figures beside")
    ap.add_argument("--shortbag", help="also: this recording (e.g. the TIERS shortbag folder) ...")
    ap.add_argument("--mapping", default="examples/tiers-shortbag.toml", help="... with this mapping")
    a = ap.parse_args(argv)
    rows = []
    print(f"machine load (1/5/15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    always = set(load_scenario("team-4-moving").always_active)
    tally: dict[int, list[int]] = {}
    for k in a.k:
        for seed in a.seeds:
            r = run_one(seed, k, a.duration)
            rows.append(r)
            if a.json:
                continue
            cal = r["calibration"]
            print(f"k={k} seed={seed}: calibration used={cal['used']} offsets={cal['offsets_m']} se={cal['se_m']}; "
                  f"flagged fixes {r['flagged_fixes']}, published {100 * r['published_share']:.1f} %, "
                  f"cpu {r['cpu_s']} s; near-line passages decided {r['passages']['decided']}, mirrored "
                  f"{r['passages']['mirrored']}; share of ticks on the minority mirror: chain "
                  f"{r['minority_mirror_share']['chain']:.3f}, MDS {r['minority_mirror_share']['mds']:.3f}")
            for nid in r["chain_m"]:
                c, m = r["chain_m"][nid], r["mds_m"][nid]
                # the targets: with k = n every robot below MDS; with fewer active nodes the always-active
                # robots below it, the others (passive part of the time) within 2x of it
                need = 1.0 if (k >= len(r["chain_m"]) or nid in always) else 2.0
                met = c < m if need == 1.0 else c <= 2.0 * m
                t = tally.setdefault(k, [0, 0, 0])
                t[0] += met
                t[1] += 1
                pub_ok = r["max_published_error_m"][nid] <= 1.0
                t[2] += pub_ok
                t.append(r["max_published_error_m"][nid])
                print(f"  robot {nid}: chain {c:.3f} m vs MDS {m:.3f} m (ratio {c / m:.2f}; target "
                      f"{'below' if need == 1.0 else 'within 2x'}: {'met' if met else 'NOT met'}), passive "
                      f"{100 * r['passive_share'][nid]:.0f} % of ticks, max published-fix error "
                      f"{r['max_published_error_m'][nid]:.2f} m | mirror per tick (diagnostic): chain "
                      f"{r['chain_mirror_per_tick_m'][nid]:.3f} MDS {r['mds_mirror_per_tick_m'][nid]:.3f} m, max "
                      f"published-fix error {r['max_published_error_mirror_per_tick_m'][nid]:.2f} m")
    for k in (a.k if a.ablation else []):
        met = tot = 0
        share = []
        for seed in a.seeds:
            r = run_one(seed, k, a.duration, smooth=False)
            share.append(r["minority_mirror_share"]["chain"])
            for nid, c in r["chain_m"].items():
                m = r["mds_m"][nid]
                below = k >= len(r["chain_m"]) or nid in always
                met += (c < m) if below else (c <= 2.0 * m)
                tot += 1
        if not a.json:
            print(f"k={k} without the passage smoother (same seeds, same run): relative-RMSE target met for {met} of "
                  f"{tot} robot-runs; mean share of ticks on the minority mirror {np.mean(share):.3f}")
    for k in a.k:
        sh = [r["minority_mirror_share"] for r in rows if r.get("k") == k]
        if sh and not a.json:
            print(f"k={k}: mean share of ticks on the minority mirror over the seeds: chain "
                  f"{np.mean([x['chain'] for x in sh]):.3f}, MDS {np.mean([x['mds'] for x in sh]):.3f}")
    for k, (met, tot, pub, *worst) in tally.items():
        print(f"k={k}: relative-RMSE target met for {met} of {tot} robot-runs; largest error of a fix published "
              f"as good <= 1 m for {pub} of {tot} (range over the robot-runs {np.nanmin(worst):.2f}-"
              f"{np.nanmax(worst):.2f} m)")
    if a.shortbag:
        sb = shortbag(a.shortbag, a.mapping)
        rows.append({"shortbag": sb})
        if not a.json:
            c = sb["calibration"]
            print(f"shortbag UWB-only calibration: model {c['model']}, used {c['used']}: {c['reason']}; "
                  f"offsets {c['offsets_m']} se {c['se_m']}")
            for label in ("uwb-only", "mocap (in-sample)"):
                r = sb[label]
                print(f"  {label}: range bias {r['range_bias_m']:.3f} m")
                for name, ch in r["chains"].items():
                    per = " ".join(f"{k}:{v:.3f}" for k, v in ch["per_node_m"].items())
                    print(f"    {name}: relative RMSE per robot (m) {per}; per role "
                          + " ".join(f"{k} {v:.3f}" for k, v in ch["per_role_m"].items()))
    if a.json:
        json.dump(rows, sys.stdout, indent=1, default=float)
    print(f"machine load after (1/5/15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
