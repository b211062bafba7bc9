"""Run metrics (``summary.json``) and the CSV files of a run.

Everything here is computed from arrays the pipeline collected
(:class:`RunData`); nothing is measured or hard-coded here. Positions are
metres in the relative UWB frame (node 1 at the origin, node 2 on +x); times in
seconds; latencies are collected in seconds and reported in milliseconds.

Role conventions (ticks ``0 .. T-1``, tick ``t`` at time ``t_s[t]``):

* ``alloc[t]`` -- the allocation *computed at* tick ``t`` from positions at
  ``t`` (the roles for tick ``t + 1``; Algorithm 1). ``roles.csv`` lists these,
  and they are what the ledger holds for tick ``t``.
* ``used[t]`` -- the role a node *had while measuring* at tick ``t``
  (``alloc[t - 1]``; at tick 0 every node ranges actively, Algorithm 1's
  initialisation). ``positions.csv``'s ``role`` column is this.

Agreement (``overlap``) compares the reference allocation (from ground truth)
with the UWB allocation computed at the same tick.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from uwbledger.files import write_atomic

ROLE_NAMES = ("passive", "active")  #: index by bool: False -> passive, True -> active
POSITIONS_HEADER = ("tick", "t", "node", "role", "x_true", "y_true", "z_true", "x_est", "y_est", "z_est")
ROLES_HEADER = ("tick", "t", "node", "role_reference", "role_uwb")

#: The paper's Table I (per-node total role overlap, %, MOCAP vs ToF) and Fig. 4
#: medians (ms), shown next to our figures in the report.
PAPER_OVERLAP_PCT = {3: 94.17, 4: 87.92, 5: 64.17, 6: 82.08, 7: 93.33, 8: 95.42}
PAPER_LATENCY_MEDIAN_MS = {"Python": 4.9, "Go": 0.12, "Fabric+Go": 32.0}


@dataclass
class ChainData:
    """One UWB chain: its estimator, estimates and role allocations over a run."""

    name: str  #: "improved" or "paper"
    description: str
    est: np.ndarray  #: (T, n, 3) estimated positions, metres (always finite)
    est_ok: np.ndarray  #: (T, n) bool: a fresh estimate (False: the previous one held)
    used: np.ndarray  #: (T, n) bool: active while measuring at tick t
    alloc: np.ndarray  #: (T, n) bool: active in the allocation computed at tick t
    alloc_latency_s: list[float] = field(default_factory=list)  #: in-process allocate() durations


@dataclass
class RunData:
    scenario: str
    seed: int
    ledger: str  #: "embedded", "fabric" or "none"
    k: int
    rate_hz: float
    node_ids: tuple[int, ...]
    robot_mask: np.ndarray  #: (n,) bool: mobile nodes
    t: np.ndarray  #: (T,) tick times, seconds
    truth: np.ndarray  #: (T, n, 3) ground truth (mocap) at tick times, metres
    reference_alloc: np.ndarray  #: (T, n) bool, allocation from ground truth at tick t
    chains: list[ChainData]  #: primary chain first
    latency_s: dict[str, list[float]] = field(default_factory=dict)  #: ledger call durations by label
    localization_rate_hz: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ticks(self) -> int:
        return int(len(self.t))

    @property
    def primary(self) -> ChainData:
        return self.chains[0]


def _r(x: float, nd: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def _triangles(k: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(k), 3)), dtype=np.int64).reshape(-1, 3)


def _outside_batched(pts: np.ndarray, hp: np.ndarray) -> np.ndarray:
    """Batched core of :func:`points_outside_hull`: pts (B, m, 2), hp (B, k, 2) -> (B, m) outside.

    Batch ``b`` tests the points ``pts[b]`` against the hull of ``hp[b]``; the
    arithmetic is elementwise, so every batch gives exactly what a call per batch gives.
    """
    B, m = pts.shape[:2]
    k = hp.shape[1]
    if m == 0:
        return np.zeros((B, 0), bool)
    if k < 3:
        return np.ones((B, m), bool)
    tri = _triangles(k)
    a, b, c = hp[:, tri[:, 0]], hp[:, tri[:, 1]], hp[:, tri[:, 2]]  # (B, m_t, 2)
    v0, v1 = b - a, c - a
    den = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]  # (B, m_t)
    good = np.abs(den) > 1e-12
    w = pts[:, :, None, :] - a[:, None]  # (B, m, m_t, 2)
    v0, v1, den, good = v0[:, None], v1[:, None], den[:, None], good[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (w[..., 0] * v1[..., 1] - w[..., 1] * v1[..., 0]) / den
        v = (v0[..., 0] * w[..., 1] - v0[..., 1] * w[..., 0]) / den
        eps = 1e-9
        inside = good & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    return ~inside.any(axis=-1)


def points_outside_hull(points: np.ndarray, hull_pts: np.ndarray) -> np.ndarray:
    """Which of ``points`` (m, 2) lie outside the convex hull of ``hull_pts`` (k, 2).

    A point is inside the hull iff it lies in some triangle of hull points
    (Carathéodory), so with small k every triangle is tested, vectorised;
    degenerate (collinear) hulls contain nothing but their segments, which we
    count as outside.
    """
    pts = np.asarray(points, float)
    hp = np.asarray(hull_pts, float)
    if len(pts) == 0:
        return np.zeros(0, bool)
    return _outside_batched(pts[None], hp[None])[0]


#: ticks per batch of :func:`outside_hull_fraction` (bounds the (B, m, triangles, 2) temporaries)
_HULL_BATCH = 512


def outside_hull_fraction(truth: np.ndarray, used: np.ndarray, robot_mask: np.ndarray) -> tuple[float, np.ndarray]:
    """Fraction of passive node-ticks whose true position is outside the hull of the active nodes' true positions.

    Returns the fraction and the per-tick (T,) count of passive nodes outside.
    Ticks with the same role pattern are tested together (a handful of patterns
    over a run), one vectorised call per pattern and batch of ticks.
    """
    T = len(truth)
    per_tick = np.zeros(T, int)
    if T == 0:
        return float("nan"), per_tick
    used = np.asarray(used, bool)
    pas_all = ~used & np.asarray(robot_mask, bool)[None, :]
    npas = pas_all.sum(axis=1)
    total = int(npas.sum())
    patterns, which = np.unique(used, axis=0, return_inverse=True)
    which = np.asarray(which).reshape(-1)
    xy = np.asarray(truth, float)[:, :, :2]
    for g, act in enumerate(patterns):
        pas = ~act & robot_mask
        if not pas.any():
            continue
        ticks = np.flatnonzero(which == g)
        ai, pi = np.flatnonzero(act), np.flatnonzero(pas)
        for lo in range(0, len(ticks), _HULL_BATCH):
            tk = ticks[lo:lo + _HULL_BATCH]
            out = _outside_batched(xy[tk][:, pi], xy[tk][:, ai])
            per_tick[tk] = out.sum(axis=1)
    return (float(per_tick.sum()) / total if total else float("nan")), per_tick


def _pct(samples: Sequence[float]) -> dict[str, float | int | None]:
    a = np.asarray(samples, float) * 1e3
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None}
    return {"n": int(a.size), "p50": _r(float(np.percentile(a, 50)), 4), "p99": _r(float(np.percentile(a, 99)), 4),
            "mean": _r(float(a.mean()), 4)}


def chain_metrics(run: RunData, chain: ChainData) -> dict[str, Any]:
    """Per-node agreement and accuracy of one UWB chain against the reference."""
    err = np.linalg.norm(chain.est[:, :, :2] - run.truth[:, :, :2], axis=-1)  # (T, n) planar error, m
    nodes: dict[str, Any] = {}
    for i, nid in enumerate(run.node_ids):
        nodes[str(nid)] = {
            "active_share_reference": _r(float(run.reference_alloc[:, i].mean())),
            "active_share_uwb": _r(float(chain.alloc[:, i].mean())),
            "overlap": _r(float((run.reference_alloc[:, i] == chain.alloc[:, i]).mean())),
            "rmse_m": _r(float(np.sqrt(np.mean(err[:, i] ** 2)))),
            "fresh_estimate_share": _r(float(chain.est_ok[:, i].mean())),
        }
    rob = run.robot_mask[None, :]
    act = chain.used & rob
    pas = ~chain.used & rob
    frac, _ = outside_hull_fraction(run.truth, chain.used, run.robot_mask)
    ov_robots = [(run.reference_alloc[:, i] == chain.alloc[:, i]).mean() for i in range(len(run.node_ids))
                 if run.robot_mask[i]]
    return {
        "description": chain.description,
        "nodes": nodes,
        "rmse_active_m": _r(float(np.sqrt(np.mean(err[act] ** 2)))) if act.any() else None,
        "rmse_passive_m": _r(float(np.sqrt(np.mean(err[pas] ** 2)))) if pas.any() else None,
        "passive_outside_hull": _r(frac),
        "overlap_min_robot": _r(float(min(ov_robots))) if ov_robots else None,
        "overlap_mean_robot": _r(float(np.mean(ov_robots))) if ov_robots else None,
        "latency_ms": {"allocation_in_process": _pct(chain.alloc_latency_s)},
    }


def reference_outside_hull(run: RunData) -> float:
    """``passive_outside_hull`` of the reference chain itself (roles from ground truth, applied next tick)."""
    used = np.vstack([np.ones((1, len(run.node_ids)), bool), run.reference_alloc[:-1]])
    return outside_hull_fraction(run.truth, used, run.robot_mask)[0]


def _published_rates(run: RunData) -> dict[str, float | None]:
    """Fresh position fixes per second the loop published, per node in each role (primary chain)."""
    ch = run.primary
    rob = run.robot_mask[None, :]
    out: dict[str, float | None] = {}
    for label, mask in (("published_active", ch.used & rob), ("published_passive", ~ch.used & rob)):
        out[label] = _r(float(ch.est_ok[mask].mean() * run.rate_hz), 4) if mask.any() else None
    return out


def build_summary(run: RunData) -> dict[str, Any]:
    """The ``summary.json`` document. Top-level node/RMSE/hull fields describe the primary chain."""
    prim = chain_metrics(run, run.primary)
    variants = {c.name: (prim if c is run.primary else chain_metrics(run, c)) for c in run.chains}
    latency = {"allocation_in_process": prim["latency_ms"]["allocation_in_process"]}
    for label, samples in run.latency_s.items():
        latency[label] = _pct(samples)
    return {
        "scenario": run.scenario,
        "seed": run.seed,
        "ticks": run.ticks,
        "rate_hz": run.rate_hz,
        "k": run.k,
        "ledger": run.ledger,
        "primary_variant": run.primary.name,
        "primary_description": run.primary.description,
        "nodes": prim["nodes"],
        "rmse_active_m": prim["rmse_active_m"],
        "rmse_passive_m": prim["rmse_passive_m"],
        "passive_outside_hull": prim["passive_outside_hull"],
        "passive_outside_hull_reference": _r(reference_outside_hull(run)),
        "localization_rate_hz": {**{k: _r(v, 4) for k, v in run.localization_rate_hz.items()},
                                 **_published_rates(run)},
        "latency_ms": latency,
        "variants": variants,
        "wall_s": _r(run.wall_s, 3),
        "simulated_s": _r(float(run.t[-1] - run.t[0] + 1.0 / run.rate_hz) if run.ticks else 0.0, 3),
        **run.extra,
    }


def _write_rows(path: Path, header: Sequence[str], template: str, columns: Sequence[list]) -> None:
    """Write a CSV file of plain fields (numbers, role words: nothing to quote) in one go.

    Every row is ``template % row``; Python's %-formatting of floats is the same
    correctly rounded conversion as ``format``/f-strings, so the bytes equal what
    ``csv.writer`` wrote row by row before (tested), at a fraction of the cost.
    """
    lines = [",".join(header)]
    lines.extend(map(template.__mod__, zip(*columns)))
    write_atomic(path, "\n".join(lines) + "\n")  # whole or not at all (e.g. on a full disk)


def _tick_columns(run: RunData) -> tuple[list[int], list[str], list[int]]:
    """tick, t (3 decimals) and node id of every (tick, node) row, tick-major."""
    n = len(run.node_ids)
    ticks = np.repeat(np.arange(run.ticks), n).tolist()
    ts = [f"{v:.3f}" for v in np.asarray(run.t, float).tolist()]
    return ticks, [ts[s] for s in ticks], list(run.node_ids) * run.ticks


def write_positions_csv(path: Path, run: RunData, chain: ChainData | None = None) -> None:
    """``positions.csv``: one row per (tick, node) of the primary chain (or ``chain``); role = role while measuring.

    True positions with 0.1 mm resolution; estimates exactly as published on the ledger (whole mm).
    """
    ch = run.primary if chain is None else chain
    n = len(run.node_ids)
    tick, ts, node = _tick_columns(run)
    role = [ROLE_NAMES[u] for u in np.asarray(ch.used, bool).reshape(-1).tolist()]
    tr = np.asarray(run.truth, float).reshape(-1, 3)
    es = np.asarray(ch.est, float).reshape(-1, 3)
    assert len(tr) == len(es) == run.ticks * n
    cols = [tick, ts, node, role] + [tr[:, c].tolist() for c in range(3)] + [es[:, c].tolist() for c in range(3)]
    _write_rows(path, POSITIONS_HEADER, "%d,%s,%d,%s,%.4f,%.4f,%.4f,%.3f,%.3f,%.3f", cols)


def secondary_positions_name(chain: str) -> str:
    """File name of a secondary chain's positions (same columns as ``positions.csv``)."""
    return f"positions.{chain}.csv"


def write_secondary_positions(out_dir: Path, run: RunData) -> None:
    """``positions.<chain>.csv`` for every chain but the primary (whose rows are ``positions.csv``)."""
    for ch in run.chains[1:]:
        write_positions_csv(out_dir / secondary_positions_name(ch.name), run, ch)


def write_roles_csv(path: Path, run: RunData) -> None:
    """``roles.csv``: allocation computed at each tick, reference vs primary UWB chain."""
    ch = run.primary
    tick, ts, node = _tick_columns(run)
    ref = [ROLE_NAMES[u] for u in np.asarray(run.reference_alloc, bool).reshape(-1).tolist()]
    uwb = [ROLE_NAMES[u] for u in np.asarray(ch.alloc, bool).reshape(-1).tolist()]
    _write_rows(path, ROLES_HEADER, "%d,%s,%d,%s,%s", [tick, ts, node, ref, uwb])


def start_epoch_s(summary: dict[str, Any]) -> float:
    """Unix time (s) of run time 0: a replay's recording clock origin, else the run's start time."""
    rp = summary.get("replay")
    if rp:
        return float(rp["t_origin_s"])
    from uwbledger.scenario import DEFAULT_START_TIME, parse_start_time

    v = summary.get("start_time_unix_s")
    return float(v) if isinstance(v, (int, float)) else parse_start_time(DEFAULT_START_TIME)
