"""One tick of localization for a team where any node may move: one filter, named frame, fix validity.

What a moving team needs beyond the laboratory chain (and what this does):

* **Ranges at a lower rate than the loop, used in time.** Every two-way range
  and every passive TDoA is fused at the time it was measured into one Kalman
  filter over the whole team (:class:`~uwbledger.localization.teamfilter.TeamFilter`:
  constant velocity per node, adaptive process noise, robust updates). A
  snapshot of held ranges of different ages is only used to start (or
  restart) nodes (:class:`RangeHold`, classical MDS + Gauss-Newton).
* **Handedness kept over time.** Ranges define the team up to a mirror image;
  the filter's updates are local, so its handedness is chosen once, at the
  start, and carried by the motion model. Where the team is nearly on a line
  (RMS distance from its principal line below ``line_enter_m``), range noise
  would bend the estimate out of the line to a side nothing decides; there the
  parts of the state across the line follow the motion model alone until the
  team is thicker than ``line_leave_m`` again.
* **Passages re-decided with hindsight.** The motion model alone still picks
  the wrong side at times (robots stop, turn, wait at waypoints near the
  line). Once the team has left a passage (its RMS distance from its line
  below ``pass_enter_m``, then above ``pass_leave_m`` for ``pass_lag_s``), the
  two-branch smoother of :mod:`~uwbledger.localization.passage` re-estimates
  the window from before the passage to now both ways and, if the mirrored
  branch fits the window's ranges, TDoA and a straight-driving motion prior
  clearly better, the filter is mirrored.
* **A named frame** (:mod:`uwbledger.localization.frames`): published
  positions have the origin node at (0, 0) and the axis node on +x, whatever
  the ids and the active set.
* **Passive-fix validity** (:mod:`uwbledger.localization.validity`): a
  listener whose position the geometry does not support (outside the active
  hull, ill-conditioned, inconsistent with its track, or more uncertain than
  ``max_sigma_m``) is flagged with its reason; its published position is the
  filter's track, marked not ``ok``, so the role allocation does not take it
  as a good fix.

Positions are metres in the relative frame (origin node at (0, 0), axis
node on +x, z the known heights). Pure numeric code; no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uwbledger.localization.rigid import rigid_fit_2d
from uwbledger.localization.frames import Frame, frame_order
from uwbledger.localization.passage import Window, decide
from uwbledger.localization.teamfilter import TeamFilter, thinness
from uwbledger.localization.validity import check_passive_fixes
from uwbledger.localization.warmstart import active_frame_gn, tdoa_batch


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
    raw: np.ndarray  #: (n, 3) positions of the nodes with a measurement fused this tick (NaN elsewhere), m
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

    ``pair_bias(i, j)``: metres subtracted from a range between i and j (the calibration's);
    sigmas in metres; ``accel_sigma_mps2`` the filter's process noise; ``max_sigma_m``: a
    published position counts as a good (``ok``) fix only while its uncertainty relative to the
    team is at most this.
    """

    def __init__(self, node_ids: Sequence[int], heights: Sequence[float], frame: Frame, pair_bias, *,
                 max_range_age_s: float = 0.6, loss: str = "soft_l1", f_scale_m: float = 0.2,
                 sigma_tof_m: float = 0.06, sigma_tdoa_m: float = 0.05, accel_sigma_mps2: float = 0.3,
                 max_sigma_m: float = 0.3):
        self.ids = [int(i) for i in node_ids]
        self.index = {nid: a for a, nid in enumerate(self.ids)}
        self.z = np.asarray(heights, float)
        self.frame = frame
        self.pair_bias = pair_bias
        self.ranges = RangeHold(max_range_age_s)
        self.tdoa = RangeHold(max_range_age_s)
        self.loss, self.f_scale, self.s_tof, self.s_tdoa = loss, float(f_scale_m), float(sigma_tof_m), float(sigma_tdoa_m)
        self.filter = TeamFilter(len(self.ids), self.z, accel_sigma_mps2=accel_sigma_mps2, sigma_tof_m=sigma_tof_m,
                                 sigma_tdoa_m=sigma_tdoa_m)
        self.max_sigma_m = float(max_sigma_m)
        self.est = np.zeros((len(self.ids), 3))
        self.est[:, 2] = self.z
        #: fuse a flagged listener's TDoA all the same (its published position is then not ``ok``)
        self.fuse_flagged = True
        self.restart_after = 3  #: ticks in a row with most of a node's measurements refused: restart it
        self._bad = np.zeros(len(self.ids), int)
        self.line_enter_m, self.line_leave_m, self.line_hold_s = 0.15, 0.25, 5.0
        self._hold_since = 0.0
        #: near-line passages re-decided by the two-branch smoother (:mod:`~uwbledger.localization.passage`):
        #: entered below ``pass_enter_m``, left above ``pass_leave_m``, decided ``pass_lag_s`` after leaving
        #: over a window from ``pass_pre_s`` before entering (of a passage longer than ``pass_max_s``, from
        #: ``pass_pre_s`` before its last ``pass_max_s``)
        self.smooth_passages = True
        self.pass_enter_m, self.pass_leave_m, self.pass_lag_s, self.pass_pre_s, self.pass_max_s = 0.3, 0.45, 2.0, 3.0, 30.0
        self.pass_margin = 3.0
        #: while a passage is undecided, no fix counts as good (the team's side is not known yet)
        self.provisional_in_passage = True
        self._hist: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._pass: dict | None = None
        self.passages: list = []  #: the verdicts, in order (diagnostics)
        self.mirrored = 0  #: passages whose verdict mirrored the team

    # -- measurements in -------------------------------------------------------------------------
    def _hold(self, meas) -> None:
        """This tick's ranges (per pair) and TDoA (per listener and pair, as ``i < j``) into the holds."""
        keys = [tuple(sorted((int(i), int(j)))) for i, j in zip(meas.tof_i, meas.tof_j)]
        for key, (t, v) in _medians(keys, np.asarray(meas.tof_t, float), np.asarray(meas.tof_range, float)).items():
            if np.isfinite(v):
                self.ranges.put(key, t, v)
        keys = [(int(l), *sorted((int(i), int(j)))) for l, i, j in zip(meas.tdoa_l, meas.tdoa_i, meas.tdoa_j)]
        sign = np.array([1.0 if int(i) < int(j) else -1.0 for i, j in zip(meas.tdoa_i, meas.tdoa_j)])
        vals = np.asarray(meas.tdoa_diff, float) * (sign if len(sign) else 1.0)
        for key, (t, v) in _medians(keys, np.asarray(meas.tdoa_t, float), vals).items():
            if np.isfinite(v):
                self.tdoa.put(key, t, v)

    def _fuse(self, meas, exclude: frozenset[int] = frozenset()) -> None:
        """Every range and TDoA of the tick into the filter at its own time (ranges first at a tie);
        the TDoA of listeners in ``exclude`` (indices) is left out."""
        ix, f = self.index, self.filter
        ev = [(float(t), 0, ix.get(int(i)), ix.get(int(j)), None, float(r))
              for t, i, j, r in zip(meas.tof_t, meas.tof_i, meas.tof_j, meas.tof_range)]
        ev += [(float(t), 1, ix.get(int(i)), ix.get(int(j)), ix.get(int(l)), float(d))
               for t, l, i, j, d in zip(meas.tdoa_t, meas.tdoa_l, meas.tdoa_i, meas.tdoa_j, meas.tdoa_diff)]
        ev.sort(key=lambda e: (e[0], e[1]))
        for t, kind, a, b, l, v in ev:
            if a is None or b is None:
                continue
            if kind == 0:
                f.update_range(t, a, b, max(v - self.pair_bias(self.ids[a], self.ids[b]), 0.0))
            elif l is not None and l not in exclude:
                f.update_tdoa(t, l, a, b, v)

    # -- starting nodes --------------------------------------------------------------------------
    def _active_matrix(self, act: list[int], now: float) -> np.ndarray:
        """Held, bias-corrected ranges among ``act`` at ``now`` (m, NaN = none young enough)."""
        k = len(act)
        R = np.full((k, k), np.nan)
        for a in range(k):
            for b in range(a + 1, k):
                i, j = sorted((act[a], act[b]))
                R[a, b] = R[b, a] = max(self.ranges.get((i, j), now) - self.pair_bias(i, j), 0.0)
        return R

    def _solve_active(self, R: np.ndarray, prior: np.ndarray, ai: np.ndarray):
        """Solve of held ranges started from ``prior`` and from classical MDS of the same ranges
        (global: no local minimum; both mirrors), the lowest residual wins; None if none converged."""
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

    def _start_actives(self, act: list[int], ai: np.ndarray, now: float, nodes: np.ndarray) -> bool:
        """Start (or restart) ``nodes`` (indices, among ``ai``) from a solve of the held active ranges,
        placed onto the started active nodes' current positions (rotation + translation; the mirror by
        :func:`_handedness` when three or more are started). False if the ranges do not solve."""
        f = self.filter
        R = self._active_matrix(act, now)
        prior = np.column_stack([np.zeros((len(ai), 2)), self.z[ai]])
        fr = self._solve_active(R, prior, ai)
        if fr is None:
            return False
        sol = fr.pos[:, :2].copy()
        f.predict(now)
        ref = np.array([f.started[a] and a not in set(nodes.tolist()) for a in ai.tolist()])
        if ref.sum() < 2 and nodes.size < len(ai):  # restarting part of a team: keep the rest as reference
            ref = f.started[ai].copy()
        if ref.sum() >= 2:
            cur = f.positions()[ai]
            flip = _handedness(sol[ref], cur[ref], np.ones(int(ref.sum()))) if ref.sum() >= 3 else 1.0
            sol = sol * np.array([1.0, flip])
            Rm, t = rigid_fit_2d(sol[ref], cur[ref])
            sol = sol @ Rm.T + t
        pos = {a: q for q, a in enumerate(ai.tolist())}
        var = [max(0.5 * float(np.trace(fr.cov_xy[pos[a]])), 0.01) for a in nodes.tolist()]
        f.start_nodes(nodes, sol[[pos[a] for a in nodes.tolist()]], var)
        return True

    def _start_passive(self, a: int, act: list[int], ai: np.ndarray, now: float) -> None:
        """Start listener ``a`` from a TDoA solve of its held differences (anchors: the filter's actives)."""
        f = self.filter
        srt = sorted(act)
        pos_in = {nid: q for q, nid in enumerate(act)}
        pair_ids = [(i, j) for q, i in enumerate(srt) for j in srt[q + 1:]]
        pairs = np.array([(pos_in[i], pos_in[j]) for i, j in pair_ids])
        d = np.array([self.tdoa.get((self.ids[a], i, j), now) for i, j in pair_ids])
        use = np.isfinite(d)
        if use.sum() < 2:
            return
        anchors = np.column_stack([f.positions()[ai], self.z[ai]])
        x0 = anchors[:, :2].mean(axis=0)
        r = tdoa_batch(anchors, pairs[use], d[use][None], x0[None], self.z[a:a + 1], loss=self.loss,
                       f_scale=self.f_scale, sigma_m=self.s_tdoa)
        if r.ok[0]:
            f.start_nodes([a], r.pos[:, :2], max(0.5 * float(np.trace(r.cov_xy[0])), 0.25))

    # -- one tick ----------------------------------------------------------------------------------
    def step(self, meas, now: float) -> TeamTick:
        """Localize every node from one tick's measurements (``TickMeasurements``-like), time ``now`` (s).

        The filter runs in a frame of its own (the team's centre of mass, no net spin); published
        positions are in the named frame (origin node at 0, axis node on +x).
        """
        n, f = len(self.ids), self.filter
        self._hold(meas)
        act = frame_order(meas.active_ids, self.frame)
        ai = np.array([self.index[a] for a in act])
        passive = [a for a in range(n) if self.ids[a] not in set(act)]
        flags: dict[int, str] = {}
        f.begin_tick()
        self._hold_through_line()
        if not f.started[ai].all():
            if not f.started.any():
                f.t = float(now)
            self._start_actives(act, ai, now, ai[~f.started[ai]])
            f.predict(now)
        else:
            snap = f.snapshot()
            pred_xy, pred_cov = f.predicted(now)
            self._fuse(meas)
            f.predict(now)
            flags = self._check(act, ai, passive, pred_xy, pred_cov)
            if flags and not self.fuse_flagged:
                f.restore(snap)
                f.begin_tick()
                self._fuse(meas, exclude=frozenset(self.index[l] for l in flags))
                f.predict(now)
            self._restart_failing(act, ai, passive, now)
            for a in passive:
                if not f.started[a]:
                    self._start_passive(a, act, ai, now)
        f.fix_gauge()
        if self.smooth_passages:
            self._passage(meas, now)
        return self._publish(flags, ai)

    def _record(self, meas, now: float) -> None:
        """This tick's filter positions and bias-corrected measurements into the passage history."""
        ix = self.index
        rng = [(float(t), ix[int(i)], ix[int(j)], float(r) - self.pair_bias(int(i), int(j)))
               for t, i, j, r in zip(meas.tof_t, meas.tof_i, meas.tof_j, meas.tof_range)
               if int(i) in ix and int(j) in ix and np.isfinite(r)]
        td = [(float(t), ix[int(l)], ix[int(i)], ix[int(j)], float(d))
              for t, l, i, j, d in zip(meas.tdoa_t, meas.tdoa_l, meas.tdoa_i, meas.tdoa_j, meas.tdoa_diff)
              if int(l) in ix and int(i) in ix and int(j) in ix and np.isfinite(d)]
        self._hist.append((float(now), self.filter.positions(), np.array(rng, float).reshape(-1, 4),
                           np.array(td, float).reshape(-1, 5)))
        keep_from = now - self.pass_max_s - self.pass_pre_s - self.pass_lag_s
        while self._hist and self._hist[0][0] < keep_from:
            self._hist.popleft()

    def _passage(self, meas, now: float) -> None:
        """Track near-line passages of the team; once one is over, let the two-branch smoother decide
        on which side the team came out, and mirror the filter if it says the other one."""
        f = self.filter
        if not f.started.all():
            self._pass = None
            self._hist.clear()
            return
        self._record(meas, now)
        d, _ = thinness(f.positions())
        p = self._pass
        if p is None:
            if d < self.pass_enter_m:
                self._pass = {"enter": now, "exit": None}
            return
        if p["exit"] is None and d > self.pass_leave_m:
            p["exit"] = now
        elif p["exit"] is not None and d < self.pass_enter_m:
            p["exit"] = None
        if p["exit"] is None or now - p["exit"] < self.pass_lag_s:
            return
        self._pass = None
        start = max(p["enter"], now - self.pass_lag_s - self.pass_max_s) - self.pass_pre_s
        hist = [h for h in self._hist if h[0] >= start - 1e-9]
        tt = np.array([h[0] for h in hist])
        win = Window(tt, np.stack([h[1] for h in hist]), np.concatenate([h[2] for h in hist]),
                     np.concatenate([h[3] for h in hist]))
        v = decide(win, self.z, thin_m=self.pass_enter_m, margin=self.pass_margin, sigma_r=self.s_tof,
                   sigma_d=self.s_tdoa)
        self.passages.append(v)
        if v.flip:
            self.mirrored += 1
            _, u = thinness(f.positions())
            f.reflect(u)
            M = 2.0 * np.outer(u, u) - np.eye(2)
            self._hist = deque((t, xy @ M.T, r, q) for t, xy, r, q in self._hist)  # continuous with the state

    def _hold_through_line(self) -> None:
        """Near-collinear team (RMS distance from its line below ``line_enter_m``): range noise would
        bend the estimate out of the line to either side, i.e. choose its handedness at random, so the
        parts of the state across the line follow the motion model alone until the team is thicker
        than ``line_leave_m`` again (or for at most ``line_hold_s``)."""
        f = self.filter
        on = f.started
        if self.line_enter_m <= 0 or on.sum() < 3:
            f.hold_normal_to = None
            return
        d, u = thinness(f.positions()[on])
        if f.hold_normal_to is None:
            if d < self.line_enter_m:
                f.hold_normal_to, self._hold_since = u, f.t
        elif d > self.line_leave_m or f.t - self._hold_since > self.line_hold_s:
            f.hold_normal_to = None
        else:
            f.hold_normal_to = u

    def _check(self, act: list[int], ai: np.ndarray, passive: list[int], pred_xy: np.ndarray,
               pred_cov: np.ndarray) -> dict[int, str]:
        """Validity of every listener's position after this tick's TDoA (node id -> reason if flagged)."""
        f = self.filter
        pos, cov = f.positions(), f.position_cov()
        anchors = np.column_stack([pos[ai], self.z[ai]])
        pairs = np.array([(p, q) for p in range(len(ai)) for q in range(p + 1, len(ai))])
        flags: dict[int, str] = {}
        for a in passive:
            if not f.started[a]:
                continue
            if f.stats.fused[a] == 0:
                if f.stats.refused[a]:
                    flags[self.ids[a]] = "TDoA refused: inconsistent with its track"
                continue
            sf = float(np.sqrt(max(np.trace(cov[a]), 0.0)))
            sp = float(np.sqrt(max(np.trace(pred_cov[a]), 0.0)))
            v = check_passive_fixes(np.array([[*pos[a], self.z[a]]]), anchors, pairs, predicted_xy=pred_xy[a:a + 1],
                                    predicted_sigma_m=np.array([sp]), fix_sigma_m=np.array([sf]))
            reasons = [] if v.ok[0] else [v.reason[0]]
            if sf > self.max_sigma_m:
                reasons.append(f"uncertain: {sf:.2f} m relative to the team (> {self.max_sigma_m:g} m)")
            if reasons:
                flags[self.ids[a]] = "; ".join(reasons)
        return flags

    def _restart_failing(self, act: list[int], ai: np.ndarray, passive: list[int], now: float) -> None:
        """A node most of whose measurements were refused ``restart_after`` ticks in a row is restarted:
        active nodes from the held ranges, a listener from its held TDoA."""
        st = self.filter.stats
        failing = (st.refused > st.fused) & self.filter.started
        self._bad = np.where(failing, self._bad + 1, 0)
        due = np.flatnonzero(self._bad >= self.restart_after)
        if not len(due):
            return
        self._bad[due] = 0
        act_due = np.array([a for a in due.tolist() if a in set(ai.tolist())], int)
        if len(act_due):
            self._start_actives(act, ai, now, act_due)
        for a in due.tolist():
            if a in passive:
                self.filter.started[a] = False
                self._start_passive(a, act, ai, now)

    def _publish(self, flags: dict[int, str], ai: np.ndarray) -> TeamTick:
        f = self.filter
        n = len(self.ids)
        o, x = self.index[self.frame.origin], self.index[self.frame.axis]
        raw = np.full((n, 3), np.nan)
        st = f.started.copy()
        cov = f.position_cov()
        sig = np.where(st, np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0)), np.inf)
        if st[o] and st[x]:
            p = f.positions()
            po = p[o]
            ang = float(np.arctan2(*(p[x] - po)[::-1]))
            c, s_ = np.cos(-ang), np.sin(-ang)
            named = (p - po) @ np.array([[c, -s_], [s_, c]]).T
            self.est[st, :2] = named[st]
        self.est[:, 2] = self.z
        fresh = st & (f.stats.fused > 0)
        raw[fresh] = self.est[fresh]
        ok = fresh & (sig <= self.max_sigma_m) & np.array([nid not in flags for nid in self.ids])
        if self.provisional_in_passage and self._pass is not None:
            ok[:] = False
        if not np.all(np.isfinite(self.est)):
            raise FloatingPointError("non-finite position in the team localizer")
        return TeamTick(self.est.copy(), ok, sig, raw, flags)
