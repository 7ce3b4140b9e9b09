"""Recovering a known rig from rendered chessboard captures, with tolerances from the noise.

Tolerance derivation: the corner noise seen in the fit is propagated to the parameters
(``calib.solve.parameter_sigmas``: sigma^2 (J^T J)^-1); a parameter must be within 4 sigma of the
truth. The sigmas are themselves bounded in physical units, so a test cannot pass by an inflated
uncertainty.
"""

import json

import mrcal
import numpy as np
import pytest

from calib.cli import main
from calib.detect import align_pair, detect_corners
from calib.solve import SolveOptions, calibrate_stereo, corner_noise_px, parameter_sigmas

from .conftest import BOARD, SQUARE_MM

K_SIGMA = 4.0


def _corners(caps):
    cl, cr = [], []
    for a, b in zip(caps.left, caps.right):
        da, db = detect_corners(a, BOARD), detect_corners(b, BOARD)
        assert da.ok and db.ok, (da.reason, db.reason)
        crr, _ = align_pair(da.corners_px, db.corners_px)
        cl.append(np.dstack([da.corners_px, np.ones(da.corners_px.shape[:2])]))
        cr.append(np.dstack([crr, np.ones(crr.shape[:2])]))
    return np.array(cl), np.array(cr)


def _rot_err_deg(R_est, R_true):
    dR = R_est @ R_true.T
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def solved(synthetic_captures):
    cl, cr = _corners(synthetic_captures)
    sol = calibrate_stereo(cl, cr, imagersize=(640, 480), square_mm=SQUARE_MM, options=SolveOptions(focal_estimate_px=450.0))
    return sol, parameter_sigmas(sol)


def test_intrinsics_within_noise(solved, synthetic_captures):
    sol, ps = solved
    rig = synthetic_captures.rig
    # noise 2 grey levels on a ~190-level edge: corner noise of a few hundredths of a px
    assert 0.005 < ps.sigma_px < 0.1
    for k, (m, cam) in enumerate(((sol.left, rig.left), (sol.right, rig.right))):
        est = m.intrinsics()[1][:4]
        truth = np.array([cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px])
        sig = ps.intrinsics[k]
        assert np.all(sig < [0.5, 0.5, 0.5, 0.5])  # px: a usable calibration
        assert np.all(np.abs(est - truth) <= K_SIGMA * sig), (k, est - truth, sig)


def test_extrinsics_within_noise(solved, synthetic_captures):
    sol, ps = solved
    rig = synthetic_captures.rig
    assert ps.baseline_mm < 0.01 and ps.rotation_deg < 0.05
    assert abs(sol.baseline_mm - rig.baseline_mm) <= K_SIGMA * ps.baseline_mm
    assert _rot_err_deg(sol.T_right_left[:3, :3], rig.T_right_left[:3, :3]) <= K_SIGMA * ps.rotation_deg
    # the 2 degree toe-in is recovered (an angle in degrees, not a cosine)
    assert sol.rotation_deg == pytest.approx(2.0, abs=K_SIGMA * ps.rotation_deg)
    assert np.linalg.norm(sol.T_right_left[:3, 3] - rig.T_right_left[:3, 3]) <= K_SIGMA * ps.translation_mm
    # the rendered board is flat: the warp is tried, found insignificant and left out
    assert sol.board_warp is None and sol.model_tests["board_warp"]["kept"] is False
    assert np.all(np.abs(sol.model_tests["board_warp"]["warp_mm"]) < 0.01)


def test_projection_error_and_uncertainty(solved, synthetic_captures):
    """mrcal's projection uncertainty at 60 mm vs the actual projection error, taken the way mrcal
    defines its uncertainty ("mean-pcam"): a point fixed in the solved left camera frame, carried into
    every solved board frame and from there through the TRUE board pose into the true camera.

    Measured over 12 seeds (bench/bench_calib.py): the detector is unbiased (mean error < 0.001 px,
    0.023 px/coord spread, = the fit residual) and the actual error / mrcal's 1-sigma has an RMS of
    ~0.7-0.9 (honest). One seed here: every point within 3 sigma (P(chi^2(2) > 9) = 1 %), and the
    sigma bounded in pixels so an inflated uncertainty cannot pass.
    """
    sol, _ = solved
    caps = synthetic_captures
    cam = caps.rig.left
    oi = sol.optimization_inputs
    sigma_px = corner_noise_px(oi)
    xs, ys = np.meshgrid(np.linspace(0.25, 0.75, 3) * (cam.width_px - 1), np.linspace(0.25, 0.75, 3) * (cam.height_px - 1))
    q = np.stack([xs.ravel(), ys.ravel()], 1)
    v = mrcal.unproject(q, *sol.left.intrinsics(), normalize=False)
    p = v / v[:, 2:3] * 60.0
    cov = mrcal.projection_uncertainty(p, sol.left, what="covariance", observed_pixel_uncertainty=sigma_px)
    sig = np.sqrt(np.trace(cov, axis1=-2, axis2=-1))
    p_true = np.mean([T[:3, :3] @ mrcal.transform_point_rt(mrcal.invert_rt(rt), p).T + T[:3, 3:4]
                      for T, rt in zip(caps.poses, oi["rt_ref_frame"])], axis=0).T
    err = np.linalg.norm(cam.project(p_true) - mrcal.project(p, *sol.left.intrinsics()), axis=1)
    assert np.all(sig < 0.03), sig  # px: ~0.3 x the corner noise, 14 boards
    assert np.all(err <= 3.0 * sig), (err, sig)


def test_cli_on_synthetic_images(synthetic_captures, tmp_path):
    out = tmp_path / "rig"
    d = synthetic_captures.dir
    rc = main(["--left", str(d / "left*.png"), "--right", str(d / "right*.png"), "--board", "9x6",
               "--square-mm", str(SQUARE_MM), "--out", str(out), "--focal-estimate-px", "450"])
    assert rc == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["pairs"]["n_used"] == 14
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.01)
    assert j["rms_per_point_px"] < 0.1
