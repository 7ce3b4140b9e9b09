"""Plain-numpy references of the compiled stereo kernels (:mod:`stereo._kernels`): the same formulas written with
array operations (cross products, ``einsum``, ``np.linalg.solve`` / ``lstsq`` / Cholesky instead of the kernels'
explicit loops, Cramer's rule and inverses), one function per kernel with the kernel's name, arguments and
results. For the tests that compare the two on the inputs the estimator really gives them
(``tests/stereo/test_kernels_reference.py``); not used on the per-frame path.

Frames, units and names: ``docs/conventions.md``; the parametrisation of the line solver: :mod:`stereo.adjust`.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "basis", "predict", "line_jacobian", "apply_step", "adjust_line", "whitening", "image_scale", "solve2",
    "residual_rms_px", "planes_sin", "affine_gls", "line_from_points", "line_summary", "line_shifted",
    "band_half_length", "band_points", "band_xy", "epipolar_px", "segment_lengths", "prior_pairs_gate",
    "marker_whitening", "whitened_chi2",
]


def _pinhole(X):
    """Normalised projections ``(x/z, y/z)`` (N, 2) of points ``X`` (N, 3) and their Jacobians (N, 2, 3)."""
    iz = 1.0 / X[:, 2]
    xy = X[:, :2] * iz[:, None]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = iz
    J[:, :, 2] = -xy * iz[:, None]
    return xy, J


def basis(D):
    """:func:`stereo._kernels.basis`: ``e1 = D x a / |D x a|`` (``a`` the x axis, or y when D is near it),
    ``e2 = D x e1``."""
    D = np.asarray(D, dtype=np.float64)
    a = np.array([1.0, 0.0, 0.0]) if abs(D[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(D, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(D, e1)


def predict(R, t, P0, D, s):
    """:func:`stereo._kernels.predict`: ``(x_l, y_l, x_r, y_r)`` (N, 4) of ``P0 + s_k D``."""
    X = P0[None, :] + np.asarray(s)[:, None] * D[None, :]
    return np.concatenate([_pinhole(X)[0], _pinhole(X @ R.T + t)[0]], axis=1)


def line_jacobian(R, t, P0, D, s):
    """:func:`stereo._kernels.line_jacobian`: the chain rule ``d pred / d theta = d pred / dX dX / d theta``."""
    n = len(s)
    e1, e2 = basis(D)
    X = P0[None, :] + s[:, None] * D[None, :]
    _, Jl = _pinhole(X)
    _, Jr = _pinhole(X @ R.T + t)
    Jp = np.concatenate([Jl, Jr @ R], axis=1)  # (N, 4, 3): d pred_k / d X_k
    J = np.zeros((n, 4, 4 + n))
    J[:, :, 0], J[:, :, 1] = Jp @ e1, Jp @ e2
    J[:, :, 2], J[:, :, 3] = (Jp @ e1) * s[:, None], (Jp @ e2) * s[:, None]
    J[np.arange(n), :, 4 + np.arange(n)] = Jp @ D
    return predict(R, t, P0, D, s), J, e1, e2


def apply_step(P0, D, s, step):
    """:func:`stereo._kernels.apply_step`."""
    e1, e2 = basis(D)
    P = P0 + step[0] * e1 + step[1] * e2
    Dn = D + step[2] * e1 + step[3] * e2
    nd = float(np.linalg.norm(Dn))
    Du = Dn / nd
    shift = float(P @ Du)
    return P - shift * Du, Du, (s + step[4:]) * nd + shift


def _block_diag(S_left, S_right):
    n = len(S_left)
    S = np.zeros((n, 4, 4))
    S[:, :2, :2], S[:, 2:, 2:] = S_left, S_right
    return S


def adjust_line(R, t, P0, D, s, xy_left, xy_right, S_left, S_right, n_iter, tol, relin):
    """:func:`stereo._kernels.adjust_line`: the same chord Gauss-Newton (the gain of the last linearisation is
    kept while the steps are below ``relin``), each step ``-H^-1 J^T S^T S r`` from ``np.linalg.solve``."""
    n = len(s)
    obs = np.concatenate([xy_left, xy_right], axis=1)
    S = _block_diag(S_left, S_right)
    p = 4 + n
    cov, gain = np.zeros((p, p)), np.zeros((p, n, 4))
    need = True
    for _ in range(max(n_iter, 1)):
        if need:
            pred, J, _, _ = line_jacobian(R, t, P0, D, s)
            Jw = S @ J  # (N, 4, P)
            Jf = Jw.reshape(4 * n, p)
            H = Jf.T @ Jf
            cov = np.linalg.inv(H)
            # gain_k = H^-1 Jw_k^T S_k: solved, not multiplied by the inverse
            gain = np.linalg.solve(H, np.einsum("kap,kab->pkb", Jw, S).reshape(p, 4 * n)).reshape(p, n, 4)
            need = False
        else:
            pred = predict(R, t, P0, D, s)
        step = -np.einsum("pka,ka->p", gain, pred - obs)
        P0, D, s = apply_step(P0, D, s, step)
        big = float(np.max(np.abs(step)))
        if big < tol:
            break
        if big > relin:
            need = True
    return P0, D, s, cov, gain


def whitening(dq_dxy, d, sigma_along, sigma_perp):
    """:func:`stereo._kernels.whitening`: ``diag(1/sa, 1/sp) [d; n] dq/dxy``."""
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    B = np.stack([d / sigma_along[:, None], n / sigma_perp[:, None]], axis=1)  # (N, 2, 2)
    return B @ dq_dxy


def image_scale(dq_dxy, X, D):
    """:func:`stereo._kernels.image_scale`: ``|dq/dxy dxy/dX D|`` per point."""
    _, J = _pinhole(X)
    return np.linalg.norm(np.einsum("kij,kj->ki", dq_dxy, J @ D), axis=1)


def solve2(A, b):
    """:func:`stereo._kernels.solve2` by ``np.linalg.solve``."""
    return np.linalg.solve(A, b[..., None])[..., 0]


def residual_rms_px(R, t, X, xyl, xyr, Jql, Jqr):
    """:func:`stereo._kernels.residual_rms_px`."""
    el = np.einsum("kij,kj->ki", Jql, _pinhole(X)[0] - xyl)
    er = np.einsum("kij,kj->ki", Jqr, _pinhole(X @ R.T + t)[0] - xyr)
    return float(np.sqrt((np.sum(el * el) + np.sum(er * er)) / (2 * len(X))))


def planes_sin(P0, D, c_right):
    """:func:`stereo._kernels.planes_sin`: ``|n_l x n_r| / (|n_l| |n_r|)`` of the planes' normals."""
    nl, nr = np.cross(P0, D), np.cross(P0 - c_right, D)
    den = max(float(nl @ nl) * float(nr @ nr), 1e-300)
    c = np.cross(nl, nr)
    return float(np.sqrt(float(c @ c) / den))


def affine_gls(s, r, C):
    """:func:`stereo._kernels.affine_gls`: whitened by the Cholesky factor of ``C``, solved by ``lstsq``."""
    L = np.linalg.cholesky(C)
    A = np.stack([np.ones(len(s)), r], axis=1)
    Aw, sw = np.linalg.solve(L, A), np.linalg.solve(L, s)
    beta = np.linalg.lstsq(Aw, sw, rcond=None)[0]
    cov_beta = np.linalg.inv(Aw.T @ Aw)
    e = s - A @ beta
    ew = np.linalg.solve(L, e)
    return beta, cov_beta, e, float(ew @ ew)


def line_summary(R, t, P0, D, s, cov):
    """:func:`stereo._kernels.line_summary`."""
    X = P0[None, :] + s[:, None] * D[None, :]
    in_front = bool(np.all((X[:, 2] > 0.0) & (X @ R[2] + t[2] > 0.0)))
    C = cov[4:, 4:]
    var_chord = C[0, 0] + C[-1, -1] - 2.0 * C[0, -1]
    d = np.diag(C)
    seg_var = d[:-1] + d[1:] - 2.0 * np.diag(C, 1)
    return X, in_front, var_chord, seg_var


def line_from_points(R, t, c_right, X_seed, xy_left, xy_right, S_left, S_right, n_iter, tol, relin):
    """:func:`stereo._kernels.line_from_points`, from the references above."""
    u = X_seed[-1] - X_seed[0]
    D = u / np.linalg.norm(u)
    c = X_seed.mean(axis=0)
    P0 = c - float(c @ D) * D
    s0 = (X_seed - P0) @ D
    P0, D, s, cov, gain = adjust_line(R, t, P0, D, s0, xy_left, xy_right, S_left, S_right, n_iter, tol, relin)
    X, in_front, var_chord, seg_var = line_summary(R, t, P0, D, s, cov)
    return P0, D, s, cov, gain, planes_sin(P0, D, c_right), X, in_front, var_chord, seg_var


def line_shifted(P0, D, s, gain, d_left, d_right):
    """:func:`stereo._kernels.line_shifted`: ``apply_step`` of ``gain . (d_left, d_right)``."""
    return apply_step(P0, D, s, np.einsum("pka,ka->p", gain, np.concatenate([d_left, d_right], axis=1)))


def band_half_length(R, t, X, D, dq_dxy_left, dq_dxy_right, len_left, len_right):
    """:func:`stereo._kernels.band_half_length`: half the median of the usable image lengths over the scales."""
    Xr, Dr = X @ R.T + t, R @ D
    with np.errstate(divide="ignore", invalid="ignore"):
        ell = np.concatenate([len_left / image_scale(dq_dxy_left, X, D), len_right / image_scale(dq_dxy_right, Xr, Dr)])
    ell = ell[np.isfinite(ell) & (ell > 0.0)]
    return (0.5 * float(np.median(ell)) if ell.size else np.nan), Xr, Dr


def band_points(X, D, h):
    """:func:`stereo._kernels.band_points`."""
    return np.concatenate([X - h * D, X + h * D, X], axis=0)


def band_xy(q, dq_dxy):
    """:func:`stereo._kernels.band_xy`."""
    q_minus, q_plus, q0 = np.split(q, 3)
    return solve2(dq_dxy, 0.5 * (q_minus + q_plus) - q0)


def epipolar_px(E, f_px, xy_left, xy_right):
    """:func:`stereo._kernels.epipolar_px`: ``f |x_r^T E x_l| / |(E x_l)_{0,1}|`` in homogeneous coordinates."""
    hl = np.concatenate([xy_left, np.ones((len(xy_left), 1))], axis=1)
    hr = np.concatenate([xy_right, np.ones((len(xy_right), 1))], axis=1)
    lines = hl @ E.T
    num = np.abs(np.sum(lines * hr, axis=1))
    return f_px * num / np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-300)


def segment_lengths(X):
    """:func:`stereo._kernels.segment_lengths`."""
    seg = np.linalg.norm(np.diff(X, axis=0), axis=1)
    return seg, float(seg.sum())


def prior_pairs_gate(ids_left, ids_right, prior_left, prior_right, E, f_px, xy_left, xy_right, sigma_left,
                     sigma_right, n_sigma, floor_px):
    """:func:`stereo._kernels.prior_pairs_gate` with a dictionary of the previous pairs (the first pair of an
    identity counts) and the first right marker of each identity."""
    prior: dict[int, int] = {}
    for a, b in zip(prior_left.tolist(), prior_right.tolist()):
        prior.setdefault(a, b)
    where_right: dict[int, int] = {}
    for j, k in enumerate(ids_right.tolist()):
        where_right.setdefault(k, j)
    pairs = [(i, where_right[prior[k]]) for i, k in enumerate(ids_left.tolist())
             if k in prior and prior[k] in where_right]
    il = np.array([p[0] for p in pairs], dtype=np.int64)
    ir = np.array([p[1] for p in pairs], dtype=np.int64)
    steps = np.diff(ir)
    monotone = bool(np.all(steps >= 1) or np.all(steps <= -1))
    d_px = epipolar_px(E, f_px, xy_left[il].reshape(-1, 2), xy_right[ir].reshape(-1, 2))
    thr = floor_px + n_sigma * np.hypot(sigma_left[il], sigma_right[ir])
    return il, ir, monotone, bool(np.all(d_px < thr)), d_px


def marker_whitening(dq_dxy, d, sigma_px, sigma_floor, perp_floor, perp_fixed, extra):
    """:func:`stereo._kernels.marker_whitening`."""
    s = np.maximum(sigma_px, sigma_floor)
    perp = np.full_like(s, perp_fixed) if perp_fixed > 0 else np.maximum(s, perp_floor)
    dd = np.broadcast_to(np.asarray(d, dtype=np.float64), (len(s), 2))
    return whitening(dq_dxy, dd, np.hypot(s, extra), np.hypot(perp, extra))


def whitened_chi2(R, t, X, xyl, xyr, S_left, S_right):
    """:func:`stereo._kernels.whitened_chi2`."""
    wl = np.einsum("kij,kj->ki", S_left, _pinhole(X)[0] - xyl)
    wr = np.einsum("kij,kj->ki", S_right, _pinhole(X @ R.T + t)[0] - xyr)
    per = np.sum(wl * wl, axis=1) + np.sum(wr * wr, axis=1)
    return float(per.sum()), per
