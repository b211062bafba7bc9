import numpy as np
from hypothesis import given, settings, strategies as st

from uwbledger.localization import solve_active_frame, tdoa_locate
from uwbledger.localization.warmstart import active_frame_gn, irls_weights, tdoa_batch

coord = st.floats(-3.0, 6.0, allow_nan=False)


def _frame(pts):
    P = np.zeros((len(pts) + 2, 3))
    P[1, 0] = 3.4
    P[2:, :2] = pts
    return P


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 4.0), st.floats(0.5, 4.0)), min_size=2, max_size=4),
       st.floats(-0.08, 0.08), st.floats(-0.08, 0.08))
def test_active_frame_noise_free_recovers_truth_from_nearby_prior(pts, dx, dy):
    P = _frame(np.array(pts))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(d, np.nan)
    prior = P.copy()
    prior[1:, 0] += dx
    prior[2:, 1] += dy
    r = active_frame_gn(d, prior, np.zeros(len(P)))
    sep = np.min(d[np.isfinite(d)])
    if sep > 0.2:
        assert r.ok.all()
        assert np.allclose(r.pos, P, atol=2e-3)
        assert np.all(np.isfinite(r.cov_xy[r.ok]))


def test_active_frame_matches_localization_room_with_noise():
    rng = np.random.default_rng(3)
    P = _frame(np.array([[1.0, 2.0], [2.5, 3.0]]))
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + rng.normal(0, 0.05, (4, 4))
    d = (d + d.T) / 2
    np.fill_diagonal(d, np.nan)
    ours = active_frame_gn(d, P, np.zeros(4))
    ref = solve_active_frame([1, 2, 3, 4], d, {i + 1: P[i] for i in range(4)}, dim=2)
    for i in range(4):
        assert np.allclose(ours.pos[i], ref[i + 1].position, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 3.1), st.floats(0.3, 3.5)), min_size=1, max_size=4))
def test_tdoa_batch_noise_free_inside_hull(listeners):
    A = np.array([[0, 0, 0], [3.4, 0, 0], [3.4, 3.8, 0], [0, 3.8, 0.0]])
    X = np.array(listeners)
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]]
    r = tdoa_batch(A, pairs, D, X + 0.05, np.zeros(len(X)))
    assert r.ok.all()
    assert np.allclose(r.pos[:, :2], X, atol=1e-3)


def test_tdoa_batch_agrees_with_tdoa_locate_and_handles_missing():
    rng = np.random.default_rng(5)
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0], [0.5, 2.5, 0.0]])
    X = np.array([[1.5, 1.2], [2.2, 1.8]])
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    dist = np.linalg.norm(X[:, None, :] - A[None, :, :2], axis=-1)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]] + rng.normal(0, 0.03, (2, len(pairs)))
    D[1, 2] = np.nan
    r = tdoa_batch(A, pairs, D, X, np.zeros(2), loss="soft_l1")
    assert r.ok.all()  # a missing difference does not invalidate the fix
    r = tdoa_batch(A, pairs, D, X, np.zeros(2))
    assert r.ok.all()
    for q in range(2):
        m = np.isfinite(D[q])
        e = tdoa_locate(A, pairs[m], D[q, m], np.append(X[q], 0.0), dim=2)
        assert np.allclose(r.pos[q, :2], e.position[:2], atol=2e-3)


def test_tdoa_batch_flags_garbage():
    A = np.array([[0, 0, 0], [3.4, 0, 0], [2.0, 3.0, 0.0]])
    pairs = np.array([(0, 1), (0, 2), (1, 2)])
    D = np.array([[5.0, -7.0, 9.0]])  # impossible differences (|d| > baseline)
    r = tdoa_batch(A, pairs, D, np.array([[1.0, 1.0]]), np.zeros(1))
    assert not r.ok[0]
    assert np.all(np.isfinite(r.pos))


def test_irls_weights():
    r = np.array([0.0, 0.1, 1.0])
    assert np.allclose(irls_weights(r, "linear", 0.1), 1)
    w = irls_weights(r, "soft_l1", 0.1)
    assert w[0] == 1 and w[2] < w[1] < 1


# ---------------------------------------------------------------------------
# The solvers were restructured for speed (fewer, larger numpy calls). They must give
# exactly the bytes of the straightforward versions below (the project's previous
# implementation, kept here as the oracle): the same seed gives identical positions.csv.
# ---------------------------------------------------------------------------


def _tdoa_batch_reference(anchors, pairs, diffs, x0, z, *, loss="linear", f_scale=0.1, sigma_m=0.05, iters=12,
                          max_rms_sigma=6.0, prior_sigma_m=None):
    A = np.asarray(anchors, float)
    pr = np.asarray(pairs, int)
    D = np.asarray(diffs, float)
    L = D.shape[0]
    mask = np.isfinite(D)
    Dm = np.where(mask, D, 0.0)
    ai, aj = A[pr[:, 0]], A[pr[:, 1]]
    dzi2 = (z[:, None] - ai[None, :, 2]) ** 2
    dzj2 = (z[:, None] - aj[None, :, 2]) ** 2
    x = np.array(x0, float).reshape(L, 2)
    lam = np.full(L, 1e-3)

    def resid(xx):
        vi = xx[:, None, :] - ai[None, :, :2]
        vj = xx[:, None, :] - aj[None, :, :2]
        ri = np.sqrt((vi * vi).sum(-1) + dzi2)
        rj = np.sqrt((vj * vj).sum(-1) + dzj2)
        r = np.where(mask, rj - ri - Dm, 0.0)
        J = vj / np.maximum(rj, 1e-9)[..., None] - vi / np.maximum(ri, 1e-9)[..., None]
        return r, J

    xp = np.array(x0, float).reshape(L, 2)
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2

    def normal(r, J, w, xx):
        wJ = J * w[..., None]
        H = np.matmul(wJ.transpose(0, 2, 1), J)
        g = (wJ * r[..., None]).sum(axis=1)
        if wp:
            H = H + wp * np.eye(2)[None]
            g = g + wp * (xx - xp)
        return H, g

    def wcost(r, w, xx):
        c = (w * r * r).sum(-1)
        return c + wp * ((xx - xp) ** 2).sum(-1) if wp else c

    r, J = resid(x)
    converged = np.zeros(L, bool)
    eye = np.eye(2)[None]
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale) * mask
        H, g = normal(r, J, w, x)
        Hd = H + (lam * (0.5 * (H[:, 0, 0] + H[:, 1, 1]) + 1e-12))[:, None, None] * eye
        det = Hd[:, 0, 0] * Hd[:, 1, 1] - Hd[:, 0, 1] * Hd[:, 1, 0]
        det = np.where(np.abs(det) > 1e-18, det, np.inf)
        dx = np.empty_like(g)
        dx[:, 0] = -(Hd[:, 1, 1] * g[:, 0] - Hd[:, 0, 1] * g[:, 1]) / det
        dx[:, 1] = -(Hd[:, 0, 0] * g[:, 1] - Hd[:, 1, 0] * g[:, 0]) / det
        xn = x + dx
        rn, Jn = resid(xn)
        better = wcost(rn, w, xn) <= wcost(r, w, x)
        x = np.where(better[:, None], xn, x)
        r = np.where(better[:, None], rn, r)
        J = np.where(better[:, None, None], Jn, J)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        converged = np.abs(dx).max(axis=1) < 1e-4
        if converged.all():
            break
    w = irls_weights(r, loss, f_scale) * mask
    H, _ = normal(r, J, w, x)
    det = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    tr = H[:, 0, 0] + H[:, 1, 1]
    wellcond = det > 1e-8 * np.maximum(tr, 1e-300) ** 2
    inv = np.zeros_like(H)
    safe = np.where(wellcond, det, 1.0)
    inv[:, 0, 0], inv[:, 1, 1] = H[:, 1, 1] / safe, H[:, 0, 0] / safe
    inv[:, 0, 1] = inv[:, 1, 0] = -H[:, 0, 1] / safe
    cnt = mask.sum(-1)
    rms = np.sqrt((r * r).sum(-1) / np.maximum(cnt, 1))
    ok = converged & wellcond & (cnt >= 2) & np.all(np.isfinite(x), axis=1)
    srt = np.sort(np.where(mask, np.abs(r), np.inf), axis=1)
    mid = np.maximum(cnt - 1, 0) // 2
    med = np.where(cnt > 0, srt[np.arange(L), mid], np.inf)
    ok &= med <= max_rms_sigma * sigma_m
    if loss == "linear":
        ok &= rms <= max_rms_sigma * sigma_m
    cov = sigma_m ** 2 * inv
    cov[~wellcond] = np.inf
    pos = np.concatenate([x, np.asarray(z, float)[:, None]], axis=1)
    return pos, cov, ok, rms


def _active_frame_reference(R, prior, z, *, loss="linear", f_scale=0.2, sigma_m=0.15, iters=15,
                            max_rms_sigma=6.0, prior_sigma_m=None):
    k = R.shape[0]
    nparam = 1 + 2 * (k - 2)
    a_all, b_all = np.triu_indices(k, 1)
    col = -np.ones((k, 2), int)
    col[1, 0] = 0
    col[2:] = np.arange(1, nparam).reshape(k - 2, 2)
    M = np.zeros((2, k, nparam))
    for a in range(k):
        for c in range(2):
            if col[a, c] >= 0:
                M[c, a, col[a, c]] = 1.0
    gx_all, gy_all = M[0, a_all] - M[0, b_all], M[1, a_all] - M[1, b_all]
    rr = R[a_all, b_all]
    m = np.isfinite(rr)
    a_idx, b_idx, rr = a_all[m], b_all[m], rr[m]
    dz2 = (z[a_idx] - z[b_idx]) ** 2

    def unpack(th):
        P = np.zeros((k, 2))
        P[1, 0] = th[0]
        P[2:] = th[1:].reshape(k - 2, 2)
        return P

    th = np.concatenate([[prior[1, 0]], prior[2:, :2].reshape(-1)])
    Gx, Gy = gx_all[m], gy_all[m]

    def resid(t):
        P = unpack(t)
        v = P[a_idx] - P[b_idx]
        d = np.sqrt((v * v).sum(-1) + dz2)
        dd = np.maximum(d, 1e-9)
        return d - rr, (v[:, 0] / dd)[:, None] * Gx + (v[:, 1] / dd)[:, None] * Gy

    th0 = th.copy()
    wp = 0.0 if prior_sigma_m is None else (sigma_m / prior_sigma_m) ** 2

    def wcost(r, w, t):
        return float((w * r * r).sum() + wp * ((t - th0) ** 2).sum())

    r, J = resid(th)
    lam = 1e-3
    converged = False
    wpI = wp * np.eye(nparam)
    diag = np.arange(nparam)
    for _ in range(iters):
        w = irls_weights(r, loss, f_scale)
        H = (J * w[:, None]).T @ J + wpI
        g = J.T @ (w * r) + wp * (th - th0)
        Hd = H.copy()
        Hd[diag, diag] += lam * (H[diag, diag] + 1e-12)
        try:
            dth = -np.linalg.solve(Hd, g)
        except np.linalg.LinAlgError:
            break
        tn = th + dth
        rn, Jn = resid(tn)
        if wcost(rn, w, tn) <= wcost(r, w, th):
            th, r, J = tn, rn, Jn
            lam *= 0.3
        else:
            lam *= 10.0
        if np.abs(dth).max() < 1e-4:
            converged = True
            break
    w = irls_weights(r, loss, f_scale)
    H = (J * w[:, None]).T @ J + wpI
    P = unpack(th)
    pos = np.concatenate([P, z[:, None]], axis=1)
    cov = np.full((k, 2, 2), np.inf)
    cov[0] = 0.0
    ok = np.zeros(k, bool)
    ev = np.linalg.eigvalsh(H)
    good = converged and ev[0] > 1e-8 * max(ev[-1], 1e-300) and P[1, 0] > 0
    rms_all = float(np.sqrt(np.mean(r * r))) if len(r) else float("inf")
    med = float(np.median(np.abs(r))) if len(r) else float("inf")
    plausible = med <= max_rms_sigma * sigma_m and (loss != "linear" or rms_all <= max_rms_sigma * sigma_m)
    deg = np.bincount(np.concatenate([a_idx, b_idx]), minlength=k)
    if good and plausible:
        inv = np.linalg.inv(H) * sigma_m ** 2
        ok[:] = True
        cov[1] = np.diag([inv[0, 0], 0.0])
        for a in range(2, k):
            cov[a] = inv[2 * a - 3:2 * a - 1, 2 * a - 3:2 * a - 1]
            ok[a] = deg[a] >= 3 or k == 3
        ok[1] = deg[1] >= 1
    return pos, cov, ok, np.full(k, rms_all)


def _same_bytes(res, ref) -> bool:
    return all(np.asarray(a).dtype == np.asarray(b).dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()
               for a, b in zip((res.pos, res.cov_xy, res.ok, res.rms), ref))


_losses = st.sampled_from(["linear", "soft_l1", "huber", "cauchy"])
_priors = st.sampled_from([None, 0.1, 0.5])


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 6), st.integers(1, 6), _losses, _priors, st.floats(0.0, 0.3))
def test_tdoa_batch_bit_identical_to_reference(seed, k, L, loss, prior, p_missing):
    rng = np.random.default_rng(seed)
    A = np.column_stack([rng.uniform(-1, 5, (k, 2)), rng.uniform(0, 0.3, k)])
    pairs = np.array([(i, j) for i in range(k) for j in range(i + 1, k)])
    X = rng.uniform(-1, 5, (L, 2))
    z = rng.uniform(0, 0.3, L)
    dist = np.sqrt(((X[:, None, :] - A[None, :, :2]) ** 2).sum(-1) + (z[:, None] - A[None, :, 2]) ** 2)
    D = dist[:, pairs[:, 1]] - dist[:, pairs[:, 0]] + rng.normal(0, 0.05, (L, len(pairs)))
    D[rng.random(D.shape) < p_missing] = np.nan
    x0 = X + rng.normal(0, 0.1, X.shape)
    kw = dict(loss=loss, f_scale=0.1, sigma_m=0.05, prior_sigma_m=prior)
    assert _same_bytes(tdoa_batch(A, pairs, D, x0, z, **kw), _tdoa_batch_reference(A, pairs, D, x0, z, **kw))


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 7), _losses, _priors, st.floats(0.0, 0.3))
def test_active_frame_bit_identical_to_reference(seed, k, loss, prior, p_missing):
    rng = np.random.default_rng(seed)
    P = np.zeros((k, 3))
    P[1, 0] = rng.uniform(1, 4)
    P[2:, :2] = rng.uniform(-1, 5, (k - 2, 2))
    P[:, 2] = rng.uniform(0, 0.3, k)
    d = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1)) + rng.normal(0, 0.05, (k, k))
    d = (d + d.T) / 2
    gone = np.triu(rng.random((k, k)) < p_missing, 1)
    d[gone | gone.T] = np.nan
    np.fill_diagonal(d, np.nan)
    prior_pos = P + rng.normal(0, 0.1, P.shape) * np.array([0, 1, 0])[None, :].clip(0, 1)
    prior_pos[2:, :2] += rng.normal(0, 0.1, (k - 2, 2))
    kw = dict(loss=loss, f_scale=0.2, sigma_m=0.15, prior_sigma_m=prior)
    got = active_frame_gn(d, prior_pos, P[:, 2], **kw)
    assert _same_bytes(got, _active_frame_reference(d, prior_pos, P[:, 2], **kw))
