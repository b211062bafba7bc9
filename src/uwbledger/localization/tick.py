"""Positions of every node from one tick's measurements: the per-tick localization strategy.

Active nodes are solved jointly by least squares over all ranges among them
in the relative UWB frame (node 1 at the origin, node 2 on +x, z up; the
robots are planar, z is the known antenna height); passive listeners by TDoA
least squares against the active nodes' estimates of the same tick. The
warm-started vectorised Gauss-Newton solves (:mod:`uwbledger.localization.warmstart`)
run first; where they do not converge plausibly, :func:`solve_active_frame` and
:func:`tdoa_locate` take over, node by node. Pure: no I/O. Metres and seconds;
node ids are 1-based, arrays indexed in the order of ``node_ids``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Mapping, NamedTuple, Protocol, Sequence

import numpy as np

from uwbledger.errors import UwbledgerError
from uwbledger.localization.multilateration import solve_active_frame
from uwbledger.localization.tdoa import tdoa_locate
from uwbledger.localization.coverage import rigid_core
from uwbledger.localization.tdoa_many import tdoa_locate_many
from uwbledger.localization.warmstart import active_frame_gn, tdoa_batch
from uwbledger.radio.measurements import TickMeasurements


class LocalizationError(UwbledgerError, RuntimeError):
    """A tick's solve produced something that must not be published (e.g. a non-finite position)."""


class TickSettings(Protocol):
    """How a tick's measurements become positions (e.g. :class:`uwbledger.pipeline.loop.EstimatorConfig`)."""

    aggregate: str  #: "last" (latest exchange of each pair) or "median" (over the tick)
    range_bias_m: float  #: constant ToF bias subtracted from every range, m
    node_offsets_m: Mapping[int, float] | None  #: per-node range offsets c_i, m (replace range_bias_m)
    loss: str  #: least-squares loss of the active solve
    tdoa_loss: str  #: least-squares loss of the passive TDoA solve
    f_scale_m: float  #: robust-loss scale, m
    sigma_tof_m: float  #: range noise used for covariances, m
    sigma_tdoa_m: float  #: TDoA noise used for covariances, m
    motion_prior_m: float | None  #: constant-position prior per tick, m (None: none)
    max_jump_m: float | None  #: plausibility gate against the previous fresh fix, m (None: off)


#: when at least this many listeners of a tick were rejected by the warm-started solve, they are
#: solved together (:func:`~uwbledger.localization.tdoa_many.tdoa_locate_many`) before the scalar
#: solver takes the rest; below, the scalar solver alone (a few per tick cost little)
MANY_FALLBACK_MIN = 8


@dataclass
class SolveStats:
    """How often the warm-started fast path was used vs the full solvers."""

    active_fast: int = 0
    active_fallback: int = 0
    passive_fast: int = 0
    passive_fallback: int = 0
    passive_many: int = 0  #: listener fixes by the batch fallback (tdoa_locate_many)
    failed: int = 0  #: node-ticks that kept their previous position
    gated: int = 0  #: fixes rejected by the plausibility gate (``max_jump_m``)
    passive_flagged: int = 0  #: passive fixes the chain's validity check held back (``passive_validity``)
    passages_decided: int = 0  #: team chain: near-line passages decided again with hindsight
    passages_mirrored: int = 0  #: team chain: of those, how many mirrored the team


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
# the tick's solve
# ---------------------------------------------------------------------------


class RoleTables(NamedTuple):
    """Index tables of one (nodes, active set), read-only and shared between ticks."""

    index: dict[int, int]  #: node id -> row
    active_ids: list[int]  #: active ids in node order
    active_rows: np.ndarray  #: their rows
    passive_ids: list[int]  #: passive ids in node order
    passive_rows: np.ndarray  #: their rows
    active_pos_of_id: np.ndarray  #: id -> position among the active nodes (-1: not active)
    passive_pos_of_id: np.ndarray  #: id -> position among the passive nodes (-1: not passive)
    active_guarded: np.ndarray  #: the active nodes' :func:`_guarded_lookup` table


@lru_cache(maxsize=256)
def _role_tables(ids: tuple[int, ...], active_ids: tuple[int, ...]) -> RoleTables:
    """The :class:`RoleTables` of (nodes, active set), built once."""
    index = {nid: a for a, nid in enumerate(ids)}
    active_set = set(active_ids)
    act = [nid for nid in ids if nid in active_set]
    passive = [nid for nid in ids if nid not in active_set]
    active_rows = np.array([index[a] for a in act], dtype=np.int64)
    passive_rows = np.array([index[p] for p in passive], dtype=np.int64)
    top = max(ids) + 1
    tables = RoleTables(index, act, active_rows, passive, passive_rows, _lookup(act, top), _lookup(passive, top),
                        _guarded_lookup(act, top))
    for arr in tables[2:]:
        if isinstance(arr, np.ndarray):
            arr.flags.writeable = False
    return tables


def _sigma_xy(cov: np.ndarray) -> float:
    v = float(cov[0, 0] + cov[1, 1])
    return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("inf")


class _TickState:
    """The arrays one :func:`localize_tick` call fills: estimates, fresh flags, planar sigmas."""

    def __init__(self, heights: np.ndarray, prev: np.ndarray | None, prev_ok: np.ndarray | None,
                 settings: TickSettings, stats: SolveStats) -> None:
        n = len(heights)
        self.est = np.zeros((n, 3)) if prev is None else prev.copy()
        self.est[:, 2] = heights
        self.ok = np.zeros(n, bool)
        self.sigma = np.full(n, np.inf)
        self.heights, self.prev, self.prev_ok = heights, prev, prev_ok
        self.settings, self.stats = settings, stats

    def jumped(self, rows: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Per row: the fix ``pos`` lies more than ``max_jump_m`` from the node's previous fresh fix."""
        prev, gate = self.prev, self.settings.max_jump_m
        if prev is None or gate is None:
            return np.zeros(len(rows), bool)
        d = np.hypot(pos[:, 0] - prev[rows, 0], pos[:, 1] - prev[rows, 1])
        fresh = np.ones(len(rows), bool) if self.prev_ok is None else self.prev_ok[rows]
        return (d > gate) & fresh

    def take_one(self, row: int, fix, keep_if_unset: bool = False) -> None:
        """A full solver's :class:`~uwbledger.localization.Estimate` for one node, through the gate."""
        good = fix.ok and not self.jumped(np.array([row]), fix.position[None, :2])[0]
        if fix.ok and not good:
            self.stats.gated += 1
        if good or keep_if_unset:
            self.est[row] = fix.position
        if good:
            self.sigma[row] = _sigma_xy(fix.covariance)
        self.ok[row] = good


def _solve_active(state: _TickState, tables: RoleTables, ranges: np.ndarray) -> None:
    """The active nodes jointly: warm-started Gauss-Newton, else :func:`solve_active_frame`."""
    cfg, prev, heights, rows = state.settings, state.prev, state.heights, tables.active_rows
    if prev is not None and len(tables.active_ids) >= 3:
        fit = active_frame_gn(ranges, prev[rows], heights[rows], loss=cfg.loss, f_scale=cfg.f_scale_m,
                              sigma_m=cfg.sigma_tof_m, prior_sigma_m=cfg.motion_prior_m)
        if all(fit.ok.tolist()) and not any(state.jumped(rows, fit.pos).tolist()):
            state.est[rows] = fit.pos
            state.ok[rows] = True
            state.sigma[rows] = np.sqrt(np.maximum(fit.cov_xy[:, 0, 0] + fit.cov_xy[:, 1, 1], 0.0))
            state.stats.active_fast += 1
            return
    state.stats.active_fallback += 1
    index, act = tables.index, tables.active_ids
    prior = None if prev is None else {nid: prev[index[nid]] for nid in act}
    z = {nid: float(heights[index[nid]]) for nid in act}
    sol = solve_active_frame(act, ranges, prior, dim=2, z=z, loss=cfg.loss, f_scale=cfg.f_scale_m,
                             sigma_m=cfg.sigma_tof_m)
    for nid, fix in sol.items():
        row = index[nid]
        state.take_one(row, fix, keep_if_unset=prev is None)
        if not state.ok[row]:
            state.sigma[row] = np.inf


def _tdoa_table(meas: TickMeasurements, tables: RoleTables, how: str) -> tuple[np.ndarray, np.ndarray]:
    """The tick's range differences reduced per (listener, anchor pair): (anchor pairs (P, 2) as
    positions among the active nodes, D (listeners, P) metres, NaN where not heard)."""
    k = len(tables.active_ids)
    listener = tables.passive_pos_of_id[meas.tdoa_l]
    first, second = tables.active_pos_of_id[meas.tdoa_i], tables.active_pos_of_id[meas.tdoa_j]
    keep = (listener >= 0) & (first >= 0) & (second >= 0) & np.isfinite(meas.tdoa_diff)
    key_all = (listener * k + first) * k + second
    if keep.all():
        key, val = group_reduce(key_all, meas.tdoa_diff, meas.tdoa_t, how)
    else:
        key, val = group_reduce(key_all[keep], meas.tdoa_diff[keep], meas.tdoa_t[keep], how)
    pair_key = key % (k * k)
    # the anchor pairs heard, sorted, and every reduced entry's column (= np.unique(pair_key,
    # return_inverse=True), by a presence table: pair_key < k * k)
    present = np.zeros(k * k, bool)
    present[pair_key] = True
    heard = np.flatnonzero(present)
    column = (np.cumsum(present) - 1)[pair_key]
    D = np.full((len(tables.passive_ids), len(heard)), np.nan)
    D[key // (k * k), column] = val
    return np.stack([heard // k, heard % k], axis=1), D


def _solve_passive(state: _TickState, tables: RoleTables, meas: TickMeasurements,
                   anchors_of: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
    """The listeners: batched warm-started TDoA Gauss-Newton, else :func:`tdoa_locate` one by one."""
    cfg, prev, heights, rows, st = state.settings, state.prev, state.heights, tables.passive_rows, state.stats
    anchors = state.est[tables.active_rows] if anchors_of is None else \
        np.asarray(anchors_of(state.est.copy()), dtype=np.float64)[tables.active_rows]
    pairs, D = _tdoa_table(meas, tables, cfg.aggregate)
    if prev is not None:
        fit = tdoa_batch(anchors, pairs, D, prev[rows, :2], heights[rows], loss=cfg.tdoa_loss,
                         f_scale=cfg.f_scale_m, sigma_m=cfg.sigma_tdoa_m, prior_sigma_m=cfg.motion_prior_m)
        good = fit.ok & ~state.jumped(rows, fit.pos)
        if all(good.tolist()):  # the usual case: every listener's fix taken, no masked copies
            state.est[rows] = fit.pos
            state.ok[rows] = True
            state.sigma[rows] = np.sqrt(np.maximum(fit.cov_xy[:, 0, 0] + fit.cov_xy[:, 1, 1], 0.0))
            st.passive_fast += len(rows)
            return
        state.est[rows[good]] = fit.pos[good]
        state.ok[rows[good]] = True
        state.sigma[rows[good]] = np.sqrt(np.maximum(fit.cov_xy[good, 0, 0] + fit.cov_xy[good, 1, 1], 0.0))
        st.passive_fast += int(good.sum())
    else:
        good = np.zeros(len(rows), bool)
    bad = np.flatnonzero(~good)
    if prev is not None and len(bad) >= MANY_FALLBACK_MIN:  # many rejected: one batch, two starts each
        many = tdoa_locate_many(anchors, pairs, D[bad], state.est[rows[bad], :2], heights[rows[bad]],
                                loss=cfg.tdoa_loss, f_scale=cfg.f_scale_m, sigma_m=cfg.sigma_tdoa_m)
        fixed = many.ok & ~state.jumped(rows[bad], many.pos)
        st.gated += int((many.ok & ~fixed).sum())
        st.passive_many += int(fixed.sum())
        took = rows[bad[fixed]]
        state.est[took] = many.pos[fixed]
        state.ok[took] = True
        state.sigma[took] = np.sqrt(np.maximum(many.cov_xy[fixed, 0, 0] + many.cov_xy[fixed, 1, 1], 0.0))
        bad = bad[~fixed]
    for q in bad:
        row = rows[q]
        heard = np.isfinite(D[q])
        st.passive_fallback += 1
        x0 = state.est[row] if prev is not None else np.append(anchors[:, :2].mean(axis=0), heights[row])
        fix = tdoa_locate(anchors, pairs[heard], D[q, heard], np.array([x0[0], x0[1], heights[row]]), dim=2,
                          z=float(heights[row]), loss=cfg.tdoa_loss, f_scale=cfg.f_scale_m,
                          sigma_m=cfg.sigma_tdoa_m)
        state.take_one(row, fix)


def localize_tick(meas: TickMeasurements, node_ids: Sequence[int], heights: np.ndarray, prev: np.ndarray | None,
                  settings: TickSettings, stats: SolveStats | None = None,
                  prev_ok: np.ndarray | None = None,
                  anchors_of: Callable[[np.ndarray], np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions of every node from one tick's measurements (pure; no I/O).

    Active nodes: joint least squares over all ranges among them in the
    relative frame (prior = previous estimates ``prev`` (n, 3) m, resolving the
    mirror and initialising the solve). Passive nodes: TDoA least squares
    against the active nodes' estimates of this tick, started from their
    previous estimate. A node whose solve fails, or whose fix jumps more than
    ``settings.max_jump_m`` from its previous fresh fix (``prev_ok``), keeps its
    previous position (``ok`` False) -- a wrong local minimum (e.g. a node
    mirrored by an outlier range) must not become the next tick's prior.
    ``heights`` (n,) m: the known antenna heights (z of every estimate).
    ``anchors_of``: maps the estimates after the active solve (n, 3) to the
    positions the listeners take as anchors (e.g. what the owners record on the
    ledger); default: the estimates themselves.

    Returns ``(est (n, 3), ok (n,), sigma_xy (n,))`` in metres.
    """
    state = _TickState(heights, prev, prev_ok, settings, stats if stats is not None else SolveStats())
    tables = _role_tables(tuple(node_ids), tuple(meas.active_ids))
    ranges = _range_matrix(meas, tables.active_ids, tables.active_guarded, settings.aggregate,
                           settings.range_bias_m, settings.node_offsets_m)
    # only the active nodes the tick's ranges can determine are solved; the others hold their prior
    # (the first tick of a large team: all n nodes active, few of the n (n - 1) / 2 pairs ranged)
    core = rigid_core(ranges)
    if core is None:
        _solve_active(state, tables, ranges)
    else:
        kept = tables._replace(active_ids=[a for a, c in zip(tables.active_ids, core.tolist()) if c],
                               active_rows=tables.active_rows[core])
        _solve_active(state, kept, ranges[np.ix_(core, core)])
    if tables.passive_ids and len(tables.active_ids) >= 3 and len(meas.tdoa_l):
        _solve_passive(state, tables, meas, anchors_of)
    state.est[:, 2] = heights
    state.stats.failed += int((~state.ok).sum())
    if not np.all(np.isfinite(state.est)):  # the solvers guarantee finite positions; check anyway
        raise LocalizationError(f"non-finite position estimate at tick {meas.tick}")
    return state.est, state.ok, state.sigma
