"""The compiled curve kernels (``mono_core._curve_kernels``, used by ``mono_core.curve``) against their array-code
references (``mono_core._curve_reference``: the code the tracker ran before), on what the tracker really gives
them: the centrelines it tracked on rendered curved frames (bow, S, edge; left and right views), cross-sections
and profiles along them, projections of off-curve points, and the ridge tracing from a part of the thread. The
kernels evaluate the same formulas in another order of operations: positions agree to 1e-9 px, grey levels to
1e-9, far below the 0.01 px / 1 grey level that matter."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mono_core import _curve_reference as ref
from mono_core.curve import ImageCurve, curve_profile, curve_strip, trace
from mono_core.tracker import SutureTracker
from service.synthetic import preset, render_view
from service.synthetic.curved import SHAPES


@pytest.fixture(scope="module")
def tracked_views():
    """(image, observation, tracker) of frames 0, 5, 10 of each shape, both views, tracked from frame 0."""
    out = []
    for shape in SHAPES:
        sc = preset("curved", shape=shape, n_frames=11)
        for view in ("left", "right"):
            trk = SutureTracker()
            for i in range(11):
                img = render_view(sc, i, view)
                obs = trk.update(img)
                if i % 5 == 0:
                    assert obs.status == "ok" and len(obs.centreline_px) > 50, (shape, view, i, obs.reason)
                    out.append((shape, view, i, img, obs, copy.copy(trk._curve)))  # this frame's state
    return out


def test_curve_geometry_matches_the_reference(tracked_views):
    rng = np.random.default_rng(5)
    for *_, obs, _ct in tracked_views:
        c, r = ImageCurve(obs.centreline_px), ref.ImageCurveReference(obs.centreline_px)
        np.testing.assert_array_equal(c.points_px, r.points_px)
        np.testing.assert_allclose(c._s, r._s, rtol=0, atol=1e-9)
        L = c.length_px
        sigma = np.concatenate([np.linspace(-30.0, L + 30.0, 997), [0.0, L], c._s[1:-1]])  # ends, knots, beyond
        np.testing.assert_allclose(c.at(sigma), r.at(sigma), rtol=0, atol=1e-9)
        np.testing.assert_allclose(c.tangent(sigma), r.tangent(sigma), rtol=0, atol=1e-12)
        np.testing.assert_allclose(c.normal(sigma), r.normal(sigma), rtol=0, atol=1e-12)
        q = c.at(rng.uniform(0, L, 50)) + rng.normal(0.0, 4.0, (50, 2))
        np.testing.assert_allclose(c.project(q), r.project(q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(c.resampled().points_px, r.resampled().points_px, rtol=0, atol=1e-9)


def test_strips_and_profiles_match_the_reference(tracked_views):
    for *_, img, _obs, ct in tracked_views:
        c, r = ct.curve, ref.ImageCurveReference(ct.curve.points_px)
        s = np.arange(-40.0, c.length_px + 40.0, 1.0)  # beyond the ends: off the image for some
        t = np.arange(-9.0, 10.0)
        for chan in (ct.chan, ct.line_chan):
            a = curve_strip(img, chan.index, chan.invert, c, s, t)
            b = ref.curve_strip(img, chan.index, chan.invert, r, s, t)
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, equal_nan=True)
            a = curve_profile(img, chan.index, chan.invert, c, s, half_width=ct.half_width)
            b = ref.curve_profile(img, chan.index, chan.invert, r, s, half_width=ct.half_width)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, equal_nan=True)
        grey = np.ascontiguousarray(img[..., 1])  # a grey image: the kernel's one-channel view
        np.testing.assert_allclose(curve_strip(grey, 0, False, c, s, t), ref.curve_strip(grey, 0, False, r, s, t),
                                   rtol=0, atol=1e-9, equal_nan=True)


def test_trace_matches_the_reference(tracked_views):
    """Traced from the middle third of the tracked curve (unlimited and 12 steps per end, as when tracking): the
    same knots; the thread found beyond the part in most cases (a dark marker band next to the part's end stops it:
    the tracker traces from the whole curve's ends)."""
    grew = []
    for shape, view, i, img, _obs, ct in tracked_views:
        c = ct.curve
        L = c.length_px
        part = ImageCurve(c.at(np.linspace(L / 3, 2 * L / 3, 12)))
        for kw in (dict(), dict(max_steps=12)):
            a = trace(img, ct.line_chan, part, width_px=ct.width_px, height=ct.height, **kw)
            b = ref.trace(img, ct.line_chan.index, ct.line_chan.invert, ref.ImageCurveReference(part.points_px),
                          width_px=ct.width_px, height=ct.height, **kw)
            assert a.points_px.shape == b.points_px.shape, (shape, view, i, kw)
            np.testing.assert_allclose(a.points_px, b.points_px, rtol=0, atol=1e-9)
            grew.append(a.length_px > part.length_px + 24.0)
    assert np.mean(grew) > 0.5, grew


def _smooth_inputs(tracked_views):
    """The inputs of refine_curve's smoothing on the tracked frames, and synthetic ones that reach its other
    branches: a long gap (the knots every other one, or none admissible), outliers (rejections), too few samples."""
    from mono_core.curve import _ridges
    rng = np.random.default_rng(9)
    for *_, img, _obs, ct in tracked_views:
        c = ct.curve.resampled()
        centre, height = _ridges(img, ct.line_chan, c, c._s, 3.0, ct.width_px)
        good = np.isfinite(centre) & (height > 0)
        yield c._s, centre, good & (height > 0.5 * np.median(height[good])), 24.0
    s = np.arange(0.0, 300.0, 6.0)
    for gap in ((60, 90), (60, 130), (30, 250), (24, 270), (0, 260)):  # (30, 250): every other knot; (24, 270): none
        d = 0.3 * np.sin(s / 40) + rng.normal(0, 0.05, s.size)
        d[rng.choice(s.size, 4, replace=False)] += 3.0
        ok = ~((s > gap[0]) & (s < gap[1]))
        yield s, d, ok, 24.0


def test_robust_smooth_matches_lsq_univariate_spline(tracked_views):
    from mono_core.curve import _robust_smooth
    branches = set()
    for s, d, ok, knot in _smooth_inputs(tracked_views):
        a, ok_a = _robust_smooth(s, d, ok, knot)
        b, ok_b = ref.robust_smooth(s, d, ok, knot)
        np.testing.assert_array_equal(ok_a, ok_b)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        branches.add("none" if a is None else ("rejected" if ok_a.sum() < (ok & np.isfinite(d)).sum() else "all"))
    assert branches == {"none", "rejected", "all"}, branches
