"""stereo.adjust: analytic Jacobians vs finite differences, Gauss-Newton covariances vs Monte-Carlo, and the
band-centre (perspective) correction against the renderer's geometry."""

import math

import numpy as np
import pytest

from service.synthetic import preset, render_frame
from stereo import adjust as adj
from stereo.estimator import StereoStrainEstimator


def _Rt(rig):
    return rig.T_right_left[:3, :3], rig.T_right_left[:3, 3]


def test_point_jacobian_matches_finite_differences(rig):
    R, t = _Rt(rig)
    X = np.array([[3.0, -2.0, 58.0], [-6.0, 4.0, 67.0]])
    _, J = adj.point_jacobians(R, t, X)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (adj.point_jacobians(R, t, X + e)[0] - adj.point_jacobians(R, t, X - e)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, i], fd, rtol=1e-6, atol=1e-10)


def test_line_jacobian_matches_finite_differences(rig, h):
    R, t = _Rt(rig)
    P = h.suture_points(angle_deg=40.0, depth_mm=62.0, azimuth_deg=35.0)
    D = (P[-1] - P[0]) / np.linalg.norm(P[-1] - P[0])
    P0 = P[0] - (P[0] @ D) * D
    s = (P - P0) @ D
    _, J, _ = adj.line_jacobian(R, t, P0, D, s)
    eps = 1e-6
    for p in range(4 + len(s)):
        step = np.zeros(4 + len(s))
        step[p] = eps
        # the same parametrisation as the solver's update (adjust._apply_step), to first order
        up = adj.line_jacobian(R, t, *adj._apply_step(P0, D, s, step))[0]
        dn = adj.line_jacobian(R, t, *adj._apply_step(P0, D, s, -step))[0]
        np.testing.assert_allclose(J[:, :, p], (up - dn) / (2 * eps), rtol=1e-5, atol=1e-9)


def test_line_covariance_matches_monte_carlo(rig, h):
    """cov_s of the joint line adjustment predicts the scatter of the abscissae (400 noisy draws)."""
    R, t = _Rt(rig)
    rng = np.random.default_rng(11)
    P = h.suture_points(angle_deg=45.0, depth_mm=60.0, azimuth_deg=35.0)
    xyl0, xyr0 = [v[:, :2] / v[:, 2:] for v in (P, P @ R.T + t)]
    sa, sp = 0.02, 0.03  # px along / across
    f = 1100.0
    d_l = (xyl0[-1] - xyl0[0]) / np.linalg.norm(xyl0[-1] - xyl0[0])
    d_r = (xyr0[-1] - xyr0[0]) / np.linalg.norm(xyr0[-1] - xyr0[0])
    J = np.broadcast_to(np.eye(2) * f, (len(P), 2, 2))  # a pinhole of focal f in normalised units
    Sl = adj.whitening(J, d_l, np.full(len(P), sa), np.full(len(P), sp))
    Sr = adj.whitening(J, d_r, np.full(len(P), sa), np.full(len(P), sp))
    D = (P[-1] - P[0]) / np.linalg.norm(P[-1] - P[0])
    P0 = P[0] - (P[0] @ D) * D
    s_true = (P - P0) @ D
    est, pred = [], None
    for _ in range(400):
        def noisy(xy, d):
            n = np.array([-d[1], d[0]])
            return xy + (rng.normal(0, sa, (len(P), 1)) * d + rng.normal(0, sp, (len(P), 1)) * n) / f
        sol = adj.adjust_line(R, t, P0, D, s_true, noisy(xyl0, d_l), noisy(xyr0, d_r), Sl, Sr, n_iter=2)
        est.append(sol.s - sol.s[0])
        pred = sol.cov_s
    est = np.array(est)
    chord = est[:, -1]
    var_pred = pred[0, 0] + pred[-1, -1] - 2 * pred[0, -1]
    ratio = np.var(chord) / var_pred
    # the variance of a 400-sample variance estimate: +-2 * sqrt(2/400) ~ +-14 %
    assert 0.8 < ratio < 1.25, ratio
    assert abs(np.mean(chord) - (s_true[-1] - s_true[0])) < 4 * math.sqrt(var_pred / 400)
    # every marker's abscissa relative to the first, not only the chord: the same +-14 % band
    var_rel = np.diag(pred)[1:] + pred[0, 0] - 2 * pred[0, 1:]
    assert np.all(np.abs(np.var(est[:, 1:], axis=0) / var_rel - 1.0) < 0.2), np.var(est[:, 1:], axis=0) / var_rel


def test_points_covariance_matches_monte_carlo(rig, h):
    R, t = _Rt(rig)
    rng = np.random.default_rng(12)
    P = h.suture_points(angle_deg=30.0, depth_mm=65.0, azimuth_deg=60.0, n=3)
    xyl0, xyr0 = [v[:, :2] / v[:, 2:] for v in (P, P @ R.T + t)]
    f, sg = 1100.0, 0.05
    S = np.broadcast_to(np.eye(2) * f / sg, (len(P), 2, 2))
    Xs = []
    for _ in range(400):
        X, C, _ = adj.adjust_points(R, t, P, xyl0 + rng.normal(0, sg / f, xyl0.shape),
                                    xyr0 + rng.normal(0, sg / f, xyr0.shape), S, S, n_iter=2)
        Xs.append(X)
    Xs = np.array(Xs)
    ratio = np.var(Xs[:, :, 2], axis=0) / C[:, 2, 2]  # depth, the worst-conditioned axis
    assert np.all((0.8 < ratio) & (ratio < 1.25)), ratio


def test_band_centre_bias_against_rendered_band_ends(rig, synth_rig):
    """The bias equals the middle of the projected band ends minus the projected centre (renderer geometry)."""
    sc = preset("oblique")
    k = int(np.argmax([sc.angle_deg(i) for i in range(0, sc.n_frames, 10)])) * 10  # the steepest (~55 deg)
    spec = sc.spec
    half = spec.marker_length_mm / 2 * (1 + sc.strain[k])
    X = sc.markers_mm(k)
    ends = [sc.material_points_mm(k, spec.u_markers_mm + sgn * spec.marker_length_mm / 2) for sgn in (-1, 1)]
    D = (X[-1] - X[0]) / np.linalg.norm(X[-1] - X[0])
    b = adj.band_centre_bias_px(rig.left, X, D, half)
    ql_a, ql_b, ql_c = synth_rig.project(ends[0])[0], synth_rig.project(ends[1])[0], synth_rig.project(X)[0]
    np.testing.assert_allclose(b, 0.5 * (ql_a + ql_b) - ql_c, atol=1e-6)
    assert np.all(np.linalg.norm(b, axis=1) > 0.03)  # perspective: not negligible at ~55 deg


@pytest.fixture(scope="module")
def steep_frames():
    """Two rendered frames of the oblique preset at its steepest (~55 deg), full size."""
    sc = preset("oblique")
    k = int(np.argmax([sc.angle_deg(i) for i in range(0, sc.n_frames, 5)])) * 5
    return sc, [render_frame(sc, k + j) for j in range(2)]


def test_band_correction_removes_the_perspective_bias_end_to_end(rig, steep_frames):
    """Rendered frames at ~55 deg -> trackers -> estimator: the tracked centres are the band centres in the image;
    the projected 3D centres plus the estimator's bias model (with its own band length from the tracked lengths)
    match them to within the noise, the projected 3D centres alone are off by the perspective bias."""
    from mono_core.tracker import SutureTracker

    sc, frames = steep_frames
    tl, tr = SutureTracker(), SutureTracker()
    est = StereoStrainEstimator(rig, reference_length_mm=40.0)
    raw, fixed, sig = [], [], []
    for fr in frames:
        ol, orr = tl.update(fr.left), tr.update(fr.right)
        m = est.update(ol, orr, fr.truth.t_s)
        assert m.status == "ok", m.reason
        assert m.band_length_mm == pytest.approx(sc.spec.marker_length_mm * (1 + fr.truth.strain), rel=0.02)
        Xt = fr.truth.markers_mm
        D = (Xt[-1] - Xt[0]) / np.linalg.norm(Xt[-1] - Xt[0])
        R, t = _Rt(rig)
        for obs, model, X, Dv, qt in ((ol, rig.left, Xt, D, fr.truth.markers_px_left),
                                      (orr, rig.right, Xt @ R.T + t, R @ D, fr.truth.markers_px_right)):
            b = adj.band_centre_bias_px(model, X, Dv, m.band_length_mm / 2)
            raw.append((obs.markers_px - qt) @ obs.direction_px)
            fixed.append((obs.markers_px - qt - b) @ obs.direction_px)
            sig.append(obs.sigma_px)
    raw, fixed, sig = np.concatenate(raw), np.concatenate(fixed), np.concatenate(sig)
    n = raw.size
    assert abs(fixed.mean()) < 4 * sig.mean() / math.sqrt(n) + 0.003, fixed
    assert np.sqrt(np.mean(fixed ** 2)) < 3 * sig.mean() + 0.005
    assert abs(raw.mean()) > 0.04  # the bias the correction removes (~0.07 px here)
