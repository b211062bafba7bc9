"""One tick of localization for a team where any node may move: held ranges, named frame, tracker, fix validity.

What a moving team needs beyond the laboratory chain (and what this does):

* **Ranges at a lower rate than the loop.** A pair not ranged during this
  tick keeps its newest range while it is at most ``max_range_age_s`` old
  (:class:`RangeHold`); same for a listener's TDoA of an anchor pair.
* **A named frame** (:mod:`uwbledger.localization.frames`): the origin node
  first, the axis node second, whatever the ids and the active set -- so the
  frame does not jump when the active set changes.
* **A motion prior that follows the motion**
  (:class:`~uwbledger.localization.motion.ConstantVelocityTracker`): every
  solve starts from the node's predicted position without a fixed-width
  prior, and the fix is fused by the node's Kalman filter with the fix's own
  covariance; what is published is the filtered position.
* **Passive-fix validity** (:mod:`uwbledger.localization.validity`): a TDoA
  fix the geometry does not support is flagged with its reason, not fused,
  and the node's published position is its prediction (``ok`` False), so the
  role allocation does not take the fix as-is.

Positions are metres in the relative frame (origin node at (0, 0), axis
node on +x, z the known heights). Pure numeric code; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uwbledger.localization.rigid import rigid_fit_2d
from uwbledger.localization.frames import Frame, frame_order
from uwbledger.localization.motion import ConstantVelocityTracker
from uwbledger.localization.multilateration import solve_active_frame
from uwbledger.localization.validity import check_passive_fixes
from uwbledger.localization.warmstart import active_frame_gn, tdoa_batch


import os
FIT = os.environ.get("FIT", "1") == "1"


class RangeHold:
    """Newest value per key (a pair, or a listener and pair), held while at most ``max_age_s`` old."""

    def __init__(self, max_age_s: float):
        if not (np.isfinite(max_age_s) and max_age_s >= 0):
            raise ValueError(f"max_age_s must be >= 0, got {max_age_s!r}")
        self.max_age_s = float(max_age_s)
        self._v: dict[tuple[int, ...], tuple[float, float]] = {}

    def put(self, key: tuple[int, ...], t: float, value: float) -> None:
        old = self._v.get(key)
        if old is None or t >= old[0]:
            self._v[key] = (float(t), float(value))

    def get(self, key: tuple[int, ...], now: float) -> float:
        """The held value, NaN if none or older than ``max_age_s`` at ``now`` (s)."""
        got = self._v.get(key)
        return got[1] if got is not None and now - got[0] <= self.max_age_s else float("nan")


def _medians(keys: list[tuple[int, ...]], t: np.ndarray, v: np.ndarray) -> dict[tuple[int, ...], tuple[float, float]]:
    """Per key: (newest time, median value) of this tick's samples."""
    out: dict[tuple[int, ...], list] = {}
    for key, ti, vi in zip(keys, t.tolist(), v.tolist()):
        out.setdefault(key, []).append((ti, vi))
    return {k_: (max(s[0] for s in rows), float(np.median([s[1] for s in rows]))) for k_, rows in out.items()}


@dataclass
class TeamTick:
    est: np.ndarray  #: (n, 3) published positions, m, always finite
    ok: np.ndarray  #: (n,) a fresh, supported fix was fused this tick
    sigma: np.ndarray  #: (n,) planar standard deviation of the published position, m (inf if unknown)
    raw: np.ndarray  #: (n, 3) this tick's solver fixes before the filter (NaN where none), m
    flags: dict[int, str]  #: node id -> why its passive fix was not used (flagged fixes only)


def _handedness(sol: np.ndarray, pred: np.ndarray, w: np.ndarray) -> float:
    """+1 if the solution (m, 2) has the predictions' handedness, -1 if it is their mirror image.

    A vote over every triple of nodes: the sign of its signed area in the solution against the
    prediction, weighted by the predicted area (a clear orientation counts, a sliver does not) and
    by the smallest weight ``w`` of its nodes. A mirror image flips every triangle; one badly
    placed node only the triangles it is in, so it cannot outvote the rest as in a least-squares fit.
    """
    m = len(sol)
    i, j, k = (np.array(c) for c in zip(*[(i, j, k) for i in range(m) for j in range(i + 1, m)
                                           for k in range(j + 1, m)])) if m >= 3 else (None, None, None)
    if i is None:
        return 1.0

    def area(p: np.ndarray) -> np.ndarray:
        return (p[j, 0] - p[i, 0]) * (p[k, 1] - p[i, 1]) - (p[j, 1] - p[i, 1]) * (p[k, 0] - p[i, 0])

    ap, asol = area(pred), area(sol)
    vote = float((np.sign(ap * asol) * np.abs(ap) * np.minimum(np.minimum(w[i], w[j]), w[k])).sum())
    return 1.0 if vote >= 0 else -1.0


class TeamLocalizer:
    """Positions of a team, tick by tick; see the module docstring.

    ``pair_bias(i, j)``: metres subtracted from a range between i and j
    (the calibration's); sigmas in metres; ``accel_sigma_mps2`` the trackers'
    process noise.
    """

    def __init__(self, node_ids: Sequence[int], heights: Sequence[float], frame: Frame, pair_bias, *,
                 max_range_age_s: float = 0.6, loss: str = "soft_l1", f_scale_m: float = 0.2,
                 sigma_tof_m: float = 0.06, sigma_tdoa_m: float = 0.05, accel_sigma_mps2: float = 0.3):
        self.ids = [int(i) for i in node_ids]
        self.index = {nid: a for a, nid in enumerate(self.ids)}
        self.z = np.asarray(heights, float)
        self.frame = frame
        self.pair_bias = pair_bias
        self.ranges = RangeHold(max_range_age_s)
        self.tdoa = RangeHold(max_range_age_s)
        self.loss, self.f_scale, self.s_tof, self.s_tdoa = loss, float(f_scale_m), float(sigma_tof_m), float(sigma_tdoa_m)
        self.tracker = ConstantVelocityTracker(len(self.ids), accel_sigma_mps2=accel_sigma_mps2)
        self.est = np.zeros((len(self.ids), 3))
        self.est[:, 2] = self.z
        self.started = False
        self.coast_decay = 0.7  #: per tick without a fix
        self.max_gated = 2  #: an active node's fix is refused at most this many ticks in a row
        self._gated = np.zeros(len(self.ids), int)

    def _active_matrix(self, act: list[int], now: float) -> np.ndarray:
        """Held, bias-corrected ranges among ``act`` at ``now`` (m, NaN = none young enough).

        (Carrying a held range forward by the tracked range rate was tried: with per-tick velocity
        noise of ~0.5 m/s it adds more error than a 0.3 s old range has.)
        """
        k = len(act)
        R = np.full((k, k), np.nan)
        for a in range(k):
            for b in range(a + 1, k):
                i, j = sorted((act[a], act[b]))
                R[a, b] = R[b, a] = max(self.ranges.get((i, j), now) - self.pair_bias(i, j), 0.0)
        return R

    def _solve_active(self, R: np.ndarray, prior: np.ndarray, ai: np.ndarray):
        """Warm-started solve from the prior and from classical MDS of the same ranges (global: no
        local minimum; both mirrors), the lowest residual wins. A solve from the prior alone can stay
        in the basin of a node flipped across the line through two others."""
        from uwbledger.localization.mds import classical_mds

        starts = [prior]
        m = classical_mds(R, self.z[ai])
        if m.ok:
            for flip in (1.0, -1.0):
                xy = m.xy * np.array([1.0, flip])
                xy = xy - xy[0]
                ang = float(np.arctan2(*xy[1][::-1]))
                c, s_ = np.cos(-ang), np.sin(-ang)
                st = prior.copy()
                st[:, :2] = xy @ np.array([[c, -s_], [s_, c]]).T
                starts.append(st)
        best = None
        for st in starts:
            fr = active_frame_gn(R, st, self.z[ai], loss=self.loss, f_scale=self.f_scale, sigma_m=self.s_tof)
            if all(fr.ok.tolist()) and (best is None or fr.rms[0] < best.rms[0] - 1e-9):
                best = fr
        return best

    def _to_named(self, xy: np.ndarray) -> np.ndarray:
        """Planar positions (n, 2) in the tracker's frame -> the named frame (origin node at 0, axis on +x)."""
        o, x = xy[self.index[self.frame.origin]], xy[self.index[self.frame.axis]]
        ang = float(np.arctan2(*(x - o)[::-1]))
        c, s_ = np.cos(-ang), np.sin(-ang)
        return (xy - o) @ np.array([[c, -s_], [s_, c]]).T

    def step(self, meas, now: float) -> TeamTick:
        """Localize every node from one tick's measurements (``TickMeasurements``-like), time ``now`` (s).

        The trackers run in a frame of their own that moves smoothly (each tick's active solution is
        rigidly fitted onto their predictions, the mirror nearer to them chosen: ranges cannot tell
        it); published positions are in the named frame. A frame pinned to two moving nodes a short
        distance apart would turn the trackers' frame with every range's noise.
        """
        n = len(self.ids)
        keys = [tuple(sorted((int(i), int(j)))) for i, j in zip(meas.tof_i, meas.tof_j)]
        for key, (t, v) in _medians(keys, np.asarray(meas.tof_t, float), np.asarray(meas.tof_range, float)).items():
            if np.isfinite(v):
                self.ranges.put(key, t, v)
        act = frame_order(meas.active_ids, self.frame)
        ai = np.array([self.index[a] for a in act])
        pred, pcov_pred, started = self.tracker.predict(now)
        run = self.started and bool(started[ai].all())
        prior = self.est.copy()
        if run:
            prior[:, :2] = self._to_named(pred)
        raw = np.full((n, 3), np.nan)
        fix_cov = np.full((n, 2, 2), np.nan)
        R = self._active_matrix(act, now)
        fr = self._solve_active(R, prior[ai], ai) if run else None
        if fr is not None and all(fr.ok.tolist()):
            raw[ai], fix_cov[ai] = fr.pos, fr.cov_xy
        else:
            sol = solve_active_frame(act, R, {a: prior[self.index[a]] for a in act} if run else None, dim=2,
                                     z={a: float(self.z[self.index[a]]) for a in act}, loss=self.loss,
                                     f_scale=self.f_scale, sigma_m=self.s_tof, origin_id=act[0], axis_id=act[1])
            for a, e in sol.items():
                if e.ok:
                    raw[self.index[a]], fix_cov[self.index[a]] = e.position, e.covariance[:2, :2]
        flags: dict[int, str] = {}
        if run and np.isfinite(raw[ai]).all():
            pvar = pcov_pred[:, 0, 0] + pcov_pred[:, 1, 1]
            far = self._into_tracker_frame(ai, raw, fix_cov, pred, pvar)[0]
            for r in far:
                if self._gated[r] >= self.max_gated:  # its track is what is wrong now: take the fix
                    self._gated[r] = 0
                    continue
                self._gated[r] += 1
                raw[r] = np.nan
                flags[self.ids[r]] = "active fix inconsistent with its track (> 0.5 m from the prediction)"
            for r in ai:
                if r not in far:
                    self._gated[r] = 0
        flags |= self._passive(meas, act, raw, fix_cov, prior if not run else np.column_stack([pred, self.z]),
                              pred, started, now)
        have = np.isfinite(raw).all(1) & np.isfinite(fix_cov).all((1, 2))
        cov = np.where(have[:, None, None], fix_cov, 0.0) + 1e-6 * np.eye(2)
        self.tracker.update(now, np.where(have[:, None], raw[:, :2], 0.0), cov, have)
        # a node without a fix coasts: its velocity decays (a stopped robot is likelier than one that keeps
        # driving straight for seconds), so an unfused passive node does not run off on its own prediction
        self.tracker.x[~have, 2:] *= self.coast_decay
        self._anchor_tracker()
        pos, pcov, st = self.tracker.predict(now)
        if st[self.index[self.frame.origin]] and st[self.index[self.frame.axis]]:
            self.est[st, :2] = pos[st]
        self.est[:, 2] = self.z
        self.started = self.started or bool(have[ai].all())
        sig = np.where(st, np.sqrt(np.maximum(pcov[:, 0, 0] + pcov[:, 1, 1], 0.0)), np.inf)
        if not np.all(np.isfinite(self.est)):
            raise FloatingPointError("non-finite position in the team localizer")
        return TeamTick(self.est.copy(), have, sig, raw, flags)

    def _anchor_tracker(self) -> None:
        """Re-express the trackers' state in the named frame (origin node at rest at 0, axis node on +x):
        the team's common translation and rotation are not observable from ranges, and left free they
        would drift."""
        trk = self.tracker
        o, x = self.index[self.frame.origin], self.index[self.frame.axis]
        if not (trk.started[o] and trk.started[x]):
            return
        p0, v0 = trk.x[o, :2].copy(), trk.x[o, 2:].copy()
        ang = float(np.arctan2(*(trk.x[x, :2] - p0)[::-1]))
        c, s_ = np.cos(-ang), np.sin(-ang)
        Rn = np.array([[c, -s_], [s_, c]])
        trk.x[:, :2] = (trk.x[:, :2] - p0) @ Rn.T
        trk.x[:, 2:] = (trk.x[:, 2:] - v0) @ Rn.T
        J = np.zeros((4, 4))
        J[:2, :2] = J[2:, 2:] = Rn
        trk.P = J @ trk.P @ J.T

    @staticmethod
    def _into_tracker_frame(ai: np.ndarray, raw: np.ndarray, fix_cov: np.ndarray, pred: np.ndarray,
                            pred_var: np.ndarray, gate_m: float = 0.5) -> tuple[list[int], float]:
        """Map the active solution onto the trackers' predictions (both in the named frame): its
        handedness by :func:`_handedness` (ranges cannot tell a solution from its mirror image), then
        the best rotation + translation, each node weighted by 1 / its prediction variance
        (``pred_var``, m^2: a node that was passive and unfused for a while must not turn the frame).
        A single node of four or more then farther than ``gate_m`` from its prediction is returned
        (the caller may refuse its fix); more than one: the team moved otherwise than predicted, and the
        solution is taken. Also returns the fit's weighted RMS (m)."""
        w = 1.0 / np.maximum(pred_var[ai], 1e-4)
        flip = _handedness(raw[ai, :2], pred[ai], w)
        src = raw[ai, :2] * np.array([1.0, flip])
        Rm, t = rigid_fit_2d(src, pred[ai], w)
        rms = float(np.sqrt((w * ((src @ Rm.T + t - pred[ai]) ** 2).sum(1)).sum() / w.sum()))
        A = Rm @ np.diag([1.0, flip])
        raw[ai, :2] = raw[ai, :2] @ A.T + t
        fix_cov[ai] = A @ fix_cov[ai] @ A.T
        far = [int(r) for r in ai if np.hypot(*(raw[r, :2] - pred[r])) > gate_m]
        if len(far) != 1 or len(ai) < 4:
            return [], rms
        return far, rms

    def _passive(self, meas, act: list[int], raw: np.ndarray, fix_cov: np.ndarray, prior: np.ndarray,
                 pred: np.ndarray, started: np.ndarray, now: float) -> dict[int, str]:
        passive = [nid for nid in self.ids if nid not in set(act)]
        ai = [self.index[a] for a in act]
        if not passive or not np.isfinite(raw[ai]).all():
            return {}
        pos_in = {a: q for q, a in enumerate(act)}
        keys = [(int(l), *sorted((int(i), int(j)))) for l, i, j in zip(meas.tdoa_l, meas.tdoa_i, meas.tdoa_j)]
        sign = np.array([1.0 if int(i) < int(j) else -1.0 for i, j in zip(meas.tdoa_i, meas.tdoa_j)])
        vals = np.asarray(meas.tdoa_diff, float) * (sign if len(sign) else 1.0)
        for key, (t, v) in _medians(keys, np.asarray(meas.tdoa_t, float), vals).items():
            if np.isfinite(v):
                self.tdoa.put(key, t, v)
        pairs = np.array([(pos_in[i], pos_in[j]) for q, i in enumerate(sorted(act)) for j in sorted(act)[q + 1:]])
        pair_ids = [(i, j) for q, i in enumerate(sorted(act)) for j in sorted(act)[q + 1:]]
        anchors = raw[ai]
        flags: dict[int, str] = {}
        for l in passive:
            a = self.index[l]
            d = np.array([self.tdoa.get((l, i, j), now) for i, j in pair_ids])
            use = np.isfinite(d)
            if use.sum() < 2:
                flags[l] = "fewer than two TDoA pairs heard"
                continue
            x0 = prior[a, :2] if self.started else anchors[:, :2].mean(axis=0)
            r = tdoa_batch(anchors, pairs[use], d[use][None], x0[None], self.z[a:a + 1], loss=self.loss,
                           f_scale=self.f_scale, sigma_m=self.s_tdoa)
            if not r.ok[0]:
                flags[l] = "TDoA solve did not converge plausibly"
                continue
            sp = np.sqrt(np.trace(self.tracker.predict(now)[1][a])) if started[a] else np.inf
            sf = np.sqrt(max(np.trace(r.cov_xy[0]), 0.0))
            v = check_passive_fixes(r.pos, anchors, pairs[use], predicted_xy=pred[a:a + 1] if started[a] else None,
                                    predicted_sigma_m=np.array([sp]), fix_sigma_m=np.array([sf]))
            if not v.ok[0]:
                flags[l] = v.reason[0]
                continue
            raw[a], fix_cov[a] = r.pos[0], r.cov_xy[0]
        return flags
