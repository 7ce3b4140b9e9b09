"""``mono_core.spline.NaturalCubicSpline`` against ``scipy.interpolate.CubicSpline(bc_type="natural")``: values,
derivatives, extrapolation, on the curves the tracker builds (a thread's centreline, knots every ~6 px)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from mono_core.spline import NaturalCubicSpline


@pytest.mark.parametrize("n", [3, 4, 9, 24, 150])
def test_matches_scipy_natural_spline(n):
    rng = np.random.default_rng(n)
    x = np.concatenate([[0.0], np.cumsum(rng.uniform(2.0, 8.0, n - 1))])
    y = np.stack([100.0 + 3.0 * x, 200.0 + 40.0 * np.sin(x / 80.0)], axis=1) + rng.normal(0.0, 0.3, (n, 2))
    mine, ref = NaturalCubicSpline(x, y), CubicSpline(x, y, bc_type="natural")
    xq = np.concatenate([np.linspace(-10.0, x[-1] + 10.0, 777), x])  # beyond both ends, and at the knots
    scale = np.abs(y).max()
    for nu in (0, 1, 2):
        np.testing.assert_allclose(mine(xq, nu), ref(xq, nu), rtol=0, atol=1e-12 * scale * (1 + nu))
    q = xq[: 3 * (xq.size // 3)].reshape(3, -1)
    assert mine(q).shape == (3, q.shape[1], 2)
    assert mine(x[3 % n]).shape == (2,)
    one = NaturalCubicSpline(x, y[:, 0])  # scalar data
    np.testing.assert_allclose(one(xq), ref(xq)[:, 0], rtol=0, atol=1e-12 * scale)


def test_two_knots_is_the_line_and_bad_input_is_refused():
    s = NaturalCubicSpline([0.0, 2.0], [[1.0, 1.0], [3.0, 5.0]])
    np.testing.assert_allclose(s(np.array([-1.0, 1.0, 4.0])), [[0.0, -1.0], [2.0, 3.0], [5.0, 9.0]])
    for x in ([0.0, 1.0, 1.0], [0.0, 2.0, 1.0], [0.0]):
        with pytest.raises(ValueError):
            NaturalCubicSpline(x, np.zeros((len(x), 2)))
    with pytest.raises(ValueError):
        s(np.zeros(2), 3)
