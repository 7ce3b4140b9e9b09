import numpy as np
import pytest

from mono_core.profile import Centreline, line_profile, s_range_in_image, sample_bilinear, sample_strip


def _ramp(h=40, w=50):
    y, x = np.mgrid[0:h, 0:w]
    return (2 * x + 3 * y).astype(np.uint8)  # max 2*49 + 3*39 = 215 < 256


def test_bilinear_is_exact_on_a_linear_image():
    img = _ramp()
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 49, 500)
    y = rng.uniform(0, 39, 500)
    v = sample_bilinear(img, 0, x, y)
    np.testing.assert_allclose(v, 2 * x + 3 * y, atol=1e-9)


def test_bilinear_channel_and_outside():
    img = np.zeros((20, 30, 3), np.uint8)
    img[..., 1] = _ramp(20, 30)
    v = sample_bilinear(img, 1, np.array([3.25, -0.1, 29.5]), np.array([4.5, 2.0, 3.0]))
    assert v[0] == pytest.approx(2 * 3.25 + 3 * 4.5)
    assert np.isnan(v[1]) and np.isnan(v[2])
    assert np.all(sample_bilinear(img, 0, np.array([3.25]), np.array([4.5])) == 0)


def test_strip_geometry_and_profile_mean():
    img = _ramp()
    u = np.array([np.cos(0.3), np.sin(0.3)])
    line = Centreline(np.array([25.0, 20.0]), u, np.array([0.5, 0.0, 0.0]))
    s = np.linspace(-10, 10, 21)
    t = np.array([-1.0, 0.0, 1.0])
    st = sample_strip(img, 0, line, s, t)
    n = line.normal
    pts = line.origin_px + s[None, :, None] * u + (0.5 + t)[:, None, None] * n
    np.testing.assert_allclose(st, 2 * pts[..., 0] + 3 * pts[..., 1], atol=1e-9)
    prof = line_profile(img, 0, line, s, half_width=1)
    np.testing.assert_allclose(prof, st.mean(axis=0), atol=1e-12)
    inv = sample_strip(img, 0, line, s, t, invert=True)
    np.testing.assert_allclose(inv, 255 - st)


def test_line_px_is_normalised_and_contains_the_line():
    u = np.array([0.6, 0.8])
    line = Centreline(np.array([10.0, 5.0]), u, np.array([2.0, 0.01, 0.0]))
    a, b, c = line.line_px()
    assert a * a + b * b == pytest.approx(1.0)
    p = line.points(np.array([-30.0, 0.0, 40.0]))
    np.testing.assert_allclose(p @ np.array([a, b]) + c, 0.0, atol=1e-9)


def test_s_range():
    lo, hi = s_range_in_image(np.array([10.0, 10.0]), np.array([1.0, 0.0]), 100, 50, margin_px=1.0)
    assert (lo, hi) == pytest.approx((-9.0, 88.0))
    lo, hi = s_range_in_image(np.array([10.0, 80.0]), np.array([1.0, 0.0]), 100, 50)
    assert np.isnan(lo) and np.isnan(hi)


def test_bilinear_on_a_strided_view_equals_the_copy():
    rng = np.random.default_rng(3)
    sbs = rng.integers(0, 256, (40, 100, 3), dtype=np.uint8)
    view = sbs[:, 50:]
    assert not view.flags.c_contiguous
    x = rng.uniform(0, 49, 300)
    y = rng.uniform(0, 39, 300)
    for ch in range(3):
        np.testing.assert_array_equal(sample_bilinear(view, ch, x, y),
                                      sample_bilinear(np.ascontiguousarray(view), ch, x, y))


@pytest.mark.parametrize("kind", ["colour", "grey", "sbs_half"])
def test_compiled_strip_equals_bilinear_everywhere(kind):
    """sample_strip (compiled loop) gives the array sampler's values, NaN outside, exact borders included."""
    rng = np.random.default_rng(11)
    full = rng.integers(0, 256, (60, 160, 3), dtype=np.uint8)
    img = {"colour": full[:, :80], "grey": np.ascontiguousarray(full[:, :80, 1]),
           "sbs_half": full[:, 80:]}[kind]
    if kind == "colour":
        img = np.ascontiguousarray(img)
    h, w = img.shape[:2]
    ch = 2 if img.ndim == 3 else 0
    # a tilted, curved line that crosses the right and bottom borders, plus samples exactly on them
    line = Centreline(np.array([40.0, 30.0]), np.array([0.8, 0.6]), np.array([0.3, 0.01, 0.002]))
    s = np.concatenate([np.linspace(-60.0, 60.0, 97), [0.0]])
    t = np.linspace(-6.0, 6.0, 13)
    got = sample_strip(img, ch, line, s, t, invert=True)
    p = line.points(s[None, :], t[:, None])
    ref = 255.0 - sample_bilinear(img, ch, p[..., 0], p[..., 1])
    assert np.array_equal(np.isnan(got), np.isnan(ref)) and np.isnan(got).any() and np.isfinite(got).any()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9, equal_nan=True)
    # the last column / row themselves (the array sampler clips them to W - 1.000001)
    edge = Centreline(np.array([w - 1.0, 0.0]), np.array([0.0, 1.0]), np.zeros(3))
    sv = np.arange(0.0, h, 1.0)
    got = sample_strip(img, ch, edge, sv, np.zeros(1))
    ref = sample_bilinear(img, ch, np.full(sv.size, w - 1.0), sv)[None, :]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-3)


def test_sample_bilinear_nan_points_give_nan():
    """A NaN point (a degenerate line under glare) is outside the image: NaN, not an IndexError from a wild index."""
    img = np.arange(40 * 30 * 3, dtype=np.uint8).reshape(40, 30, 3)
    v = sample_bilinear(img, 2, np.array([np.nan, 3.0, 5.5]), np.array([4.0, np.nan, 6.0]))
    assert np.isnan(v[:2]).all() and np.isfinite(v[2])
