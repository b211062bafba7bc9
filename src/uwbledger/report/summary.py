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

import csv
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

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
    if len(hp) < 3:
        return np.ones(len(pts), bool)
    tri = np.array(list(itertools.combinations(range(len(hp)), 3)))
    a, b, c = hp[tri[:, 0]], hp[tri[:, 1]], hp[tri[:, 2]]  # (m_t, 2)
    v0, v1 = b - a, c - a
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]  # (m_t,)
    good = np.abs(den) > 1e-12
    w = pts[:, None, :] - a[None]  # (m, m_t, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (w[..., 0] * v1[:, 1] - w[..., 1] * v1[:, 0]) / den
        v = (v0[:, 0] * w[..., 1] - v0[:, 1] * w[..., 0]) / den
        eps = 1e-9
        inside = good & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    return ~inside.any(axis=1)


def outside_hull_fraction(truth: np.ndarray, used: np.ndarray, robot_mask: np.ndarray) -> tuple[float, np.ndarray]:
    """Fraction of passive node-ticks whose true position is outside the hull of the active nodes' true positions.

    Returns the fraction and the per-tick (T,) count of passive nodes outside.
    """
    T = len(truth)
    per_tick = np.zeros(T, int)
    total = 0
    for s in range(T):
        act = used[s]
        pas = ~act & robot_mask
        if not pas.any():
            continue
        total += int(pas.sum())
        per_tick[s] = int(points_outside_hull(truth[s, pas, :2], truth[s, act, :2]).sum())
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


def _fmt(v: float) -> str:
    return f"{v:.4f}"


def write_positions_csv(path: Path, run: RunData) -> None:
    """``positions.csv``: one row per (tick, node) of the primary chain; role = role while measuring.

    True positions with 0.1 mm resolution; estimates exactly as published on the ledger (whole mm).
    """
    ch = run.primary
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(POSITIONS_HEADER)
        for s in range(run.ticks):
            ts = f"{run.t[s]:.3f}"
            for i, nid in enumerate(run.node_ids):
                tr, es = run.truth[s, i], ch.est[s, i]
                w.writerow((s, ts, nid, ROLE_NAMES[int(ch.used[s, i])], _fmt(tr[0]), _fmt(tr[1]), _fmt(tr[2]),
                            f"{es[0]:.3f}", f"{es[1]:.3f}", f"{es[2]:.3f}"))


def write_roles_csv(path: Path, run: RunData) -> None:
    """``roles.csv``: allocation computed at each tick, reference vs primary UWB chain."""
    ch = run.primary
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(ROLES_HEADER)
        for s in range(run.ticks):
            ts = f"{run.t[s]:.3f}"
            for i, nid in enumerate(run.node_ids):
                w.writerow((s, ts, nid, ROLE_NAMES[int(run.reference_alloc[s, i])], ROLE_NAMES[int(ch.alloc[s, i])]))
