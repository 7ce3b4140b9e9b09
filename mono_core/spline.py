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

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

__all__ = ["NaturalCubicSpline", "second_derivatives"]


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
