"""stereo.curve: a 3D spline through the markers, its arc lengths, their covariance, the arc-length strain."""

import numpy as np
import pytest

from service.synthetic import preset
from service.synthetic.curved import SHAPES, curve_truth
from stereo.curve import CurveFit, arc_strain, fit_curve


def _iso(M, s=0.01):
    return np.tile(np.eye(3) * s * s, (M, 1, 1))


@pytest.mark.parametrize("shape", SHAPES)
def test_arc_length_of_exact_markers(shape):
    """On the rendered shapes the spline's arc lengths (exact markers) are within its interpolation error:
    0.1 mm for the 10 mm segment on the 15 mm edge, and the strain after a tare within 0.02 % (segments 0.04 %);
    the chord's strain error is larger on the bow and the S."""
    sc = preset("curved", shape=shape)
    ref = fit_curve(sc.markers_mm(0), _iso(5))
    assert isinstance(ref, CurveFit)
    np.testing.assert_allclose(ref.segment_arc_mm, curve_truth(sc, 0).segment_arc_mm, atol=0.1)
    worst, worst_seg, worst_chord = 0.0, 0.0, 0.0
    for f in range(0, sc.n_frames, 7):
        ct = curve_truth(sc, f)
        fit = fit_curve(sc.markers_mm(f), _iso(5))
        st = arc_strain(fit, ref.segment_arc_mm)
        worst = max(worst, abs(st.strain - ct.strain))
        worst_seg = max(worst_seg, float(np.abs(st.segment_strains - ct.segment_strains).max()))
        worst_chord = max(worst_chord, abs(fit.chord_mm / ref.chord_mm - 1 - ct.strain))
        assert fit.chord_mm == pytest.approx(ct.chord_mm)
    assert worst < 2e-4 and worst_seg < 4e-4
    if shape != "edge":
        assert worst_chord > 5 * worst


def test_straight_is_the_chord():
    X = np.array([0.0, 0.0, 60.0]) + np.outer(np.arange(5) * 10.0, np.array([0.6, 0.0, 0.8]))
    fit = fit_curve(X, _iso(5))
    assert fit.arc_mm == pytest.approx(40.0, abs=1e-9) and fit.chord_mm == pytest.approx(40.0)
    assert fit.curvature_max_per_mm < 1e-9


def test_circle_arc():
    """Markers on a circle of radius 15 mm: arc lengths R dphi to the spline's error, curvature 1/R."""
    R, dphi = 15.0, 10.0 / 15.0 / 2
    phi = np.arange(5) * dphi
    X = np.stack([R * np.sin(phi), R * (1 - np.cos(phi)), 60 + 0 * phi], axis=1)
    fit = fit_curve(X, _iso(5))
    np.testing.assert_allclose(fit.segment_arc_mm, R * dphi, rtol=4e-4)  # end segments: 2e-4
    assert fit.arc_mm == pytest.approx(4 * R * dphi, rel=1.5e-4)
    assert fit.curvature_max_per_mm == pytest.approx(1 / R, rel=0.1)  # not-a-knot ends: +7 %


def test_jacobian_finite_differences():
    sc = preset("curved", shape="edge")
    X = sc.markers_mm(30)
    fit = fit_curve(X, _iso(5))
    h = 1e-6
    for k in range(5):
        for c in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[k, c] += h
            Xm[k, c] -= h
            num = (fit_curve(Xp, _iso(5)).segment_arc_mm - fit_curve(Xm, _iso(5)).segment_arc_mm) / (2 * h)
            np.testing.assert_allclose(fit.jacobian[:, k, c], num, atol=1e-6)


def test_sigma_monte_carlo():
    """The propagated arc and strain sigmas match the spread of noisy markers (anisotropic, depth-heavy
    covariance as from a triangulation) within 10 %."""
    rng = np.random.default_rng(11)
    sc = preset("curved", shape="bow")
    X = sc.markers_mm(0)
    C = np.tile(np.diag([0.004 ** 2, 0.004 ** 2, 0.02 ** 2]), (5, 1, 1))
    fit = fit_curve(X, C)
    ref = fit.segment_arc_mm
    arcs, strains = [], []
    Lc = np.linalg.cholesky(C[0])
    for _ in range(3000):
        Xn = X + rng.standard_normal((5, 3)) @ Lc.T
        f = fit_curve(Xn, C)
        arcs.append(f.arc_mm)
        strains.append(arc_strain(f, ref).strain)
    assert np.std(arcs) == pytest.approx(fit.arc_sigma_mm, rel=0.1)
    assert np.mean(arcs) == pytest.approx(fit.arc_mm, abs=3 * fit.arc_sigma_mm / np.sqrt(3000) + 1e-4)
    assert np.std(strains) == pytest.approx(arc_strain(fit, ref).strain_sigma, rel=0.1)


def test_uniform_stretch_and_reference_noise():
    sc = preset("curved", shape="s")
    f0 = fit_curve(sc.markers_mm(0), _iso(5, 0.01))
    st = arc_strain(f0, f0.segment_arc_mm * 0.99)
    assert st.strain == pytest.approx(1 / 0.99 - 1)
    np.testing.assert_allclose(st.segment_strains, 1 / 0.99 - 1)
    assert st.chi2 < 1e-12
    with_ref = arc_strain(f0, f0.segment_arc_mm, n_reference=4)
    assert with_ref.strain_sigma == pytest.approx(arc_strain(f0, f0.segment_arc_mm).strain_sigma * np.sqrt(1.25),
                                                  rel=1e-6)


def test_knot_between_markers_fails_uniformity():
    """A segment 0.3 mm shorter than its reference (a knot taking up thread) stands out in chi2."""
    sc = preset("curved", shape="bow")
    f0 = fit_curve(sc.markers_mm(0), _iso(5, 0.01))
    r = f0.segment_arc_mm.copy()
    r[2] += 0.3
    assert arc_strain(f0, r).chi2 > 100


@pytest.mark.parametrize("case, match", [
    ("two", "too short"), ("loop", "runs back"), ("fold", "folds back"), ("sharp", "too curved"),
    ("double", "coincide")])
def test_refusals(case, match):
    d = np.array([1.0, 0.0, 0.0])
    X = np.array([0.0, 0.0, 60.0]) + np.outer(np.arange(5) * 10.0, d)
    if case == "two":
        X = X[:2]
    elif case == "loop":
        X[3] = X[2] + [-3.0, 8.0, 0.0]
        X[4] = X[3] + [-9.0, -1.0, 0.0]
    elif case == "fold":  # a spiral: every turn 55 deg, the fifth marker comes back towards the first
        ang = np.radians(55.0 * np.arange(5))
        X = np.concatenate([[[0.0, 0.0, 60.0]], [0.0, 0.0, 60.0] + np.cumsum(
            10.0 * np.stack([np.cos(ang), np.sin(ang), 0 * ang], axis=1), axis=0)])
    elif case == "sharp":
        X[3:] = X[2] + 10.0 * np.outer([1.0, 2.0], [np.cos(np.radians(70)), np.sin(np.radians(70)), 0.0])
    elif case == "double":
        X[3] = X[2]
    got = fit_curve(X, _iso(len(X)))
    assert isinstance(got, str) and match in got
