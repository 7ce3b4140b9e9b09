"""The solve itself, on exact corner projections plus known Gaussian noise (no rendering, no detector).

With unbiased corners of known noise the errors must be explained by the propagated uncertainty,
the staged mrcal solve must reach the same maximum-likelihood solution as OpenCV's
``calibrateCamera`` + ``stereoCalibrate`` (same corners, flat board, OPENCV5 = the true model), and
the board-warp and lens-model tests must keep the extra terms only when the data need them.
Measured over 12 seeds in ``bench/bench_calib.py`` (docs/calibration.md, "Measured").
"""

import cv2
import mrcal
import numpy as np
import pytest

from calib.solve import SolveOptions, calibrate_stereo, corner_noise_px, parameter_sigmas
from service.synthetic import SyntheticRig

from .conftest import exact_corners

BOARD = (9, 6)
SQUARE_MM = 3.0
SIGMA_PX = 0.025  # per coordinate, about what the detector shows on the renders (bench: 0.023)
W, H = 640, 480


def _rig():
    return SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)


def _corners(rig, seed, *, n=14, warp_mm=None, sigma=SIGMA_PX):
    """Exact projections of the board corners (optionally a warped board, mrcal's warp model) + noise."""
    return exact_corners(rig, seed, n=n, sigma_px=sigma, board=BOARD, square_mm=SQUARE_MM, warp_mm=warp_mm)


def _errors(sol, rig):
    truth = np.array([[c.fx_px, c.fy_px, c.cx_px, c.cy_px] for c in (rig.left, rig.right)])
    est = np.array([sol.left.intrinsics()[1][:4], sol.right.intrinsics()[1][:4]])
    dR = sol.T_right_left[:3, :3] @ rig.T_right_left[:3, :3].T
    rot = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return est - truth, sol.baseline_mm - rig.baseline_mm, rot


def _solve(cl, cr, **kw):
    return calibrate_stereo(cl, cr, imagersize=(W, H), square_mm=SQUARE_MM,
                            options=SolveOptions(focal_estimate_px=450.0, **kw))


@pytest.fixture(scope="module")
def rig():
    return _rig()


@pytest.fixture(scope="module")
def flat_solves(rig):
    out = []
    for seed in range(4):
        cl, cr = _corners(rig, 100 + seed)
        sol = _solve(cl, cr)
        out.append((cl, cr, sol, parameter_sigmas(sol)))
    return out


def test_flat_board_drops_warp_and_rational_terms(flat_solves):
    for _, _, sol, _ in flat_solves:
        # P(chi^2(2) > 13.8) = 0.1 %: a flat board keeps the warp out, OPENCV5 (the truth) is enough
        assert sol.model_tests["board_warp"]["kept"] is False
        assert sol.model_tests["lensmodel"]["kept"] is False
        assert sol.left.intrinsics()[0] == "LENSMODEL_OPENCV5" and sol.board_warp is None
        assert np.all(np.abs(sol.model_tests["board_warp"]["warp_mm"]) < 0.01)


def test_noise_estimate(flat_solves):
    # DOF-corrected residual RMS vs the known noise: 3000 residuals, relative spread ~1.3 %
    for _, _, sol, ps in flat_solves:
        assert corner_noise_px(sol.optimization_inputs) == pytest.approx(SIGMA_PX, rel=0.06)
        assert ps.sigma_px == pytest.approx(SIGMA_PX, rel=0.06)


def test_uncertainty_covers_errors(flat_solves, rig):
    """Errors / propagated 1-sigma over 4 seeds x 10 parameters: RMS ~1 when the sigmas are honest."""
    z = []
    for _, _, sol, ps in flat_solves:
        di, db, dr = _errors(sol, rig)
        z += list((di / ps.intrinsics).ravel()) + [db / ps.baseline_mm, dr / ps.rotation_deg]
        assert np.all(np.abs(di) <= 4 * ps.intrinsics)
    z = np.abs(np.array(z))
    # 40 (correlated) values: the RMS of honest z lies well inside 0.6..1.5; an overconfident
    # (5x too small) or useless (5x too large) sigma does not
    assert 0.6 < np.sqrt(np.mean(z**2)) < 1.5, z
    assert np.mean(z <= 2) >= 0.85


def test_same_solution_as_opencv(flat_solves):
    """Same corners, same (true) model: mrcal's staged solve = OpenCV's stereoCalibrate, within 1 % of sigma."""
    obj = np.zeros((BOARD[1], BOARD[0], 3), np.float32)
    obj[..., 0], obj[..., 1] = np.meshgrid(np.arange(BOARD[0]), np.arange(BOARD[1]))
    for cl, cr, sol, ps in flat_solves[:2]:
        objs = [(obj * SQUARE_MM).reshape(-1, 3)] * len(cl)
        il = [c[..., :2].reshape(-1, 1, 2).astype(np.float32) for c in cl]
        ir = [c[..., :2].reshape(-1, 1, 2).astype(np.float32) for c in cr]
        _, K1, D1, _, _ = cv2.calibrateCamera(objs, il, (W, H), None, None)
        _, K2, D2, _, _ = cv2.calibrateCamera(objs, ir, (W, H), None, None)
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
        _, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(objs, il, ir, K1, D1, K2, D2, (W, H),
                                                            flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
        for K, m, sig in ((K1, sol.left, ps.intrinsics[0]), (K2, sol.right, ps.intrinsics[1])):
            cv_i = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
            assert np.all(np.abs(m.intrinsics()[1][:4] - cv_i) <= 0.01 * sig)
        assert abs(np.linalg.norm(T) - sol.baseline_mm) <= 0.01 * ps.baseline_mm


def test_warped_board_keeps_the_warp(rig):
    """A board sagging by 0.05 mm (mrcal's warp model): the test keeps it, recovered within 4 sigma."""
    warp = np.array([0.05, -0.03])
    cl, cr = _corners(rig, 7, warp_mm=warp)
    sol = _solve(cl, cr)
    ps = parameter_sigmas(sol)
    assert sol.model_tests["board_warp"]["kept"] is True
    assert ps.board_warp_mm is not None and np.all(ps.board_warp_mm < 0.01)
    assert np.all(np.abs(sol.board_warp - warp) <= 4 * ps.board_warp_mm)
    di, db, _ = _errors(sol, rig)
    assert np.all(np.abs(di) <= 4 * ps.intrinsics) and abs(db) <= 4 * ps.baseline_mm
    # without the warp the same corners give a biased focal length: the warp is needed there
    flat = _solve(cl, cr, board_warp=False)
    di_flat, _, _ = _errors(flat, rig)
    assert np.max(np.abs(di_flat[:, :2])) > np.max(np.abs(di[:, :2]))


def test_model_test_alpha_checked(rig):
    cl, cr = _corners(rig, 1, n=3)
    from mono_core.errors import InputError

    with pytest.raises(InputError, match="model_test_alpha"):
        _solve(cl, cr, model_test_alpha=0.0)
