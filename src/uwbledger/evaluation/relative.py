"""Frame-free ("relative") errors: every tick, the team's shape against the reference's.

A relative localization only determines the team up to a rigid motion (and,
with ranges alone, a mirror). The standard figure for it is therefore taken
after the best rigid fit of the estimated team onto the reference *at every
tick* (rotation + translation in the plane, no scale): what remains is the
error of the shape, not of the frame. The mirror (reflection) is decided once
per run -- the one with the smaller total squared error -- and reported, so a
per-tick reflection can never hide a flipped node.

Positions are metres; the estimate is in the relative UWB frame, the
reference in the motion-capture (world) frame; only x, y are used. Pure numpy,
no I/O.

The per-tick fit is :func:`uwbledger.localization.rigid.batched_rigid_fit_2d`
(closed-form 2-D Kabsch/Umeyama without scale, all ticks at once).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike

from uwbledger.localization.rigid import batched_rigid_fit_2d as _fit, rigid_fit_2d  # noqa: F401 (re-exported)

#: fewest nodes with a valid estimate for a tick to be scored (2 points only fix a distance)
MIN_NODES = 3


@dataclass(frozen=True)
class RelativeErrors:
    """Relative (frame-free) errors of one run, metres.

    ``per_node[id]`` / ``per_role[role]``: RMSE over the scored ticks of the
    2-D distance between the aligned estimate and the reference.
    ``mirrored``: the estimate was reflected (x -> -x) before every fit.
    ``ticks_scored`` of ``ticks_total``: ticks with >= ``MIN_NODES`` valid nodes.
    """

    per_node: dict[int, float]
    per_role: dict[str, float]
    overall: float
    mirrored: bool
    ticks_scored: int
    ticks_total: int
    samples_per_node: dict[int, int] = field(default_factory=dict)
    samples_per_role: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (node ids as strings), with a line saying what the figure measures."""
        return {
            "measures": ("per tick, best rigid 2-D fit (rotation + translation, no scale) of the estimated "
                         "team onto the reference, mirror decided once per run; RMSE of the remaining 2-D "
                         "distances, metres"),
            "mirrored": self.mirrored, "overall_m": _r(self.overall),
            "per_node_m": {str(k): _r(v) for k, v in self.per_node.items()},
            "per_role_m": {k: _r(v) for k, v in self.per_role.items()},
            "samples_per_node": {str(k): v for k, v in self.samples_per_node.items()},
            "samples_per_role": dict(self.samples_per_role),
            "ticks_scored": self.ticks_scored, "ticks_total": self.ticks_total,
        }


def _r(v: float) -> float | None:
    return round(float(v), 6) if np.isfinite(v) else None


def align_per_tick(est: ArrayLike, ref: ArrayLike, valid: ArrayLike | None = None, *,
                   mirror: bool | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Each tick's estimate rigidly fitted onto its reference.

    est (T, n, >=2), ref (T, n, >=2) metres; valid (T, n) bool (default: all
    finite). ``mirror``: reflect the estimate first; None = decide once for
    the run (smaller total squared error). Returns (aligned (T, n, 2), scored
    (T,) bool, mirrored). Ticks with fewer than :data:`MIN_NODES` valid nodes
    are not scored (their aligned rows are the unaligned estimate).
    """
    E = np.asarray(est, float)[..., :2]
    Rf = np.asarray(ref, float)[..., :2]
    if E.shape != Rf.shape or E.ndim != 3:
        raise ValueError(f"est and ref must both be (T, n, 2+), got {E.shape} and {Rf.shape}")
    fin = np.isfinite(E).all(-1) & np.isfinite(Rf).all(-1)
    v = fin if valid is None else (np.asarray(valid, bool) & fin)
    if v.shape != E.shape[:2]:
        raise ValueError(f"valid must be (T, n) = {E.shape[:2]}, got {v.shape}")
    scored = v.sum(axis=1) >= MIN_NODES
    w = v.astype(float)
    E0, R0 = np.where(v[..., None], E, 0.0), np.where(v[..., None], Rf, 0.0)

    def run(flip: bool) -> tuple[np.ndarray, float]:
        Ef = E0 * np.array([-1.0, 1.0]) if flip else E0
        R, t = _fit(Ef, R0, w)
        A = np.einsum("tij,tnj->tni", R, Ef) + t[:, None]
        sse = float((w[scored] * ((A - R0) ** 2).sum(-1)[scored]).sum())
        return A, sse

    if mirror is None:
        (a0, s0), (a1, s1) = run(False), run(True)
        mirrored = s1 < s0
        A = a1 if mirrored else a0
    else:
        mirrored = bool(mirror)
        A, _ = run(mirrored)
    out = np.where((scored[:, None] & v)[..., None], A, E)
    return out, scored, mirrored


def relative_errors(est: ArrayLike, ref: ArrayLike, node_ids: Sequence[int], valid: ArrayLike | None = None,
                    roles: ArrayLike | None = None, *, mirror: bool | None = None) -> RelativeErrors:
    """Per-node and per-role relative RMSE (m) of a run; see :func:`align_per_tick`.

    ``roles`` (T, n) bool: True = active while measuring (role "active"),
    False = "passive"; None = one role "all".
    """
    A, scored, mirrored = align_per_tick(est, ref, valid, mirror=mirror)
    E = np.asarray(est, float)[..., :2]
    Rf = np.asarray(ref, float)[..., :2]
    fin = np.isfinite(E).all(-1) & np.isfinite(Rf).all(-1)
    v = (fin if valid is None else np.asarray(valid, bool) & fin) & scored[:, None]
    ids = [int(i) for i in node_ids]
    if len(ids) != E.shape[1]:
        raise ValueError(f"node_ids has {len(ids)} ids for {E.shape[1]} nodes")
    err2 = np.where(v, ((A - np.where(v[..., None], Rf, 0.0)) ** 2).sum(-1), 0.0)

    def rms(mask: np.ndarray) -> tuple[float, int]:
        m = int(mask.sum())
        return (float(np.sqrt(err2[mask].sum() / m)) if m else float("nan")), m

    per_node, n_node = {}, {}
    for a, nid in enumerate(ids):
        col = np.zeros_like(v)
        col[:, a] = v[:, a]
        per_node[nid], n_node[nid] = rms(col)
    per_role, n_role = {}, {}
    if roles is None:
        per_role["all"], n_role["all"] = rms(v)
    else:
        act = np.asarray(roles, bool)
        for name, mask in (("active", v & act), ("passive", v & ~act)):
            per_role[name], n_role[name] = rms(mask)
    overall, _ = rms(v)
    return RelativeErrors(per_node, per_role, overall, mirrored, int(scored.sum()), int(len(scored)),
                          n_node, n_role)


def max_published_error(est: ArrayLike, ref: ArrayLike, node_ids: Sequence[int], published: ArrayLike,
                        valid: ArrayLike | None = None, *, mirror: bool | None = None) -> dict[int, float]:
    """Per node, the largest relative error (m) of a fix published as good; NaN where none was.

    The error is the one :func:`relative_errors` averages: per tick, after the best rigid 2-D fit
    of the team (``valid`` nodes) onto the reference, mirror decided once per run (or ``mirror``);
    taken over the scored ticks at which ``published`` (T, n) bool marks the node's fix as good.
    """
    A, scored, _ = align_per_tick(est, ref, valid, mirror=mirror)
    Rf = np.asarray(ref, float)[..., :2]
    pub = np.asarray(published, bool)
    if pub.shape != A.shape[:2]:
        raise ValueError(f"published must be (T, n) = {A.shape[:2]}, got {pub.shape}")
    E = np.asarray(est, float)[..., :2]
    fin = np.isfinite(E).all(-1) & np.isfinite(Rf).all(-1)
    v = (fin if valid is None else np.asarray(valid, bool) & fin) & scored[:, None] & pub
    err = np.where(v, np.linalg.norm(np.where(v[..., None], A - Rf, 0.0), axis=-1), -np.inf)
    ids = [int(i) for i in node_ids]
    if len(ids) != E.shape[1]:
        raise ValueError(f"node_ids has {len(ids)} ids for {E.shape[1]} nodes")
    worst = err.max(axis=0) if len(err) else np.full(len(ids), -np.inf)
    return {nid: float(w) if np.isfinite(w) else float("nan") for nid, w in zip(ids, worst)}


def minority_mirror_share(est: ArrayLike, ref: ArrayLike, valid: ArrayLike | None = None) -> float:
    """Share of the scored ticks on which the estimate fits the reference better with the other mirror
    than the run's majority: the time a team spent on its mirror image (NaN if no tick is scored).

    Per tick the best rigid 2-D fit both ways (see :func:`align_per_tick`), over the ``valid`` nodes.
    """
    sse = []
    for mirror in (False, True):
        A, scored, _ = align_per_tick(est, ref, valid, mirror=mirror)
        Rf = np.asarray(ref, float)[..., :2]
        v = np.isfinite(A).all(-1) & np.isfinite(Rf).all(-1)
        if valid is not None:
            v &= np.asarray(valid, bool)
        sse.append(np.where(v, ((A - np.where(v[..., None], Rf, 0.0)) ** 2).sum(-1), 0.0).sum(1))
    side = (sse[0] <= sse[1])[scored]
    return float(min(side.mean(), 1.0 - side.mean())) if side.size else float("nan")
