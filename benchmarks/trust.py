"""Trust between owners: does the ledger's consistency check catch a lying robot, and only it?

Drives the simulated team tick by tick at 5 Hz: radio (with the scenario's
adversary) -> localization (listeners' TDoA anchors = the active nodes'
positions *as their owners record them*) -> each organisation's RecordTick
(positions + the ranges its nodes measured) -> ``roleallocation:AllocateRoles``
with trust on (runs ``trust:Assess``) -> the roles for the next tick, read
from the contract. The contracts run unchanged on an in-memory world state
(the embedded ledger's simulation; no signatures or blocks: this measures the
check, not the ledger; ``--ledger-cost`` times both paths on the embedded ledger).

Prints, for honest paper runs (seeds, default radio and RadioParams.conservative())
the nodes ever flagged suspect; for each byzantine scenario the time from the
lie's start to suspicion, honest nodes flagged, and the honest robots'
relative RMSE and role agreement with the defence and without it (same seed).

    .venv/bin/python benchmarks/trust.py [--seeds 1 2 3 4 5] [--duration 600] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from uwbledger.evaluation.relative import relative_errors
from uwbledger.ledger.api import CHANNEL, Creator
from uwbledger.ledger.client import encode_positions, encode_ranges
from uwbledger.ledger.contracts import all_contracts, canonical_json
from uwbledger.ledger.embedded.stub import MemoryState, simulate
from uwbledger.ledger.identity import create_ca, issue_identity
from uwbledger.pipeline.ledger_link import quality_ppm
from uwbledger.localization import localize_tick
from uwbledger.pipeline.loop import improved_estimator, reference_allocation
from uwbledger.radio import RadioParams, draw_node_biases
from uwbledger.scenario import Scenario, load_scenario
from uwbledger.sim.adversary import Adversary
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.session.simulated import SIM_DT_S
from uwbledger.sim.robots import RobotLimits, simulate_trajectories
from uwbledger.trust import check_config, tick_ranges

ROOT = Path(__file__).resolve().parents[1]
BYZANTINE = ("byzantine-offset", "byzantine-ranges", "byzantine-replay", "byzantine-collude")


class World:
    """The three contracts on one in-memory world state, called as each organisation's client."""

    def __init__(self, scenario: Scenario, trust: bool, radio: RadioParams):
        self.state, self.contracts, self.n = MemoryState(), all_contracts(), 0
        self.ids = {}
        for o in scenario.orgs:
            ca = create_ca(o.name, o.msp_id)
            for user in ("admin", "client"):
                self.ids[f"{o.name}/{user}"] = issue_identity(ca, user, user)
        first = scenario.orgs[0].name
        self.call(f"{first}/admin", "pathtracking", "SetNodes", canonical_json(
            {"nodes": {str(nd.id): scenario.owner_of(nd.id).msp_id for nd in scenario.nodes}}))
        self.call(f"{first}/admin", "roleallocation", "SetConfig", canonical_json(
            {"k": scenario.k, "always_active": list(scenario.always_active), "cost": scenario.cost,
             "solver": scenario.solver, "hysteresis": scenario.hysteresis, "source": "uwb", "trust": trust}))
        # the check's parameters for this radio: a team decision (proposed by one admin, approved by a majority)
        prop = json.loads(self.call(f"{first}/admin", "trust", "Propose", "SetConfig",
                                    canonical_json(check_config(radio))))
        for o in scenario.orgs[1:]:
            if prop["status"] == "applied":
                break
            prop = json.loads(self.call(f"{o.name}/admin", "trust", "Approve", prop["id"]))

    def call(self, label: str, cc: str, fn: str, *args: bytes | str) -> bytes:
        ident = self.ids[label]
        self.n += 1
        tx, ts = f"tx{self.n}", (1_800_000_000 + self.n, 0)
        raw = [a if isinstance(a, bytes) else a.encode() for a in args]
        out, rw = simulate(self.state, self.contracts, cc, fn, raw, Creator(ident.msp_id, ident.cert_pem), tx, ts,
                           CHANNEL)
        if rw.writes:
            self.state.apply(rw, (self.n, 0), tx, ts)
        return out


def run(scenario: Scenario, radio: RadioParams, seed: int, duration_s: float, defence: bool) -> dict[str, Any]:
    """One run; returns what the trust section of a summary holds (times in s, errors in m)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 14]))
    ticks = int(round(duration_s * scenario.loop_hz))
    dt = 1.0 / scenario.loop_hz
    traj = simulate_trajectories(scenario, ticks * dt, SIM_DT_S, RobotLimits.from_scenario(scenario))
    biases = draw_node_biases(scenario.node_ids, np.random.default_rng([seed, 2]), radio)
    sim = MeasurementSimulator(traj, radio, rng, scenario.f_uwb_max_hz, biases)
    cfg = improved_estimator(scenario, radio, motion_prior_m=0.1)
    adv = Adversary(scenario.adversary, scenario.node_ids, scenario.loop_hz) if scenario.adversary else None
    world = World(scenario, defence, radio)
    ids = list(scenario.node_ids)
    owner = {nd.id: nd.owner for nd in scenario.nodes}
    orgs = sorted({o for o in owner.values()})
    heights = np.array([nd.height_m for nd in scenario.nodes])
    prev = traj.pos[0].copy()  # the surveyed start layout, as uwbledger run starts
    prev_ok = np.ones(len(ids), bool)
    active = tuple(ids)
    suspects: set[int] = set()
    est_all, truth_all, act_all, ref_all, cpu = [], [], [], [], 0.0
    for tick in range(ticks):
        t0, t1 = tick * dt, (tick + 1) * dt
        meas = sim.measure(tick, t0, t1, active)
        if adv is not None:
            meas = adv.measurements(meas)

        def anchors_of(e: np.ndarray) -> np.ndarray:
            rec = adv.apply(t1, e) if adv is not None else e
            if defence and suspects:  # a suspect's record is not an anchor: the loop's own estimate instead
                rows = [ids.index(s) for s in suspects]
                rec = rec.copy()
                rec[rows] = e[rows]
            return rec

        est, ok, sig = localize_tick(meas, ids, heights, prev, cfg, prev_ok=prev_ok, anchors_of=anchors_of)
        rec = adv.apply(t1, est) if adv is not None else est
        if adv is not None:
            adv.remember(est)
        c0 = time.thread_time()
        q = quality_ppm(ok, sig) / 1e6
        ranges = tick_ranges(meas) if adv is None else adv.evidence(t1, tick_ranges(meas))
        for org in orgs:
            pos = {n: (*rec[a].tolist(), float(q[a])) for a, n in enumerate(ids) if owner[n] == org}
            body = encode_positions(tick, t1, "uwb", pos)
            if defence:
                world.call(f"{org}/client", "trust", "RecordTick", body,
                           encode_ranges(tick, t1, [r for r in ranges if owner[r[0]] == org]))
            else:
                world.call(f"{org}/client", "pathtracking", "RecordPositions", body)
        a = json.loads(world.call(f"{orgs[0]}/client", "roleallocation", "AllocateRoles", str(tick)))
        if defence:
            suspects = {int(s) for s in json.loads(world.call(f"{orgs[0]}/client", "trust", "GetSuspects"))["suspects"]}
        cpu += time.thread_time() - c0
        truth = traj.at(np.array([t1]))[0]
        est_all.append(est.copy())
        truth_all.append(truth)
        act_all.append([n in active for n in ids])
        ref_all.append(set(reference_allocation(scenario, truth)))
        active = tuple(a["active"])
        prev, prev_ok = est, ok
    return score(scenario, world, adv, defence, ids, np.array(est_all), np.array(truth_all), np.array(act_all),
                 ref_all, ticks, cpu)


def score(scenario: Scenario, world: World, adv: Adversary | None, defence: bool, ids: list[int], est: np.ndarray,
          truth: np.ndarray, act: np.ndarray, ref: list[set[int]], ticks: int, cpu: float) -> dict[str, Any]:
    dt = 1.0 / scenario.loop_hz
    liars = set(adv.spec.nodes) if adv else set()
    honest = [a for a, n in enumerate(ids) if n not in liars]
    rel = relative_errors(est[:, honest], truth[:, honest], [ids[a] for a in honest])
    agree = np.mean([[(ids[a] in ref[t]) == act[t, a] for a in honest] for t in range(ticks)])
    since: dict[str, float] = {}
    flagged: dict[str, int] = {}
    org1 = scenario.orgs[0].name
    if defence:
        hist = json.loads(world.call(f"{org1}/client", "trust", "GetSuspectHistory"))
        for entry in hist["log"]:
            for e in entry["value"]["events"]:
                if e["event"] == "suspect" and str(e["node"]) not in since:
                    since[str(e["node"])] = round((e["tick"] + 1) * dt, 3)
        for n in ids:
            flags = json.loads(world.call(f"{org1}/client", "trust", "GetFlags", str(n), "0",
                                          str(min(ticks - 1, 9999))))["flags"]
            if flags:
                flagged[str(n)] = len(flags)
    return {"defence": defence, "adversaries": {str(n): adv.spec.start_s for n in sorted(liars)} if adv else {},
            "suspect_since_s": since, "flagged_ticks": flagged,
            "honest_relative_rmse_m": round(rel.overall, 4), "honest_role_agreement": round(float(agree), 4),
            "contract_cpu_ms_per_tick": round(1000 * cpu / ticks, 3)}


def ledger_cost(ticks: int) -> dict[str, Any]:
    """The paper team's record + allocate tick on the embedded ledger (signed, endorsed by 4 of 6
    peers, blocks, fsync), trust off (RecordPositions) and on (RecordTick with ranges, Assess),
    same run: p50 latency per tick and ledger bytes per tick."""
    import tempfile

    from uwbledger.ledger import open_ledger
    from uwbledger.ledger.api import ROLE_ALLOCATION, TRUST
    from uwbledger.ledger.client import LedgerClient, config_body, team_decision

    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    radio = RadioParams()
    layout = simulate_trajectories(sc, 1.0, SIM_DT_S, RobotLimits.from_scenario(sc)).pos[0]
    rng = np.random.default_rng(5)
    out = {}
    for trust in (False, True):
        with tempfile.TemporaryDirectory() as d:
            session = open_ledger("embedded", Path(d) / "ledger", sc)
            try:
                voters = [o.name for o in sc.orgs]
                if trust:
                    team_decision(session, voters, ROLE_ALLOCATION, "SetConfig", config_body(
                        k=sc.k, always_active=sc.always_active, cost=sc.cost, solver=sc.solver, trust=True))
                team_decision(session, voters, TRUST, "SetConfig", check_config(radio))
                client = LedgerClient(session, sc)
                size0 = sum(f.stat().st_size for f in (Path(d) / "ledger").rglob("*") if f.is_file())
                active, lat = tuple(sc.node_ids), []
                for tick in range(ticks):
                    p = layout + rng.normal(0, 0.01, layout.shape) * [1, 1, 0]
                    pos = {n: (*p[a].tolist(), 0.9) for a, n in enumerate(sc.node_ids)}
                    ranges = [(x, y, float(np.linalg.norm(p[sc.node_ids.index(x)] - p[sc.node_ids.index(y)]))
                               + radio.tof_bias_m) for x in active for y in active if x != y]
                    t0 = time.perf_counter()
                    client.record_tick(tick, (tick + 1) * 0.2, {"uwb": pos}, durable=False,
                                       ranges=ranges if trust else None)
                    active = tuple(client.allocate_roles(tick).active)
                    lat.append(time.perf_counter() - t0)
                session.sync()
                size1 = sum(f.stat().st_size for f in (Path(d) / "ledger").rglob("*") if f.is_file())
            finally:
                session.close()
        out["trust" if trust else "plain"] = {"p50_ms": round(1000 * float(np.median(lat)), 2),
                                              "p90_ms": round(1000 * float(np.percentile(lat, 90)), 2),
                                              "bytes_per_tick": int((size1 - size0) / ticks)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--duration", type=float, default=600.0, help="honest runs, s")
    ap.add_argument("--byzantine-seed", type=int, default=1)
    ap.add_argument("--skip-honest", action="store_true")
    ap.add_argument("--only", nargs="*", default=list(BYZANTINE))
    ap.add_argument("--no-sweep", dest="sweep", action="store_false", help="skip the offset direction sweep")
    ap.add_argument("--ledger-cost", type=int, default=200, metavar="TICKS",
                    help="time record + allocate on the embedded ledger, trust off and on (0: skip)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"load_before": os.getloadavg()[0]}
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    w0 = time.time()
    if args.ledger_cost:
        out["ledger_cost"] = c = ledger_cost(args.ledger_cost)
        print(f"embedded ledger, paper team, record + allocate per tick ({args.ledger_cost} ticks each, same run): "
              f"plain p50 {c['plain']['p50_ms']} ms (p90 {c['plain']['p90_ms']}), {c['plain']['bytes_per_tick']} "
              f"B/tick; with trust evidence + check p50 {c['trust']['p50_ms']} ms (p90 {c['trust']['p90_ms']}), "
              f"{c['trust']['bytes_per_tick']} B/tick", flush=True)
    if not args.skip_honest:
        for name, radio in (("default", RadioParams()), ("conservative", RadioParams.conservative())):
            for seed in args.seeds:
                r = run(paper, radio, seed, args.duration, True)
                out.setdefault("honest", []).append({"radio": name, "seed": seed, **r})
                print(f"honest {name:12s} seed {seed}: suspects {sorted(r['suspect_since_s']) or 'none'}, "
                      f"flagged {r['flagged_ticks'] or 'none'}, relative RMSE {r['honest_relative_rmse_m']} m, "
                      f"role agreement {r['honest_role_agreement']}, contracts {r['contract_cpu_ms_per_tick']} "
                      f"ms CPU/tick", flush=True)
    for name in args.only:
        sc = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        base = run(replace(sc, adversary=None), RadioParams.from_mapping(sc.radio), args.byzantine_seed,
                   sc.duration_s, True)
        rows = {d: run(sc, RadioParams.from_mapping(sc.radio), args.byzantine_seed, sc.duration_s, d)
                for d in (True, False)}
        on, off = rows[True], rows[False]
        start = min(on["adversaries"].values())
        liars = sorted(on["adversaries"])
        ttd = {n: round(on["suspect_since_s"][n] - start, 3) if n in on["suspect_since_s"] else None for n in liars}
        false = sorted(n for n in on["flagged_ticks"] if n not in liars)
        out.setdefault("byzantine", {})[name] = {"honest_run": base, "defence": on, "no_defence": off,
                                                 "time_to_suspect_s": ttd, "honest_nodes_flagged": false}
        print(f"{name}: liars {liars} from {start} s; time to suspect {ttd}; honest nodes flagged "
              f"{false or 'none'} (suspect {sorted(n for n in on['suspect_since_s'] if n not in liars) or 'none'}); "
              f"honest relative RMSE: no liar {base['honest_relative_rmse_m']} m, defence "
              f"{on['honest_relative_rmse_m']} m ({on['honest_relative_rmse_m'] / base['honest_relative_rmse_m']:.2f}x), "
              f"no defence {off['honest_relative_rmse_m']} m "
              f"({off['honest_relative_rmse_m'] / base['honest_relative_rmse_m']:.2f}x); role agreement "
              f"{base['honest_role_agreement']} / {on['honest_role_agreement']} / {off['honest_role_agreement']}",
              flush=True)
    if "byzantine-ranges" in args.only:
        # the same liar lying only in its records of the ranges (the radio honest)
        sc = load_scenario(ROOT / "scenarios" / "byzantine-ranges.toml")
        sc = replace(sc, adversary=replace(sc.adversary, kind="recorded-ranges"))
        rows = {d: run(sc, RadioParams.from_mapping(sc.radio), args.byzantine_seed, sc.duration_s, d)
                for d in (True, False)}
        on, liar = rows[True], str(sc.adversary.nodes[0])
        since = on["suspect_since_s"].get(liar)
        ttd = None if since is None else round(since - sc.adversary.start_s, 3)
        false = sorted(n for n in on["flagged_ticks"] if n != liar)
        out["recorded_ranges"] = {"defence": on, "no_defence": rows[False], "time_to_suspect_s": ttd,
                                  "honest_nodes_flagged": false}
        print(f"byzantine-ranges as recorded-ranges (radio honest): time to suspect {ttd} s; honest nodes flagged "
              f"{false or 'none'}; honest relative RMSE defence {on['honest_relative_rmse_m']} m, no defence "
              f"{rows[False]['honest_relative_rmse_m']} m", flush=True)
    if "byzantine-offset" in args.only and args.sweep:
        # the ranges only see the offset's component along each measured pair: the same lie in 8 directions
        sc = load_scenario(ROOT / "scenarios" / "byzantine-offset.toml")
        for deg in range(0, 360, 45):
            adv = replace(sc.adversary, direction=(round(math.cos(math.radians(deg)), 6),
                                                   round(math.sin(math.radians(deg)), 6)))
            r = run(replace(sc, adversary=adv), RadioParams.from_mapping(sc.radio), args.byzantine_seed, 60.0, True)
            since = r["suspect_since_s"].get(str(adv.nodes[0]))
            ttd = None if since is None else round(since - adv.start_s, 3)
            false = sorted(n for n in r["flagged_ticks"] if int(n) not in adv.nodes)
            out.setdefault("offset_direction_sweep", []).append({"direction_deg": deg, "time_to_suspect_s": ttd,
                                                                 "honest_nodes_flagged": false})
            print(f"byzantine-offset, 0.5 m at {deg:3d} deg, 60 s: time to suspect {ttd} s, honest nodes flagged "
                  f"{false or 'none'}", flush=True)
    out["wall_s"] = round(time.time() - w0, 1)
    out["load_after"] = os.getloadavg()[0]
    print(f"wall {out['wall_s']} s, load average {out['load_before']:.2f} -> {out['load_after']:.2f}")
    if args.json:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
