"""The weighted lines of the marker profile (:func:`mono_core.profile.profile_lines`): kernels against their
numpy references, and what the weights are for: tissue blurred into the lines next to the thread edges moves a
marker's measured centre as the thread slides over the tissue (the slow drift of docs/conditions.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr

from mono_core import _kernels, _reference
from mono_core.errors import InputError
from mono_core.markers import subpixel_fit
from mono_core.profile import EDGE_MARGIN_PX, Centreline, line_profile, profile_lines, sample_strip, weighted_profile


@pytest.mark.parametrize("width", [float("nan"), 0.0, 3.0, 5.2, 5.3, 6.95, 7.1, 7.6, 8.0, 9.35, 14.0])
def test_profile_lines_kernel_matches_reference_and_fades(width):
    t, w = profile_lines(width)
    rt, rw = _reference.profile_lines(width, -1, EDGE_MARGIN_PX)
    np.testing.assert_array_equal(t, rt)
    np.testing.assert_allclose(w, rw, rtol=0, atol=1e-15)
    assert t.size % 2 == 1 and np.all(t == -t[::-1]) and np.all(w == w[::-1])  # symmetric across
    assert np.all(w > 0) and np.all(w <= 1)
    if np.isfinite(width) and width / 2 - EDGE_MARGIN_PX > 1:
        # a line counts fully from 1 px past the margin, not at all within it
        np.testing.assert_allclose(w, np.clip(width / 2 - np.abs(t) - EDGE_MARGIN_PX, 0, 1))
        assert width / 2 - (t.max() + 1) - EDGE_MARGIN_PX <= 0
    else:
        assert t.tolist() == [0.0] and w.tolist() == [1.0]


def test_profile_lines_fixed_and_continuity():
    for n in (0, 1, 3):
        t, w = profile_lines(7.6, half_width=n)
        assert t.tolist() == list(range(-n, n + 1)) and np.all(w == 1)
        rt, rw = _reference.profile_lines(7.6, n, EDGE_MARGIN_PX)
        np.testing.assert_array_equal(t, rt)
        np.testing.assert_array_equal(w, rw)
    with pytest.raises(InputError):
        profile_lines(7.0, half_width=-1)
    # the weighted sum of the lines' offsets squared (what a small across shift changes) is continuous in the
    # width: no jump where a hard line count would step
    widths = np.linspace(5.0, 11.0, 601)
    m = [np.sum(w * t * t) / np.sum(w) for t, w in (profile_lines(x) for x in widths)]
    assert np.max(np.abs(np.diff(m))) < 0.05


def _frame(rng, h=60, w=90):
    img = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    return img


def test_weighted_profile_kernel_matches_reference():
    rng = np.random.default_rng(7)
    img = _frame(rng)
    line = Centreline(np.array([45.0, 30.0]), np.array([math.cos(0.4), math.sin(0.4)]), np.array([0.3, 0.01, 1e-4]))
    s = np.arange(-30.0, 31.0)
    for width in (6.9, 7.6, 9.0):
        t, w = profile_lines(width)
        for inv in (False, True):
            got = weighted_profile(img, 1, line, s, t, w, invert=inv)
            ref = _reference.profile_weighted(img, 1, line, s, t, w, inv)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
            # and the numpy fall-back of weighted_profile (a non-uint8 image) gives the same
            np.testing.assert_allclose(weighted_profile(img.astype(np.float64), 1, line, s, t, w, invert=inv), ref,
                                       atol=1e-9)
    # unit weights: the paper's multi-line mean, exactly
    t, w = profile_lines(0.0, half_width=2)
    np.testing.assert_array_equal(weighted_profile(img, 2, line, s, t, w), line_profile(img, 2, line, s, half_width=2))
    # a line leaving the image: NaN there, as line_profile
    far = np.arange(-120.0, -60.0)
    assert np.isnan(weighted_profile(img, 0, line, far, t, w)).all()
    with pytest.raises(InputError):
        weighted_profile(img, 0, line, s, t, w[:-1])
    # the compiled kernel itself against the strip (the tracker calls it directly)
    from mono_core.profile import kernel_line_args
    k = _kernels.profile_weighted(*kernel_line_args(img, 0, line), s, *profile_lines(7.6), False)
    st = sample_strip(img, 0, line, s, profile_lines(7.6)[0])
    np.testing.assert_allclose(k, (profile_lines(7.6)[1][:, None] * st).sum(0) / profile_lines(7.6)[1].sum(),
                               atol=1e-9)


def _thread_on_tissue(x0: float, tissue: np.ndarray, *, r=3.5, sigma=1.45, L=24.0, y0=40.0):
    """A horizontal thread (radius ``r`` px, light 200) with one dark band (length ``L``, 90) centred at ``x0``
    over a static ``tissue``, blurred by ``sigma`` (closed form, as the renderer): float image."""
    h, w = tissue.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cover = ndtr((yy - y0 + r) / sigma) - ndtr((yy - y0 - r) / sigma)
    band = ndtr((xx - x0 + L / 2) / sigma) - ndtr((xx - x0 - L / 2) / sigma)
    # the tissue seen around the thread, blurred like the rest (separable Gaussian)
    k = np.exp(-0.5 * (np.arange(-6, 7) / sigma) ** 2)
    k /= k.sum()
    tb = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, tissue)
    tb = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 1, tb)
    return cover * (200.0 - 110.0 * band) + (1.0 - cover) * tb


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_edge_lines_fade_out_the_tissue_under_a_blurred_thread(seed):
    """A thread sliding over coarse tissue texture (a vessel-sized pattern, static): the error of the band centre
    with all the lines of the old rule (``floor(width / 2 - 1.6)`` = 2 for this 7.6 px FWHM) against the
    weighted lines (the outer pair at 0.2). Noise-free images, so the difference is the tissue alone."""
    rng = np.random.default_rng(seed)
    h, w = 80, 140
    # coarse texture: smoothed noise, 40 grey levels rms, plus a dark vessel crossing under the thread
    from scipy.ndimage import gaussian_filter
    tissue = 120.0 + 40.0 * gaussian_filter(rng.standard_normal((h, w)), 6.0) / 0.047
    xv = rng.uniform(55, 85)
    tissue -= 70.0 * np.exp(-0.5 * ((np.arange(w)[None, :] - xv - 0.3 * (np.arange(h)[:, None] - 40)) / 2.0) ** 2)
    line = Centreline(np.array([0.0, 40.0]), np.array([1.0, 0.0]), np.zeros(3))
    s = np.arange(10.0, 131.0)
    errs = {"uniform": [], "weighted": []}
    for x0 in np.linspace(55.0, 85.0, 31):  # the band slides 30 px over the static tissue
        img = _thread_on_tissue(x0, tissue)
        for name, (t, wt) in (("uniform", profile_lines(0.0, half_width=2)), ("weighted", profile_lines(7.6))):
            prof = weighted_profile(img, 0, line, s, t, wt)
            c, *_ = subpixel_fit(prof, np.array([x0 - s[0]]), length_px=24.0, blur_px=1.0, iterations=4)
            errs[name].append(c[0] + s[0] - x0)
    # what moves (the per-marker constant removed: the tare does that)
    spread = {k: float(np.std(v)) for k, v in errs.items()}
    assert spread["uniform"] > 0.01  # the tissue does move the centre with the old lines (px)
    assert spread["weighted"] < 0.75 * spread["uniform"], spread
