"""The compiled not-a-knot splines of ``stereo._curve_kernels`` (the 3D curve of a curved thread) against their
references (``stereo._curve_reference``: scipy's ``CubicSpline``), on the markers of the rendered curved shapes
(bow, S, edge; every 20th frame), with 1-sigma-sized noise of 0.02 mm, 3 to 5 markers. Values agree to 1e-9 mm;
the knot Jacobian (central differences of step 1e-5 of a ~10 mm chord) to 1e-9, the rounding of arcs of ~10 mm
(1e-14 mm) over that step."""

from __future__ import annotations

import numpy as np
import pytest

from service.synthetic import preset
from service.synthetic.curved import SHAPES
from stereo import _curve_kernels as ck
from stereo import _curve_reference as ref
from stereo.curve import _WG, _XG, fit_curve


def _cases():
    rng = np.random.default_rng(11)
    for shape in SHAPES:
        sc = preset("curved", shape=shape)
        for f in range(0, sc.n_frames, 20):
            X = sc.markers_mm(f) + rng.normal(0.0, 0.02, (5, 3))
            for sub in (slice(0, 5), slice(1, 5), slice(0, 3)):
                Xs = np.ascontiguousarray(X[sub])
                tk = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Xs, axis=0), axis=1))])
                yield shape, f, Xs, tk


def test_splines_match_scipy():
    n = 0
    for shape, f, X, tk in _cases():
        m = ck.second_derivatives(tk, X)
        np.testing.assert_allclose(m, ref.second_derivatives(tk, X), rtol=0, atol=1e-9, err_msg=f"{shape} {f}")
        xq = np.linspace(-2.0, tk[-1] + 2.0, 301)  # and beyond the ends
        for nu in (0, 1, 2):
            np.testing.assert_allclose(ck.evaluate(tk, X, m, xq, nu), ref.evaluate(tk, X, m, xq, nu), rtol=0,
                                       atol=1e-9, err_msg=f"{shape} {f} nu={nu}")
        eye = np.eye(len(X))
        np.testing.assert_allclose(ck.evaluate(tk, eye, ck.second_derivatives(tk, eye), xq, 1),
                                   ref.evaluate(tk, eye, None, xq, 1), rtol=0, atol=1e-9)
        np.testing.assert_allclose(ck.segment_arcs(tk, X, _XG, _WG), ref.segment_arcs(tk, X, _XG, _WG), rtol=0,
                                   atol=1e-9)
        J, Jr = ck.knot_jacobian(X, tk, _XG, _WG), ref.knot_jacobian(X, tk, _XG, _WG)
        np.testing.assert_allclose(J, Jr, rtol=1e-6, atol=1e-9)  # rounding of arcs ~10 mm over a step of 1e-4 mm
        n += 1
    assert n == 3 * 3 * 13


def test_fit_curve_arcs_and_their_jacobian():
    """fit_curve on the compiled splines: the arcs are the reference's, and the full Jacobian (the fixed-knot part
    plus the knots') matches central differences of the reference's arcs in the markers."""
    for shape, f, X, tk in list(_cases())[::9]:
        fit = fit_curve(X, np.tile(np.eye(3) * 1e-4, (len(X), 1, 1)))
        assert not isinstance(fit, str), fit
        np.testing.assert_allclose(fit.segment_arc_mm, ref.segment_arcs(tk, X, _XG, _WG), rtol=0, atol=1e-9)
        num = np.zeros_like(fit.jacobian)
        for k in range(len(X)):
            for a in range(3):
                d = np.zeros_like(X)
                d[k, a] = 1e-5
                arcs = []
                for Y in (X + d, X - d):
                    t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Y, axis=0), axis=1))])
                    arcs.append(ref.segment_arcs(t, Y, _XG, _WG))
                num[:, k, a] = (arcs[0] - arcs[1]) / 2e-5
        np.testing.assert_allclose(fit.jacobian, num, rtol=0, atol=2e-5, err_msg=f"{shape} {f}")


@pytest.mark.parametrize("M", [3, 4])
def test_few_markers(M):
    """3 knots: one parabola (scipy's not-a-knot with 3 points); 4 knots: one cubic."""
    tk = np.array([0.0, 1.0, 2.5, 4.0])[:M]
    Y = np.stack([tk, tk ** 2, tk ** 3 if M == 4 else 0 * tk], axis=1)
    m = ck.second_derivatives(tk, Y)
    np.testing.assert_allclose(m, ref.second_derivatives(tk, Y), atol=1e-12)
    np.testing.assert_allclose(m[:, 1], 2.0, atol=1e-12)
