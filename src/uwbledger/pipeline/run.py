"""Drive a simulated experiment end to end and write its outputs.

``run_experiment`` builds the world (lock-step robots, mocap ground truth,
radio measurements per UWB chain), runs :class:`~uwbledger.pipeline.loop.Pipeline`
for ``duration_s * loop_hz`` ticks, and writes ``summary.json``,
``positions.csv``, ``roles.csv``, ``report.html`` and (with a ledger)
``ledger/`` into the output folder.

Tick ``s`` (0-based) closes the measurement window
``[s / loop_hz, (s + 1) / loop_hz)``; its time stamp is ``t = (s + 1) / loop_hz``
seconds and the ground truth of the tick is the latest mocap sample at ``t``.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from uwbledger.pipeline.calibration import (calibrate_node_offsets, check_calibration_s, default_calibration_s,
                                           measure_session)
from uwbledger.pipeline.loop import EstimatorConfig, Pipeline, UwbChain, improved_estimator, paper_estimator
from uwbledger.proc import ChildCall
from uwbledger.radio import RadioParams, draw_node_biases, localization_rates
from uwbledger.report.summary import ChainData, RunData, build_summary, write_positions_csv, write_roles_csv
from uwbledger.scenario import Scenario
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.mocap import DEFAULT_MOCAP_NOISE_M, sample_mocap
from uwbledger.sim.robots import RobotLimits, simulate_trajectories

LEDGERS = ("embedded", "fabric", "none")
VARIANTS = ("improved", "paper", "improved-crlb")
SIM_DT_S = 0.02


@dataclass
class RunOutcome:
    out_dir: Path
    summary: dict
    run: RunData


def _child_rng(seed: int, *labels: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *labels]))


def _run_chain_alone(scenario: Scenario, traj, radio: RadioParams, cfg: EstimatorConfig, seed: int, label: int,
                     biases: dict[int, float], ticks: int, dt_tick: float) -> dict:
    """One secondary UWB chain for all ticks, on its own (no ledger): what the main loop does for it.

    Secondary chains share nothing with the primary chain or the reference
    (own measurement stream ``_child_rng(seed, 3, label)``, own state), so
    running them here, e.g. in a worker process, gives the same bytes as in line.
    Returns the per-tick arrays (ticks, n, ...) and the solver statistics.
    """
    n = scenario.n
    sim = MeasurementSimulator(traj, radio, _child_rng(seed, 3, label), scenario.f_uwb_max_hz, biases)
    chain = UwbChain(scenario, cfg, None)
    _start_from_layout(chain, traj, n)
    index = {nid: a for a, nid in enumerate(scenario.node_ids)}
    est = np.empty((ticks, n, 3))
    ok = np.zeros((ticks, n), bool)
    used = np.zeros((ticks, n), bool)
    alloc = np.zeros((ticks, n), bool)
    lat: list[float] = []
    for s in range(ticks):
        t0, t1 = s * dt_tick, (s + 1) * dt_tick
        ct = chain.step(s, t1, sim.measure(s, t0, t1, chain.next_active))
        est[s] = ct.est
        ok[s] = ct.ok
        used[s, [index[i] for i in ct.used_active]] = True
        alloc[s, [index[i] for i in ct.next_active]] = True
        lat.append(ct.alloc_latency_s)
    return {"est": est, "ok": ok, "used": used, "alloc": alloc, "alloc_lat": lat, "stats": dict(vars(chain.stats))}


class _ChainWorker:
    """A secondary chain in a child process (:class:`uwbledger.proc.ChildCall`: it dies with
    this process and leaves no temporary files)."""

    def __init__(self, *args: object):
        self._call = ChildCall("uwbledger.pipeline.run:_run_chain_alone", *args)

    def result(self) -> dict:
        try:
            return self._call.result()
        except RuntimeError as exc:
            raise RuntimeError(f"secondary chain worker failed: {exc}") from None

    def kill(self) -> None:
        self._call.kill()


def _start_from_layout(chain: UwbChain, traj, n: int) -> None:
    # every chain starts from the surveyed start layout (where the robots stand for the calibration
    # session): tick 0 has all n nodes active, and at large n its few exchanges (f_uwb_max / loop_hz)
    # cover only a fraction of the n (n - 1) / 2 pairs, so the positions cannot come from them alone
    chain.prev = traj.pos[0].copy()
    chain.prev_ok = np.ones(n, bool)


def run_experiment(scenario: Scenario, out_dir: Path, *, ledger: str = "embedded", seed: int | None = None,
                   duration_s: float | None = None, variants: Sequence[str] = ("improved", "paper"),
                   hysteresis: float = 0.0, progress: Callable[[int], None] | None = None,
                   command: str = "", calibration_s: float | None = None,
                   motion_prior_m: float | None = 0.1, workers: int | None = None) -> RunOutcome:
    """Run the scenario and write every output file into ``out_dir`` (created; must not hold a previous run).

    ``variants``: UWB chains, the first is primary (on the ledger, in the CSVs
    and the top-level summary fields). ``seed`` overrides the scenario's.
    ``calibration_s``: length (s) of the static all-pairs ranging session at the
    start layout before the experiment, from which the improved chains
    calibrate per-node range offsets (0: no session; they subtract the radio's
    constant bias instead; None: the default for n nodes,
    :func:`~uwbledger.pipeline.calibration.default_calibration_s`). Every chain
    starts from the surveyed start layout as its prior (the layout the
    calibration session stands at); summary.json states both. ``motion_prior_m``: the improved chains' per-tick
    constant-position prior (m), None or 0 for none. ``workers``: how many of
    the secondary chains run in child processes (they are independent of the
    primary chain, the ledger and the reference, so they run concurrently with
    byte-identical results); None = 1 if the machine has >= 2 CPUs, 0 = all in line.
    """
    if ledger not in LEDGERS:
        raise ValueError(f"ledger must be one of {LEDGERS}, got {ledger!r}")
    seed = scenario.seed if seed is None else int(seed)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    ticks = int(round(duration * scenario.loop_hz))
    if ticks < 2:
        raise ValueError(f"duration {duration} s gives {ticks} tick(s) at {scenario.loop_hz} Hz; need at least 2")
    if not variants or len(set(variants)) != len(variants):
        raise ValueError(f"variants must be distinct and non-empty, got {list(variants)}")
    out_dir = Path(out_dir)
    for name in ("summary.json", "positions.csv", "roles.csv", "report.html", "ledger"):
        if (out_dir / name).exists():
            raise FileExistsError(f"{out_dir / name} already exists; choose a new --out folder (nothing was changed)")
    radio = RadioParams.from_mapping(scenario.radio)
    if abs(radio.f_uwb_max_hz - scenario.f_uwb_max_hz) > 1e-9 and "f_uwb_max_hz" in scenario.radio:
        raise ValueError("radio.f_uwb_max_hz and rates.f_uwb_max_hz disagree")
    limits = RobotLimits.from_scenario(scenario)
    mocap_noise = DEFAULT_MOCAP_NOISE_M

    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; choose from {list(VARIANTS)}")
    cal_rule = "given"
    if calibration_s is None:
        calibration_s = default_calibration_s(scenario.n, scenario.f_uwb_max_hz)
        cal_rule = "default: 3 rounds of all pairs, at least 2 s"
    if not (np.isfinite(calibration_s) and calibration_s >= 0):
        raise ValueError(f"calibration_s must be >= 0 seconds, got {calibration_s!r}")
    check_calibration_s(calibration_s, scenario.n, scenario.f_uwb_max_hz)
    if not (np.isfinite(hysteresis) and 0.0 <= hysteresis < 1.0):
        raise ValueError(f"hysteresis must be a relative margin in [0, 1), got {hysteresis!r}")
    prior = motion_prior_m if motion_prior_m else None
    if prior is not None and not (np.isfinite(prior) and prior > 0):
        raise ValueError(f"motion_prior_m must be a positive number of metres, got {motion_prior_m!r}")

    if workers is None:
        workers = 1 if len(variants) > 1 and (os.cpu_count() or 1) >= 2 else 0
    if isinstance(workers, bool) or not (isinstance(workers, int) and workers >= 0):
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")

    out_dir.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    cpu_start = time.thread_time()
    dt_tick = 1.0 / scenario.loop_hz
    t_end = ticks * dt_tick
    # kinematics integrated at 50 Hz (5 mm steps at full speed); mocap samples at mocap_hz are
    # interpolated from it (the motion is smooth at that scale)
    traj = simulate_trajectories(scenario, t_end, SIM_DT_S, limits)
    mocap = sample_mocap(traj, scenario.mocap_hz, _child_rng(seed, 1), mocap_noise)
    biases = draw_node_biases(scenario.node_ids, _child_rng(seed, 2), radio)
    offsets = None
    calibration: dict = {"method": "none: the improved chains subtract the radio's constant ToF bias"}
    if calibration_s > 0 and any(v.startswith("improved") for v in variants):
        # static session before t = 0: every node at its start position ranges with every other
        cal_sim = MeasurementSimulator(traj, radio, _child_rng(seed, 4), scenario.f_uwb_max_hz, biases)
        cal = measure_session(cal_sim.measure, scenario.node_ids, calibration_s, scenario.f_uwb_max_hz)
        layout = {nid: tuple(traj.pos[0, a]) for a, nid in enumerate(scenario.node_ids)}
        offsets = calibrate_node_offsets(cal, layout)
        true_c = {nid: radio.tof_bias_m / 2 + biases[nid] for nid in scenario.node_ids}
        n_pairs = scenario.n * (scenario.n - 1) // 2
        calibration = {"method": "static all-pairs session at the surveyed start layout, per-node offsets",
                       "session_s": round(calibration_s, 4), "session_rule": cal_rule, "pairs": n_pairs,
                       "rounds": round(calibration_s * scenario.f_uwb_max_hz / n_pairs, 2),
                       "exchanges": int(len(cal.tof_t)),
                       "offsets_m": {str(k): round(v, 5) for k, v in offsets.items()},
                       "true_offsets_m": {str(k): round(v, 5) for k, v in true_c.items()},
                       "max_abs_error_m": round(max(abs(offsets[k] - true_c[k]) for k in offsets), 5)}
    cfgs: list[EstimatorConfig] = []
    for v in variants:
        if v == "improved":
            cfgs.append(improved_estimator(scenario, radio, hysteresis=hysteresis, node_offsets_m=offsets,
                                           motion_prior_m=prior))
        elif v == "paper":
            cfgs.append(paper_estimator(scenario))
        else:
            cfgs.append(improved_estimator(scenario, radio, hysteresis=hysteresis, cost="tdoa-crlb",
                                           name="improved-crlb", node_offsets_m=offsets, motion_prior_m=prior))
    sims = {c.name: MeasurementSimulator(traj, radio, _child_rng(seed, 3, i), scenario.f_uwb_max_hz, biases)
            for i, c in enumerate(cfgs)}

    # secondary chains (no ledger, independent of everything else) in child processes, the last
    # ``workers`` of them; the others run in line. Started first, so their start-up (imports) overlaps
    # the ledger's set-up here.
    n_off = min(workers, len(cfgs) - 1)
    offload: dict[str, _ChainWorker] = {}
    session = None
    link = None
    latency: dict[str, list[float]] = {}
    try:
        for i in range(len(cfgs) - n_off, len(cfgs)):
            offload[cfgs[i].name] = _ChainWorker(scenario, traj, radio, cfgs[i], seed, i, biases, ticks, dt_tick)
        if ledger != "none":
            from uwbledger.pipeline.ledger_link import LedgerLink, open_session

            session = open_session(ledger, out_dir / "ledger", scenario)
            link = LedgerLink(session, scenario, cfgs[0], latency)
    except BaseException:
        for w in offload.values():
            w.kill()
        if session is not None:
            session.close()
        raise
    chains = [UwbChain(scenario, c, link if i == 0 else None) for i, c in enumerate(cfgs) if c.name not in offload]
    for c in chains:
        _start_from_layout(c, traj, scenario.n)
    # Fabric: the primary chain's ledger round trip (network waits) overlaps the other chains' work and
    # the reference. Not for the embedded ledger: its many short GIL releases (SQLite) made a worker
    # thread slower than running in line in our measurements.
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ledger") if ledger == "fabric" else None
    pipe = Pipeline(scenario, chains, executor)

    n = scenario.n
    T = ticks
    t = (np.arange(T) + 1) * dt_tick
    truth = np.empty((T, n, 3))
    ref = np.zeros((T, n), bool)
    est = {c.name: np.empty((T, n, 3)) for c in cfgs}
    ok = {c.name: np.zeros((T, n), bool) for c in cfgs}
    used = {c.name: np.zeros((T, n), bool) for c in cfgs}
    alloc = {c.name: np.zeros((T, n), bool) for c in cfgs}
    alloc_lat: dict[str, list[float]] = {c.name: [] for c in cfgs}
    index = {nid: a for a, nid in enumerate(scenario.node_ids)}
    # CPU time of this (main) thread by stage: the child processes and the Fabric network are not in it
    cpu = time.thread_time
    cpu_setup = cpu() - cpu_start
    cpu_meas = cpu_step = 0.0
    cpu_loop0 = cpu()
    try:
        for s in range(T):
            t0, t1 = s * dt_tick, (s + 1) * dt_tick
            c0 = cpu()
            meas = {c.cfg.name: sims[c.cfg.name].measure(s, t0, t1, c.next_active) for c in chains}
            c1 = cpu()
            gt = mocap.nearest(t1)
            res = pipe.step(s, t1, meas, gt)
            c2 = cpu()
            cpu_meas += c1 - c0
            cpu_step += c2 - c1
            truth[s] = gt
            assert res.reference_active is not None
            ref[s, [index[i] for i in res.reference_active]] = True
            for name, ct in res.chains.items():
                est[name][s] = ct.est
                ok[name][s] = ct.ok
                used[name][s, [index[i] for i in ct.used_active]] = True
                alloc[name][s, [index[i] for i in ct.next_active]] = True
                alloc_lat[name].append(ct.alloc_latency_s)
            if progress is not None:
                progress(1)
        cpu_loop = cpu() - cpu_loop0
        solver_stats: dict[str, dict] = {c.cfg.name: dict(vars(c.stats)) for c in chains}
        wait0 = time.perf_counter()
        for name, fut in offload.items():
            got = fut.result()  # a worker's failure surfaces here
            est[name], ok[name], used[name], alloc[name] = got["est"], got["ok"], got["used"], got["alloc"]
            alloc_lat[name] = got["alloc_lat"]
            solver_stats[name] = got["stats"]
        # the only time the main process waits for the child processes: after its last tick
        child_wait_s = time.perf_counter() - wait0
        solver_stats = {c.name: solver_stats[c.name] for c in cfgs}
        if link is not None:
            link.finish()
            # every tick's roles are on the ledger and equal what the chain used
            stored = link.read_assignments(0, T - 1)
            prim = cfgs[0].name
            mismatch = [s_ for s_ in range(T)
                        if stored.get(s_) != tuple(scenario.node_ids[a] for a in np.flatnonzero(alloc[prim][s_]))]
            if mismatch:
                raise RuntimeError(f"ledger assignments differ from the run's roles at ticks {mismatch[:10]}")
            ledger_check = {"assignments_on_ledger": len(stored), "roles_match_ledger": True,
                            "config_on_ledger": link.config}
        else:
            ledger_check = {}
    finally:
        for w in offload.values():
            w.kill()  # no-op when its result was collected
        if executor is not None:
            executor.shutdown(wait=True)
        if session is not None:
            session.close()
    wall = time.perf_counter() - wall0
    cpu_ledger = link.cpu_s if link is not None else 0.0
    per_tick = {"simulate_measurements": cpu_meas, "uwb_chains_in_process": cpu_step - cpu_ledger - pipe.reference_cpu_s,
                "reference_allocation": pipe.reference_cpu_s, "ledger_calls": cpu_ledger,
                "loop_other": cpu_loop - cpu_meas - cpu_step}
    main_cpu = {"what": "CPU time of the main thread (child processes excluded), ms per tick by stage; "
                        "setup (trajectories, calibration, ledger set-up) in seconds",
                "setup_s": round(cpu_setup, 3),
                "per_tick_ms": {k: round(1e3 * v / T, 4) for k, v in per_tick.items()},
                "non_ledger_per_tick_ms": round(1e3 * (cpu_loop - cpu_ledger) / T, 4)}

    rates = localization_rates(n, scenario.k, scenario.f_uwb_max_hz)
    run = RunData(
        scenario=scenario.name, seed=seed, ledger=ledger, k=scenario.k, rate_hz=scenario.loop_hz,
        node_ids=scenario.node_ids, robot_mask=np.array([not nd.fixed for nd in scenario.nodes]), t=t,
        truth=truth, reference_alloc=ref,
        chains=[ChainData(c.name, c.description, est[c.name], ok[c.name], used[c.name], alloc[c.name],
                          alloc_lat[c.name]) for c in cfgs],
        latency_s=latency,
        localization_rate_hz={"active": rates.active_hz, "passive": rates.passive_hz,
                              "all_active": rates.all_active_hz},
        wall_s=wall,
        extra={"radio": {k: getattr(radio, k) for k in radio.__dataclass_fields__},
               "node_biases_m": {str(k): round(v, 6) for k, v in biases.items()},
               "mocap_hz": scenario.mocap_hz, "mocap_noise_m": mocap_noise,
               "waypoint_rounds": int(np.count_nonzero(np.diff(traj.target_index))),
               "ledger_path": "ledger" if ledger == "embedded" else None,
               "ledger_check": ledger_check,
               "calibration": calibration,
               "initial_prior": "surveyed start layout (scenario start/position), all chains",
               "solver_stats": solver_stats,
               "secondary_chains": (f"{n_off} in child process(es), concurrently with the primary chain"
                                    if n_off else "in line"),
               "secondary_chains_wait_s": round(child_wait_s, 3),
               "main_process_cpu": main_cpu},
    )
    summary = build_summary(run)
    write_positions_csv(out_dir / "positions.csv", run)
    write_roles_csv(out_dir / "roles.csv", run)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n")
    from uwbledger.report.html import render_report

    planned = {nd.id: list(nd.waypoints) for nd in scenario.nodes if not nd.fixed}
    (out_dir / "report.html").write_text(render_report(run, summary, planned=planned, command=command))
    return RunOutcome(out_dir, summary, run)
