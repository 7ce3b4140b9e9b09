"""stereo.estimator / geometry / correspondence on synthetic markers projected through the renderer's rig.

Ground truth: straight sutures 15-55 degrees out of the image plane at 55-70 mm depth, projected with
``SyntheticRig.project`` (distorting lenses), plus Gaussian pixel noise of known sigma.
"""

import math

import numpy as np
import pytest

from mono_core.errors import InputError
from stereo import geometry as geo
from stereo.estimator import StereoStrainEstimator
from stereo.lens import Lens

F_PX, B_MM = 1100.0, 5.5


def noisy(q, rng, sigma_along, sigma_perp):
    d = q[-1] - q[0]
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    return q + rng.normal(0, sigma_along, (len(q), 1)) * d + rng.normal(0, sigma_perp, (len(q), 1)) * n


def pair(h, synth_rig, P, rng, sigma, sigma_perp=None):
    sp = sigma if sigma_perp is None else sigma_perp
    ql, qr = synth_rig.project(P)
    return h.make_obs(noisy(ql, rng, sigma, sp), sigma), h.make_obs(noisy(qr, rng, sigma, sp), sigma)


@pytest.mark.parametrize("angle_deg", [15.0, 35.0, 55.0])
@pytest.mark.parametrize("depth_mm", [55.0, 70.0])
def test_triangulated_markers_3d_error(h, rig, synth_rig, angle_deg, depth_mm):
    rng = np.random.default_rng(1)
    sigma = 0.1
    P = h.suture_points(angle_deg=angle_deg, depth_mm=depth_mm, azimuth_deg=60.0)
    est = StereoStrainEstimator(rig, reference_length_mm=40.0, method="points")
    errs = []
    for i in range(20):
        m = est.update(*pair(h, synth_rig, P, rng, sigma), t_s=i)
        assert m.status == "ok", m.reason
        errs.append(np.linalg.norm(m.markers_mm - P, axis=-1))
    # depth dominates: sigma_z = z^2 / (f b) * sqrt(2) sigma (markers are up to ~16 mm deeper than the centre)
    z = depth_mm + 20.0 * math.sin(math.radians(angle_deg))
    sigma_z = z**2 / (F_PX * B_MM) * math.sqrt(2) * sigma
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert rms < 1.5 * sigma_z
    assert m.angle_deg == pytest.approx(angle_deg, abs=2.0)
    assert m.residual_px < 3 * sigma


def test_strain_error_within_noise(h, rig, synth_rig):
    rng = np.random.default_rng(2)
    est = StereoStrainEstimator(rig, reference_length_mm=40.0, perp_sigma_px=0.02)
    errs, sigmas = [], []
    for i in range(60):
        strain = 0.01 * (i % 3)
        P = h.suture_points(angle_deg=40.0, depth_mm=62.0, azimuth_deg=70.0, strain=strain)
        m = est.update(*pair(h, synth_rig, P, rng, 0.1, 0.02), t_s=i)
        assert m.status == "ok", m.reason
        errs.append(m.strain - strain)
        sigmas.append(m.strain_sigma)
        assert len(m.segment_strains) == 4
    errs, sig = np.array(errs), float(np.mean(sigmas))
    assert sig < 0.0005  # 0.05 % strain at 0.1 px along-line noise
    assert np.sqrt(np.mean(errs**2)) < 1.5 * sig
    assert abs(errs.mean()) < 4 * sig / math.sqrt(len(errs))


@pytest.mark.parametrize("motion", ["translate", "rotate", "depth"])
def test_rigid_motion_gives_zero_strain(h, rig, synth_rig, motion):
    """Noise-free: exact; the suture moves 10 mm / rotates 30 deg out of plane / goes 20 mm deeper."""
    est = StereoStrainEstimator(rig, tare_frames=1)
    for k in range(6):
        f = k / 5
        if motion == "translate":
            P = h.suture_points(angle_deg=30.0, depth_mm=60.0, centre_xy_mm=(10.0 * f - 5.0, 0.0), azimuth_deg=70.0)
        elif motion == "rotate":
            P = h.suture_points(angle_deg=15.0 + 30.0 * f, depth_mm=62.0, azimuth_deg=70.0)
        else:
            P = h.suture_points(angle_deg=30.0, depth_mm=55.0 + 20.0 * f, azimuth_deg=70.0)
        ql, qr = synth_rig.project(P)
        m = est.update(h.make_obs(ql, 0.05), h.make_obs(qr, 0.05), t_s=k)
        assert m.status == ("tare" if k == 0 else "ok"), m.reason
        if k:
            assert abs(m.strain) < 1e-6
            assert m.length_mm == pytest.approx(40.0, abs=1e-4)


def test_uncertainty_coverage_monte_carlo(h, rig, synth_rig):
    """|error| < 2 sigma in 90-98 % of frames over random poses, along / across noise told to the estimator
    (independent frames: exact reference)."""
    rng = np.random.default_rng(3)
    inside = []
    for i in range(300):
        strain = rng.uniform(0.0, 0.02)
        P = h.suture_points(angle_deg=rng.uniform(15, 55), depth_mm=rng.uniform(55, 70), strain=strain,
                            azimuth_deg=rng.uniform(0, 180), centre_xy_mm=tuple(rng.uniform(-4, 4, 2)))
        sigma, sp = rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.1)
        est = StereoStrainEstimator(rig, reference_length_mm=40.0, perp_sigma_px=sp, sigma_floor_px=0.0)
        m = est.update(*pair(h, synth_rig, P, rng, sigma, sp), t_s=i)
        if m.status == "ok":
            inside.append(abs(m.strain - strain) < 2 * m.strain_sigma)
    assert len(inside) > 250
    assert 0.90 <= np.mean(inside) <= 0.98


def test_points_versus_line_constraint(h, rig, synth_rig):
    """Which 3D solver is more accurate, and by how much: each method's error matches its predicted sigma,
    and the per-frame choice (auto) is at least as good as the better one. The modelled covariance is the truth
    here (adaptive_noise off): the solvers' propagated precisions are compared under the same model, not under
    each one's data-driven scale (0.9-1.0 here, from its own residuals)."""
    rms, pred = {}, {}
    for method in ("points", "line", "auto"):
        rng = np.random.default_rng(4)
        est = StereoStrainEstimator(rig, reference_length_mm=40.0, method=method, perp_sigma_px=0.02,
                                    adaptive_noise=False)
        e, s = [], []
        for i in range(150):
            P = h.suture_points(angle_deg=35.0, depth_mm=60.0, azimuth_deg=80.0)
            m = est.update(*pair(h, synth_rig, P, rng, 0.2, 0.02), t_s=i)
            assert m.status == "ok"
            assert m.method == ("points" if method == "points" else "line")
            e.append(m.strain)
            s.append(m.strain_sigma)
        rms[method], pred[method] = float(np.sqrt(np.mean(np.square(e)))), float(np.mean(s))
        assert rms[method] == pytest.approx(pred[method], rel=0.25)
    assert pred["line"] < pred["points"]
    assert rms["auto"] <= 1.1 * min(rms["points"], rms["line"])


def test_statuses(h, rig, synth_rig):
    rng = np.random.default_rng(5)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=60.0)
    est = StereoStrainEstimator(rig, tare_frames=2)
    ol, orr = pair(h, synth_rig, P, rng, 0.1)
    assert est.update(ol, h.lost_obs(), 0.0).status == "one_view"
    assert est.update(h.lost_obs(), h.lost_obs(), 0.0).status == "lost"
    slack = h.make_obs(orr.markers_px, 0.1, status="slack", reason="curved")
    m = est.update(ol, slack, 0.0)
    assert m.status == "slack" and m.strain is None
    assert [est.update(*pair(h, synth_rig, P, rng, 0.1), t_s=i).status for i in range(3)] == ["tare", "tare", "ok"]
    # right view shifted off the epipolar lines by 15 px: mismatch, no strain
    bad = h.make_obs(orr.markers_px + [0.0, 15.0], 0.1)
    m = est.update(ol, bad, 1.0)
    assert m.status == "mismatch" and m.strain is None and "epipolar" in m.reason


def test_reversed_order_and_marker_in_one_view(h, rig, synth_rig):
    rng = np.random.default_rng(6)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=60.0, strain=0.01)
    est = StereoStrainEstimator(rig, reference_length_mm=40.0 * 1.0)
    ol, orr = pair(h, synth_rig, P, rng, 0.05)
    ref = est.update(ol, orr, 0.0)
    rev = h.make_obs(orr.markers_px[::-1], 0.05, ids=np.arange(10, 15))
    m = est.update(ol, rev, 1.0)
    assert m.status == "ok"
    np.testing.assert_allclose(m.markers_mm, ref.markers_mm, atol=1e-9)
    np.testing.assert_allclose(m.markers_px_right, orr.markers_px, atol=0)
    # the last marker hidden in the right view: reported, and strain from the remaining span
    m = est.update(ol, h.make_obs(orr.markers_px[:-1], 0.05), 2.0)
    assert m.status == "ok" and "one view only" in m.reason and "left [4]" in m.reason
    assert len(m.markers_mm) == 4
    assert m.strain == pytest.approx(0.01, abs=4 * m.strain_sigma)


def test_retare(h, rig, synth_rig):
    est = StereoStrainEstimator(rig, tare_frames=1)
    px_len = []
    for k, strain in enumerate([0.0, 0.01]):
        ql, qr = synth_rig.project(h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=60.0, strain=strain))
        m = est.update(h.make_obs(ql, 0.05), h.make_obs(qr, 0.05), t_s=k)
        px_len.append(np.linalg.norm(ql[-1] - ql[0]))
    assert m.strain == pytest.approx(0.01, abs=1e-6)
    assert m.visible_strain_left == pytest.approx(px_len[1] / px_len[0] - 1.0, abs=1e-12)
    est.tare()
    assert est.update(h.make_obs(ql, 0.05), h.make_obs(qr, 0.05), t_s=2).status == "tare"
    m = est.update(h.make_obs(ql, 0.05), h.make_obs(qr, 0.05), t_s=3)
    assert abs(m.strain) < 1e-6


def test_bad_input(h, rig, synth_rig):
    with pytest.raises(InputError, match="method"):
        StereoStrainEstimator(rig, method="magic")
    with pytest.raises(InputError, match="reference_length_mm"):
        StereoStrainEstimator(rig, reference_length_mm=-1.0)
    est = StereoStrainEstimator(rig)
    ql, qr = synth_rig.project(h.suture_points(angle_deg=30.0, depth_mm=60.0))
    with pytest.raises(InputError, match="sigma_px"):
        est.update(h.make_obs(ql, 0.0), h.make_obs(qr, 0.1), 0.0)
    with pytest.raises(InputError, match=r"markers_px must have shape"):
        est.update(h.make_obs(ql, 0.1), h.Obs("ok", "", qr[:, 0], np.arange(5), np.full(5, 0.1), np.zeros(3),
                                               np.array([1.0, 0.0])), 0.0)


def test_epipolar_distance_is_pixels(h, rig, synth_rig):
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0)
    ql, qr = synth_rig.project(P)
    xyl = geo.unproject_xy(rig.left, ql)
    d0 = geo.epipolar_distance_px(rig, xyl, geo.unproject_xy(rig.right, qr))
    d5 = geo.epipolar_distance_px(rig, xyl, geo.unproject_xy(rig.right, qr + [0.0, 5.0]))
    assert np.max(d0) < 1e-6
    np.testing.assert_allclose(d5, 5.0, atol=0.3)  # first order through the distorting lens


def test_left_reacquisition_restarts_the_reference(h, rig, synth_rig):
    """A new left epoch (identities reassigned) must not reuse the old reference blindly. When the new markers can
    be matched to the previous ones by their 3D positions (the next frame, within max_remap_gap_s), the same
    reference goes on (issue 10: no re-tare, no run of lost); when they cannot (here: 3 s later), the estimator
    does not take a new one silently either (the suture may be loaded): lost until tare(); with auto_retare it
    re-tares."""
    import dataclasses

    ql, qr = synth_rig.project(h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=60.0))
    ol, orr = h.make_obs(ql, 0.05), h.make_obs(qr, 0.05)
    ol2 = dataclasses.replace(ol, epoch=1, marker_ids=ol.marker_ids + 7)           # renumbered
    ol3 = dataclasses.replace(h.make_obs(ql[::-1], 0.05), epoch=2)                 # and the other way round
    est = StereoStrainEstimator(rig, tare_frames=1)
    assert [est.update(ol, orr, t).status for t in (0, 1)] == ["tare", "ok"]
    m = est.update(ol2, orr, 1.5)
    assert m.status == "ok" and "matched to the previous ones" in m.reason, m.reason
    assert m.marker_ids.tolist() == [0, 1, 2, 3, 4] and abs(m.strain) < 1e-6
    m = est.update(ol3, orr, 2.0)
    assert m.status == "ok" and "matched to the previous ones" in m.reason, m.reason
    assert m.marker_ids.tolist() == [0, 1, 2, 3, 4] and abs(m.strain) < 1e-6
    assert est.update(ol3, orr, 2.1).status == "ok"
    ol4 = dataclasses.replace(ol, epoch=3)
    for t in (5.2, 5.3):  # 3 s after the last measured frame: not matched
        m = est.update(ol4, orr, t)
        assert m.status == "lost" and "tare again" in m.reason and "last measured" in m.reason and m.strain is None
    est.tare()
    assert [est.update(ol4, orr, t).status for t in (6, 7)] == ["tare", "ok"]

    auto = StereoStrainEstimator(rig, tare_frames=1, auto_retare=True)
    assert [auto.update(ol, orr, t).status for t in (0, 1)] == ["tare", "ok"]
    m = auto.update(ol2, orr, 2)
    assert m.status == "tare" and "re-acquired" in m.reason and m.strain is None
    assert auto.update(ol2, orr, 3).status == "ok"


def test_reacquisition_that_is_ambiguous_says_why(h, rig, synth_rig):
    """Re-acquired while the suture slid half a marker spacing along itself: no identity rule fits: lost, with
    the reason."""
    import dataclasses

    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=60.0)
    d = (P[1] - P[0]) / np.linalg.norm(P[1] - P[0])
    ql, qr = synth_rig.project(P)
    est = StereoStrainEstimator(rig, tare_frames=1)
    assert [est.update(h.make_obs(ql, 0.05), h.make_obs(qr, 0.05), t).status for t in (0, 1)] == ["tare", "ok"]
    ql2, qr2 = synth_rig.project(P + 5.0 * d)
    m = est.update(dataclasses.replace(h.make_obs(ql2, 0.05), epoch=1), h.make_obs(qr2, 0.05), 1.1)
    assert m.status == "lost" and "ambiguous" in m.reason and "tare again" in m.reason


def test_mislocalised_marker_is_rejected(h, rig, synth_rig):
    """A marker 6 px off along a near-epipolar suture passes the epipolar test but not the consistency gates: it is
    dropped and named, the frame measured from the others (issue 10)."""
    rng = np.random.default_rng(7)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=12.0)
    est = StereoStrainEstimator(rig, tare_frames=5, perp_sigma_px=0.02)
    for i in range(6):
        m = est.update(*pair(h, synth_rig, P, rng, 0.05, 0.01), t_s=i)
    assert m.status == "ok", m.reason
    ol, orr = pair(h, synth_rig, P, rng, 0.05, 0.01)
    q = orr.markers_px.copy()
    q[0] += 6.0 * orr.direction_px
    m = est.update(ol, h.make_obs(q, 0.05), t_s=7)
    assert m.status == "ok" and m.rejected_ids == (0,) and "marker id 0 dropped" in m.reason, m.reason
    assert abs(m.strain) < 4 * m.strain_sigma and m.marker_ids.tolist() == [1, 2, 3, 4]
    q[1] -= 6.0 * orr.direction_px  # two markers off: no single marker explains it
    m = est.update(ol, h.make_obs(q, 0.05), t_s=8)
    assert m.status == "mismatch" and m.strain is None and m.reason


def test_generalised_least_squares_strain_beats_the_outermost_pair(h, rig, synth_rig):
    """The default strain, a generalised least-squares fit over all markers with the abscissae's full
    covariance, is markedly less noisy than the outermost pair (chord) and its sigma matches its error, on
    white noise of known sigma (no model error term: the estimator's statistics alone)."""
    rms, pred = {}, {}
    for estimator in ("fit", "chord"):
        rng = np.random.default_rng(12)
        est = StereoStrainEstimator(rig, reference_length_mm=40.0, strain_estimator=estimator, perp_sigma_px=0.02,
                                    model_sigma_px=0.0, sigma_floor_px=0.0)
        e, s = [], []
        for i in range(200):
            P = h.suture_points(angle_deg=rng.uniform(25, 55), depth_mm=rng.uniform(55, 70),
                                azimuth_deg=rng.uniform(20, 70))
            m = est.update(*pair(h, synth_rig, P, rng, 0.011, 0.02), t_s=i)
            assert m.status == "ok", m.reason
            e.append(m.strain)
            s.append(m.strain_sigma)
        rms[estimator], pred[estimator] = float(np.sqrt(np.mean(np.square(e)))), float(np.sqrt(np.mean(np.square(s))))
        assert rms[estimator] == pytest.approx(pred[estimator], rel=0.2)  # 200 frames: the RMS to ~5 %
    assert rms["fit"] < 0.6 * rms["chord"], rms  # measured 0.011 % vs 0.028 %


def test_previous_pairing_shortcut_equals_the_full_search(h, rig, synth_rig):
    """``match_markers`` with the previous frame's pairs (the per-frame shortcut) gives the full search's answer:
    same direction, one-view markers at either end, reversed right order; a pairing that no longer passes the
    epipolar gate falls back to the search."""
    from stereo.correspondence import match_markers

    rng = np.random.default_rng(11)
    P = h.suture_points(angle_deg=35.0, depth_mm=60.0, azimuth_deg=60.0)
    ql, qr = synth_rig.project(P)
    ql, qr = noisy(ql, rng, 0.05, 0.05), noisy(qr, rng, 0.05, 0.05)
    xl, _ = Lens.of(rig.left).undistort(ql)
    xr, _ = Lens.of(rig.right).undistort(qr)
    sig = np.full(5, 0.05)
    cases = {
        "all": (slice(None), slice(None), False),
        "first hidden right": (slice(None), slice(1, None), False),
        "last hidden left": (slice(0, 4), slice(None), False),
        "reversed right": (slice(None), slice(None, None, -1), True),
    }
    for name, (sl, sr, rev) in cases.items():
        ids_l = np.arange(5)[sl]
        ids_r = (np.arange(5) + 20)[sr]
        a, b = xl[sl], xr[sr]
        full = match_markers(rig, a, b, sig[sl], sig[sr], ids_left=ids_l, ids_right=ids_r)
        prior = {(int(i), int(i) + 20) for i in range(5)}
        fast = match_markers(rig, a, b, sig[sl], sig[sr], prior_pairs=prior, ids_left=ids_l, ids_right=ids_r)
        assert full.status == fast.status == "ok", name
        assert full.reversed == fast.reversed == rev, name
        np.testing.assert_array_equal(fast.idx_left, full.idx_left, err_msg=name)
        np.testing.assert_array_equal(fast.idx_right, full.idx_right, err_msg=name)
        np.testing.assert_allclose(fast.epipolar_px, full.epipolar_px, rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(fast.points_mm, full.points_mm, rtol=0, atol=1e-9, err_msg=name)
        assert fast.reason == full.reason, name
    # a stale pairing (complete and in order, but reversed) fails the epipolar gate: the search answers
    stale = {(int(i), 24 - int(i)) for i in range(5)}
    ids_r = np.arange(5) + 20
    got = match_markers(rig, xl, xr, sig, sig, prior_pairs=stale, ids_left=np.arange(5), ids_right=ids_r)
    assert got.status == "ok" and not got.reversed
    np.testing.assert_array_equal(got.idx_right, np.arange(5))
