"""Plain references of the compiled splines of :mod:`stereo._curve_kernels`: scipy's
``CubicSpline(bc_type="not-a-knot")`` and the array code :mod:`stereo.curve` ran with it before (issue 11), one
function per kernel with its name, arguments and results, for ``tests/stereo/test_curve_kernels.py``. Not used on
the per-frame path.
"""

from __future__ import annotations

import numpy as np

__all__ = ["second_derivatives", "evaluate", "segment_arcs", "knot_jacobian"]


def _spline(tk, Y):
    from scipy.interpolate import CubicSpline

    return CubicSpline(tk, Y, bc_type="not-a-knot")


def second_derivatives(tk, Y):
    """:func:`stereo._curve_kernels.second_derivatives`: the spline's second derivatives at the knots (M, D)."""
    return _spline(tk, Y)(tk, 2)


def evaluate(tk, Y, m, xq, nu: int):
    """:func:`stereo._curve_kernels.evaluate` (``m`` unused: scipy solves for it)."""
    del m
    return _spline(tk, Y)(xq, nu)


def segment_arcs(tk, X, xg, wg):
    """:func:`stereo._curve_kernels.segment_arcs`: Gauss-Legendre arc lengths between consecutive knots."""
    cs = _spline(tk, X)
    a, b = tk[:-1], tk[1:]
    half = 0.5 * (b - a)
    nodes = (0.5 * (a + b))[:, None] + half[:, None] * xg[None, :]
    return (np.linalg.norm(cs(nodes, 1), axis=2) * wg).sum(axis=1) * half


def knot_jacobian(X, tk, xg, wg):
    """:func:`stereo._curve_kernels.knot_jacobian`: central differences in the chord lengths."""
    M = len(X)
    d = np.diff(X, axis=0)
    c = np.linalg.norm(d, axis=1)
    u = d / c[:, None]
    out = np.zeros((M - 1, M, 3))
    for j in range(M - 1):  # chord j moves knots j+1.. by dc
        h = 1e-5 * c[j]
        tp, tm = tk.copy(), tk.copy()
        tp[j + 1:] += h
        tm[j + 1:] -= h
        dseg_dc = (segment_arcs(tp, X, xg, wg) - segment_arcs(tm, X, xg, wg)) / (2 * h)
        out[:, j + 1, :] += dseg_dc[:, None] * u[j][None, :]
        out[:, j, :] -= dseg_dc[:, None] * u[j][None, :]
    return out
