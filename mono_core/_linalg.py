"""A small dense solve, Gaussian elimination with partial pivoting, shared by the compiled curve kernels of the
views and of the 3D curve (:mod:`mono_core._curve_kernels`, :mod:`stereo._curve_kernels`; n <= ~20 there). Its
reference is ``np.linalg.solve`` (``tests/mono_core/test_curve_kernels.py``)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["solve_dense"]


@njit(cache=True, nogil=True)
def solve_dense(A, r):  # pragma: no cover - compiled
    """``A x = r`` for ``A`` (n, n) and ``r`` (n, D) by Gaussian elimination with partial pivoting: ``x`` (n, D)."""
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
