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


# ------------------------------------------------------------------------------------------ the estimator's path
from dataclasses import dataclass, field  # noqa: E402

from stereo.estimator import StereoStrainEstimator  # noqa: E402


@dataclass(frozen=True, eq=False)
class CurvedObs:
    """A tracker's observation of a curved thread: markers and the image centreline."""

    markers_px: np.ndarray
    sigma_px: np.ndarray
    centreline_px: np.ndarray
    marker_ids: np.ndarray = field(default_factory=lambda: np.arange(5, dtype=np.int64))
    status: str = "ok"
    reason: str = ""
    epoch: int = 1

    @property
    def direction_px(self):
        d = self.markers_px[-1] - self.markers_px[0]
        return d / np.linalg.norm(d)


def _tangents(c, q):
    seg = np.diff(c, axis=0)
    mid = 0.5 * (c[1:] + c[:-1])
    j = np.argmin(((q[:, None] - mid[None]) ** 2).sum(2), axis=1)
    t = seg[j]
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _observe(sc, frame, rng, sigma_along=0.02, sigma_across=0.06):
    """Both views' observations of ``frame``: projected markers with noise along / across the curve."""
    m = sc.markers_mm(frame)
    u = np.linspace(*sc.spec.u_range_mm, 400)
    dense = sc.material_points_mm(frame, u)
    out = []
    for k in (0, 1):
        q = sc.rig.project(m)[k]
        c = sc.rig.project(dense)[k]
        t = _tangents(c, q)
        n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        qn = (q + t * (sigma_along * rng.standard_normal(5))[:, None]
              + n * (sigma_across * rng.standard_normal(5))[:, None])
        out.append(CurvedObs(qn, np.full(5, sigma_along), c))
    return out


@pytest.mark.parametrize("shape", SHAPES)
def test_estimator_curved_strain(rig, shape):
    """Through the estimator, with the curve tracker's noise (0.02 px along, 0.06 px across the thread): the
    arc-length strain follows the material strain (RMSE within the propagated sigma: markers triangulated one by
    one, 0.06-0.12 % measured), 2-sigma coverage 85-99.5 %, length_mm is the arc (within 4 sigma), chord_mm the
    chord; the straight-chord strain on the same frames is worse (bow, S)."""
    rng = np.random.default_rng(5)
    sc = preset("curved", shape=shape)
    est = StereoStrainEstimator(rig, tare_frames=10)
    err, z, chord_err, sig = [], [], [], []
    c0 = None
    for f in range(0, sc.n_frames, 2):
        ol, orr = _observe(sc, f, rng)
        m = est.update(ol, orr, sc.t_s(f))
        ct = curve_truth(sc, f)
        if f < 20:
            assert m.status == "tare", m.reason
            c0 = ct.chord_mm if c0 is None else c0
            continue
        assert m.status == "ok", m.reason
        assert m.method == "curve" and "curved suture under tension" in m.reason
        assert m.length_mm == pytest.approx(ct.arc_mm, abs=4 * m.length_sigma_mm)
        assert m.chord_mm == pytest.approx(ct.chord_mm, abs=4 * m.length_sigma_mm)
        # a second derivative of 5 noisy markers (+-0.002 /mm of noise on 10 mm spacing; the S's two lobes are
        # undersampled, its ends extrapolated): within a factor 2
        assert 0.5 * ct.curvature_max_per_mm - 0.002 < m.curvature_max_per_mm < 2 * ct.curvature_max_per_mm + 0.002
        err.append(m.strain - ct.strain)
        z.append((m.strain - ct.strain) / m.strain_sigma)
        sig.append(m.strain_sigma)
        chord_err.append(m.chord_mm / c0 - 1 - ct.strain)
        assert len(m.segment_strains) == 4
    rmse = float(np.sqrt(np.mean(np.square(err))))
    within = float(np.mean(np.abs(z) < 2))
    # the error is the propagated noise (and the spline's 0.02 %): RMSE within 1.25 x the RMS sigma, <= 0.15 %
    assert rmse <= 1.25 * float(np.sqrt(np.mean(np.square(sig)))) and rmse <= 1.5e-3, rmse
    assert 0.85 <= within <= 0.995, within
    assert abs(np.mean(err)) < 2e-4  # no bias: the chord's is systematic (+0.05 % on average, bow and S)
    if shape != "edge":
        assert np.mean(chord_err) > 4e-4


def test_estimator_slack_when_pushed(rig):
    """A curved thread pushed together (same arc, more bow than at the tare) is slack, with the reason."""
    rng = np.random.default_rng(6)
    sc = preset("curved", shape="bow", n_frames=30)
    est = StereoStrainEstimator(rig, tare_frames=10)
    for f in range(10):
        est.update(*_observe(sc, f, rng), sc.t_s(f))
    pushed = sc.with_(amplitude_mm=np.full(sc.n_frames, 3.0))  # twice the bow, the same arc length
    m = est.update(*_observe(pushed, 15, rng), 0.5)
    assert m.status == "slack" and "not under tension" in m.reason and m.strain is None
    m = est.update(*_observe(sc, 16, rng), 0.53)
    assert m.status == "ok"


def test_estimator_refuses_a_loop(rig):
    rng = np.random.default_rng(7)
    sc = preset("curved", shape="bow", n_frames=12)
    est = StereoStrainEstimator(rig, tare_frames=10)
    for f in range(10):
        est.update(*_observe(sc, f, rng), sc.t_s(f))
    ol, orr = _observe(sc, 11, rng)
    # markers 2 and 3 exchanged in both views: the thread would run back
    sw = [3, 2]
    ol2 = CurvedObs(ol.markers_px[[0, 1, 3, 2, 4]], ol.sigma_px, ol.centreline_px)
    or2 = CurvedObs(orr.markers_px[[0, 1, 3, 2, 4]], orr.sigma_px, orr.centreline_px)
    del sw
    m = est.update(ol2, or2, 1.0)
    assert m.status in ("lost", "mismatch") and m.strain is None and m.reason
