"""The synthetic renderer is the ground truth of every other test: check its geometry exactly."""

import json

import cv2
import mrcal
import numpy as np
import pytest

from mono_core.errors import InputError
from service.synthetic import (
    SutureSpec,
    SyntheticRig,
    chessboard_corners_mm,
    chessboard_poses,
    frame_truth,
    preset,
    render_chessboard_pair,
    render_view,
    transform,
    write_scenario,
)

NO_DIST = (0.0, 0.0, 0.0, 0.0, 0.0)
ENDO_DIST = (-0.12, 0.05, 2e-4, -1e-4, 0.0)


def marker_signal(sc, frame, view="left"):
    """Marker-only image: the render without markers minus the render with them (no noise, no rounding)."""
    plain = sc.with_(spec=SutureSpec(**{**sc.spec.__dict__, "marker_bgr": sc.spec.thread_bgr}))
    return (render_view(plain, frame, view, quantize=False) - render_view(sc, frame, view, quantize=False)).sum(2)


def expected_centroid(sc, frame, k, cam, T_cam_left):
    """Centroid of marker k's image: its area density along the thread is the image arc length times the
    projected width (1/z): int q(u) |q'(u)| / z(u) du / int |q'(u)| / z(u) du."""
    half = sc.spec.marker_length_mm / 2
    u = sc.spec.u_markers_mm[k] + np.linspace(-half, half, 4001)
    p = transform(T_cam_left, sc.material_points_mm(frame, u))
    q = cam.project(p)
    w = np.linalg.norm(np.gradient(q, axis=0), axis=1) / p[:, 2]
    return (q * w[:, None]).sum(0) / w.sum()


@pytest.mark.parametrize("dist", [NO_DIST, ENDO_DIST])
def test_marker_centroid_matches_projection(dist):
    rig = SyntheticRig.endoscope(dist=dist)
    sc = preset("paper", rig=rig, noise_grey=0.0, flicker=0.0, n_frames=1)
    sig = marker_signal(sc, 0)
    truth = frame_truth(sc, 0)
    for k, q in enumerate(truth.markers_px_left):
        x0, y0 = int(round(q[0])), int(round(q[1]))
        ys, xs = np.mgrid[y0 - 30: y0 + 31, x0 - 30: x0 + 31]
        w = sig[y0 - 30: y0 + 31, x0 - 30: x0 + 31]
        centroid = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
        if dist == NO_DIST:  # fronto-parallel, no distortion: the centroid is the projected centre
            assert np.linalg.norm(centroid - q) <= 0.01
        # with distortion the image of a marker is itself slightly asymmetric (~0.02 px at the edges):
        # compare with the exact centroid of the projected marker
        assert np.linalg.norm(centroid - expected_centroid(sc, 0, k, rig.left, np.eye(4))) <= 0.01


def test_oblique_right_view_centroids():
    sc = preset("oblique", noise_grey=0.0, flicker=0.0)
    f = 150
    sig = marker_signal(sc, f, "right")
    for k in range(sc.spec.n_markers):
        e = expected_centroid(sc, f, k, sc.rig.right, sc.rig.T_right_left)
        x0, y0 = int(round(e[0])), int(round(e[1]))
        ys, xs = np.mgrid[y0 - 40: y0 + 41, x0 - 40: x0 + 41]
        w = sig[y0 - 40: y0 + 41, x0 - 40: x0 + 41]
        c = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
        assert np.linalg.norm(c - e) <= 0.01


def test_cameramodels_reproduce_projection(tmp_path):
    rig = SyntheticRig.endoscope(toe_in_deg=3.0)
    lp, rp = rig.write_cameramodels(tmp_path)
    ml, mr = mrcal.cameramodel(str(lp)), mrcal.cameramodel(str(rp))
    assert np.allclose(ml.Rt_cam_ref(), np.vstack([np.eye(3), np.zeros(3)]))
    p = np.random.default_rng(1).uniform([-15, -10, 50], [15, 10, 75], size=(50, 3))
    ql, qr = rig.project(p)
    assert np.abs(mrcal.project(p, *ml.intrinsics()) - ql).max() < 1e-6
    pr = mrcal.transform_point_Rt(mr.Rt_cam_ref(), p)
    assert np.abs(mrcal.project(pr, *mr.intrinsics()) - qr).max() < 1e-6
    assert rig.baseline_mm == pytest.approx(5.5)
    assert rig.toe_in_deg == pytest.approx(3.0)
    # OpenCV agrees with our projection (same distortion model)
    qcv = cv2.projectPoints(p, np.zeros(3), np.zeros(3), rig.left.K, np.array(rig.left.dist))[0].reshape(-1, 2)
    assert np.abs(qcv - ql).max() < 1e-6


def test_strain_stretches_material_points():
    sc = preset("paper")
    s = sc.strain
    assert s.max() == pytest.approx(0.0045)
    rate = np.abs(np.diff(s)) * sc.fps
    assert rate.max() == pytest.approx(0.002, rel=1e-6)  # 0.2 %/s
    for f in (0, int(np.argmax(s)), len(s) // 3):
        t = frame_truth(sc, f)
        assert t.length_mm == pytest.approx((1 + s[f]) * sc.spec.spacing_mm * (sc.spec.n_markers - 1), rel=1e-12)
        assert t.angle_deg == pytest.approx(0.0, abs=1e-9)
    # one end fixed: marker 0 is clamped; neither it nor the unloaded thread before it moves
    fmax = int(np.argmax(s))
    for u in (sc.spec.u_range_mm[0], 0.0):
        assert np.allclose(sc.material_points_mm(0, [u]), sc.material_points_mm(fmax, [u]), atol=1e-12)
    assert np.linalg.norm(frame_truth(sc, fmax).markers_mm[0] - frame_truth(sc, 0).markers_mm[0]) < 1e-12


def test_oblique_preset_ranges():
    sc = preset("oblique")
    angles = np.array([sc.angle_deg(f) for f in range(sc.n_frames)])
    assert angles.min() == pytest.approx(15.0, abs=0.2) and angles.max() == pytest.approx(55.0, abs=0.2)
    assert 55.0 - 1e-9 <= sc.anchor_mm[:, 2].min() and sc.anchor_mm[:, 2].max() <= 70.0 + 1e-9
    assert sc.strain.max() == pytest.approx(0.02)
    for f in range(0, sc.n_frames, 20):  # every marker is in both views
        t = frame_truth(sc, f)
        for q in (t.markers_px_left, t.markers_px_right):
            assert (q > 20).all() and (q[:, 0] < 1260).all() and (q[:, 1] < 1004).all()


def test_rigid_preset_has_no_strain_and_moves():
    sc = preset("rigid")
    assert not sc.strain.any()
    t0, t1 = frame_truth(sc, 0), frame_truth(sc, sc.n_frames - 1)
    assert t0.length_mm == pytest.approx(t1.length_mm, rel=1e-12)
    assert t1.angle_deg - t0.angle_deg == pytest.approx(30.0, abs=1.0)
    assert t1.markers_mm[:, 2].mean() - t0.markers_mm[:, 2].mean() == pytest.approx(20.0, abs=0.5)


def test_noise_level_is_as_specified():
    sc = preset("still", n_frames=2, noise_grey=2.5, flicker=0.0)
    a = render_view(sc, 0, "left").astype(float)
    b = render_view(sc, 1, "left").astype(float)
    # two frames of a still scene differ only by noise: std(a - b) = sqrt(2) sigma (plus rounding)
    sd = (a - b).std() / np.sqrt(2)
    assert sd == pytest.approx(np.sqrt(2.5 ** 2 + 1 / 12), rel=0.05)


def test_chessboard_corners_detected_where_projected():
    rig = SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0)
    rng = np.random.default_rng(3)
    T = chessboard_poses(rig, 1, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng)[0]
    left, right, ql, qr = render_chessboard_pair(rig, T, board=(9, 6), square_mm=3.0, noise_grey=1.0, rng=rng)
    for img, q in ((left, ql), (right, qr)):
        # classic detection + cornerSubPix (5x5 window) is unbiased on these renders (the SB detector shows
        # a ~0.07 px bias in y on them, so it is not used as the judge here)
        found, c = cv2.findChessboardCorners(img, (9, 6))
        assert found
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1), crit).reshape(-1, 2)
        if np.linalg.norm(c[0] - q[0]) > np.linalg.norm(c[0] - q[-1]):
            c = c[::-1]
        assert np.sqrt(((c - q) ** 2).sum(1).mean()) < 0.06  # px, for 1 grey level of noise
        assert np.abs((c - q).mean(0)).max() < 0.015  # no bias
    assert chessboard_corners_mm((9, 6), 3.0).shape == (54, 3)


def test_write_scenario_sbs_lossless(tmp_path):
    sc = preset("oblique", rig=SyntheticRig.endoscope(width_px=320, height_px=256, f_px=275.0), n_frames=3)
    paths = write_scenario(sc, tmp_path, layout="sbs", codec="FFV1")
    cap = cv2.VideoCapture(str(paths["video"]))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    assert len(frames) == 3
    assert frames[1].shape == (256, 640, 3)
    assert np.array_equal(frames[1][:, :320], render_view(sc, 1, "left"))
    assert np.array_equal(frames[1][:, 320:], render_view(sc, 1, "right"))
    truth = [json.loads(line) for line in paths["truth"].read_text().splitlines()]
    assert [t["frame"] for t in truth] == [0, 1, 2]
    assert np.allclose(truth[2]["markers_px_left"], frame_truth(sc, 2).markers_px_left, atol=1e-5)
    assert (paths["rig"] / "right.cameramodel").exists()


def test_bad_input():
    with pytest.raises(InputError, match="unknown preset"):
        preset("nope")
    with pytest.raises(InputError, match="n_markers"):
        preset("paper", n_markers=1)
    with pytest.raises(InputError, match="layout"):
        write_scenario(preset("still", n_frames=1), "/tmp/never-written", layout="cube")
    with pytest.raises(InputError, match="frame"):
        render_view(preset("still", n_frames=1), 5, "left")
