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


def _ridge_offsets(rng, n, gaps):
    """Offsets (px) of a thread's ridge from a resampled curve at knots ~1 px apart, as refine_curve gives them:
    a slow bow, sub-pixel noise, a few outliers, and samples missing where ``gaps`` say (occlusions)."""
    s = np.cumsum(rng.uniform(0.8, 1.2, n))
    d = 2.5 * np.sin(s / rng.uniform(40.0, 120.0)) + rng.normal(0.0, 0.15, n)
    d[rng.choice(n, n // 20, replace=False)] += rng.normal(0.0, 4.0, n // 20)
    ok = np.ones(n, dtype=bool)
    for lo, hi in gaps:
        ok[int(lo * n):int(hi * n)] = False
    return s, d, ok


@pytest.mark.parametrize("seed", range(8))
def test_lsq_cubic_spline_matches_scipy_and_its_reference(seed):
    """``LsqCubicSpline`` is ``LSQUnivariateSpline(k=3)``: the values at the data, between and beyond its ends
    (the samples ``refine_curve`` drops still get a value), with knots every 24 px (``_SMOOTH_KNOT_PX``) and
    other spacings, on seeds and gaps not used to write it; its compiled kernels give what their plain-numpy
    references (``mono_core._reference``: dense QR) give, refusals included."""
    from scipy.interpolate import LSQUnivariateSpline

    from mono_core import _reference as ref_k
    from mono_core.spline import LsqCubicSpline, lsq_spline_fit, spline_knots, spline_values

    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(60, 600))
    s, d, ok = _ridge_offsets(rng, n, [(0.3, 0.36)] if seed % 2 else [])
    ss, dd = s[ok], d[ok]
    for knot_px in (24.0, 11.0, 60.0):
        n_int = max(1, int((ss[-1] - ss[0]) / knot_px))
        knots = np.linspace(ss[0], ss[-1], n_int + 1)[1:-1]
        t = spline_knots(ss, knots, 3)
        ok_k, c_k = lsq_spline_fit(ss, dd, t, 3)
        ok_r, c_r = ref_k.lsq_spline_fit(ss, dd, t, 3)
        assert ok_k == ok_r
        try:
            ref = LSQUnivariateSpline(ss, dd, knots, k=3)
        except ValueError:
            assert not ok_k
            with pytest.raises(ValueError):
                LsqCubicSpline(ss, dd, knots)
            continue
        mine = LsqCubicSpline(ss, dd, knots)
        xq = np.concatenate([s, np.linspace(s[0] - 15.0, s[-1] + 15.0, 301)])
        np.testing.assert_allclose(mine(xq), ref(xq), rtol=0, atol=1e-9)  # px; the data are ~1-5 px
        np.testing.assert_allclose(c_k, c_r, rtol=0, atol=1e-9)
        np.testing.assert_allclose(spline_values(t, c_k, 3, xq), ref_k.spline_values(t, c_k, 3, xq), rtol=0,
                                   atol=1e-12)
        q = xq[: 2 * (xq.size // 2)].reshape(2, -1)
        assert mine(q).shape == q.shape


def test_lsq_cubic_spline_refuses_what_scipy_refuses():
    """Knots without enough data between them (a long gap: FITPACK's Schoenberg-Whitney check), knots outside or
    not increasing, too few points: ``ValueError`` from both, on the same inputs; both accept the gap when every
    B-spline still has a datum of its own."""
    from scipy.interpolate import LSQUnivariateSpline

    from mono_core import _reference as ref_k
    from mono_core.spline import LsqCubicSpline, lsq_spline_fit, spline_knots

    x = np.concatenate([np.arange(0.0, 30.0), np.arange(90.0, 120.0)])  # a 60 px gap
    y = np.sin(x / 20.0)
    refused = {
        "a B-spline inside the gap": (x, y, np.array([20.0, 35.0, 45.0, 55.0, 65.0, 75.0, 85.0, 100.0])),
        "knot outside": (x, y, np.array([-5.0, 50.0])),
        "knots not increasing": (x, y, np.array([50.0, 40.0])),
        "too few points": (x[:3], y[:3], np.array([1.0])),
        "x decreasing": (x[::-1], y, np.array([50.0])),
        "more knots than points": (x[:8], y[:8], np.linspace(0.5, 6.5, 7)),
    }
    for xx, yy, kk in refused.values():
        with pytest.raises(ValueError):
            LSQUnivariateSpline(xx, yy, kk, k=3)
        with pytest.raises(ValueError):
            LsqCubicSpline(xx, yy, kk)
    accepted = np.array([20.0, 40.0, 50.0, 60.0, 70.0, 100.0])  # knots in the gap, each B-spline with a datum
    np.testing.assert_allclose(LsqCubicSpline(x, y, accepted)(x), LSQUnivariateSpline(x, y, accepted, k=3)(x),
                               rtol=0, atol=1e-9)
    for kk in (accepted, refused["a B-spline inside the gap"][2]):  # the kernel's knot check and its reference's
        t = spline_knots(x, kk, 3)
        assert lsq_spline_fit(x, y, t, 3)[0] == ref_k.lsq_spline_fit(x, y, t, 3)[0]
