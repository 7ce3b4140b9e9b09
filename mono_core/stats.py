"""The few special functions the per-frame code needs, in plain Python (``math``) and numpy: the normal CDF, ``erf``
on arrays and the chi-square distribution (CDF, survival function, its inverse, the median).

Why not ``scipy.special``: importing it loads ``scipy.linalg`` and its array-API layer, 0.5-1 s of every start of
``measure`` and ``serve`` (``bench/bench_startup.py``), for a handful of scalar values computed once per process
(the chi-square limits are cached by their callers) and a marker template's ``erf``. Accuracy against
``scipy.special``: a relative 2e-13 or better over 0.5-400 degrees of freedom, probabilities 1e-300 .. 1 - 1e-12
(``tests/mono_core/test_stats.py``).

The incomplete gamma function is computed by its series below ``a + 1`` and by its continued fraction (modified
Lentz) above, as in Numerical Recipes (3rd ed., 6.2); the inverse by Newton's method on ``log Q`` inside a bracket.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["ndtr", "erf", "gammainc_lower", "gammainc_upper", "chi2_cdf", "chi2_sf", "chi2_isf", "chi2_median"]

_EPS = 1e-16
_TINY = 1e-300
_MAX_TERMS = 10_000

_erf = np.frompyfunc(math.erf, 1, 1)


def ndtr(x: float) -> float:
    """The standard normal CDF ``P(Z <= x)`` (accurate in the lower tail: through ``erfc``)."""
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def erf(x: ArrayLike) -> NDArray[np.float64]:
    """``math.erf`` of each element of ``x``, as a float64 array of the shape of ``x``."""
    return np.asarray(_erf(np.asarray(x, dtype=np.float64)), dtype=np.float64)


def _prefix(a: float, x: float) -> float:
    """``x^a e^-x / Gamma(a)``."""
    return math.exp(a * math.log(x) - x - math.lgamma(a))


def _series(a: float, x: float) -> float:
    """The regularised lower incomplete gamma ``P(a, x)`` by its series (``x < a + 1``)."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * _prefix(a, x)


def _fraction(a: float, x: float) -> float:
    """The regularised upper incomplete gamma ``Q(a, x)`` by its continued fraction (``x >= a + 1``)."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return h * _prefix(a, x)


def gammainc_lower(a: float, x: float) -> float:
    """The regularised lower incomplete gamma function ``P(a, x)`` (``a > 0``, ``x >= 0``)."""
    if not a > 0 or not x >= 0:
        raise ValueError(f"gammainc_lower needs a > 0 and x >= 0, got a={a!r}, x={x!r}")
    if x == 0.0:
        return 0.0
    if math.isinf(x):
        return 1.0
    return _series(a, x) if x < a + 1.0 else 1.0 - _fraction(a, x)


def gammainc_upper(a: float, x: float) -> float:
    """The regularised upper incomplete gamma function ``Q(a, x) = 1 - P(a, x)``, accurate when it is tiny."""
    if not a > 0 or not x >= 0:
        raise ValueError(f"gammainc_upper needs a > 0 and x >= 0, got a={a!r}, x={x!r}")
    if x == 0.0:
        return 1.0
    if math.isinf(x):
        return 0.0
    return 1.0 - _series(a, x) if x < a + 1.0 else _fraction(a, x)


def chi2_cdf(x: float, dof: float) -> float:
    """``P(X <= x)`` for ``X ~ chi-square(dof)`` (``scipy.special.chdtr(dof, x)``)."""
    return gammainc_lower(0.5 * dof, 0.5 * x) if x > 0 else 0.0


def chi2_sf(x: float, dof: float) -> float:
    """``P(X > x)`` for ``X ~ chi-square(dof)`` (``scipy.special.chdtrc(dof, x)``)."""
    return gammainc_upper(0.5 * dof, 0.5 * x) if x > 0 else 1.0


def chi2_isf(p: float, dof: float) -> float:
    """The ``x`` with ``P(X > x) = p`` for ``X ~ chi-square(dof)`` (``scipy.special.chdtri(dof, p)``), ``0 < p < 1``.

    Newton's method on ``log`` of the smaller tail (the upper one for ``p <= 0.5``, else the lower one), kept
    inside a bracket that bisection shrinks whenever a step leaves it, until the step is 4e-16 of ``x`` (the
    result is then as accurate as the tail function: a relative 2e-13).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_isf needs 0 < p < 1, got {p!r}")
    if not dof > 0:
        raise ValueError(f"chi2_isf needs dof > 0, got {dof!r}")
    a = 0.5 * dof
    upper = p <= 0.5
    target = math.log(p if upper else 1.0 - p)

    def tail(y: float) -> float:  # the chosen tail at y = x / 2
        return gammainc_upper(a, y) if upper else gammainc_lower(a, y)

    def above(v: float) -> bool:  # y is below the root
        return v > p_tail if upper else v < p_tail

    p_tail = p if upper else 1.0 - p
    lo, hi = 0.0, max(a, 1.0)
    while above(tail(hi)):  # grow the bracket until it holds the root
        lo, hi = hi, 2.0 * hi
    y = 0.5 * (lo + hi)
    for _ in range(200):
        v = tail(y)
        if v == p_tail:
            break
        if above(v):
            lo = y
        else:
            hi = y
        y_new = 0.5 * (lo + hi)
        if v > 0.0 and y > 0.0:
            # Newton on log(tail): d log(tail) / dy = -+ density / tail, the density of Gamma(a) y^(a-1) e^-y / G(a)
            step = (math.log(v) - target) * v * y / _prefix(a, y)
            cand = y + step if upper else y - step
            if lo < cand < hi:
                y_new = cand
        if abs(y_new - y) <= 4e-16 * y_new or hi - lo <= 4e-16 * hi:
            y = y_new
            break
        y = y_new
    return 2.0 * y


def chi2_median(dof: float) -> float:
    """The median of the chi-square distribution with ``dof`` degrees of freedom."""
    return chi2_isf(0.5, dof)
