"""The moving-team localizer on simulated measurements (radio model, any ids, no fixed node)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uwbledger.evaluation import minority_mirror_share, relative_errors
from uwbledger.localization.frames import resolve_frame
from uwbledger.localization.team import RangeHold, TeamLocalizer
from uwbledger.radio import RadioParams
from uwbledger.scenario import load_scenario
from uwbledger.sim.measurements import MeasurementSimulator
from uwbledger.sim.robots import simulate_trajectories


def _run(params: RadioParams, seconds: float, seed: int = 1, active=None):
    sc = load_scenario("team-4-moving")
    ids = list(sc.node_ids)
    dt = 1.0 / sc.loop_hz
    traj = simulate_trajectories(sc, seconds + 1.0, 0.02, waypoint_seed=seed)
    sim = MeasurementSimulator(traj, params, np.random.default_rng(seed), sc.f_uwb_max_hz, {i: 0.0 for i in ids})
    frame = resolve_frame(ids, sc.always_active, {}, sc.frame_nodes)
    loc = TeamLocalizer(ids, np.zeros(len(ids)), frame, lambda i, j: params.tof_bias_m)
    E, T, ticks = [], [], []
    for s in range(int(seconds / dt)):
        t1 = (s + 1) * dt
        tk = loc.step(sim.measure(s, s * dt, t1, tuple(active or ids)), t1)
        E.append(tk.est)
        T.append(traj.at(t1))
        ticks.append(tk)
    return ids, np.array(E), np.array(T), ticks, frame


def test_noise_free_moving_team_with_gapped_ids_is_localized_in_the_named_frame() -> None:
    ids, E, T, ticks, frame = _run(RadioParams.noise_free(), 30.0)
    err = relative_errors(E[10:], T[10:], ids)
    # ranges arrive at ~3.3 Hz per pair while the robots drive: held ranges are up to 0.3 s old
    assert err.overall < 0.1, err.per_node
    o, x = ids.index(frame.origin), ids.index(frame.axis)
    assert np.allclose(E[10:, o, :2], 0.0, atol=1e-6)
    assert np.allclose(E[10:, x, 1], 0.0, atol=1e-6) and np.all(E[10:, x, 0] > 0)
    assert all(np.isfinite(tk.est).all() for tk in ticks)


def test_default_radio_moving_team_is_not_far_off() -> None:
    ids, E, T, ticks, _ = _run(RadioParams(), 30.0, seed=2)
    err = relative_errors(E[10:], T[10:], ids)
    assert err.overall < 0.3, err.per_node


def test_passive_listener_outside_the_active_triangle_is_flagged_not_published() -> None:
    ids, E, T, ticks, _ = _run(RadioParams(), 30.0, seed=1, active=(2, 5, 6))
    flagged = [tk for tk in ticks[5:] if 9 in tk.flags]
    assert flagged, "some fix of the passive robot 9 must be flagged in 30 s of random motion"
    for tk in flagged:
        assert not tk.ok[ids.index(9)] and tk.flags[9]
    assert all(isinstance(r, str) and r for tk in flagged for r in tk.flags.values())


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 10.0), st.floats(0.0, 2.0), st.floats(-5, 5))
def test_range_hold_keeps_the_newest_while_young(t: float, age: float, v: float) -> None:
    h = RangeHold(0.6)
    h.put((2, 5), t, v)
    h.put((2, 5), t - 1.0, v + 1.0)  # an older sample never replaces a newer one
    got = h.get((2, 5), t + age)
    assert (got == v) if age <= 0.6 else np.isnan(got)
    assert np.isnan(h.get((5, 6), t))


def _shape_rmse(E: np.ndarray, T: np.ndarray) -> float:
    """RMSE (m) after the best rigid fit per tick with the mirror chosen per tick: the shape's error only."""
    from uwbledger.evaluation import align_per_tick

    errs = []
    for mirror in (False, True):
        A, _, _ = align_per_tick(E, T, mirror=mirror)
        errs.append(((A - T[..., :2]) ** 2).sum(-1).mean(1))
    return float(np.sqrt(np.minimum(*errs).mean()))


def _moving_team(seed: int, seconds: float):
    """team-4-moving with the default radio and no node biases: (ids, trajectory, simulator, localizer)."""
    params = RadioParams()
    sc = load_scenario("team-4-moving")
    ids = list(sc.node_ids)
    traj = simulate_trajectories(sc, seconds + 1.0, 0.02, waypoint_seed=seed)
    sim = MeasurementSimulator(traj, params, np.random.default_rng(seed), sc.f_uwb_max_hz, {i: 0.0 for i in ids})
    loc = TeamLocalizer(ids, np.zeros(len(ids)), resolve_frame(ids, sc.always_active, {}, sc.frame_nodes),
                        lambda i, j: params.tof_bias_m)
    return ids, traj, sim, loc


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_motion_prior_is_never_worse_than_no_prior_on_a_moving_team(seed: int) -> None:
    # no prior: every tick's held ranges on their own (classical MDS of the snapshot, the same holds);
    # with the motion prior: the team filter. Scored by the shape (mirror per tick) so a snapshot
    # method's arbitrary per-tick mirror costs it nothing.
    from uwbledger.localization.mds import classical_mds

    params = RadioParams()
    ids, traj, sim, loc = _moving_team(seed, 60.0)
    dt = 0.2
    hold = RangeHold(0.6)
    E, M, T = [], [], []
    for s in range(300):
        t1 = (s + 1) * dt
        meas = sim.measure(s, s * dt, t1, tuple(ids))
        E.append(loc.step(meas, t1).est)
        for t, i, j, r in zip(meas.tof_t, meas.tof_i, meas.tof_j, meas.tof_range):
            hold.put(tuple(sorted((int(i), int(j)))), float(t), float(r))
        R = np.array([[hold.get(tuple(sorted((a, b))), t1) - params.tof_bias_m if a != b else 0.0 for b in ids]
                      for a in ids])
        m = classical_mds(R)
        M.append(np.column_stack([m.xy, np.zeros(len(ids))]) if m.ok else np.full((len(ids), 3), np.nan))
        T.append(traj.at(t1))
    E, M, T = np.array(E)[10:], np.array(M)[10:], np.array(T)[10:]
    good = np.isfinite(M).all((1, 2))
    assert good.mean() > 0.9
    assert _shape_rmse(E[good], T[good]) <= _shape_rmse(M[good], T[good])


@pytest.mark.parametrize("seed", [1, 4])
def test_passages_decided_with_hindsight_keep_the_team_on_its_side(seed: int) -> None:
    # team-4-moving, every robot active, 300 s: several near-line passages; with the two-branch
    # smoother the estimate spends far less of the run on the team's mirror image than without
    shares = {}
    for smooth in (False, True):
        ids, traj, sim, loc = _moving_team(seed, 300.0)
        dt = 0.2
        loc.smooth_passages = smooth
        E, T = [], []
        for s in range(1500):
            t1 = (s + 1) * dt
            E.append(loc.step(sim.measure(s, s * dt, t1, tuple(ids)), t1).est)
            T.append(traj.at(t1))
        shares[smooth] = minority_mirror_share(np.array(E)[5:], np.array(T)[5:])
        assert np.isfinite(np.array(E)).all()
        if smooth:
            assert loc.passages, "300 s of random lock-step waypoints pass near a line"
    assert shares[True] < 0.1 and shares[True] < shares[False], shares


def test_a_long_passage_is_decided_over_its_last_part(monkeypatch) -> None:
    import uwbledger.localization.team as team_mod

    spans = []
    real = team_mod.decide

    def spy(win, z, **kw):
        spans.append(float(win.t[-1] - win.t[0]))
        return real(win, z, **kw)

    monkeypatch.setattr(team_mod, "decide", spy)
    ids, traj, sim, loc = _moving_team(4, 120.0)
    loc.pass_max_s = 2.0
    for s in range(600):
        loc.step(sim.measure(s, s * 0.2, (s + 1) * 0.2, tuple(ids)), (s + 1) * 0.2)
    assert spans and len(spans) == len(loc.passages)
    assert max(spans) <= loc.pass_max_s + loc.pass_pre_s + loc.pass_lag_s + 1e-6
