"""mono_core.curve: the centreline of a curved thread, its markers along the curve, the tracker's hand-over."""

import numpy as np
import pytest

from mono_core.curve import ImageCurve
from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import preset, render_view
from service.synthetic.curved import SHAPES


def _along_across(curve, q_meas, q_true):
    s = curve.project(q_true)
    t = curve.tangent(s)
    e = q_meas - q_true
    return (e * t).sum(1), e[:, 0] * -t[:, 1] + e[:, 1] * t[:, 0]


def test_image_curve_geometry():
    """Arc length, tangents and the projection of points on a circle of radius 200 px."""
    phi = np.linspace(0, 1.0, 60)
    c = ImageCurve(np.stack([300 + 200 * np.sin(phi), 300 + 200 * (1 - np.cos(phi))], axis=1))
    assert c.length_px == pytest.approx(200.0, rel=1e-4)
    s = np.array([20.0, 100.0, 180.0])
    # the parameter is the knots' chord length: the arc length to 1e-5 of it at this knot spacing
    np.testing.assert_allclose(c.at(s), np.stack([300 + 200 * np.sin(s / 200), 300 + 200 * (1 - np.cos(s / 200))], 1),
                               atol=5e-3)
    np.testing.assert_allclose(c.tangent(s), np.stack([np.cos(s / 200), np.sin(s / 200)], 1), atol=1e-4)
    np.testing.assert_allclose(c.project(c.at(s) + 3.0 * c.normal(s)), s, atol=1e-3)
    assert c.max_turn_deg() == pytest.approx(np.degrees(1.0), rel=0.02)


@pytest.fixture(scope="module")
def tracked():
    """Every other frame of the first 60 of each curved shape (left view), tracked."""
    out = {}
    for shape in SHAPES:
        sc = preset("curved", shape=shape, n_frames=60)
        trk = SutureTracker()
        out[shape] = (sc, [(i, trk.update(render_view(sc, i, "left"))) for i in range(0, 60, 2)])
    return out


@pytest.mark.parametrize("shape", SHAPES)
def test_curved_thread_is_tracked(tracked, shape):
    """A curved thread is followed, not slack: every frame ok with all 5 markers, the centreline within 0.05 px of
    the projected thread (median; 1 px at worst), the markers within 0.3 px along and 0.2 px RMS across (the
    perspective bias of band centres, 0.04-0.12 px, is the stereo stage's to correct) and with a sigma of a few
    hundredths of a px."""
    sc, rows = tracked[shape]
    acr = []
    for i, obs in rows:
        assert obs.status == "ok", (i, obs.reason)
        assert len(obs.markers_px) == 5 and obs.centreline_px.shape[1] == 2 and len(obs.centreline_px) > 50
        assert obs.epoch == rows[0][1].epoch  # identities kept
        q = sc.rig.project(sc.markers_mm(i))[0]
        dense = sc.rig.project(sc.material_points_mm(i, np.linspace(0.0, 40.0, 2000)))[0]
        curve = ImageCurve(obs.centreline_px)
        inside = (curve.project(dense) > 0) & (curve.project(dense) < curve.length_px)
        d = np.linalg.norm(curve.at(curve.project(dense[inside])) - dense[inside], axis=1)
        # locally worse where a vessel crosses the thread
        assert np.median(d) < 0.05 and np.percentile(d, 90) < 0.25 and d.max() < 1.0
        along, across = _along_across(curve, obs.markers_px, q)
        assert (np.abs(along) < 0.3 + 4 * obs.sigma_px).all()  # a marker the fit finds worse says so
        acr.append(across)
        assert (obs.sigma_px > 0.002).all() and (obs.sigma_px < 0.5).all()
        d_chord = obs.markers_px[-1] - obs.markers_px[0]
        assert obs.direction_px @ d_chord > 0
    # across the thread: 0.2 px RMS per marker; the edge's last marker, where a vessel crosses the thread near the
    # bend, up to 0.6 px (a known shortfall: the curve follows the vessel's edge there)
    rms = np.sqrt(np.mean(np.square(acr), axis=0))
    limit = np.array([0.2, 0.2, 0.2, 0.2, 0.6 if shape == "edge" else 0.2])
    assert (rms < limit).all(), rms


@pytest.mark.parametrize("shape", SHAPES)
def test_across_sigma_covers_the_across_error(tracked, shape):
    """``across_sigma_px`` (the ridge centres' scatter about the curve near each marker) is honest across the
    thread: >= 90 % of the markers within 2 sigma (not below the stereo stage's floor of 0.06 px), and on the edge,
    where a vessel crosses the thread near its far marker in frames 0-46, that marker's sigma is several times the
    others' (it was chosen on the edge's left view; the bow and the S check it)."""
    from stereo.curve import CURVE_PERP_FLOOR_PX
    sc, rows = tracked[shape]
    z, far, rest = [], [], []
    for i, obs in rows:
        q = sc.rig.project(sc.markers_mm(i))[0]
        _, across = _along_across(ImageCurve(obs.centreline_px), obs.markers_px, q)
        sd = obs.across_sigma_px
        assert sd.shape == (len(q),) and np.isfinite(sd).all() and (sd > 0).all()
        z.extend(np.abs(across) / np.maximum(sd, CURVE_PERP_FLOOR_PX))
        if 4 <= i <= 46:
            far.append(sd[-1])
            rest.extend(sd[:-1])
    assert np.mean(np.array(z) < 2.0) >= 0.9, np.percentile(z, [50, 90, 100])
    if shape == "edge":
        assert np.median(far) > 4 * np.median(rest), (np.median(far), np.median(rest))
    else:
        assert np.median(far) < 3 * np.median(rest) and np.median(rest) < 0.06


def test_straight_thread_stays_straight():
    """The oblique (straight) preset never enters the curve model: no centreline, the same observations as with
    the curve model disabled."""
    sc = preset("oblique", n_frames=8)
    a, b = SutureTracker(), SutureTracker(TrackerConfig(curve=False))
    for i in range(8):
        img = render_view(sc, i, "left")
        oa, ob = a.update(img), b.update(img)
        assert oa.status == ob.status == "ok"
        assert len(oa.centreline_px) == 0
        np.testing.assert_array_equal(oa.markers_px, ob.markers_px)
        np.testing.assert_array_equal(oa.sigma_px, ob.sigma_px)


@pytest.mark.parametrize("seed", [7, 3, 11])
def test_straight_thread_on_random_looks_stays_straight(seed):
    """Random looks (half size, vessels crossing the thread, highlights, blood): a straight thread never hands over
    to the curve model. Look 7's right view did (a vessel leaving the thread's end passed the continuation test);
    looks 3 and 11 were not used to choose the criterion (bench: 12 looks, 2 rigid looks, 30 frames, none)."""
    from service.synthetic.evaluate import make_scenario

    sc = make_scenario("random", seed=seed, n_frames=4, scale=0.5)
    for view in ("left", "right"):
        a, b = SutureTracker(), SutureTracker(TrackerConfig(curve=False))
        for i in range(4):
            img = render_view(sc, i, view)
            oa, ob = a.update(img), b.update(img)
            assert len(oa.centreline_px) == 0, (seed, view, i)
            assert oa.status == ob.status
            np.testing.assert_array_equal(oa.markers_px, ob.markers_px)


def test_s_shape_right_view_is_a_curve():
    """The S's right view, where the straight model finds 3 markers on the middle part (ok) and its quadratic's
    ends lie 5 px off the thread: the curve beyond is found and the view followed as a curve with all 5 markers
    (it stayed straight with 3, and the views could not be matched: 57 ``mismatch`` frames)."""
    sc = preset("curved", shape="s", n_frames=2)
    obs = SutureTracker().update(render_view(sc, 0, "right"))
    assert obs.status == "ok" and len(obs.centreline_px) > 50 and len(obs.markers_px) == 5


def test_lost_curve_is_reacquired_with_the_same_identities():
    """A frame where the thread jumped away (the image shifted by 300 px) loses the curved track; the next frame
    finds it again around its last curve, with the same identities (epoch unchanged)."""
    sc = preset("curved", shape="bow", n_frames=10)
    trk = SutureTracker()
    obs = [trk.update(render_view(sc, i, "left")) for i in range(3)]
    assert obs[-1].status == "ok"
    jumped = np.roll(render_view(sc, 3, "left"), 300, axis=0)
    lost = trk.update(jumped)
    assert lost.status == "lost" and "curved" in lost.reason
    back = trk.update(render_view(sc, 4, "left"))
    assert back.status == "ok" and back.epoch == obs[-1].epoch and len(back.markers_px) == 5


def test_a_degenerate_curve_is_a_reason_not_an_allocation():
    """A curve whose arc length blew up (seen on a random look: 2.6e9 px, a 19 GiB profile) is refused with a
    reason before anything is sampled."""
    from types import SimpleNamespace

    from mono_core.curve import measure_markers
    img = np.zeros((64, 80), np.uint8)
    got = measure_markers(img, None, SimpleNamespace(length_px=2.6e9), half_width=2, length_px=12.0, blur_px=1.0,
                          ncc_min=0.6)
    assert isinstance(got, str) and "degenerate curve" in got
