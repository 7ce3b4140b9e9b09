"""Compiled (numba) cubic splines of the 3D curve through a curved thread's markers (:mod:`stereo.curve`).

``scipy.interpolate.CubicSpline(tk, Y, bc_type="not-a-knot")`` was the curve: ~0.3 ms to build, and the arc
lengths' Jacobian through the chord-length knots built 2 (M - 1) of them per frame (~30 ms of a curved frame on
the loaded machine). Here the same spline: on each interval ``[t_i, t_i+1]`` (``h = t_i+1 - t_i``, ``u = t - t_i``)
``y_i + b_i u + m_i u^2 / 2 + (m_i+1 - m_i) u^3 / (6 h)``, ``b_i = (y_i+1 - y_i) / h - h (2 m_i + m_i+1) / 6``, the
second derivatives ``m`` from continuous first derivatives at the interior knots and the not-a-knot ends (a
continuous third derivative at the second and the last-but-one knot; with 3 knots one parabola, as scipy).
The plain reference is scipy's ``CubicSpline`` (:mod:`stereo._curve_reference`,
``tests/stereo/test_curve_kernels.py``). Beyond the ends the end intervals' cubics continue (scipy's
``extrapolate=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _solve(A, r):  # pragma: no cover - compiled
    """``A x = r`` (n, n), (n, D) by Gaussian elimination with partial pivoting (n <= ~20: the markers)."""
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
    x = np.empty((n, D))
    for i in range(n - 1, -1, -1):
        for d in range(D):
            acc = r[i, d]
            for j in range(i + 1, n):
                acc -= A[i, j] * x[j, d]
            x[i, d] = acc / A[i, i]
    return x


@njit(cache=True, nogil=True)
def second_derivatives(tk, Y):  # pragma: no cover - compiled
    """The not-a-knot spline's second derivatives ``m`` (M, D) at the knots ``tk`` (M,) of the data ``Y`` (M, D),
    M >= 3."""
    M, D = Y.shape
    A = np.zeros((M, M))
    r = np.zeros((M, D))
    for i in range(1, M - 1):
        h0 = tk[i] - tk[i - 1]
        h1 = tk[i + 1] - tk[i]
        A[i, i - 1] = h0
        A[i, i] = 2.0 * (h0 + h1)
        A[i, i + 1] = h1
        for d in range(D):
            r[i, d] = 6.0 * ((Y[i + 1, d] - Y[i, d]) / h1 - (Y[i, d] - Y[i - 1, d]) / h0)
    if M == 3:  # one parabola: a constant second derivative
        A[0, 0], A[0, 1] = 1.0, -1.0
        A[2, 1], A[2, 2] = 1.0, -1.0
    else:  # (m1 - m0) / h0 = (m2 - m1) / h1, and at the other end
        h0, h1 = tk[1] - tk[0], tk[2] - tk[1]
        A[0, 0], A[0, 1], A[0, 2] = h1, -(h0 + h1), h0
        g0, g1 = tk[M - 2] - tk[M - 3], tk[M - 1] - tk[M - 2]
        A[M - 1, M - 3], A[M - 1, M - 2], A[M - 1, M - 1] = g1, -(g0 + g1), g0
    return _solve(A, r)


@njit(cache=True, nogil=True)
def evaluate(tk, Y, m, xq, nu):  # pragma: no cover - compiled
    """The spline (``nu`` = 0) or its ``nu``-th derivative (1, 2) at ``xq`` (Q,): (Q, D)."""
    M, D = Y.shape
    Q = xq.size
    out = np.empty((Q, D))
    for q in range(Q):
        v = xq[q]
        i = np.searchsorted(tk, v, side="right") - 1
        if i < 0:
            i = 0
        elif i > M - 2:
            i = M - 2
        h = tk[i + 1] - tk[i]
        u = v - tk[i]
        for d in range(D):
            m0, m1 = m[i, d], m[i + 1, d]
            b = (Y[i + 1, d] - Y[i, d]) / h - h * (2.0 * m0 + m1) / 6.0
            d3 = (m1 - m0) / h
            if nu == 0:
                out[q, d] = Y[i, d] + u * (b + u * (0.5 * m0 + u * d3 / 6.0))
            elif nu == 1:
                out[q, d] = b + u * (m0 + 0.5 * u * d3)
            else:
                out[q, d] = m0 + u * d3
    return out


@njit(cache=True, nogil=True)
def segment_arcs(tk, X, xg, wg):  # pragma: no cover - compiled
    """Arc lengths (M - 1,) between consecutive knots of the spline through ``X`` (M, 3) with knots ``tk``:
    Gauss-Legendre nodes ``xg`` (G,) and weights ``wg`` on each interval."""
    m = second_derivatives(tk, X)
    M = X.shape[0]
    G = xg.size
    out = np.empty(M - 1)
    nodes = np.empty(G)
    for i in range(M - 1):
        half = 0.5 * (tk[i + 1] - tk[i])
        mid = 0.5 * (tk[i] + tk[i + 1])
        for g in range(G):
            nodes[g] = mid + half * xg[g]
        d = evaluate(tk, X, m, nodes, 1)
        acc = 0.0
        for g in range(G):
            acc += math.sqrt(d[g, 0] ** 2 + d[g, 1] ** 2 + d[g, 2] ** 2) * wg[g]
        out[i] = acc * half
    return out


@njit(cache=True, nogil=True)
def knot_jacobian(X, tk, xg, wg):  # pragma: no cover - compiled
    """The part of ``d segment_arcs / d X`` (M - 1, M, 3) through the chord-length knots ``tk``: central
    differences (step 1e-5 of the chord) in each of the M - 1 chords, times the chords' analytic derivatives."""
    M = X.shape[0]
    out = np.zeros((M - 1, M, 3))
    for j in range(M - 1):
        dx, dy, dz = X[j + 1, 0] - X[j, 0], X[j + 1, 1] - X[j, 1], X[j + 1, 2] - X[j, 2]
        c = math.sqrt(dx * dx + dy * dy + dz * dz)
        u = (dx / c, dy / c, dz / c)
        h = 1e-5 * c
        tp = tk.copy()
        tm = tk.copy()
        for k in range(j + 1, M):
            tp[k] += h
            tm[k] -= h
        ds = (segment_arcs(tp, X, xg, wg) - segment_arcs(tm, X, xg, wg)) / (2.0 * h)
        for i in range(M - 1):
            for a in range(3):
                out[i, j + 1, a] += ds[i] * u[a]
                out[i, j, a] -= ds[i] * u[a]
    return out
