"""Compiled (numba) inner loops of a curved thread's tracking (:mod:`mono_core.curve`, issue 11).

Each kernel computes what the array code of :mod:`mono_core._curve_reference` computes (same formulas; the
plain-numpy reference is what the tracker ran before, and ``tests/mono_core/test_curve_kernels.py`` compares the
two on rendered curved frames): the centreline's natural cubic spline of arc length evaluated point by point
(:func:`curve_eval`), the cross-sections along its local normals sampled in one loop (:func:`curve_strip`,
:func:`curve_profile`), the nearest-point projection (:func:`curve_project`) and the ridge tracing beyond a
curve's end (:func:`trace_end`). At ~2 us per numpy call on arrays of a few hundred elements the call overhead,
not the arithmetic, was the cost of a curved frame (~50 ms per view, ~20 spline evaluations and ~30 small
curves built per frame).

Spline layout (as :class:`mono_core.spline.NaturalCubicSpline`): knots ``x`` (K,) strictly increasing (the arc
length of the knot polyline, px), values ``y`` (K, 2) (image points, px), second derivatives ``m`` (K, 2)
(:func:`mono_core.spline.second_derivatives`), K >= 3. Beyond the ends a point continues along the end tangent
(linear extrapolation, :meth:`mono_core.curve.ImageCurve.at`); tangents are those at the clipped arc length.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import ridge_centres


@njit(cache=True, nogil=True)
def _point_tangent(x, y, m, v):  # pragma: no cover - compiled
    """Point (px, py) with linear extrapolation beyond the ends and unit tangent (tx, ty) at arc length ``v``."""
    n = x.size
    L = x[n - 1]
    c = min(max(v, 0.0), L)
    i = np.searchsorted(x, c, side="right") - 1
    if i < 0:
        i = 0
    elif i > n - 2:
        i = n - 2
    h = x[i + 1] - x[i]
    t = c - x[i]
    m0x, m0y, m1x, m1y = m[i, 0], m[i, 1], m[i + 1, 0], m[i + 1, 1]
    bx = (y[i + 1, 0] - y[i, 0]) / h - h * (2.0 * m0x + m1x) / 6.0
    by = (y[i + 1, 1] - y[i, 1]) / h - h * (2.0 * m0y + m1y) / 6.0
    dx3 = (m1x - m0x) / h
    dy3 = (m1y - m0y) / h
    px = y[i, 0] + t * (bx + t * (0.5 * m0x + t * dx3 / 6.0))
    py = y[i, 1] + t * (by + t * (0.5 * m0y + t * dy3 / 6.0))
    gx = bx + t * (m0x + 0.5 * t * dx3)
    gy = by + t * (m0y + 0.5 * t * dy3)
    g = math.sqrt(gx * gx + gy * gy)
    tx, ty = gx / g, gy / g
    beyond = v - c
    if beyond != 0.0:
        px += beyond * tx
        py += beyond * ty
    return px, py, tx, ty


@njit(cache=True, nogil=True)
def curve_eval(x, y, m, sigma):  # pragma: no cover - compiled
    """Points (M, 2) and unit tangents (M, 2) of the spline at arc lengths ``sigma`` (M,) (module docstring)."""
    M = sigma.size
    P = np.empty((M, 2))
    T = np.empty((M, 2))
    for j in range(M):
        px, py, tx, ty = _point_tangent(x, y, m, sigma[j])
        P[j, 0], P[j, 1], T[j, 0], T[j, 1] = px, py, tx, ty
    return P, T


@njit(cache=True, nogil=True)
def _sample(img, channel, x, y, w, h):  # pragma: no cover - compiled
    """Bilinear sample as :func:`mono_core.profile.sample_bilinear` (NaN outside ``[0, W-1] x [0, H-1]``)."""
    if not (x >= 0.0 and y >= 0.0 and x <= w - 1 and y <= h - 1):
        return np.nan
    x = min(x, w - 1.000001)
    y = min(y, h - 1.000001)
    x0 = int(x)
    y0 = int(y)
    fx = x - x0
    fy = y - y0
    v00 = float(img[y0, x0, channel])
    v10 = float(img[y0 + 1, x0, channel])
    top = v00 + fx * (float(img[y0, x0 + 1, channel]) - v00)
    bot = v10 + fx * (float(img[y0 + 1, x0 + 1, channel]) - v10)
    return top + fy * (bot - top)


@njit(cache=True, nogil=True)
def curve_strip(img, channel, invert, x, y, m, sigma, t):  # pragma: no cover - compiled
    """Samples (K, M) of ``img`` (H, W, C) uint8 at arc lengths ``sigma`` (M,) and offsets ``t`` (K,) along the
    local left normals ``(-t_y, t_x)``; ``255 - v`` when ``invert``; NaN outside the image."""
    h, w = img.shape[0], img.shape[1]
    K, M = t.size, sigma.size
    out = np.empty((K, M))
    for j in range(M):
        px, py, tx, ty = _point_tangent(x, y, m, sigma[j])
        nx, ny = -ty, tx
        for k in range(K):
            v = _sample(img, channel, px + t[k] * nx, py + t[k] * ny, w, h)
            out[k, j] = 255.0 - v if invert else v
    return out


@njit(cache=True, nogil=True)
def curve_profile(img, channel, invert, x, y, m, sigma, t):  # pragma: no cover - compiled
    """The mean over the rows of :func:`curve_strip` (M,): NaN where a line leaves the image."""
    strip = curve_strip(img, channel, invert, x, y, m, sigma, t)
    K, M = strip.shape
    out = np.empty(M)
    for j in range(M):
        acc = 0.0
        for k in range(K):
            acc += strip[k, j]
        out[j] = acc / K
    return out


@njit(cache=True, nogil=True)
def curve_project(x, y, m, q):  # pragma: no cover - compiled
    """Arc lengths (N,) of the curve points nearest to ``q`` (N, 2): the nearest knot-segment midpoint, then three
    Newton steps ``s += (q - p(s)) . t(s)``."""
    N = q.shape[0]
    K = x.size
    out = np.empty(N)
    for a in range(N):
        best = np.inf
        jb = 0
        for j in range(K - 1):
            dx = q[a, 0] - 0.5 * (y[j + 1, 0] + y[j, 0])
            dy = q[a, 1] - 0.5 * (y[j + 1, 1] + y[j, 1])
            d = dx * dx + dy * dy
            if d < best:
                best = d
                jb = j
        s = 0.5 * (x[jb] + x[jb + 1])
        for _ in range(3):
            px, py, tx, ty = _point_tangent(x, y, m, s)
            s = s + ((q[a, 0] - px) * tx + (q[a, 1] - py) * ty)
        out[a] = s
    return out


@njit(cache=True, nogil=True)
def trace_end(img, channel, invert, pts, step_px, half_window, R, search_px, height, max_steps, misses, margin_px,
              max_turn):  # pragma: no cover - compiled
    """Extend the knot polyline ``pts`` (n, 2) beyond its LAST knot along the thread's ridge
    (:func:`mono_core.curve.trace`, one end): predict ``step_px`` along the end tangent, a cross-section of
    ``2 R + 1`` samples across it, the ridge centre (:func:`mono_core._kernels.ridge_centres`, within
    ``search_px``); accepted when its height exceeds ``0.5 height`` and the tangent turns by at most
    ``2 max_turn`` (rad); a miss appends the prediction; stop after ``misses`` misses in a row, a sharp turn, or
    within ``margin_px`` of the border. Returns the knots up to the last accepted one ((n', 2))."""
    h, w = img.shape[0], img.shape[1]
    n0 = pts.shape[0]
    buf = np.empty((n0 + max_steps, 2))
    buf[:n0] = pts
    n = n0
    if n >= 4:
        tx, ty = buf[n - 1, 0] - buf[n - 4, 0], buf[n - 1, 1] - buf[n - 4, 1]
    else:
        tx, ty = buf[n - 1, 0] - buf[0, 0], buf[n - 1, 1] - buf[0, 1]
    g = math.sqrt(tx * tx + ty * ty)
    tx, ty = tx / g, ty / g
    miss = 0
    last_ok = n
    K = 2 * R + 1
    strip = np.empty((K, 1))
    empty = np.empty(1)
    for _ in range(max_steps):
        prx = buf[n - 1, 0] + step_px * tx
        pry = buf[n - 1, 1] + step_px * ty
        if not (margin_px <= prx <= w - 1 - margin_px and margin_px <= pry <= h - 1 - margin_px):
            break
        nx, ny = -ty, tx
        for k in range(K):
            off = float(k - R)
            v = _sample(img, channel, prx + off * nx, pry + off * ny, w, h)
            strip[k, 0] = 255.0 - v if invert else v
        c, hgt = ridge_centres(strip, float(-R), half_window, empty, False, 3, 3)
        centre = c[0]
        if np.isfinite(centre) and abs(centre) <= search_px and hgt[0] > 0.5 * height:
            px = prx + centre * nx
            py = pry + centre * ny
            if n >= 3:
                ux, uy = px - buf[n - 3, 0], py - buf[n - 3, 1]
            else:
                ux, uy = px - buf[n - 1, 0], py - buf[n - 1, 1]
            g = math.sqrt(ux * ux + uy * uy)
            ux, uy = ux / g, uy / g
            if math.acos(max(-1.0, min(1.0, ux * tx + uy * ty))) > 2.0 * max_turn:
                break
            buf[n, 0], buf[n, 1] = px, py
            n += 1
            tx, ty = ux, uy
            miss = 0
            last_ok = n
        else:
            miss += 1
            if miss > misses:
                break
            buf[n, 0], buf[n, 1] = prx, pry
            n += 1
    return buf[:last_ok].copy()


@njit(cache=True, nogil=True)
def curve_knots(points):  # pragma: no cover - compiled
    """The knots of :class:`mono_core.curve.ImageCurve`: ``points`` (K, 2) without a point within 1e-6 px of its
    predecessor in the input, and their arc lengths (the polyline's cumulative length, px)."""
    K = points.shape[0]
    keep = np.empty(K, dtype=np.bool_)
    keep[0] = True
    for i in range(1, K):
        dx = points[i, 0] - points[i - 1, 0]
        dy = points[i, 1] - points[i - 1, 1]
        keep[i] = math.sqrt(dx * dx + dy * dy) > 1e-6
    p = points[keep]
    n = p.shape[0]
    s = np.empty(n)
    s[0] = 0.0
    acc = 0.0
    for i in range(1, n):
        dx = p[i, 0] - p[i - 1, 0]
        dy = p[i, 1] - p[i - 1, 1]
        acc += math.sqrt(dx * dx + dy * dy)
        s[i] = acc
    return p, s


# ----------------------------------------------------------------------------------------- robust smoothing
# A least-squares cubic B-spline of the ridge offsets with fixed interior knots, as FITPACK's (scipy's
# LSQUnivariateSpline, the reference): the same knot vector (end knots repeated k + 1 times at the first and last
# sample), the same admissibility check (fpchec: Schoenberg-Whitney), the least-squares coefficients (normal
# equations of the banded design matrix instead of FITPACK's Givens rotations: the same solution to rounding,
# the matrix is well conditioned for knots >= 2 samples apart) and the same evaluation (extrapolated beyond the
# end knots by the end pieces, splev's ext=0).


@njit(cache=True, nogil=True)
def _fpchec(x, t, k):  # pragma: no cover - compiled
    """FITPACK's fpchec: True when the knots ``t`` (n,) of degree ``k`` admit a least-squares spline of ``x`` (m,)."""
    m = x.size
    n = t.size
    k1 = k + 1
    nk1 = n - k1
    if nk1 < k1 or nk1 > m:
        return False
    j = n - 1
    for i in range(k):
        if t[i] > t[i + 1] or t[j] < t[j - 1]:
            return False
        j -= 1
    for i in range(k1, nk1 + 1):  # 1-based k2..nk2
        if t[i] <= t[i - 1]:
            return False
    if x[0] < t[k1 - 1] or x[m - 1] > t[nk1]:
        return False
    if x[0] >= t[k1] or x[m - 1] <= t[nk1 - 1]:
        return False
    i = 0  # 1-based 1
    ll = k1 + 1  # 1-based l = k2
    for jj in range(2, nk1):  # 1-based j = 2..nk1 - 1
        tj = t[jj - 1]
        ll += 1
        tl = t[ll - 1]
        while True:
            i += 1
            if i >= m - 1:  # 1-based i >= m
                return False
            if x[i] > tj:
                break
        if x[i] >= tl:
            return False
    return True


@njit(cache=True, nogil=True)
def _bspl(t, k, x, l0, N):  # pragma: no cover - compiled
    """The k + 1 nonzero B-splines B_{l0-k..l0} at ``x`` (Cox-de Boor), into ``N``."""
    left = np.empty(k + 1)
    right = np.empty(k + 1)
    N[0] = 1.0
    for j in range(1, k + 1):
        left[j] = x - t[l0 + 1 - j]
        right[j] = t[l0 + j] - x
        saved = 0.0
        for r in range(j):
            temp = N[r] / (right[r + 1] + left[j - r])
            N[r] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        N[j] = saved


@njit(cache=True, nogil=True)
def _interval(t, k, x):  # pragma: no cover - compiled
    l0 = np.searchsorted(t, x, side="right") - 1
    return min(max(l0, k), t.size - k - 2)


@njit(cache=True, nogil=True)
def _lsq_spline(x, y, interior, k):  # pragma: no cover - compiled
    """Knots and coefficients of the least-squares spline, or an empty knot vector when fpchec refuses."""
    m = x.size
    ni = interior.size
    t = np.empty(ni + 2 * (k + 1))
    t[: k + 1] = x[0]
    t[k + 1: k + 1 + ni] = interior
    t[k + 1 + ni:] = x[m - 1]
    n = t.size
    for i in range(k + 1, n - k):  # interior knots strictly increasing and inside (scipy's first check)
        if not t[i] - t[i - 1] > 0.0:
            return np.empty(0), np.empty(0)
    if not _fpchec(x, t, k):
        return np.empty(0), np.empty(0)
    nc = n - k - 1
    A = np.zeros((nc, nc))
    r = np.zeros((nc, 1))
    N = np.empty(k + 1)
    for a in range(m):
        l0 = _interval(t, k, x[a])
        _bspl(t, k, x[a], l0, N)
        for p in range(k + 1):
            ip = l0 - k + p
            r[ip, 0] += N[p] * y[a]
            for q in range(k + 1):
                A[ip, l0 - k + q] += N[p] * N[q]
    c = _gauss(A, r)
    return t, c[:, 0]


@njit(cache=True, nogil=True)
def _gauss(A, r):  # pragma: no cover - compiled
    """``A x = r`` by Gaussian elimination with partial pivoting."""
    A = A.copy()
    r = r.copy()
    n = A.shape[0]
    D = r.shape[1]
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(A[i, c]) > abs(A[p, c]):
                p = i
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            for d in range(D):
                r[c, d], r[p, d] = r[p, d], r[c, d]
        piv = A[c, c]
        for i in range(c + 1, n):
            f = A[i, c] / piv
            if f != 0.0:
                for j in range(c, n):
                    A[i, j] -= f * A[c, j]
                for d in range(D):
                    r[i, d] -= f * r[c, d]
    out = np.empty((n, D))
    for i in range(n - 1, -1, -1):
        for d in range(D):
            acc = r[i, d]
            for j in range(i + 1, n):
                acc -= A[i, j] * out[j, d]
            out[i, d] = acc / A[i, i]
    return out


@njit(cache=True, nogil=True)
def _splev(t, c, k, x):  # pragma: no cover - compiled
    out = np.empty(x.size)
    N = np.empty(k + 1)
    for a in range(x.size):
        l0 = _interval(t, k, x[a])
        _bspl(t, k, x[a], l0, N)
        acc = 0.0
        for p in range(k + 1):
            acc += c[l0 - k + p] * N[p]
        out[a] = acc
    return out


@njit(cache=True, nogil=True)
def robust_smooth(s, d, ok_in, knot_px):  # pragma: no cover - compiled
    """:func:`mono_core.curve._robust_smooth`: ``(values (M,), ok (M,), found)``: a least-squares cubic spline of
    ``d(s)`` over the ``ok_in`` samples (interior knots every ~``knot_px``; every other one when those are not
    admissible), samples farther than ``max(0.4, 3.5 MAD)`` rejected, up to 4 fits; ``found`` False (values
    undefined) when fewer than 8 samples agree or no knots are admissible."""
    M = s.size
    ok = ok_in & np.isfinite(d)
    t = np.empty(0)
    c = np.empty(0)
    for _ in range(4):
        cnt = 0
        for a in range(M):
            cnt += ok[a]
        if cnt < 8:
            return np.empty(M), ok, False
        ss = s[ok]
        dd = d[ok]
        n_int = max(1, int((ss[cnt - 1] - ss[0]) / knot_px))
        knots = np.linspace(ss[0], ss[cnt - 1], n_int + 1)[1:-1]
        t, c = _lsq_spline(ss, dd, knots, 3)
        if t.size == 0:
            t, c = _lsq_spline(ss, dd, knots[::2].copy(), 3)
            if t.size == 0:
                return np.empty(M), ok, False
        res = d - _splev(t, c, 3, s)
        r = res[ok]
        med = np.median(r)
        tol = max(0.4, 3.5 * 1.4826 * np.median(np.abs(r - med)))
        new = ok & (np.abs(res) <= tol)
        if new.sum() == cnt:
            break
        ok = new
    return _splev(t, c, 3, s), ok, True
