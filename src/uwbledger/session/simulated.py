"""A simulated experiment end to end: the world, the session over it, and its outputs.

``run_experiment`` builds the world (lock-step robots, mocap ground truth,
radio measurements per UWB chain: :class:`SimulatedSource`), runs
:func:`~uwbledger.session.loop.run_session` for ``duration_s * loop_hz`` ticks,
and writes ``summary.json``, ``positions.csv``, ``roles.csv``, ``report.html``
and (with a ledger) ``ledger/`` into the output folder.

Tick ``s`` (0-based) closes the measurement window
``[s / loop_hz, (s + 1) / loop_hz)``; its time stamp is ``t = (s + 1) / loop_hz``
seconds and the ground truth of the tick is the latest mocap sample at ``t``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.localization.frames import Frame, FrameError, resolve_frame
from uwbledger.pipeline.calibration import (calibrate_node_offsets, check_calibration_s, default_calibration_s,
                                           measure_session)
from uwbledger.pipeline.loop import EstimatorConfig, improved_estimator, paper_estimator
from uwbledger.proc import ChildCall
from uwbledger.radio import RadioParams, draw_node_biases, localization_rates
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.report.summary import ChainData, RunData
from uwbledger.scenario import SEED_MAX, Scenario
from uwbledger.session.loop import Session, SessionStats, Sink, StopRequest, StoppedError, Tick, run_session
from uwbledger.session.outputs import (check_out_dir, check_trust_ledger, claim_out_dir, open_ledger_link,
                                      read_trust_ledger, verify_ledger_roles, write_outputs)
from uwbledger.session.sinks import RealtimePacer, ResultCollector
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.mocap import DEFAULT_MOCAP_NOISE_M, MocapStream, sample_mocap
from uwbledger.sim.adversary import Adversary
from uwbledger.sim.robots import RobotLimits, Trajectory, simulate_trajectories
from uwbledger.trust import check_config
from uwbledger.trust.owners import Owners
from uwbledger.report.trust import trust_outputs

LEDGERS = ("embedded", "fabric", "none")
VARIANTS = ("improved", "paper", "improved-crlb", "team")
SIM_DT_S = 0.02
#: a motion prior's standard deviation per tick (m): narrower than 0.1 mm is a constraint, not a prior
#: (and its weight (sigma / prior)^2 overflows for absurdly small values)
MOTION_PRIOR_RANGE_M = (1e-4, 1e3)


class ChainWorkerError(UwbledgerError, RuntimeError):
    """A secondary chain's child process failed (its standard error is in the message)."""


@dataclass
class RunOutcome:
    out_dir: Path
    summary: dict
    run: RunData


def _child_rng(seed: int, *labels: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *labels]))  # seeds: 0..2^32-1, checked


class SimulatedSource:
    """Measurements from the radio model on simulated trajectories, one stream per chain; truth from mocap.

    Chain ``name`` measures with its own generator ``_child_rng(seed, 3, labels[name])``,
    so a chain's measurements do not depend on which other chains run beside it.
    """

    def __init__(self, traj: Trajectory, radio: RadioParams, seed: int, f_uwb_max_hz: float,
                 biases: Mapping[int, float], labels: Mapping[str, int], ticks: int, dt_tick: float,
                 mocap: MocapStream | None = None, lie: Adversary | None = None) -> None:
        """``lie``: a byzantine robot's radio-level lie applied to every chain's measurements
        (:meth:`Adversary.measurements`, kind ``ranges``; the other kinds leave the radio honest)."""
        self.lie = lie
        self.sims = {name: MeasurementSimulator(traj, radio, _child_rng(seed, 3, i), f_uwb_max_hz, dict(biases))
                     for name, i in labels.items()}
        self.n_ticks, self.dt_tick, self.mocap = int(ticks), float(dt_tick), mocap

    def ticks(self) -> Iterator[Tick]:
        for s in range(self.n_ticks):
            yield Tick(s, s * self.dt_tick, (s + 1) * self.dt_tick)

    def measure(self, tick: Tick, chain: str, active_ids: tuple[int, ...]) -> TickMeasurements:
        meas = self.sims[chain].measure(tick.index, tick.t0, tick.t1, active_ids)
        return meas if self.lie is None else self.lie.measurements(meas)

    def truth(self, tick: Tick) -> np.ndarray | None:
        return None if self.mocap is None else self.mocap.nearest(tick.t1)


def _run_chain_alone(scenario: Scenario, traj: Trajectory, radio: RadioParams, cfg: EstimatorConfig, seed: int,
                     label: int, biases: dict[int, float], ticks: int, dt_tick: float) -> dict:
    """One secondary UWB chain for all ticks, on its own (no ledger, no reference): a session of its own.

    Secondary chains share nothing with the primary chain or the reference
    (own measurement stream, own state), so running them here, e.g. in a
    worker process, gives the same bytes as in line. Returns the per-tick
    arrays (ticks, n, ...) and the solver statistics.
    """
    source = SimulatedSource(traj, radio, seed, scenario.f_uwb_max_hz, biases, {cfg.name: label}, ticks, dt_tick,
                             lie=_adversary(scenario))
    collector = ResultCollector(scenario.node_ids)
    session = run_session(source, [collector], None, scenario=scenario, estimators=[cfg], reference=False,
                          start=traj.pos[0])
    return {**collector.chain(cfg.name).as_dict(), "stats": session.stats.solver_stats[cfg.name]}


def _adversary(scenario: Scenario) -> Adversary | None:
    return None if scenario.adversary is None else Adversary(scenario.adversary, scenario.node_ids, scenario.loop_hz)


class _ChainWorker:
    """A secondary chain in a child process (:class:`uwbledger.proc.ChildCall`: it dies with
    this process and leaves no temporary files)."""

    def __init__(self, *args: object):
        self._call = ChildCall("uwbledger.session.simulated:_run_chain_alone", *args)

    def result(self) -> dict:
        try:
            return self._call.result()
        except RuntimeError as exc:
            raise ChainWorkerError(f"secondary chain worker failed: {exc}") from None

    def kill(self) -> None:
        self._call.kill()


@dataclass(frozen=True)
class _Settings:
    """``run_experiment``'s arguments, checked."""

    seed: int
    ticks: int
    calibration_s: float
    calibration_rule: str
    prior: float | None
    workers: int
    defence: bool  #: the consistency check on the ledger (trust:RecordTick, AllocateRoles with trust)


def _check_arguments(scenario: Scenario, out_dir: Path, ledger: str, seed: int | None, duration_s: float | None,
                     variants: Sequence[str], hysteresis: float, calibration_s: float | None,
                     motion_prior_m: float | None, workers: int | None, trust: bool | None = None) -> _Settings:
    """Every argument checked before anything is written (ValueError / FileExistsError naming it)."""
    if ledger not in LEDGERS:
        raise ValueError(f"ledger must be one of {LEDGERS}, got {ledger!r}")
    seed = scenario.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed must be an integer in [0, {SEED_MAX}], got {seed!r}")
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    ticks = int(round(duration * scenario.loop_hz))
    if ticks < 2:
        raise ValueError(f"duration {duration} s gives {ticks} tick(s) at {scenario.loop_hz} Hz; need at least 2")
    if not variants or len(set(variants)) != len(variants):
        raise ValueError(f"variants must be distinct and non-empty, got {list(variants)}")
    check_out_dir(out_dir)
    radio = RadioParams.from_mapping(scenario.radio)
    if abs(radio.f_uwb_max_hz - scenario.f_uwb_max_hz) > 1e-9 and "f_uwb_max_hz" in scenario.radio:
        raise ValueError("radio.f_uwb_max_hz and rates.f_uwb_max_hz disagree")
    RobotLimits.from_scenario(scenario)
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
    if prior is not None and not (np.isfinite(prior) and MOTION_PRIOR_RANGE_M[0] <= prior <= MOTION_PRIOR_RANGE_M[1]):
        raise ValueError(f"motion_prior_m must be {MOTION_PRIOR_RANGE_M[0]:g} to {MOTION_PRIOR_RANGE_M[1]:g} metres "
                         f"(0: none), got {motion_prior_m!r}")
    if workers is None:
        workers = 1 if len(variants) > 1 and (os.cpu_count() or 1) >= 2 else 0
    if isinstance(workers, bool) or not (isinstance(workers, int) and workers >= 0):
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
    check_trust_ledger(bool(trust), ledger, "--no-trust")
    defence = (scenario.adversary is not None and ledger != "none") if trust is None else bool(trust)
    return _Settings(seed, ticks, float(calibration_s), cal_rule, prior, workers, defence)


def _calibrate(scenario: Scenario, traj: Trajectory, radio: RadioParams, seed: int, biases: dict[int, float],
               calibration_s: float, rule: str) -> tuple[dict[int, float] | None, dict]:
    """The static all-pairs session before t = 0 at the start layout: per-node offsets and its summary."""
    cal_sim = MeasurementSimulator(traj, radio, _child_rng(seed, 4), scenario.f_uwb_max_hz, biases)
    cal = measure_session(cal_sim.measure, scenario.node_ids, calibration_s, scenario.f_uwb_max_hz)
    layout = {nid: tuple(traj.pos[0, a]) for a, nid in enumerate(scenario.node_ids)}
    offsets = calibrate_node_offsets(cal, layout)
    true_c = {nid: radio.tof_bias_m / 2 + biases[nid] for nid in scenario.node_ids}
    n_pairs = scenario.n * (scenario.n - 1) // 2
    return offsets, {"method": "static all-pairs session at the surveyed start layout, per-node offsets",
                     "session_s": round(calibration_s, 4), "session_rule": rule, "pairs": n_pairs,
                     "rounds": round(calibration_s * scenario.f_uwb_max_hz / n_pairs, 2),
                     "exchanges": int(len(cal.tof_t)),
                     "offsets_m": {str(k): round(v, 5) for k, v in offsets.items()},
                     "true_offsets_m": {str(k): round(v, 5) for k, v in true_c.items()},
                     "max_abs_error_m": round(max(abs(offsets[k] - true_c[k]) for k in offsets), 5)}


def scenario_frame(scenario: Scenario) -> Frame:
    """The relative frame of ``scenario``'s team: its named frame nodes, else the two smallest always-active ids."""
    return resolve_frame(scenario.node_ids, scenario.always_active, {nd.id: nd.fixed for nd in scenario.nodes},
                         scenario.frame_nodes)


def default_variants(scenario: Scenario) -> tuple[str, ...]:
    """The chains a run has when none are asked for, primary first.

    A team whose frame nodes are fixed (the laboratory: the frame is the room) runs the improved and
    the paper's chain; a team whose frame moves with its nodes (no static node defines it) runs the
    moving-team localizer as primary, the laboratory's improved chain beside it for comparison.
    """
    try:
        moving = scenario_frame(scenario).moving
    except FrameError:  # no frame nodes: the laboratory chain's frame (two smallest active ids per tick)
        moving = False
    return ("team", "improved") if moving else ("improved", "paper")


def _estimators(scenario: Scenario, radio: RadioParams, variants: Sequence[str], hysteresis: float,
                offsets: dict[int, float] | None, prior: float | None) -> list[EstimatorConfig]:
    cfgs: list[EstimatorConfig] = []
    # passive-fix validity in the laboratory chains only for a moving frame: on the paper scenario
    # (seed 7) it held back 75 fixes and made the improved chain worse (passive RMSE 0.034 -> 0.037 m,
    # least role agreement 98.9 -> 98.4 %), so the laboratory keeps its chains unchanged
    validity = default_variants(scenario)[0] == "team"
    for v in variants:
        if v == "improved":
            cfgs.append(improved_estimator(scenario, radio, hysteresis=hysteresis, node_offsets_m=offsets,
                                           motion_prior_m=prior, passive_validity=validity))
        elif v == "paper":
            cfgs.append(paper_estimator(scenario))
        elif v == "team":
            base = improved_estimator(scenario, radio, hysteresis=hysteresis, node_offsets_m=offsets, name="team")
            cfgs.append(replace(base, team=True, description=(
                "team: moving-team localizer (named frame, ranges held while young, adaptive constant-velocity "
                "trackers, passive-fix validity), " + base.description.split(": ", 1)[1])))
        else:
            cfgs.append(improved_estimator(scenario, radio, hysteresis=hysteresis, cost="tdoa-crlb",
                                           name="improved-crlb", node_offsets_m=offsets, motion_prior_m=prior,
                                           passive_validity=validity))
    return cfgs



@dataclass(frozen=True)
class _World:
    """What the simulation drew before the loop (for the summary)."""

    traj: Trajectory
    radio: RadioParams
    biases: dict[int, float]
    calibration: dict


def _main_cpu(st: SessionStats, cpu_ledger: float, ref_cpu: float, cpu_setup: float, ticks: int) -> dict:
    """The summary's ``main_process_cpu``: the main thread's CPU per tick by stage (ms), set-up (s)."""
    per_tick = {"simulate_measurements": st.measure_s, "uwb_chains_in_process": st.step_s - cpu_ledger - ref_cpu,
                "reference_allocation": ref_cpu, "ledger_calls": cpu_ledger,
                "loop_other": st.loop_s - st.measure_s - st.step_s}
    return {"what": "CPU time of the main thread (child processes excluded), ms per tick by stage; "
                    "setup (trajectories, calibration, ledger set-up) in seconds",
            "setup_s": round(cpu_setup, 3),
            "per_tick_ms": {k: round(1e3 * v / ticks, 4) for k, v in per_tick.items()},
            "non_ledger_per_tick_ms": round(1e3 * (st.loop_s - cpu_ledger) / ticks, 4)}


def _run_data(scenario: Scenario, opt: _Settings, ledger: str, cfgs: Sequence[EstimatorConfig], results: dict,
              latency: dict[str, list[float]], wall: float, world: _World, session_extra: dict,
              collector: ResultCollector) -> RunData:
    """The run's :class:`RunData` (chains in ``cfgs`` order, primary first)."""
    rates = localization_rates(scenario.n, scenario.k, scenario.f_uwb_max_hz)
    radio = world.radio
    return RunData(
        scenario=scenario.name, seed=opt.seed, ledger=ledger, k=scenario.k, rate_hz=scenario.loop_hz,
        node_ids=scenario.node_ids, robot_mask=np.array([not nd.fixed for nd in scenario.nodes]),
        t=(np.arange(opt.ticks) + 1) * (1.0 / scenario.loop_hz), truth=collector.truth(),
        reference_alloc=collector.reference_alloc(),
        chains=[ChainData(c.name, c.description, results[c.name]["est"], results[c.name]["ok"],
                          results[c.name]["used"], results[c.name]["alloc"], results[c.name]["alloc_lat"])
                for c in cfgs],
        latency_s=latency,
        localization_rate_hz={"active": rates.active_hz, "passive": rates.passive_hz,
                              "all_active": rates.all_active_hz},
        wall_s=wall,
        extra={"start_time_unix_s": scenario.start_time_unix_s,  # wall clock of tick time 0 (exports stamp from it)
               "role_cost": cfgs[0].cost,  # the primary chain's allocation cost function
               "radio": {k: getattr(radio, k) for k in radio.__dataclass_fields__},
               "node_biases_m": {str(k): round(v, 6) for k, v in world.biases.items()},
               "mocap_hz": scenario.mocap_hz, "mocap_noise_m": DEFAULT_MOCAP_NOISE_M,
               "waypoint_rounds": int(np.count_nonzero(np.diff(world.traj.target_index))),
               **session_extra},
    )



def _all_pairs_figures(scenario: Scenario, opt: _Settings, world: _World, primary: EstimatorConfig,
                       run: RunData) -> dict:
    """The same-run MDS baseline and the UWB-only calibration's findings, from a stream of its own in
    which every node ranges (:mod:`uwbledger.session.allpairs`; the chains' streams are untouched)."""
    from uwbledger.session.allpairs import simulated_figures

    sim = MeasurementSimulator(world.traj, world.radio, _child_rng(opt.seed, 5), scenario.f_uwb_max_hz, world.biases)
    z = np.array([nd.height_m for nd in scenario.nodes])
    true_c = {nid: world.radio.tof_bias_m / 2 + world.biases[nid] for nid in scenario.node_ids}
    return simulated_figures(sim, scenario.node_ids, z, run.t, 1.0 / scenario.loop_hz, run.truth, run.robot_mask,
                             primary, world.radio, scenario.f_uwb_max_hz, used=world.calibration["method"],
                             truth_offsets=true_c)


def _frame_info(scenario: Scenario) -> dict:
    """The summary's ``frame``: which nodes define the relative frame and whether it moves."""
    try:
        fr = scenario_frame(scenario)
    except FrameError as exc:
        return {"origin": None, "axis": None, "rule": None, "moving": None,
                "statement": f"no frame nodes ({exc}); the per-tick solver takes the two smallest active ids"}
    return {"origin": fr.origin, "axis": fr.axis, "rule": fr.rule, "moving": fr.moving,
            "statement": fr.statement()}


@dataclass
class _Loop:
    """What the session and the child processes produced."""

    session: Session
    collector: ResultCollector
    results: dict[str, dict]  #: per chain, :meth:`ChainArrays.as_dict`
    solver_stats: dict[str, dict]
    n_offloaded: int
    child_wait_s: float
    ledger_check: dict
    ledger_cpu_s: float
    cpu_setup_s: float
    trust_ledger: dict | None  #: the trust contract's history and flags (defence on), read before closing


def _run_chains(scenario: Scenario, opt: _Settings, ledger: str, out_dir: Path, traj: Trajectory,
                radio: RadioParams, biases: dict[int, float], mocap: MocapStream, cfgs: Sequence[EstimatorConfig],
                sinks: Sequence[Sink], latency: dict[str, list[float]], cpu_start: float,
                stop: StopRequest | None = None) -> _Loop:
    """The chains over every tick: the session in this process (primary chain on the ledger, the
    reference), the last ``opt.workers`` secondary chains in child processes.

    Stopped early (``stop``): the child processes are ended and their chains run here for the ticks
    the session did (same bytes: a secondary chain depends on nothing but its own stream)."""
    dt_tick = 1.0 / scenario.loop_hz
    # secondary chains (no ledger, independent of everything else) in child processes, the last
    # ``workers`` of them; the others run in line. Started first, so their start-up (imports) overlaps
    # the ledger's set-up here.
    n_off = min(opt.workers, len(cfgs) - 1)
    inline = cfgs[:len(cfgs) - n_off]
    offload: dict[str, _ChainWorker] = {}
    client = link = None
    try:
        for i in range(len(inline), len(cfgs)):
            offload[cfgs[i].name] = _ChainWorker(scenario, traj, radio, cfgs[i], opt.seed, i, biases, opt.ticks,
                                                 dt_tick)
        # the check subtracts the biases the primary chain does (the calibration's per-node offsets)
        client, link = open_ledger_link(ledger, out_dir, scenario, cfgs[0], latency,
                                        trust=check_config(radio, cfgs[0].node_offsets_m, scenario.always_active)
                                        if opt.defence else None)
    except BaseException:
        for w in offload.values():
            w.kill()
        raise
    source = SimulatedSource(traj, radio, opt.seed, scenario.f_uwb_max_hz, biases,
                             {c.name: i for i, c in enumerate(inline)}, opt.ticks, dt_tick, mocap,
                             lie=_adversary(scenario))
    # the organisations' records of the primary chain: a liar's lie, the defence's evidence and anchors
    owners = Owners(scenario.node_ids, _adversary(scenario), opt.defence) \
        if scenario.adversary is not None or opt.defence else None
    collector = ResultCollector(scenario.node_ids)
    # Fabric: the primary chain's ledger round trip (network waits) overlaps the other chains' work and
    # the reference. Not for the embedded ledger: its many short GIL releases (SQLite) made a worker
    # thread slower than running in line in our measurements.
    executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ledger") if ledger == "fabric" else None
    cpu_setup = time.thread_time() - cpu_start
    try:
        session = run_session(source, [collector, *sinks], link, scenario=scenario, estimators=inline,
                              executor=executor, start=traj.pos[0], stop=stop,
                              owners=owners)
        done = session.stats.ticks
        if done < 2:
            raise StoppedError(f"stopped ({stop.reason if stop else 'source ended'}) after {done} tick(s), "
                               "before there was a run to write")
        results = {c.name: collector.chain(c.name).as_dict() for c in inline}
        solver_stats: dict[str, dict] = dict(session.stats.solver_stats)
        wait0 = time.perf_counter()
        for name, fut in offload.items():
            if done < opt.ticks:  # stopped early: this chain for the ticks done, here
                fut.kill()
                i = next(j for j, c in enumerate(cfgs) if c.name == name)
                got = _run_chain_alone(scenario, traj, radio, cfgs[i], opt.seed, i, biases, done, dt_tick)
            else:
                got = fut.result()  # a worker's failure surfaces here
            solver_stats[name] = got.pop("stats")
            results[name] = got
        # the only time the main process waits for the child processes: after its last tick
        child_wait_s = time.perf_counter() - wait0
        ledger_check = {} if link is None else verify_ledger_roles(link, scenario.node_ids,
                                                                   results[cfgs[0].name]["alloc"])
        trust_ledger = read_trust_ledger(client, scenario.node_ids, done) if opt.defence else None
    finally:
        for w in offload.values():
            w.kill()  # no-op when its result was collected
        if executor is not None:
            executor.shutdown(wait=True)
        if client is not None:
            client.close()
    return _Loop(session, collector, results, solver_stats, n_off, child_wait_s, ledger_check,
                 link.cpu_s if link is not None else 0.0, cpu_setup, trust_ledger)


def run_experiment(scenario: Scenario, out_dir: Path, *, ledger: str = "embedded", seed: int | None = None,
                   duration_s: float | None = None, variants: Sequence[str] | None = None,
                   hysteresis: float = 0.0, sinks: Sequence[Sink] = (), command: str = "",
                   calibration_s: float | None = None, motion_prior_m: float | None = 0.1,
                   workers: int | None = None, stop: StopRequest | None = None,
                   trust: bool | None = None) -> RunOutcome:
    """Run the scenario and write every output file into ``out_dir`` (created; must not hold a previous run).

    ``stop``: when requested, the run ends at the next tick boundary and every output (CSVs, summary
    with ``stopped_early`` and ``stopped_reason``, report, ledger) covers the ticks done; before two
    ticks have run, :class:`StoppedError`.

    ``variants``: UWB chains, the first is primary (on the ledger, in the CSVs
    and the top-level summary fields); None = :func:`default_variants` of the scenario. ``seed`` overrides the scenario's.
    ``sinks``: extra :class:`~uwbledger.session.loop.Sink` s that take every tick
    (progress, live view, ROS 2 bridge, range capture). ``calibration_s``:
    length (s) of the static all-pairs ranging session at the start layout
    before the experiment, from which the improved chains calibrate per-node
    range offsets (0: no session; they subtract the radio's constant bias
    instead; None: the default for n nodes,
    :func:`~uwbledger.pipeline.calibration.default_calibration_s`). Every chain
    starts from the surveyed start layout as its prior (the layout the
    calibration session stands at); summary.json states both.
    ``motion_prior_m``: the improved chains' per-tick constant-position prior
    (m), None or 0 for none. ``workers``: how many of the secondary chains run
    in child processes (they are independent of the primary chain, the ledger
    and the reference, so they run concurrently with byte-identical results);
    None = 1 if the machine has >= 2 CPUs, 0 = all in line. ``trust``: the ledger's consistency
    check between owners (docs/trust.md); None = on for a scenario with an ``[adversary]``, off for
    the others (its ledger cost is not settled); it needs a ledger. A scenario's ``[adversary]`` is
    simulated either way (the liar's records, and its radio-level lie on every chain).
    """
    out_dir = Path(out_dir)
    if variants is None:
        variants = default_variants(scenario)
    opt = _check_arguments(scenario, out_dir, ledger, seed, duration_s, variants, hysteresis, calibration_s,
                           motion_prior_m, workers, trust)
    lock = claim_out_dir(out_dir)
    try:
        return _run(scenario, out_dir, opt, ledger, variants, hysteresis, sinks, command, stop)
    finally:
        lock.release()


def _run(scenario: Scenario, out_dir: Path, opt: _Settings, ledger: str, variants: Sequence[str],
         hysteresis: float, sinks: Sequence[Sink], command: str, stop: StopRequest | None) -> RunOutcome:
    radio = RadioParams.from_mapping(scenario.radio)
    wall0 = time.perf_counter()
    cpu_start = time.thread_time()
    dt_tick = 1.0 / scenario.loop_hz
    # kinematics integrated at 50 Hz (5 mm steps at full speed); mocap samples at mocap_hz are
    # interpolated from it (the motion is smooth at that scale)
    traj = simulate_trajectories(scenario, opt.ticks * dt_tick, SIM_DT_S, RobotLimits.from_scenario(scenario))
    mocap = sample_mocap(traj, scenario.mocap_hz, _child_rng(opt.seed, 1), DEFAULT_MOCAP_NOISE_M)
    biases = draw_node_biases(scenario.node_ids, _child_rng(opt.seed, 2), radio)
    offsets = None
    calibration: dict = {"method": "none: the improved chains subtract the radio's constant ToF bias"}
    if opt.calibration_s > 0 and any(v.startswith("improved") or v == "team" for v in variants):
        offsets, calibration = _calibrate(scenario, traj, radio, opt.seed, biases, opt.calibration_s,
                                          opt.calibration_rule)
    cfgs = _estimators(scenario, radio, variants, hysteresis, offsets, opt.prior)
    latency: dict[str, list[float]] = {}
    loop = _run_chains(scenario, opt, ledger, out_dir, traj, radio, biases, mocap, cfgs, sinks, latency, cpu_start,
                       stop)
    planned_ticks = opt.ticks
    if loop.session.stats.ticks < opt.ticks:  # stopped early: every output covers the ticks done
        opt = dataclasses.replace(opt, ticks=loop.session.stats.ticks)
    wall = time.perf_counter() - wall0
    cpu = _main_cpu(loop.session.stats, loop.ledger_cpu_s, loop.session.pipeline.reference_cpu_s,
                    loop.cpu_setup_s, opt.ticks)
    world = _World(traj, radio, biases, calibration)
    run = _run_data(scenario, opt, ledger, cfgs, loop.results, latency, wall, world, {
        "ledger_path": "ledger" if ledger == "embedded" else None,
        "ledger_check": loop.ledger_check,
        "calibration": calibration,
        "initial_prior": "surveyed start layout (scenario start/position), all chains",
        "frame": _frame_info(scenario),
        "solver_stats": {c.name: loop.solver_stats[c.name] for c in cfgs},
        "secondary_chains": (f"{loop.n_offloaded} in child process(es), concurrently with the primary chain"
                             if loop.n_offloaded else "in line"),
        "secondary_chains_wait_s": round(loop.child_wait_s, 3),
        "main_process_cpu": cpu,
        "tick_time": {**loop.session.clock.summary(),
                      **{"paced": p.summary() for p in sinks if isinstance(p, RealtimePacer)}},
        "stopped_early": opt.ticks < planned_ticks, "stopped_reason": stop.reason if stop else None,
        "ticks_planned": planned_ticks}, loop.collector)
    run.extra.update(_all_pairs_figures(scenario, opt, world, cfgs[0], run))
    sections = []
    if scenario.adversary is not None or opt.defence:  # honest runs without the defence keep their bytes
        primary = loop.results[cfgs[0].name]
        run.extra["trust"], section = trust_outputs(scenario, opt.defence, loop.trust_ledger, primary["est"],
                                                    run.truth, primary["used"], run.reference_alloc,
                                                    opt.ticks * dt_tick)
        sections.append(section)
    planned = {nd.id: list(nd.waypoints) for nd in scenario.nodes if not nd.fixed}
    summary = write_outputs(out_dir, run, planned=planned, command=command, sections=sections)
    return RunOutcome(out_dir, summary, run)
