"""Compiled (numba) core of the stereo stage: the line Jacobian, the parameter update and the chord
Gauss-Newton loop of :func:`stereo.adjust.adjust_line`, the estimator's whole line solution from its seed
points (:func:`line_from_points`, :func:`line_summary`, :func:`line_shifted`), the band-centre correction
(:func:`band_half_length`, :func:`band_points`, :func:`band_xy`), whitening, residual and the uniformity GLS:
a few calls per frame instead of ~150 small numpy calls.

The formulas are those documented in :mod:`stereo.adjust` and :mod:`stereo.estimator` (parametrisation,
whitening, gain); the public functions there wrap these kernels, so the finite-difference and Monte-Carlo
tests of ``tests/stereo/test_adjust.py`` exercise this code. Compiled code is cached next to this file.
:mod:`stereo._reference` holds a plain-numpy reference of every kernel here, compared with it on the inputs of
rendered frames by ``tests/stereo/test_kernels_reference.py`` (also run without JIT: ``tests/test_kernels_without_jit.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def basis(D):  # pragma: no cover - compiled
    """Two unit vectors ``e1, e2`` orthogonal to the unit vector ``D`` (and to each other), (3,) each."""
    e1 = np.empty(3)
    if abs(D[0]) < 0.9:  # e1 = D x (1, 0, 0)
        e1[0], e1[1], e1[2] = 0.0, D[2], -D[1]
    else:  # e1 = D x (0, 1, 0)
        e1[0], e1[1], e1[2] = -D[2], 0.0, D[0]
    ne = math.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    e1 /= ne
    e2 = np.empty(3)
    e2[0] = D[1] * e1[2] - D[2] * e1[1]
    e2[1] = D[2] * e1[0] - D[0] * e1[2]
    e2[2] = D[0] * e1[1] - D[1] * e1[0]
    return e1, e2


@njit(cache=True, nogil=True)
def predict(R, t, P0, D, s):  # pragma: no cover - compiled
    """Normalised projections ``(x_l, y_l, x_r, y_r)`` (N, 4) of the markers ``P0 + s_k D``."""
    n = s.size
    pred = np.empty((n, 4))
    for k in range(n):
        X0 = P0[0] + s[k] * D[0]
        X1 = P0[1] + s[k] * D[1]
        X2 = P0[2] + s[k] * D[2]
        pred[k, 0] = X0 / X2
        pred[k, 1] = X1 / X2
        r0 = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2 + t[0]
        r1 = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2 + t[1]
        r2 = R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2 + t[2]
        pred[k, 2] = r0 / r2
        pred[k, 3] = r1 / r2
    return pred


@njit(cache=True, nogil=True)
def line_jacobian(R, t, P0, D, s):  # pragma: no cover - compiled
    """``(pred (N, 4), J (N, 4, 4 + N), e1, e2)``: see :func:`stereo.adjust.line_jacobian`."""
    n = s.size
    e1, e2 = basis(D)
    pred = predict(R, t, P0, D, s)
    J = np.zeros((n, 4, 4 + n))
    Jp = np.zeros((4, 3))
    for k in range(n):
        X = P0 + s[k] * D
        iz = 1.0 / X[2]
        Jp[0, 0] = iz
        Jp[0, 1] = 0.0
        Jp[0, 2] = -pred[k, 0] * iz
        Jp[1, 0] = 0.0
        Jp[1, 1] = iz
        Jp[1, 2] = -pred[k, 1] * iz
        Xr2 = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
        izr = 1.0 / Xr2
        # right view: d(xy_r)/dXr @ R
        for c in range(3):
            Jp[2, c] = izr * R[0, c] - pred[k, 2] * izr * R[2, c]
            Jp[3, c] = izr * R[1, c] - pred[k, 3] * izr * R[2, c]
        for r in range(4):
            a = Jp[r, 0] * e1[0] + Jp[r, 1] * e1[1] + Jp[r, 2] * e1[2]
            b = Jp[r, 0] * e2[0] + Jp[r, 1] * e2[1] + Jp[r, 2] * e2[2]
            J[k, r, 0] = a
            J[k, r, 1] = b
            J[k, r, 2] = a * s[k]
            J[k, r, 3] = b * s[k]
            J[k, r, 4 + k] = Jp[r, 0] * D[0] + Jp[r, 1] * D[1] + Jp[r, 2] * D[2]
    return pred, J, e1, e2


@njit(cache=True, nogil=True)
def apply_step(P0, D, s, step):  # pragma: no cover - compiled
    """The update of :func:`stereo.adjust.adjust_line`'s parametrisation: ``(P0, D, s)`` after ``step``."""
    e1, e2 = basis(D)
    P = P0 + step[0] * e1 + step[1] * e2
    Dn = D + step[2] * e1 + step[3] * e2
    nd = math.sqrt(Dn[0] * Dn[0] + Dn[1] * Dn[1] + Dn[2] * Dn[2])
    Du = Dn / nd
    s2 = (s + step[4:]) * nd
    shift = P[0] * Du[0] + P[1] * Du[1] + P[2] * Du[2]  # keep P0 the point nearest the left camera centre
    return P - shift * Du, Du, s2 + shift


@njit(cache=True, nogil=True)
def adjust_line(R, t, P0, D, s, xy_left, xy_right, S_left, S_right, n_iter, tol, relin):  # pragma: no cover
    """Chord Gauss-Newton of :func:`stereo.adjust.adjust_line` (observations (N, 2) and whitening (N, 2, 2)
    per view). Returns ``(P0, D, s, cov (P, P), gain (P, N, 4))`` with ``P = 4 + N``."""
    n = s.size
    obs = np.empty((n, 4))
    S = np.zeros((n, 4, 4))
    for k in range(n):
        obs[k, 0], obs[k, 1] = xy_left[k, 0], xy_left[k, 1]
        obs[k, 2], obs[k, 3] = xy_right[k, 0], xy_right[k, 1]
        for a in range(2):
            for b in range(2):
                S[k, a, b] = S_left[k, a, b]
                S[k, 2 + a, 2 + b] = S_right[k, a, b]
    P = 4 + n
    cov = np.zeros((P, P))
    gain = np.zeros((P, n, 4))
    G = np.zeros((P, 4 * n))
    need = True
    for _ in range(max(n_iter, 1)):
        if need:
            pred, J, _, _ = line_jacobian(R, t, P0, D, s)
            Jw = np.empty((n, 4, P))
            for k in range(n):
                Jw[k] = S[k] @ J[k]
            Jf = Jw.reshape(4 * n, P)
            cov = np.linalg.inv(Jf.T @ Jf)
            for k in range(n):
                gk = cov @ (Jw[k].T @ S[k])  # (P, 4)
                gain[:, k, :] = gk
            G = gain.reshape(P, 4 * n).copy()
            need = False
        else:
            pred = predict(R, t, P0, D, s)
        r = (pred - obs).reshape(4 * n)
        step = -(G @ r)
        P0, D, s = apply_step(P0, D, s, step)
        big = 0.0
        for v in step:
            big = max(big, abs(v))
        if big < tol:
            break
        if big > relin:
            need = True
    return P0, D, s, cov, gain


@njit(cache=True, nogil=True)
def whitening(dq_dxy, d, sigma_along, sigma_perp):  # pragma: no cover - compiled
    """``S_k = diag(1/sa_k, 1/sp_k) [d_k; n_k] dq/dxy_k`` (N, 2, 2), ``d`` (N, 2) unit, ``n = (-d_y, d_x)``;
    see :func:`stereo.adjust.whitening`."""
    n = dq_dxy.shape[0]
    S = np.empty((n, 2, 2))
    for k in range(n):
        dx, dy = d[k, 0], d[k, 1]
        b00, b01 = dx / sigma_along[k], dy / sigma_along[k]
        b10, b11 = -dy / sigma_perp[k], dx / sigma_perp[k]
        for c in range(2):
            S[k, 0, c] = b00 * dq_dxy[k, 0, c] + b01 * dq_dxy[k, 1, c]
            S[k, 1, c] = b10 * dq_dxy[k, 0, c] + b11 * dq_dxy[k, 1, c]
    return S


@njit(cache=True, nogil=True)
def image_scale(dq_dxy, X, D):  # pragma: no cover - compiled
    """Image length (px) per mm along the unit direction ``D`` at points ``X`` (N, 3) of one camera's frame:
    ``|dq/dxy dxy/dX D|`` per point (pinhole Jacobian of ``xy = (x/z, y/z)``, then the lens Jacobian)."""
    n = X.shape[0]
    out = np.empty(n)
    for k in range(n):
        iz = 1.0 / X[k, 2]
        gx = iz * D[0] - X[k, 0] * iz * iz * D[2]
        gy = iz * D[1] - X[k, 1] * iz * iz * D[2]
        a = dq_dxy[k, 0, 0] * gx + dq_dxy[k, 0, 1] * gy
        b = dq_dxy[k, 1, 0] * gx + dq_dxy[k, 1, 1] * gy
        out[k] = math.sqrt(a * a + b * b)
    return out


@njit(cache=True, nogil=True)
def solve2(A, b):  # pragma: no cover - compiled
    """``x_k = A_k^-1 b_k`` for (N, 2, 2) ``A`` and (N, 2) ``b`` (Cramer's rule)."""
    n = A.shape[0]
    x = np.empty((n, 2))
    for k in range(n):
        det = A[k, 0, 0] * A[k, 1, 1] - A[k, 0, 1] * A[k, 1, 0]
        x[k, 0] = (A[k, 1, 1] * b[k, 0] - A[k, 0, 1] * b[k, 1]) / det
        x[k, 1] = (A[k, 0, 0] * b[k, 1] - A[k, 1, 0] * b[k, 0]) / det
    return x


@njit(cache=True, nogil=True)
def residual_rms_px(R, t, X, xyl, xyr, Jql, Jqr):  # pragma: no cover - compiled
    """RMS over the markers of both views of the reprojection residual (px, through the lens Jacobians)."""
    n = X.shape[0]
    ss = 0.0
    for k in range(n):
        ex = X[k, 0] / X[k, 2] - xyl[k, 0]
        ey = X[k, 1] / X[k, 2] - xyl[k, 1]
        a = Jql[k, 0, 0] * ex + Jql[k, 0, 1] * ey
        b = Jql[k, 1, 0] * ex + Jql[k, 1, 1] * ey
        ss += a * a + b * b
        r0 = R[0, 0] * X[k, 0] + R[0, 1] * X[k, 1] + R[0, 2] * X[k, 2] + t[0]
        r1 = R[1, 0] * X[k, 0] + R[1, 1] * X[k, 1] + R[1, 2] * X[k, 2] + t[1]
        r2 = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
        ex = r0 / r2 - xyr[k, 0]
        ey = r1 / r2 - xyr[k, 1]
        a = Jqr[k, 0, 0] * ex + Jqr[k, 0, 1] * ey
        b = Jqr[k, 1, 0] * ex + Jqr[k, 1, 1] * ey
        ss += a * a + b * b
    return math.sqrt(ss / (2 * n))


@njit(cache=True, nogil=True)
def planes_sin(P0, D, c_right):  # pragma: no cover - compiled
    """Sine of the angle between the planes through the line ``P0 + s D`` and each camera centre (the left
    one at the origin, the right one at ``c_right``): the conditioning of the two-plane intersection."""
    nl = np.array([P0[1] * D[2] - P0[2] * D[1], P0[2] * D[0] - P0[0] * D[2], P0[0] * D[1] - P0[1] * D[0]])
    Q = P0 - c_right
    nr = np.array([Q[1] * D[2] - Q[2] * D[1], Q[2] * D[0] - Q[0] * D[2], Q[0] * D[1] - Q[1] * D[0]])
    x0 = nl[1] * nr[2] - nl[2] * nr[1]
    x1 = nl[2] * nr[0] - nl[0] * nr[2]
    x2 = nl[0] * nr[1] - nl[1] * nr[0]
    den = max((nl[0] * nl[0] + nl[1] * nl[1] + nl[2] * nl[2]) * (nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2]),
              1e-300)
    return math.sqrt((x0 * x0 + x1 * x1 + x2 * x2) / den)


@njit(cache=True, nogil=True)
def affine_gls(s, r, C):  # pragma: no cover - compiled
    """Generalised least squares ``s ~ a + b r`` with covariance ``C`` of ``s``: residuals ``e`` and
    ``chi2 = e^T C^-1 e``."""
    m = s.size
    Ci = np.linalg.inv(C)
    A = np.ones((m, 2))
    A[:, 1] = r
    CiA = Ci @ A
    cov_beta = np.linalg.inv(A.T @ CiA)
    beta = cov_beta @ (CiA.T @ s)
    e = s - A @ beta
    return beta, cov_beta, e, float(e @ (Ci @ e))


@njit(cache=True, nogil=True)
def line_from_points(R, t, c_right, X_seed, xy_left, xy_right, S_left, S_right, n_iter, tol, relin):  # pragma: no cover
    """The estimator's line solution from seed points ``X_seed`` (M, 3): the chord's direction through their
    centroid, its point nearest the left camera centre, the seed abscissae, then :func:`adjust_line`; with the
    plane conditioning and :func:`line_summary`. Returns ``(P0, D, s, cov, gain, sin_angle, X, in_front,
    var_chord, seg_var)``."""
    m = X_seed.shape[0]
    u = X_seed[m - 1] - X_seed[0]
    D = u / math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    c = np.zeros(3)
    for k in range(m):
        c += X_seed[k]
    c /= m
    P0 = c - (c[0] * D[0] + c[1] * D[1] + c[2] * D[2]) * D
    D = D / math.sqrt(D[0] * D[0] + D[1] * D[1] + D[2] * D[2])  # adjust.adjust_line normalises again
    s0 = np.empty(m)
    for k in range(m):
        s0[k] = (X_seed[k, 0] - P0[0]) * D[0] + (X_seed[k, 1] - P0[1]) * D[1] + (X_seed[k, 2] - P0[2]) * D[2]
    P0, D, s, cov, gain = adjust_line(R, t, P0, D, s0, xy_left, xy_right, S_left, S_right, n_iter, tol, relin)
    sin_a = planes_sin(P0, D, c_right)
    X, in_front, var_chord, seg_var = line_summary(R, t, P0, D, s, cov)
    return P0, D, s, cov, gain, sin_a, X, in_front, var_chord, seg_var


@njit(cache=True, nogil=True)
def line_summary(R, t, P0, D, s, cov):  # pragma: no cover - compiled
    """Markers ``X = P0 + s D`` (M, 3), whether all are in front of both cameras, the variance of the outermost
    chord and of each segment (mm^2) from the abscissae's covariance ``cov[4:, 4:]``."""
    m = s.size
    X = np.empty((m, 3))
    in_front = True
    for k in range(m):
        for a in range(3):
            X[k, a] = P0[a] + s[k] * D[a]
        zr = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
        if not (X[k, 2] > 0.0 and zr > 0.0):
            in_front = False
    o = 4
    var_chord = cov[o, o] + cov[o + m - 1, o + m - 1] - 2.0 * cov[o, o + m - 1]
    seg_var = np.empty(m - 1)
    for k in range(m - 1):
        seg_var[k] = cov[o + k, o + k] + cov[o + k + 1, o + k + 1] - 2.0 * cov[o + k, o + k + 1]
    return X, in_front, var_chord, seg_var


@njit(cache=True, nogil=True)
def line_shifted(P0, D, s, gain, d_left, d_right):  # pragma: no cover - compiled
    """``(P0, D, s)`` for observations moved by ``d_left``, ``d_right`` (M, 2): first order through ``gain``
    (P, M, 4); :meth:`stereo.adjust.LineSolution.shifted`."""
    p, m = gain.shape[0], gain.shape[1]
    step = np.zeros(p)
    for i in range(p):
        acc = 0.0
        for k in range(m):
            acc += (gain[i, k, 0] * d_left[k, 0] + gain[i, k, 1] * d_left[k, 1]
                    + gain[i, k, 2] * d_right[k, 0] + gain[i, k, 3] * d_right[k, 1])
        step[i] = acc
    return apply_step(P0, D, s, step)


@njit(cache=True, nogil=True)
def band_half_length(R, t, X, D, dq_dxy_left, dq_dxy_right, len_left, len_right):  # pragma: no cover - compiled
    """Half the 3D marker band length (mm): the median over markers and views of the tracker's image band
    lengths (px) over the local image scale (px per mm along the suture, :func:`image_scale`); NaN when no
    length is usable. Also the markers and the direction in the right camera's frame."""
    m = X.shape[0]
    Xr = np.empty((m, 3))
    for k in range(m):
        for a in range(3):
            Xr[k, a] = R[a, 0] * X[k, 0] + R[a, 1] * X[k, 1] + R[a, 2] * X[k, 2] + t[a]
    Dr = R @ D
    sl = image_scale(dq_dxy_left, X, D)
    sr = image_scale(dq_dxy_right, Xr, Dr)
    ell = np.empty(2 * m)
    n = 0
    for k in range(m):
        v = len_left[k] / sl[k]
        if math.isfinite(v) and v > 0.0:
            ell[n] = v
            n += 1
    for k in range(m):
        v = len_right[k] / sr[k]
        if math.isfinite(v) and v > 0.0:
            ell[n] = v
            n += 1
    if n == 0:
        return np.nan, Xr, Dr
    e = np.sort(ell[:n])
    h = n // 2
    med = e[h] if n % 2 else 0.5 * (e[h - 1] + e[h])
    return 0.5 * med, Xr, Dr


@njit(cache=True, nogil=True)
def band_points(X, D, h):  # pragma: no cover - compiled
    """The band ends and centres ``[X - h D; X + h D; X]`` (3M, 3) of markers ``X`` along ``D``."""
    m = X.shape[0]
    P = np.empty((3 * m, 3))
    for k in range(m):
        for a in range(3):
            P[k, a] = X[k, a] - h * D[a]
            P[m + k, a] = X[k, a] + h * D[a]
            P[2 * m + k, a] = X[k, a]
    return P


@njit(cache=True, nogil=True)
def band_xy(q, dq_dxy):  # pragma: no cover - compiled
    """Normalised-coordinate correction of each band centre from the projections ``q`` (3M, 2) of
    :func:`band_points`: ``dq/dxy^-1 ((q_- + q_+) / 2 - q_0)``."""
    m = q.shape[0] // 3
    b = np.empty((m, 2))
    for k in range(m):
        for a in range(2):
            b[k, a] = 0.5 * (q[k, a] + q[m + k, a]) - q[2 * m + k, a]
    return solve2(dq_dxy, b)


@njit(cache=True, nogil=True)
def epipolar_px(E, f_px, xy_left, xy_right):  # pragma: no cover - compiled
    """Distance (px) of each right observation (N, 2) from the epipolar line ``E (x_l, y_l, 1)`` of its left
    one, scaled by ``f_px``: :func:`stereo.geometry.epipolar_distance_px`."""
    n = xy_left.shape[0]
    out = np.empty(n)
    for k in range(n):
        x, y = xy_left[k, 0], xy_left[k, 1]
        a = E[0, 0] * x + E[0, 1] * y + E[0, 2]
        b = E[1, 0] * x + E[1, 1] * y + E[1, 2]
        c = E[2, 0] * x + E[2, 1] * y + E[2, 2]
        num = abs(a * xy_right[k, 0] + b * xy_right[k, 1] + c)
        out[k] = f_px * num / max(math.hypot(a, b), 1e-300)
    return out


@njit(cache=True, nogil=True)
def segment_lengths(X):  # pragma: no cover - compiled
    """Lengths (M-1,) of the segments between consecutive points ``X`` (M, 3), and their sum (mm)."""
    m = X.shape[0]
    seg = np.empty(max(m - 1, 0))
    total = 0.0
    for k in range(m - 1):
        dx, dy, dz = X[k + 1, 0] - X[k, 0], X[k + 1, 1] - X[k, 1], X[k + 1, 2] - X[k, 2]
        seg[k] = math.sqrt(dx * dx + dy * dy + dz * dz)
        total += seg[k]
    return seg, total


@njit(cache=True, nogil=True)
def prior_pairs_gate(ids_left, ids_right, prior_left, prior_right, E, f_px, xy_left, xy_right, sigma_left,
                     sigma_right, n_sigma, floor_px):  # pragma: no cover - compiled
    """The previous frame's pairing (``prior_left[k] <-> prior_right[k]`` identities) applied to this frame's
    markers: the index pairs ``(il, ir)`` in left order, whether the right indices strictly increase (or all
    decrease; gaps are markers hidden in one view), and whether every pair passes the epipolar gate
    ``floor + n_sigma hypot(sigma_l, sigma_r)`` (:func:`epipolar_px`). Returns ``(il, ir, monotone, gate_ok, d_px)``."""
    nl, nr, npr = ids_left.size, ids_right.size, prior_left.size
    il = np.empty(nl, dtype=np.int64)
    ir = np.empty(nl, dtype=np.int64)
    m = 0
    for i in range(nl):
        want, found = 0, False
        for k in range(npr):
            if prior_left[k] == ids_left[i]:
                want, found = prior_right[k], True
                break
        if not found:
            continue
        for j in range(nr):
            if ids_right[j] == want:
                il[m] = i
                ir[m] = j
                m += 1
                break
    il, ir = il[:m].copy(), ir[:m].copy()
    up = True
    down = True
    for k in range(m - 1):
        step = ir[k + 1] - ir[k]
        up = up and step >= 1     # markers hidden in one view (stable identities) leave gaps
        down = down and step <= -1
    xl = np.empty((m, 2))
    xr = np.empty((m, 2))
    for k in range(m):
        xl[k] = xy_left[il[k]]
        xr[k] = xy_right[ir[k]]
    d_px = epipolar_px(E, f_px, xl, xr)
    gate_ok = True
    for k in range(m):
        thr = floor_px + n_sigma * math.hypot(sigma_left[il[k]], sigma_right[ir[k]])
        if not d_px[k] < thr:
            gate_ok = False
    return il, ir, up or down, gate_ok, d_px


@njit(cache=True, nogil=True)
def marker_whitening(dq_dxy, d, sigma_px, sigma_floor, perp_floor, perp_fixed, extra):  # pragma: no cover
    """The estimator's whitening of each marker (:func:`whitening`) from the tracker's ``sigma_px``: along the
    suture ``hypot(max(sigma, sigma_floor), extra)``, across it ``hypot(perp_fixed or max(sigma, sigma_floor,
    perp_floor), extra)`` (``perp_fixed`` <= 0: none); ``d`` (2,) the unit image direction."""
    n = sigma_px.size
    sa = np.empty(n)
    sp = np.empty(n)
    dd = np.empty((n, 2))
    for k in range(n):
        s = max(sigma_px[k], sigma_floor)
        sa[k] = math.hypot(s, extra)
        sp[k] = math.hypot(perp_fixed if perp_fixed > 0 else max(s, perp_floor), extra)
        dd[k, 0], dd[k, 1] = d[0], d[1]
    return whitening(dq_dxy, dd, sa, sp)


@njit(cache=True, nogil=True)
def whitened_chi2(R, t, X, xyl, xyr, S_left, S_right):  # pragma: no cover - compiled
    """Chi-square of the whitened reprojection residuals of markers ``X`` (M, 3) in both views (whitening
    ``S`` (M, 2, 2) per view, normalised coordinates), and each marker's share (M,)."""
    n = X.shape[0]
    per = np.zeros(n)
    for k in range(n):
        ex = X[k, 0] / X[k, 2] - xyl[k, 0]
        ey = X[k, 1] / X[k, 2] - xyl[k, 1]
        a = S_left[k, 0, 0] * ex + S_left[k, 0, 1] * ey
        b = S_left[k, 1, 0] * ex + S_left[k, 1, 1] * ey
        c2 = a * a + b * b
        r0 = R[0, 0] * X[k, 0] + R[0, 1] * X[k, 1] + R[0, 2] * X[k, 2] + t[0]
        r1 = R[1, 0] * X[k, 0] + R[1, 1] * X[k, 1] + R[1, 2] * X[k, 2] + t[1]
        r2 = R[2, 0] * X[k, 0] + R[2, 1] * X[k, 1] + R[2, 2] * X[k, 2] + t[2]
        ex = r0 / r2 - xyr[k, 0]
        ey = r1 / r2 - xyr[k, 1]
        a = S_right[k, 0, 0] * ex + S_right[k, 0, 1] * ey
        b = S_right[k, 1, 0] * ex + S_right[k, 1, 1] * ey
        per[k] = c2 + a * a + b * b
    return per.sum(), per
