"""Algorithm 1 of the paper, one tick at a time: measure -> localize -> record -> allocate -> switch.

The per-tick core is pure with respect to I/O: :func:`localize_tick` maps
(measurements, previous estimates, estimator configuration) to estimates, and
:class:`UwbChain` keeps the state of one UWB chain (estimates and roles) across
ticks. The optional ledger (a :class:`~uwbledger.pipeline.ledger_link.LedgerLink`)
is the only side effect: when attached, the chain's positions are recorded on
the ledger and the roles for the next tick are *read back from the ledger*
(computed there by the role-allocation contract); the in-process allocation is
then only timed and cross-checked.

Positions are metres in the relative UWB frame (node 1 at the origin, node 2
on +x, z up; the robots are planar, z is the known antenna height). Node ids
are 1-based; arrays are indexed in scenario order (``index = position in
node_ids``).

Used by ``uwbledger run`` (simulated measurements) and meant for
``uwbledger replay`` (measurements from a real recording):
``Pipeline(...).step(tick, t, {chain: measurements}, truth)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import lru_cache
from concurrent.futures import Executor
from typing import Callable, Mapping, Sequence

import numpy as np

from uwbledger.localization import solve_active_frame, tdoa_locate
from uwbledger.localization.warmstart import active_frame_gn, tdoa_batch
from uwbledger.pipeline.ledger_link import quantize_m
from uwbledger.radio import RadioParams
from uwbledger.roles import allocate
from uwbledger.scenario import Scenario
from uwbledger.sim.measurements import TickMeasurements


class PipelineError(RuntimeError):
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
                       motion_prior_m: float | None = None) -> EstimatorConfig:
    """Bias-calibrated, tick-median, robust (soft-L1) estimation; the scenario's allocation unless ``cost`` is given.

    ``node_offsets_m``: per-node offsets from a calibration session (else the
    radio's constant ``tof_bias_m`` is subtracted). ``motion_prior_m``: MAP
    solves with a constant-position prior of that standard deviation per tick.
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
        node_offsets_m=dict(node_offsets_m) if node_offsets_m else None, motion_prior_m=motion_prior_m)


# ---------------------------------------------------------------------------
# aggregation of a tick's measurements
# ---------------------------------------------------------------------------


def group_reduce(keys: np.ndarray, values: np.ndarray, times: np.ndarray, how: str) -> tuple[np.ndarray, np.ndarray]:
    """Reduce ``values`` grouped by integer ``keys``: the latest (by ``times``) or the median.

    Returns (unique keys, reduced values). Vectorised (one lexsort).
    """
    n = len(keys)
    if n == 0:
        return keys[:0], values[:0]
    if how == "last":
        order = np.lexsort((times, keys))
        k = keys[order]
        last = np.empty(n, bool)
        np.not_equal(k[1:], k[:-1], out=last[:-1])
        last[-1] = True
        return k[last], values[order][last]
    order = np.lexsort((values, keys))
    k, v = keys[order], values[order]
    bounds = np.empty(n + 1, dtype=np.int64)  # group starts, then n
    brk = np.flatnonzero(k[1:] != k[:-1])
    g = len(brk) + 1
    bounds[0] = 0
    bounds[1:g] = brk + 1
    bounds[g] = n
    starts = bounds[:g]
    counts = bounds[1:g + 1] - starts
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    return k[starts], 0.5 * (v[lo] + v[hi])


def _lookup(ids: Sequence[int], top: int) -> np.ndarray:
    """Table of size ``top``: position of every id in ``ids``, -1 elsewhere."""
    lut = np.full(top, -1, dtype=np.int64)
    lut[np.asarray(ids, dtype=np.int64)] = np.arange(len(ids))
    return lut


def _positions_of(node_ids: np.ndarray, ids: Sequence[int]) -> np.ndarray:
    """Position of every id of ``node_ids`` in ``ids`` (-1 where absent), by one table look-up."""
    q = np.asarray(node_ids, dtype=np.int64)
    if len(q) == 0:
        return np.zeros(0, dtype=np.int64)
    lut = _lookup(ids, max(int(q.max()), max(ids, default=0)) + 1)
    return np.where(q >= 0, lut[np.clip(q, 0, None)], -1)


def _guarded_lookup(ids: Sequence[int], top: int) -> np.ndarray:
    """:func:`_lookup` shifted by one with a -1 sentinel at both ends (size ``top + 2``):
    ``table[clip(q + 1, 0, top + 1)]`` is the position of id ``q`` in ``ids``, -1 for any id
    that is not there (negative or >= ``top`` included), without a bounds check per call."""
    t = np.full(top + 2, -1, dtype=np.int64)
    t[np.asarray(ids, dtype=np.int64) + 1] = np.arange(len(ids))
    return t


def _range_matrix(meas: TickMeasurements, ids: Sequence[int], table: np.ndarray, how: str, bias_m: float,
                  node_offsets_m: Mapping[int, float] | None) -> np.ndarray:
    """:func:`range_matrix` with a :func:`_guarded_lookup` table of ``ids`` built by the caller."""
    k = len(ids)
    R = np.full((k, k), np.nan)
    E = len(meas.tof_i)
    if E == 0 or k == 0:
        return R
    ends = np.concatenate((np.asarray(meas.tof_i, dtype=np.int64), np.asarray(meas.tof_j, dtype=np.int64)))
    ab = table[np.clip(ends + 1, 0, len(table) - 1)]
    a, b = ab[:E], ab[E:]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    rng = np.asarray(meas.tof_range, float)
    keep = (lo >= 0) & np.isfinite(rng)  # both ends among ids (lo is the smaller), a finite range
    if all(keep.tolist()):
        key, val = group_reduce(lo * k + hi, rng, meas.tof_t, how)
    else:
        key, val = group_reduce((lo * k + hi)[keep], rng[keep], np.asarray(meas.tof_t)[keep], how)
    row, col = np.divmod(key, k)
    if node_offsets_m is not None:
        c = np.array([node_offsets_m.get(int(nid), 0.0) for nid in ids])
        r = np.maximum(val - c[row] - c[col], 0.0)
    else:
        r = np.maximum(val - bias_m, 0.0)
    flat = R.reshape(-1)  # a view: key = row * k + col
    flat[key] = r
    flat[col * k + row] = r
    return R


def range_matrix(meas: TickMeasurements, ids: Sequence[int], how: str, bias_m: float = 0.0,
                 node_offsets_m: Mapping[int, float] | None = None) -> np.ndarray:
    """(k, k) symmetric matrix of the tick's ranges among ``ids`` (m), NaN where missing.

    Subtracts ``c_i + c_j`` with per-node offsets if given, else the constant ``bias_m``.
    """
    top = max(ids, default=0) + 1
    return _range_matrix(meas, ids, _guarded_lookup(ids, max(top, 1)), how, bias_m, node_offsets_m)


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


def _sigma_xy(cov: np.ndarray) -> float:
    v = float(cov[0, 0] + cov[1, 1])
    return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("inf")


@dataclass
class SolveStats:
    """How often the warm-started fast path was used vs the localization room's solvers."""

    active_fast: int = 0
    active_fallback: int = 0
    passive_fast: int = 0
    passive_fallback: int = 0
    failed: int = 0  #: node-ticks that kept their previous position
    gated: int = 0  #: fixes rejected by the plausibility gate (``max_jump_m``)


@lru_cache(maxsize=256)
def _role_tables(ids: tuple[int, ...], active_ids: tuple[int, ...]) -> tuple[dict[int, int], list[int], np.ndarray,
                                                                           list[int], np.ndarray, np.ndarray,
                                                                           np.ndarray, np.ndarray]:
    """Per (nodes, active set), built once: id -> index, active ids and indices (scenario order),
    passive ids and indices, id -> position tables among the active and the passive nodes, and the
    active nodes' :func:`_guarded_lookup` table. The arrays are read-only (shared between ticks)."""
    index = {nid: a for a, nid in enumerate(ids)}
    active_set = set(active_ids)
    act = [nid for nid in ids if nid in active_set]
    passive = [nid for nid in ids if nid not in active_set]
    ai = np.array([index[a] for a in act], dtype=np.int64)
    pi = np.array([index[p] for p in passive], dtype=np.int64)
    top = max(ids) + 1
    apos, lpos = _lookup(act, top), _lookup(passive, top)
    gtab = _guarded_lookup(act, top)
    for arr in (ai, pi, apos, lpos, gtab):
        arr.flags.writeable = False
    return index, act, ai, passive, pi, apos, lpos, gtab


def localize_tick(meas: TickMeasurements, node_ids: Sequence[int], heights: np.ndarray, prev: np.ndarray | None,
                  cfg: EstimatorConfig, stats: SolveStats | None = None,
                  prev_ok: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions of every node from one tick's measurements (pure; no I/O).

    Active nodes: joint least squares over all ranges among them in the
    relative frame (prior = previous estimates, resolving the mirror and
    initialising the solve). Passive nodes: TDoA least squares against the
    active nodes' estimates of this tick, started from their previous estimate.
    Warm-started vectorised Gauss-Newton (:mod:`uwbledger.localization.warmstart`)
    first; where it does not converge plausibly, the localization room's
    ``solve_active_frame`` / ``tdoa_locate``. A node whose solve fails, or
    whose fix jumps more than ``cfg.max_jump_m`` from its previous fresh fix
    (``prev_ok``), keeps its previous position (``ok`` False) -- a wrong local
    minimum (e.g. a node mirrored by an outlier range) must not become the
    next tick's prior.

    Returns ``(est (n, 3), ok (n,), sigma_xy (n,))`` in metres.
    """
    st = stats if stats is not None else SolveStats()
    ids = list(node_ids)
    n = len(ids)
    est = np.zeros((n, 3)) if prev is None else prev.copy()
    est[:, 2] = heights
    ok = np.zeros(n, bool)
    sig = np.full(n, np.inf)
    index, act, ai, passive, pi, apos, lpos, gtab = _role_tables(tuple(ids), tuple(meas.active_ids))
    R = _range_matrix(meas, act, gtab, cfg.aggregate, cfg.range_bias_m, cfg.node_offsets_m)
    def jumped(rows: np.ndarray, pos: np.ndarray) -> np.ndarray:
        if prev is None or cfg.max_jump_m is None:
            return np.zeros(len(rows), bool)
        d = np.hypot(pos[:, 0] - prev[rows, 0], pos[:, 1] - prev[rows, 1])
        fresh = np.ones(len(rows), bool) if prev_ok is None else prev_ok[rows]
        return (d > cfg.max_jump_m) & fresh

    done = False
    if prev is not None and len(act) >= 3:
        fr = active_frame_gn(R, prev[ai], heights[ai], loss=cfg.loss, f_scale=cfg.f_scale_m, sigma_m=cfg.sigma_tof_m,
                             prior_sigma_m=cfg.motion_prior_m)
        if all(fr.ok.tolist()) and not any(jumped(ai, fr.pos).tolist()):
            est[ai] = fr.pos
            ok[ai] = True
            sig[ai] = np.sqrt(np.maximum(fr.cov_xy[:, 0, 0] + fr.cov_xy[:, 1, 1], 0.0))
            st.active_fast += 1
            done = True
    if not done:
        st.active_fallback += 1
        prior = None if prev is None else {nid: prev[index[nid]] for nid in act}
        z = {nid: float(heights[index[nid]]) for nid in act}
        sol = solve_active_frame(act, R, prior, dim=2, z=z, loss=cfg.loss, f_scale=cfg.f_scale_m,
                                 sigma_m=cfg.sigma_tof_m)
        for nid, e in sol.items():
            a = index[nid]
            good = e.ok and not jumped(np.array([a]), e.position[None, :2])[0]
            if e.ok and not good:
                st.gated += 1
            if good or prev is None:
                est[a] = e.position
            ok[a] = good
            sig[a] = _sigma_xy(e.covariance) if good else np.inf
    if passive and len(act) >= 3 and len(meas.tdoa_l):
        k = len(act)
        anchors = est[ai]
        li, i_, j_ = lpos[meas.tdoa_l], apos[meas.tdoa_i], apos[meas.tdoa_j]
        keep = (li >= 0) & (i_ >= 0) & (j_ >= 0) & np.isfinite(meas.tdoa_diff)
        if keep.all():
            key, val = group_reduce((li * k + i_) * k + j_, meas.tdoa_diff, meas.tdoa_t, cfg.aggregate)
        else:
            key, val = group_reduce(((li * k + i_) * k + j_)[keep], meas.tdoa_diff[keep], meas.tdoa_t[keep],
                                    cfg.aggregate)
        pk = key % (k * k)
        # the anchor pairs heard, sorted, and every reduced entry's column (= np.unique(pk,
        # return_inverse=True), by a presence table: pk < k * k)
        present = np.zeros(k * k, bool)
        present[pk] = True
        upairs = np.flatnonzero(present)
        pcol = (np.cumsum(present) - 1)[pk]
        D = np.full((len(passive), len(upairs)), np.nan)
        D[key // (k * k), pcol] = val
        pairs = np.stack([upairs // k, upairs % k], axis=1)
        if prev is not None:
            res = tdoa_batch(anchors, pairs, D, prev[pi, :2], heights[pi], loss=cfg.tdoa_loss,
                             f_scale=cfg.f_scale_m, sigma_m=cfg.sigma_tdoa_m, prior_sigma_m=cfg.motion_prior_m)
            jump = jumped(pi, res.pos)
            good = res.ok & ~jump
            if all(good.tolist()):  # the usual case: every listener's fix taken, no masked copies
                est[pi] = res.pos
                ok[pi] = True
                sig[pi] = np.sqrt(np.maximum(res.cov_xy[:, 0, 0] + res.cov_xy[:, 1, 1], 0.0))
                st.passive_fast += len(pi)
            else:
                est[pi[good]] = res.pos[good]
                ok[pi[good]] = True
                sig[pi[good]] = np.sqrt(np.maximum(res.cov_xy[good, 0, 0] + res.cov_xy[good, 1, 1], 0.0))
                st.passive_fast += int(good.sum())
        else:
            good = np.zeros(len(passive), bool)
        for q in ([] if all(good.tolist()) else np.flatnonzero(~good)):
            a = pi[q]
            row = np.isfinite(D[q])
            st.passive_fallback += 1
            x0 = est[a] if prev is not None else np.append(anchors[:, :2].mean(axis=0), heights[a])
            e = tdoa_locate(anchors, pairs[row], D[q, row], np.array([x0[0], x0[1], heights[a]]), dim=2,
                            z=float(heights[a]), loss=cfg.tdoa_loss, f_scale=cfg.f_scale_m, sigma_m=cfg.sigma_tdoa_m)
            good = e.ok and not jumped(np.array([a]), e.position[None, :2])[0]
            if e.ok and not good:
                st.gated += 1
            if good:
                est[a] = e.position
                sig[a] = _sigma_xy(e.covariance)
            ok[a] = good
    est[:, 2] = heights
    st.failed += int((~ok).sum())
    if not np.all(np.isfinite(est)):  # the solvers guarantee finite positions; check anyway
        raise PipelineError(f"non-finite position estimate at tick {meas.tick}")
    return est, ok, sig


class UwbChain:
    """State of one UWB chain: estimates and roles, tick after tick.

    ``next_active`` holds the ids that range actively in the coming tick
    (all nodes before the first tick: Algorithm 1's initialisation).
    """

    def __init__(self, scenario: Scenario, cfg: EstimatorConfig, ledger: "LedgerLinkProtocol | None" = None):
        self.scenario = scenario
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
        est, ok, sig = localize_tick(meas, self.node_ids, self.heights, self.prev, self.cfg, self.stats, self.prev_ok)
        used = tuple(meas.active_ids)
        # published positions are what the ledger holds: integer millimetres
        est = quantize_m(est)
        t0 = time.perf_counter()
        alloc = allocate(est[:, :2], self.scenario.k, cost=self.cfg.cost, always_active=self.always,
                         solver=self.cfg.solver, previous=self._prev_alloc, hysteresis=self.cfg.hysteresis)
        dt_alloc = time.perf_counter() - t0
        local = tuple(sorted(self.node_ids[a] for a in alloc.active))
        fut = None
        if self.ledger is not None:
            ledger = self.ledger
            if executor is not None:
                fut = executor.submit(ledger.publish, tick, t, est, ok, sig)
            else:
                res = ledger.publish(tick, t, est, ok, sig)

        def finish() -> ChainTick:
            lat: dict[str, float] = {}
            if self.ledger is not None:
                chosen, lat = fut.result() if fut is not None else res
                if tuple(sorted(chosen)) != local:
                    raise PipelineError(f"tick {tick}: roles read back from the ledger {sorted(chosen)} differ from "
                                        f"the in-process allocation {list(local)} of the same positions")
                nxt = tuple(sorted(chosen))
            else:
                nxt = local
            self.prev = est
            self.prev_ok = ok
            self._prev_alloc = tuple(sorted(self.index[i] for i in nxt))
            self.next_active = nxt
            return ChainTick(est=est, ok=ok, sigma=sig, used_active=used, next_active=nxt,
                             alloc_latency_s=dt_alloc, ledger_latency_s=lat)

        return finish


class LedgerLinkProtocol:  # pragma: no cover - documentation of the seam
    def publish(self, tick: int, t: float, est: np.ndarray, ok: np.ndarray,
                sigma: np.ndarray) -> tuple[tuple[int, ...], dict[str, float]]:
        """Record positions, allocate on the ledger, read the roles back; returns (active ids, latencies s)."""
        raise NotImplementedError


@lru_cache(maxsize=32)
def _reference_setup(node_ids: tuple[int, ...], always_active: tuple[int, ...], k: int) -> tuple[tuple[int, ...], str]:
    """The reference's fixed inputs, once per scenario: always-active indices and the solver."""
    index = {nid: a for a, nid in enumerate(node_ids)}
    always = tuple(index[a] for a in always_active)
    # (roles engineer) swarm scenarios: C(n, k) is beyond the exhaustive solver there; "auto"
    # then gives the proven optimum where branch and bound finishes, else the swap-optimal set.
    from uwbledger.roles.exhaustive import EXHAUSTIVE_MAX_SETS, n_candidate_sets
    solver = "exhaustive" if n_candidate_sets(len(node_ids), k, len(always)) <= EXHAUSTIVE_MAX_SETS // 100 \
        else "auto"
    return always, solver


def reference_allocation(scenario: Scenario, truth: np.ndarray) -> tuple[int, ...]:
    """The reference: the authors' algorithm exactly on ground-truth positions (ids of the active nodes).

    Always ``cost="tiers-triangles"``, exhaustive, the scenario's k and
    always-active nodes, no hysteresis -- whatever the UWB chains use.
    """
    ids = tuple(scenario.node_ids)
    always, solver = _reference_setup(ids, tuple(scenario.always_active), int(scenario.k))
    alloc = allocate(np.asarray(truth)[:, :2], scenario.k, cost="tiers-triangles",
                     always_active=always, solver=solver, previous=None, hysteresis=0.0)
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

    def step(self, tick: int, t: float, measurements: Mapping[str, TickMeasurements],
             truth: np.ndarray | None = None) -> TickResult:
        """One tick of Algorithm 1 for every chain; ``truth`` (n, 3) m enables the reference allocation."""
        pending = [(c.cfg.name, c.start(tick, t, measurements[c.cfg.name], self.executor)) for c in self.chains]
        c0 = time.thread_time()
        ref = reference_allocation(self.scenario, truth) if truth is not None else None
        self.reference_cpu_s += time.thread_time() - c0
        out = {name: finish() for name, finish in pending}
        return TickResult(tick, t, out, ref)
