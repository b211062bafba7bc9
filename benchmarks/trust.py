"""Trust between owners: does the ledger's consistency check catch a lying robot, and only it?

Every run is ``uwbledger run`` (:func:`uwbledger.session.simulated.run_experiment`,
embedded ledger, the improved chain alone, the default calibration session):
radio (with the scenario's adversary) -> localization (listeners' TDoA anchors
= the active nodes' positions *as their owners record them*, a suspect's
record not used) -> each organisation's ``trust:RecordTick`` (positions + the
ranges its nodes measured) -> ``roleallocation:AllocateRoles`` with trust on
(runs ``trust:Assess``) -> the roles for the next tick, read back from the
ledger; ``--no-trust`` for the runs without the defence (same seed). Scores
are the runs' summary.json ``trust`` sections. ``--ledger-cost`` times the
record + allocate tick alone on the embedded ledger, trust off and on.

Prints, for honest paper runs (seeds, default radio and RadioParams.conservative())
the nodes ever flagged suspect; for each byzantine scenario the time from the
lie's start to suspicion, honest nodes flagged, and the honest robots'
relative RMSE and role agreement with the defence and without it (same seed),
with the ledger calls' CPU and the ledger's growth per tick of both runs;
byzantine-ranges also as kinds ``delay`` (on the air) and ``recorded-ranges``
(records only); the 0.5 m offset in 8 directions.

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
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from uwbledger.radio import RadioParams
from uwbledger.scenario import Scenario, load_scenario
from uwbledger.session.simulated import SIM_DT_S, run_experiment
from uwbledger.sim.robots import RobotLimits, simulate_trajectories
from uwbledger.trust import check_config

ROOT = Path(__file__).resolve().parents[1]
BYZANTINE = ("byzantine-offset", "byzantine-ranges", "byzantine-replay", "byzantine-collude")


def run(scenario: Scenario, radio: dict[str, float] | None, seed: int, duration_s: float,
        defence: bool) -> dict[str, Any]:
    """One ``uwbledger run`` (embedded ledger, the improved chain alone) with the defence on or off
    (``--trust`` / ``--no-trust``); returns its summary.json ``trust`` section plus the ledger calls'
    main-thread CPU per tick (ms). ``radio``: overrides of the scenario's [radio] table (None: as it is)."""
    sc = scenario if radio is None else replace(scenario, radio={**scenario.radio, **radio})
    with tempfile.TemporaryDirectory() as d:
        o = run_experiment(sc, Path(d) / "run", seed=seed, duration_s=duration_s, variants=("improved",),
                           trust=defence)
        size = sum(f.stat().st_size for f in (Path(d) / "run" / "ledger").rglob("*") if f.is_file())
    ledger_ms = o.summary["main_process_cpu"]["per_tick_ms"]["ledger_calls"]
    ticks = max(int(round(duration_s * scenario.loop_hz)), 1)
    return {**o.summary["trust"], "ledger_cpu_ms_per_tick": round(ledger_ms, 3),
            "ledger_bytes_per_tick": int(size / ticks)}


def ledger_cost(ticks: int) -> dict[str, Any]:
    """The paper team's record + allocate tick on the embedded ledger (signed, endorsed by 4 of 6
    peers, blocks, fsync), trust off (RecordPositions) and on (RecordTick with ranges and the
    passive listeners' TDoA of every ordered active pair, Assess),
    same run: p50 latency per tick and ledger bytes per tick."""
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
                    # what each passive listener heard of the active pairs' exchanges
                    at = {x: p[sc.node_ids.index(x)] for x in sc.node_ids}
                    heard = [(x, i, j, float(np.linalg.norm(at[x] - at[j]) - np.linalg.norm(at[x] - at[i])))
                             for x in sc.node_ids if x not in active for i in active for j in active if i != j]
                    t0 = time.perf_counter()
                    client.record_tick(tick, (tick + 1) * 0.2, {"uwb": pos}, durable=False,
                                       ranges=ranges if trust else None, tdoa=heard if trust else ())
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
        c = RadioParams.conservative()
        for name, radio in (("default", None), ("conservative", {"tof_bias_m": c.tof_bias_m,
                                                                 "tof_sigma_m": c.tof_sigma_m})):
            for seed in args.seeds:
                r = run(paper, radio, seed, args.duration, True)
                out.setdefault("honest", []).append({"radio": name, "seed": seed, **r})
                print(f"honest {name:12s} seed {seed}: suspects {sorted(r['suspect_since_s']) or 'none'}, "
                      f"flagged {r['flagged_ticks'] or 'none'}, relative RMSE {r['honest_relative_rmse_m']} m, "
                      f"role agreement {r['honest_role_agreement']}, ledger calls {r['ledger_cpu_ms_per_tick']} "
                      f"ms CPU/tick, ledger {r['ledger_bytes_per_tick']} B/tick", flush=True)
    for name in args.only:
        sc = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        base = run(replace(sc, adversary=None), None, args.byzantine_seed,
                   sc.duration_s, True)
        rows = {d: run(sc, None, args.byzantine_seed, sc.duration_s, d)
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
              f"{base['honest_role_agreement']} / {on['honest_role_agreement']} / {off['honest_role_agreement']}; "
              f"ledger calls CPU {on['ledger_cpu_ms_per_tick']} / {off['ledger_cpu_ms_per_tick']} ms/tick, ledger "
              f"{on['ledger_bytes_per_tick']} / {off['ledger_bytes_per_tick']} B/tick (defence / none)",
              flush=True)
    if "byzantine-ranges" in args.only:
        # the same liar inflating its ranges otherwise: on the air (kind delay: both ends measure the long
        # range, the listeners' TDoA shifted) and only in its ledger records (kind recorded-ranges)
        for kind in ("delay", "recorded-ranges"):
            sc = load_scenario(ROOT / "scenarios" / "byzantine-ranges.toml")
            sc = replace(sc, adversary=replace(sc.adversary, kind=kind))
            rows = {d: run(sc, None, args.byzantine_seed, sc.duration_s, d)
                    for d in (True, False)}
            on, liar = rows[True], str(sc.adversary.nodes[0])
            since = on["suspect_since_s"].get(liar)
            ttd = None if since is None else round(since - sc.adversary.start_s, 3)
            false = sorted(n for n in on["flagged_ticks"] if n != liar)
            out.setdefault("ranges_kinds", {})[kind] = {"defence": on, "no_defence": rows[False],
                                                        "time_to_suspect_s": ttd, "honest_nodes_flagged": false}
            print(f"byzantine-ranges as kind {kind}: time to suspect {ttd} s; honest nodes flagged "
                  f"{false or 'none'}; honest relative RMSE defence {on['honest_relative_rmse_m']} m, no defence "
                  f"{rows[False]['honest_relative_rmse_m']} m", flush=True)
    if "byzantine-offset" in args.only and args.sweep:
        # the ranges only see the offset's component along each measured pair: the same lie in 8 directions
        sc = load_scenario(ROOT / "scenarios" / "byzantine-offset.toml")
        for deg in range(0, 360, 45):
            adv = replace(sc.adversary, direction=(round(math.cos(math.radians(deg)), 6),
                                                   round(math.sin(math.radians(deg)), 6)))
            r = run(replace(sc, adversary=adv), None, args.byzantine_seed, 60.0, True)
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
