import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial import Delaunay

from uwbledger.report.summary import ChainData, RunData, build_summary, outside_hull_fraction, points_outside_hull

pt = st.tuples(st.floats(-5, 5), st.floats(-5, 5))


@settings(max_examples=60, deadline=None)
@given(st.lists(pt, min_size=3, max_size=6), st.lists(pt, min_size=1, max_size=6))
def test_outside_hull_matches_qhull(hull, pts):
    H, P = np.array(hull), np.array(pts)
    # skip (near-)degenerate hulls, where qhull refuses; ours reports "outside" there
    c = H - H.mean(axis=0)
    if np.linalg.svd(c, compute_uv=False)[-1] < 1e-2:
        return
    tri = Delaunay(H)
    inside_q = tri.find_simplex(P, tol=1e-12) >= 0
    ours = points_outside_hull(P, H)
    # points within 1e-6 of the boundary may go either way
    from scipy.spatial import ConvexHull

    hull_eq = ConvexHull(H).equations
    dist = (P @ hull_eq[:, :2].T + hull_eq[:, 2]).max(axis=1)
    clear = np.abs(dist) > 1e-6
    assert np.array_equal(ours[clear], ~inside_q[clear])


def test_outside_hull_degenerate_and_small():
    assert points_outside_hull(np.array([[0.5, 0.0]]), np.array([[0, 0], [1, 0]])).all()
    assert points_outside_hull(np.array([[0.5, 0.0]]), np.array([[0, 0], [1, 0], [2, 0]])).all()
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert list(points_outside_hull(np.array([[0.5, 0.5], [1.5, 0.5]]), sq)) == [False, True]


def _toy_run():
    T, n = 4, 4
    truth = np.zeros((T, n, 3))
    truth[:, :, :2] = [[0, 0], [2, 0], [1, 2], [1, 0.5]]
    truth[2:, 3, :2] = [5, 5]  # node 4 leaves the hull in ticks 2, 3
    ref = np.array([[1, 1, 1, 0]] * T, bool)
    alloc = ref.copy()
    alloc[1] = [1, 1, 0, 1]  # one tick of disagreement on nodes 3 and 4
    used = np.vstack([np.ones((1, n), bool), alloc[:-1]])
    est = truth.copy()
    est[:, 2, 0] += 0.3  # node 3 always 0.3 m off
    ch = ChainData("improved", "toy", est, np.ones((T, n), bool), used, alloc, [0.001] * T)
    return RunData("toy", 1, "none", 3, 5.0, (1, 2, 3, 4), np.array([False, False, True, True]),
                   np.arange(1, T + 1) / 5.0, truth, ref, [ch], {"ledger: x": [0.01, 0.02, 0.03, 0.04]})


def test_summary_metrics_on_a_known_run():
    s = build_summary(_toy_run())
    assert s["nodes"]["3"]["overlap"] == 0.75 and s["nodes"]["4"]["overlap"] == 0.75
    assert s["nodes"]["1"]["overlap"] == 1.0
    assert s["nodes"]["4"]["active_share_uwb"] == 0.25 and s["nodes"]["4"]["active_share_reference"] == 0.0
    assert s["nodes"]["3"]["rmse_m"] == pytest.approx(0.3)
    assert s["nodes"]["4"]["rmse_m"] == 0.0
    # used roles: tick 0 all active; tick 1 node 4 passive at (1, 0.5), inside the hull of 1, 2, 3;
    # tick 2 (roles of tick 1) node 3 passive at (1, 2), outside the triangle (0,0), (2,0), (5,5);
    # tick 3 node 4 passive at (5, 5), outside -> 2 of 3 passive node-ticks outside
    run = _toy_run()
    frac, per_tick = outside_hull_fraction(run.truth, run.chains[0].used, run.robot_mask)
    assert list(per_tick) == [0, 0, 1, 1] and frac == pytest.approx(2 / 3)
    assert s["passive_outside_hull"] == pytest.approx(frac)
    assert s["latency_ms"]["ledger: x"]["p50"] == pytest.approx(25.0)
    assert s["latency_ms"]["allocation_in_process"]["n"] == 4
    assert s["simulated_s"] == pytest.approx(0.8)


def _random_run(seed: int, T: int = 37, n: int = 6) -> RunData:
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-4, 4, (T, n, 3))
    truth[rng.random((T, n)) < 0.05] = -0.0  # signed zeros and exact values
    truth[0, 0] = [1e-5, -4e-5, 2.00005]  # values on rounding edges
    est = np.round(rng.uniform(-4, 4, (T, n, 3)) * 1000) / 1000
    used = rng.random((T, n)) < 0.5
    alloc = rng.random((T, n)) < 0.5
    ref = rng.random((T, n)) < 0.5
    ch = ChainData("improved", "random", est, np.ones((T, n), bool), used, alloc, [0.001] * T)
    t = (np.arange(T) + 1) / 5.0
    return RunData("rand", seed, "none", 3, 5.0, tuple(range(1, n + 1)), np.arange(n) >= 2, t, truth, ref, [ch])


def _csv_reference(path, header, rows) -> None:
    # the row-by-row csv.writer the fast writers replaced: the oracle for byte equality
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            w.writerow(r)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_csv_writers_give_the_bytes_of_csv_writer(tmp_path, seed):
    from uwbledger.report.summary import (POSITIONS_HEADER, ROLE_NAMES, ROLES_HEADER, write_positions_csv,
                                          write_roles_csv)

    run = _random_run(seed)
    ch = run.primary
    pos_rows, role_rows = [], []
    for s in range(run.ticks):
        ts = f"{run.t[s]:.3f}"
        for i, nid in enumerate(run.node_ids):
            tr, es = run.truth[s, i], ch.est[s, i]
            pos_rows.append((s, ts, nid, ROLE_NAMES[int(ch.used[s, i])], f"{tr[0]:.4f}", f"{tr[1]:.4f}",
                             f"{tr[2]:.4f}", f"{es[0]:.3f}", f"{es[1]:.3f}", f"{es[2]:.3f}"))
            role_rows.append((s, ts, nid, ROLE_NAMES[int(run.reference_alloc[s, i])], ROLE_NAMES[int(ch.alloc[s, i])]))
    _csv_reference(tmp_path / "p_ref.csv", POSITIONS_HEADER, pos_rows)
    _csv_reference(tmp_path / "r_ref.csv", ROLES_HEADER, role_rows)
    write_positions_csv(tmp_path / "p.csv", run)
    write_roles_csv(tmp_path / "r.csv", run)
    assert (tmp_path / "p.csv").read_bytes() == (tmp_path / "p_ref.csv").read_bytes()
    assert (tmp_path / "r.csv").read_bytes() == (tmp_path / "r_ref.csv").read_bytes()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 40), st.integers(3, 8))
def test_outside_hull_fraction_equals_per_tick_calls(seed, T, n):
    # the grouped, batched fraction must equal one points_outside_hull call per tick
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-3, 3, (T, n, 3))
    truth[:, 1, 1] = 0.0  # collinear anchors happen (nodes 1, 2 on y = 0)
    truth[:, 0, :2] = 0.0
    used = rng.random((T, n)) < 0.5
    robots = np.arange(n) >= 2
    frac, per_tick = outside_hull_fraction(truth, used, robots)
    want = np.zeros(T, int)
    total = 0
    for s in range(T):
        pas = ~used[s] & robots
        if pas.any():
            total += int(pas.sum())
            want[s] = int(points_outside_hull(truth[s, pas, :2], truth[s, used[s], :2]).sum())
    assert np.array_equal(per_tick, want)
    if total:
        assert frac == want.sum() / total
    else:
        assert np.isnan(frac)
