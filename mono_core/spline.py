"""A natural cubic interpolating spline of vector data: ``scipy.interpolate.CubicSpline(x, y, bc_type="natural")``
without scipy (importing ``scipy.interpolate`` costs 0.3-0.7 s of every start, and a straight thread's acquisition
check builds a few of these curves: :class:`mono_core.curve.ImageCurve`).

On each interval ``[x_i, x_i+1]`` (``h = x_i+1 - x_i``, ``t = x - x_i``) the spline is
``y_i + b_i t + M_i t^2 / 2 + (M_i+1 - M_i) t^3 / (6 h)`` with ``b_i = (y_i+1 - y_i) / h - h (2 M_i + M_i+1) / 6``;
the second derivatives ``M`` solve the tridiagonal system of continuous first derivatives with ``M_0 = M_n-1 = 0``
(compiled Thomas algorithm, :func:`second_derivatives`). Beyond the ends the end intervals' cubics continue, as
scipy's ``extrapolate=True``. Agrees with scipy to rounding (``tests/mono_core/test_spline.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = ["LsqCubicSpline", "NaturalCubicSpline", "lsq_spline_fit", "second_derivatives", "spline_values"]


@njit(cache=True, nogil=True)
def second_derivatives(x, y):  # pragma: no cover - compiled
    """The natural spline's second derivatives ``M`` (N, D) at the knots ``x`` (N,) of the data ``y`` (N, D)."""
    n, dim = y.shape
    M = np.zeros((n, dim))
    m = n - 2
    if m <= 0:
        return M
    cp = np.empty(m)
    rp = np.empty((m, dim))
    for i in range(m):  # row i: h_i M_i + 2 (h_i + h_i+1) M_i+1 + h_i+1 M_i+2 = 6 (slope_i+1 - slope_i)
        h0 = x[i + 1] - x[i]
        h1 = x[i + 2] - x[i + 1]
        den = 2.0 * (h0 + h1) - (h0 * cp[i - 1] if i > 0 else 0.0)
        cp[i] = h1 / den
        for k in range(dim):
            r = 6.0 * ((y[i + 2, k] - y[i + 1, k]) / h1 - (y[i + 1, k] - y[i, k]) / h0)
            rp[i, k] = (r - (h0 * rp[i - 1, k] if i > 0 else 0.0)) / den
    for i in range(m - 2, -1, -1):
        for k in range(dim):
            rp[i, k] -= cp[i] * rp[i + 1, k]
    M[1:-1] = rp
    return M


class NaturalCubicSpline:
    """The natural cubic spline through ``(x_i, y_i)``: ``x`` (N,) strictly increasing, ``y`` (N,) or (N, D),
    N >= 2. ``spline(xq, nu=0)`` is its value (``nu`` = 1, 2: derivative), of shape ``xq.shape + y.shape[1:]``.
    """

    def __init__(self, x: ArrayLike, y: ArrayLike) -> None:
        x = np.ascontiguousarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or x.size < 2 or y.shape[:1] != x.shape:
            raise ValueError(f"NaturalCubicSpline needs x (N,), N >= 2, and y (N, ...); got {x.shape}, {y.shape}")
        if not np.all(np.diff(x) > 0):
            raise ValueError("NaturalCubicSpline: x must be strictly increasing")
        self._tail = y.shape[1:]
        y2 = np.ascontiguousarray(y.reshape(x.size, -1))
        self.x = x
        self.y = y2
        self.M = second_derivatives(x, y2)

    def __call__(self, xq: ArrayLike, nu: int = 0) -> NDArray[np.float64]:
        xq = np.asarray(xq, dtype=np.float64)
        x, y, M = self.x, self.y, self.M
        i = np.clip(np.searchsorted(x, xq.ravel(), side="right") - 1, 0, x.size - 2)
        h = (x[i + 1] - x[i])[:, None]
        t = (xq.ravel() - x[i])[:, None]
        m0, m1 = M[i], M[i + 1]
        b = (y[i + 1] - y[i]) / h - h * (2.0 * m0 + m1) / 6.0
        d3 = (m1 - m0) / h  # third derivative
        if nu == 0:
            out = y[i] + t * (b + t * (0.5 * m0 + t * d3 / 6.0))
        elif nu == 1:
            out = b + t * (m0 + 0.5 * t * d3)
        elif nu == 2:
            out = m0 + t * d3
        else:
            raise ValueError(f"nu must be 0, 1 or 2, got {nu!r}")
        return out.reshape(xq.shape + self._tail)



class LsqCubicSpline:
    """The least-squares cubic B-spline of ``y(x)`` with the given interior knots: ``scipy.interpolate.
    LSQUnivariateSpline(x, y, interior_knots, k=3)`` (unit weights, the ends of ``x`` as the boundary knots)
    without scipy (the curve's ridge smoothing, :func:`mono_core.curve.refine_curve`, runs at every acquisition
    of a straight thread too, to check whether it continues curved: importing ``scipy.interpolate`` was 0.8-1.9 s
    of ``measure``'s first frame on the loaded 2-core machine).

    FITPACK's algorithm, compiled: the knot check ``fpchec`` (the same inputs are refused as scipy refuses them,
    ``ValueError``: ``x`` (M,) not increasing, 3 points or fewer, interior knots not strictly increasing inside
    ``(x[0], x[-1])``, or too few data between knots for the Schoenberg-Whitney conditions), the B-splines of
    ``fpbspl``, the banded least-squares solve of ``fpcurf`` (Givens rotations, back-substitution) and ``splev``'s
    evaluation, which continues the end intervals' cubics beyond the ends (scipy's ``ext=0``). Agrees with scipy
    to rounding, and with the plain-numpy reference :func:`mono_core._reference.lsq_cubic_spline` (QR);
    ``tests/mono_core/test_spline.py``.
    """

    k = 3

    def __init__(self, x: ArrayLike, y: ArrayLike, interior_knots: ArrayLike) -> None:
        x = np.ascontiguousarray(x, dtype=np.float64)
        y = np.ascontiguousarray(y, dtype=np.float64)
        k = self.k
        if x.ndim != 1 or y.shape != x.shape:
            raise ValueError(f"LsqCubicSpline needs x and y of one shape (M,); got {x.shape}, {y.shape}")
        if x.size <= k:
            raise ValueError(f"LsqCubicSpline needs more than {k} points, got {x.size}")
        if not np.all(np.diff(x) >= 0.0):
            raise ValueError("x must be increasing")
        t = spline_knots(x, interior_knots, k)
        n = t.size
        if not np.all(t[k + 1:n - k] - t[k:n - k - 1] > 0):
            raise ValueError("Interior knots t must satisfy Schoenberg-Whitney conditions")
        ok, c = lsq_spline_fit(x, y, t, k)
        if not ok:
            raise ValueError("the knots are rejected by FITPACK's fpchec (too few data between knots: "
                             "Schoenberg-Whitney conditions)")
        self.t, self.c = t, c

    def __call__(self, xq: ArrayLike) -> NDArray[np.float64]:
        xq = np.asarray(xq, dtype=np.float64)
        return spline_values(self.t, self.c, self.k, np.ascontiguousarray(xq.ravel())).reshape(xq.shape)


def spline_knots(x: NDArray[np.float64], interior_knots: ArrayLike, k: int) -> NDArray[np.float64]:
    """The full knot vector: ``k + 1`` copies of each end of ``x`` around the interior knots."""
    return np.concatenate([np.full(k + 1, x[0]), np.asarray(interior_knots, dtype=np.float64).ravel(),
                           np.full(k + 1, x[-1])])


@njit(cache=True, nogil=True)
def _fpchec(x, t, k):  # pragma: no cover - compiled
    """FITPACK's ``fpchec`` (0-based): whether the knots ``t`` (n,) of degree ``k`` suit the data ``x`` (m,)."""
    m, n = x.size, t.size
    k1 = k + 1
    nk1 = n - k1
    if nk1 < k1 or nk1 > m:  # 1) k+1 <= n-k-1 <= m
        return False
    for i in range(k):  # 2) t(1) <= ... <= t(k+1), t(n-k) <= ... <= t(n)
        if t[i] > t[i + 1] or t[n - 1 - i] < t[n - 2 - i]:
            return False
    for i in range(k1, nk1 + 1):  # 3) t(k+1) < ... < t(n-k)
        if t[i] <= t[i - 1]:
            return False
    if x[0] < t[k] or x[m - 1] > t[nk1]:  # 4)
        return False
    if x[0] >= t[k1] or x[m - 1] <= t[nk1 - 1]:  # 5) Schoenberg-Whitney, scanned as fpchec does
        return False
    i = 0
    ll = k1
    for j in range(1, nk1 - 1):
        tj = t[j]
        ll += 1
        tl = t[ll]
        while True:
            i += 1
            if i >= m - 1:
                return False
            if x[i] > tj:
                break
        if x[i] >= tl:
            return False
    return True


@njit(cache=True, nogil=True)
def _fpbspl(t, k, x, ll, h):  # pragma: no cover - compiled
    """FITPACK's ``fpbspl`` (0-based): the ``k + 1`` B-splines not zero at ``x`` in ``[t[ll], t[ll+1])``, into
    ``h``."""
    hh = np.empty(k)
    h[0] = 1.0
    for j in range(1, k + 1):
        for i in range(j):
            hh[i] = h[i]
        h[0] = 0.0
        for i in range(1, j + 1):
            li = t[ll + i]
            lj = t[ll + i - j]
            if li == lj:
                h[i] = 0.0
                continue
            f = hh[i - 1] / (li - lj)
            h[i - 1] += f * (li - x)
            h[i] = f * (x - lj)


@njit(cache=True, nogil=True)
def lsq_spline_fit(x, y, t, k):  # pragma: no cover - compiled
    """``(ok, c)``: FITPACK's ``fpchec``, then ``fpcurf``'s least-squares coefficients ``c`` (n - k - 1,) of the
    degree-``k`` spline with knots ``t`` (n,) through the data ``(x, y)`` (m,) (unit weights; Givens rotations into
    the banded triangle, back-substitution); ``ok`` false (and ``c`` empty) when ``fpchec`` refuses the knots."""
    if not _fpchec(x, t, k):
        return False, np.empty(0)
    n = t.size
    k1 = k + 1
    nk1 = n - k1
    a = np.zeros((nk1, k1))  # the banded upper triangle: a[j, 0] the diagonal
    z = np.zeros(nk1)
    h = np.empty(k1)
    ll = k
    for it in range(x.size):
        xi = x[it]
        yi = y[it]
        while xi >= t[ll + 1] and ll != nk1 - 1:
            ll += 1
        _fpbspl(t, k, xi, ll, h)
        j = ll - k1
        for i in range(k1):
            j += 1
            piv = h[i]
            if piv == 0.0:
                continue
            ww = a[j, 0]  # fpgivs
            store = abs(piv)
            if store >= ww:
                dd = store * math.sqrt(1.0 + (ww / piv) ** 2)
            else:
                dd = ww * math.sqrt(1.0 + (piv / ww) ** 2)
            cos = ww / dd
            sin = piv / dd
            a[j, 0] = dd
            s1, s2 = yi, z[j]  # fprota on the right-hand side
            z[j] = cos * s2 + sin * s1
            yi = cos * s1 - sin * s2
            if i == k:
                break
            i2 = 0
            for i1 in range(i + 1, k1):
                i2 += 1
                s1, s2 = h[i1], a[j, i2]
                a[j, i2] = cos * s2 + sin * s1
                h[i1] = cos * s1 - sin * s2
    c = np.zeros(nk1)  # fpback
    c[nk1 - 1] = z[nk1 - 1] / a[nk1 - 1, 0]
    i = nk1 - 2
    for j in range(2, nk1 + 1):
        store = z[i]
        i1 = k if j > k else j - 1
        mm = i
        for col in range(1, i1 + 1):
            mm += 1
            store -= c[mm] * a[i, col]
        c[i] = store / a[i, 0]
        i -= 1
    return True, c


@njit(cache=True, nogil=True)
def spline_values(t, c, k, xq):  # pragma: no cover - compiled
    """The degree-``k`` spline of knots ``t`` and coefficients ``c`` at ``xq`` (M,): FITPACK's ``splev`` with
    ``ext=0`` (the first or last interval's polynomial beyond the ends)."""
    n = t.size
    nk1 = n - k - 1
    h = np.empty(k + 1)
    out = np.empty(xq.size)
    for q in range(xq.size):
        x = xq[q]
        ll = k
        while ll != nk1 - 1 and x >= t[ll + 1]:
            ll += 1
        _fpbspl(t, k, x, ll, h)
        v = 0.0
        for j in range(k + 1):
            v += c[ll - k + j] * h[j]
        out[q] = v
    return out
