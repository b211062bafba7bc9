"""Algorithm 1 of the paper, one tick at a time: measure -> localize -> record -> allocate -> switch.

:class:`UwbChain` keeps the state of one UWB chain (estimates and roles)
across ticks; it localizes with :func:`uwbledger.localization.localize_tick`
and allocates with :func:`uwbledger.roles.allocate`. :class:`Pipeline` steps
several chains and the ground-truth reference allocation. The optional ledger
(a :class:`LedgerPort`, e.g. :class:`~uwbledger.pipeline.ledger_link.LedgerLink`)
is the only side effect: when attached, the chain's positions are recorded on
the ledger and the roles for the next tick are *read back from the ledger*
(computed there by the role-allocation contract); the in-process allocation is
then only timed and cross-checked.

Positions are metres in the relative UWB frame (node 1 at the origin, node 2
on +x, z up; the robots are planar, z is the known antenna height). Node ids
are 1-based; arrays are indexed in scenario order (``index = position in
node_ids``). The session loop (:func:`uwbledger.session.run_session`) drives
``Pipeline(...).step(tick, t, {chain: measurements}, truth)`` for simulated,
recorded and live measurements alike.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from concurrent.futures import Executor
from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.ledger.client import Assignment, quantize_m
from uwbledger.localization import SolveStats, localize_tick
from uwbledger.radio import RadioParams
from uwbledger.radio.measurements import TickMeasurements
from uwbledger.roles import allocate
from uwbledger.scenario import Scenario

if TYPE_CHECKING:
    from uwbledger.trust.owners import Owners


class PipelineError(UwbledgerError, RuntimeError):
    """The loop cannot continue (e.g. the ledger's roles disagree with the contract's inputs)."""


@dataclass(frozen=True)
class EstimatorConfig:
    """How one UWB chain turns a tick's measurements into positions and roles.

    ``paper`` is the plain chain (last round of raw ranges, plain least squares,
    the authors' allocation); ``improved`` calibrates the range bias, fuses all
    rounds of the tick with medians, uses a robust loss, and allocates with a
    hysteresis against estimation noise.
    """

    name: str
    description: str
    aggregate: str = "last"  #: "last" (latest exchange of each pair) or "median" (over the tick)
    range_bias_m: float = 0.0  #: constant ToF bias subtracted from every range, m
    loss: str = "linear"  #: least-squares loss of the active solve
    tdoa_loss: str = "linear"  #: least-squares loss of the passive TDoA solve
    f_scale_m: float = 0.2  #: robust-loss scale, m
    sigma_tof_m: float = 0.15  #: range noise used for covariances, m
    sigma_tdoa_m: float = 0.05  #: TDoA noise used for covariances, m
    cost: str = "tiers-triangles"
    solver: str = "exhaustive"
    hysteresis: float = 0.0
    #: per-node range offsets c_i (m) from a calibration session; when set, r_ij - c_i - c_j
    #: replaces r_ij - range_bias_m (see :mod:`uwbledger.pipeline.calibration`)
    node_offsets_m: Mapping[int, float] | None = None
    #: standard deviation of a constant-position motion prior per tick (m) for the warm-started
    #: solves (MAP: regularises TDoA fixes outside the active nodes' hull); None = no prior
    motion_prior_m: float | None = None
    #: physical plausibility gate (m): a fresh fix more than this far from the node's previous
    #: fresh fix is rejected (the node holds its position); robots move ~5 cm per tick. None = off
    max_jump_m: float | None = 1.0
    #: localize with :class:`uwbledger.localization.team.TeamLocalizer` (any team, moving frame nodes,
    #: held ranges, adaptive trackers, passive-fix validity) instead of the per-tick solves
    team: bool = False
    #: check every fresh passive (TDoA) fix for geometric support (:mod:`uwbledger.localization.validity`:
    #: > 1 m outside the active hull, TDoA DOP > 8 or singular); a flagged fix is not published as fresh
    #: (``ok`` False, sigma inf) and the node keeps its previous published position, which is what the
    #: role allocation then sees. The team chain does this itself (with its track test too)
    passive_validity: bool = False

    def __post_init__(self) -> None:
        if self.aggregate not in ("last", "median"):
            raise ValueError(f"estimator {self.name!r}: aggregate must be 'last' or 'median', got {self.aggregate!r}")
        if not np.isfinite(self.range_bias_m):
            raise ValueError(f"estimator {self.name!r}: range_bias_m must be finite")
        if not (np.isfinite(self.hysteresis) and self.hysteresis >= 0):
            raise ValueError(f"estimator {self.name!r}: hysteresis must be >= 0, got {self.hysteresis!r}")


def paper_estimator(scenario: Scenario) -> EstimatorConfig:
    """The paper's plain chain: raw ranges, latest round, plain LS, the scenario's allocation settings."""
    return EstimatorConfig(
        name="paper", description="plain (as in the paper): latest range of each pair, no bias calibration, "
        "linear least squares, allocation with the scenario's cost/solver/hysteresis",
        cost=scenario.cost, solver=scenario.solver, hysteresis=scenario.hysteresis)


def improved_estimator(scenario: Scenario, radio: RadioParams, hysteresis: float = 0.0, *,
                       cost: str | None = None, name: str = "improved",
                       node_offsets_m: Mapping[int, float] | None = None,
                       motion_prior_m: float | None = None, passive_validity: bool = False) -> EstimatorConfig:
    """Bias-calibrated, tick-median, robust (soft-L1) estimation; the scenario's allocation unless ``cost`` is given.

    ``node_offsets_m``: per-node offsets from a calibration session (else the
    radio's constant ``tof_bias_m`` is subtracted). ``motion_prior_m``: MAP
    solves with a constant-position prior of that standard deviation per tick. ``passive_validity``:
    hold back passive fixes the geometry does not support (:attr:`EstimatorConfig.passive_validity`).
    ``cost="tdoa-crlb"`` makes the allocation uncertainty-aware (the TDoA
    Cramer-Rao bound of the listeners), at the price of agreeing less with the
    reference, which always uses the authors' ``tiers-triangles``.
    """
    c = scenario.cost if cost is None else cost
    bias = (f"per-node range offsets from a static calibration session subtracted "
            f"(mean {np.mean(list(node_offsets_m.values())):.3f} m per node)" if node_offsets_m
            else f"ToF bias {radio.tof_bias_m:.3f} m subtracted (radio calibration)")
    prior = f", motion prior {motion_prior_m:g} m per tick (MAP)" if motion_prior_m else ""
    return EstimatorConfig(
        name=name,
        description=(f"{name}: {bias}, median of all exchanges of the tick per pair, soft-L1 robust least "
                     f"squares{prior}, allocation {c!r} with hysteresis {hysteresis:g}"),
        aggregate="median", range_bias_m=radio.tof_bias_m, loss="soft_l1", tdoa_loss="soft_l1",
        sigma_tof_m=radio.tof_sigma_m, sigma_tdoa_m=radio.tdoa_sigma_m,
        cost=c, solver=scenario.solver, hysteresis=hysteresis,
        node_offsets_m=dict(node_offsets_m) if node_offsets_m else None, motion_prior_m=motion_prior_m,
        passive_validity=passive_validity)


# ---------------------------------------------------------------------------
# one chain
# ---------------------------------------------------------------------------


@dataclass
class ChainTick:
    """What one chain produced at one tick."""

    est: np.ndarray  #: (n, 3) positions, m, always finite
    ok: np.ndarray  #: (n,) bool, fresh estimate this tick
    sigma: np.ndarray  #: (n,) planar position standard deviation from the covariance, m (inf if unknown)
    used_active: tuple[int, ...]  #: ids active while measuring
    next_active: tuple[int, ...]  #: ids allocated for the next tick
    alloc_latency_s: float
    ledger_latency_s: dict[str, float] = field(default_factory=dict)
    cost: float = 0.0  #: cost of ``next_active`` under the chain's cost function (the ledger's, with one)
    ledger_tx: str = ""  #: id of the ledger transaction that published ``next_active`` ("" without a ledger)


class UwbChain:
    """State of one UWB chain: estimates and roles, tick after tick.

    ``next_active`` holds the ids that range actively in the coming tick
    (all nodes before the first tick: Algorithm 1's initialisation).
    """

    def __init__(self, scenario: Scenario, cfg: EstimatorConfig, ledger: "LedgerPort | None" = None,
                 owners: "Owners | None" = None):
        """``owners``: what the organisations record (lies, evidence, suspects' anchors); None: the
        estimates themselves, no evidence (:class:`uwbledger.trust.owners.Owners`)."""
        self.scenario = scenario
        self.owners = owners
        self.cfg = cfg
        self.ledger = ledger
        self.node_ids = scenario.node_ids
        self.index = {nid: a for a, nid in enumerate(self.node_ids)}
        self.heights = np.array([nd.height_m for nd in scenario.nodes])
        self.always = tuple(self.index[a] for a in scenario.always_active)
        self.prev: np.ndarray | None = None
        self.prev_ok: np.ndarray | None = None
        self.next_active: tuple[int, ...] = tuple(self.node_ids)
        self._prev_alloc: tuple[int, ...] | None = None
        self.stats = SolveStats()
        self.team = None
        if cfg.team:
            from uwbledger.localization.frames import resolve_frame
            from uwbledger.localization.team import TeamLocalizer

            frame = resolve_frame(self.node_ids, scenario.always_active, {nd.id: nd.fixed for nd in scenario.nodes},
                                  scenario.frame_nodes)
            offs = cfg.node_offsets_m
            bias = ((lambda i, j: offs.get(i, 0.0) + offs.get(j, 0.0)) if offs else (lambda i, j: cfg.range_bias_m))
            self.team = TeamLocalizer(self.node_ids, self.heights, frame, bias, loss=cfg.loss, f_scale_m=cfg.f_scale_m,
                                      sigma_tof_m=cfg.sigma_tof_m, sigma_tdoa_m=cfg.sigma_tdoa_m)

    def step(self, tick: int, t: float, meas: TickMeasurements) -> ChainTick:
        """One tick of Algorithm 1 for this chain (localize, allocate, ledger round trip)."""
        return self.start(tick, t, meas)()

    def start(self, tick: int, t: float, meas: TickMeasurements,
              executor: "Executor | None" = None) -> "Callable[[], ChainTick]":
        """Localize and allocate in-process now; the ledger round trip runs on ``executor`` if given.

        Returns a function that waits for the ledger (if any), updates the
        chain's state and returns the :class:`ChainTick`. Call it before the
        chain's next tick: the roles for tick t + 1 are those read back here.
        """
        if tuple(sorted(meas.active_ids)) != tuple(sorted(self.next_active)):
            raise PipelineError(f"tick {tick}: measurements were taken with active set {meas.active_ids}, "
                                f"but chain {self.cfg.name!r} allocated {self.next_active}")
        owners = self.owners
        if self.team is not None:
            tk = self.team.step(meas, float(t))
            est, ok, sig = tk.est, tk.ok, tk.sigma
            self.stats.passages_decided, self.stats.passages_mirrored = len(self.team.passages), self.team.mirrored
        else:
            est, ok, sig = localize_tick(meas, self.node_ids, self.heights, self.prev, self.cfg, self.stats,
                                         self.prev_ok, anchors_of=None if owners is None else owners.anchors_of(t))
            if self.cfg.passive_validity:
                est, ok, sig = self._validate_passive(meas, est, ok, sig)
        used = tuple(meas.active_ids)
        # published positions are what the ledger holds: integer millimetres
        est = quantize_m(est)
        # what the owners record (a liar's lie applied): the ledger allocates on these
        rec = est if owners is None else quantize_m(owners.recorded(t, est))
        ranges = None if owners is None else owners.evidence(t, meas)
        heard = None if owners is None else owners.tdoa(t, meas)
        t0 = time.perf_counter()
        alloc = allocate(rec[:, :2], self.scenario.k, cost=self.cfg.cost, always_active=self.always,
                         solver=self.cfg.solver, previous=self._prev_alloc, hysteresis=self.cfg.hysteresis)
        dt_alloc = time.perf_counter() - t0
        local = tuple(sorted(self.node_ids[a] for a in alloc.active))
        fut = None
        if self.ledger is not None:
            ledger = self.ledger
            extra = {} if ranges is None else {"ranges": ranges, **({"tdoa": heard} if heard else {})}
            if executor is not None:
                fut = executor.submit(ledger.publish, tick, t, rec, ok, sig, **extra)
            else:
                res = ledger.publish(tick, t, rec, ok, sig, **extra)

        def finish() -> ChainTick:
            lat: dict[str, float] = {}
            tx, cost = "", float(alloc.cost)
            suspects: tuple[int, ...] = ()
            if self.ledger is not None:
                chosen, lat = fut.result() if fut is not None else res
                published = self.ledger.last_assignment
                tx, cost = published.tx_id, float(published.cost)
                suspects = tuple(self.ledger.suspects)
                barred = set(suspects) - set(self.scenario.always_active)
                if barred:  # the contract allocated among the others: so does the cross-check
                    local_now = self._allocate_without(rec, barred)
                else:
                    local_now = local
                if tuple(sorted(chosen)) != local_now:
                    raise PipelineError(f"tick {tick}: roles read back from the ledger {sorted(chosen)} differ from "
                                        f"the in-process allocation {list(local_now)} of the same positions")
                nxt = tuple(sorted(chosen))
            else:
                nxt = local
            if owners is not None:
                owners.end_tick(est, suspects)
            self.prev = est
            self.prev_ok = ok
            self._prev_alloc = tuple(sorted(self.index[i] for i in nxt))
            self.next_active = nxt
            return ChainTick(est=est, ok=ok, sigma=sig, used_active=used, next_active=nxt,
                             alloc_latency_s=dt_alloc, ledger_latency_s=lat, cost=cost, ledger_tx=tx)

        return finish

    def _validate_passive(self, meas: TickMeasurements, est: np.ndarray, ok: np.ndarray,
                          sig: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh passive fixes (m) that the active nodes' geometry does not support: held at the previous
        published position, not fresh, sigma inf (:func:`uwbledger.localization.validity.check_passive_fixes`,
        every active pair as heard)."""
        from uwbledger.localization.validity import check_passive_fixes

        act = [self.index[a] for a in meas.active_ids]
        aset = set(act)
        pas = np.array([a for a in range(len(self.node_ids)) if ok[a] and a not in aset], dtype=np.int64)
        if len(pas) == 0 or len(act) < 3 or not ok[act].all():
            return est, ok, sig
        k = len(act)
        pairs = np.array([(p, q) for p in range(k) for q in range(p + 1, k)])
        bad = pas[~check_passive_fixes(est[pas], est[act], pairs).ok]
        if len(bad) == 0:
            return est, ok, sig
        est, ok, sig = est.copy(), ok.copy(), sig.copy()
        held = self.prev if self.prev is not None else est
        est[bad], ok[bad], sig[bad] = held[bad], False, np.inf
        self.stats.passive_flagged += len(bad)
        return est, ok, sig

    def _allocate_without(self, rec: np.ndarray, barred: set[int]) -> tuple[int, ...]:
        """The allocation on the records ``rec`` (n, 3) m among the nodes not in ``barred`` (ids), as the
        role-allocation contract makes it when trust bars suspects; returns the active ids, sorted."""
        keep = [a for a, nid in enumerate(self.node_ids) if nid not in barred]
        sub = {a: s for s, a in enumerate(keep)}
        prev = self._prev_alloc
        prev = tuple(sub[a] for a in prev) if prev and set(prev) <= sub.keys() else None
        alloc = allocate(rec[keep, :2], self.scenario.k, cost=self.cfg.cost,
                         always_active=tuple(sub[a] for a in self.always), solver=self.cfg.solver, previous=prev,
                         hysteresis=self.cfg.hysteresis)
        return tuple(sorted(self.node_ids[keep[int(a)]] for a in alloc.active))


class LedgerPort(Protocol):
    """What a chain asks of the ledger each tick (:class:`uwbledger.pipeline.ledger_link.LedgerLink`)."""

    #: the trust contract's suspects after the last :meth:`publish` (ids; empty without the defence)
    suspects: tuple[int, ...]
    #: the assignment (roles, cost, transaction id) the last :meth:`publish` read back
    last_assignment: Assignment

    def publish(self, tick: int, t: float, est: np.ndarray, ok: np.ndarray, sigma: np.ndarray, *,
                ranges: Sequence[tuple[int, int, float]] | None = None,
                tdoa: Sequence[tuple[int, int, int, float]] = ()) -> tuple[tuple[int, ...], dict[str, float]]:
        """Record positions, allocate on the ledger, read the roles back; returns (active ids, latencies s)."""
        ...


@lru_cache(maxsize=32)
def _reference_setup(node_ids: tuple[int, ...], always_active: tuple[int, ...], k: int) -> tuple[tuple[int, ...], str]:
    """The reference's fixed inputs, once per scenario: always-active indices and the solver."""
    index = {nid: a for a, nid in enumerate(node_ids)}
    always = tuple(index[a] for a in always_active)
    # swarm scenarios: C(n, k) is beyond the exhaustive solver there; "auto"
    # then gives the proven optimum where branch and bound finishes, else the swap-optimal set.
    from uwbledger.roles.exhaustive import EXHAUSTIVE_MAX_SETS, n_candidate_sets
    solver = "exhaustive" if n_candidate_sets(len(node_ids), k, len(always)) <= EXHAUSTIVE_MAX_SETS // 100 \
        else "auto"
    return always, solver


def reference_allocation(scenario: Scenario, truth: np.ndarray,
                         previous: tuple[int, ...] | None = None) -> tuple[int, ...]:
    """The reference: the authors' algorithm exactly on ground-truth positions (ids of the active nodes).

    Always ``cost="tiers-triangles"``, exhaustive, the scenario's k and
    always-active nodes, no hysteresis -- whatever the UWB chains use.
    Beyond the exhaustive solver's reach (swarm scenarios: ``auto``, a
    swap-optimal search) ``previous`` (the reference's active ids of the last
    tick) warm-starts the search: ground truth moves ~5 cm per tick, so it
    converges in a scan or two instead of searching from scratch; the set found
    is swap-optimal either way (proven optimal where branch and bound finishes).
    The exhaustive reference ignores ``previous``.
    """
    ids = tuple(scenario.node_ids)
    always, solver = _reference_setup(ids, tuple(scenario.always_active), int(scenario.k))
    prev = None
    if previous is not None and solver != "exhaustive":
        index = {nid: a for a, nid in enumerate(ids)}
        prev = tuple(sorted(index[i] for i in previous))
    alloc = allocate(np.asarray(truth)[:, :2], scenario.k, cost="tiers-triangles",
                     always_active=always, solver=solver, previous=prev, hysteresis=0.0)
    return tuple(sorted(ids[a] for a in alloc.active))


@dataclass
class TickResult:
    tick: int
    t: float
    chains: dict[str, ChainTick]
    reference_active: tuple[int, ...] | None


class Pipeline:
    """Several UWB chains (the first is primary) plus the ground-truth reference allocation."""

    def __init__(self, scenario: Scenario, chains: Sequence[UwbChain], executor: "Executor | None" = None):
        """``executor``: if given, ledger round trips run on it while the other chains and the
        reference compute (e.g. a one-thread pool; the ledger waits on disk or network)."""
        self.executor = executor
        if not chains:
            raise ValueError("a pipeline needs at least one UWB chain")
        names = [c.cfg.name for c in chains]
        if len(set(names)) != len(names):
            raise ValueError(f"chain names must be distinct, got {names}")
        self.scenario = scenario
        self.chains = list(chains)
        self.reference_cpu_s = 0.0  #: CPU time (this thread) spent in the reference allocation, seconds
        self._ref_prev: tuple[int, ...] | None = None  #: the reference's last active ids (warm start)

    def step(self, tick: int, t: float, measurements: Mapping[str, TickMeasurements],
             truth: np.ndarray | None = None) -> TickResult:
        """One tick of Algorithm 1 for every chain; ``truth`` (n, 3) m enables the reference allocation."""
        pending = [(c.cfg.name, c.start(tick, t, measurements[c.cfg.name], self.executor)) for c in self.chains]
        c0 = time.thread_time()
        ref = reference_allocation(self.scenario, truth, self._ref_prev) if truth is not None else None
        self._ref_prev = ref
        self.reference_cpu_s += time.thread_time() - c0
        out = {name: finish() for name, finish in pending}
        return TickResult(tick, t, out, ref)
