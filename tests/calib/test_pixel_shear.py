"""The opt-in relative pixel shear of the right camera (``SolveOptions(pixel_shear=True)``, calib.solve).

``x' = x + k (y - (H - 1) / 2)`` on the right pixels. On exact corners + known noise: a true shear is recovered
and kept, none is kept where there is none (likelihood-ratio test, 1 parameter). On the real laparoscope pairs
the shear is kept (k ~ 0.0022, chi2 drop ~166 against 10.8) and the 3-fold pose-to-pose spread falls to about
0.3 % (docs/calibration.md).
"""

from pathlib import Path

import numpy as np
import pytest

from calib.boards import BoardSpec
from calib.crossval import cross_validate
from calib.io import read_corners_cache
from calib.solve import SolveOptions, apply_pixel_shear, calibrate_stereo
from service.synthetic import SyntheticRig

from .conftest import exact_corners

W, H = 640, 480
LAP = Path(__file__).resolve().parents[1] / "data" / "laparoscope-corners" / "corners.vnl"


def _rig():
    return SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)


def _solve(cl, cr):
    return calibrate_stereo(cl, cr, imagersize=(W, H), square_mm=3.0,
                            options=SolveOptions(focal_estimate_px=450.0, pixel_shear=True))


def test_apply_pixel_shear_keeps_weights_and_centre_row():
    q = np.array([[10.0, (H - 1) / 2.0, 1.0], [10.0, 0.0, -1.0]])
    out = apply_pixel_shear(q, 0.01, H)
    np.testing.assert_allclose(out[:, 1:], q[:, 1:])
    np.testing.assert_allclose(out[:, 0], [10.0, 10.0 - 0.01 * (H - 1) / 2.0])
    np.testing.assert_array_equal(apply_pixel_shear(q, 0.0, H), q)


@pytest.mark.parametrize("seed", [3, 4])
def test_no_shear_is_not_kept(seed):
    cl, cr = exact_corners(_rig(), seed, n=12, sigma_px=0.025)
    t = _solve(cl, cr).model_tests["pixel_shear"]
    assert not t["kept"] and abs(t["shear"]) < 1e-4, t  # chi2 drop 0.1-1.3 on renders (threshold 10.8)


def test_a_true_shear_is_recovered():
    k_true = 0.002
    cl, cr = exact_corners(_rig(), 5, n=12, sigma_px=0.025)
    cr = apply_pixel_shear(cr, -k_true, H)  # the observed right pixels; the solve's shear undoes it
    sol = _solve(cl, cr)
    t = sol.model_tests["pixel_shear"]
    assert t["kept"] and sol.pixel_shear_right == pytest.approx(k_true, abs=1e-4), t
    assert sol.stats[1].rms_per_point_px < 0.05  # the noise (0.035 px/point), not the shear (up to 0.5 px)


def test_laparoscope_cross_validation_with_the_shear():
    cache = read_corners_cache(LAP, board=(14, 10))
    names = sorted(n for n in cache if n.startswith("left"))
    cl = np.array([cache[n] for n in names])
    cr = np.array([cache[n.replace("left", "right")] for n in names])
    spec = BoardSpec("chessboard", 14, 10, 3.0)
    r = cross_validate(cl, cr, k=3, imagersize=(1920, 1080), square_mm=3.0, obj_mm=spec.object_points_mm(),
                       options=SolveOptions(focal_estimate_px=0.7 * 1920, pixel_shear=True))
    ks = [f["pixel_shear_right"] for f in r["folds"]]
    assert all(0.001 < k < 0.004 for k in ks), ks  # each fold's own estimate: 0.0015-0.0027 measured
    m, p = r["measured"], r["predicted"]
    for key in ("scale_error_rms", "pose_to_pose_spread"):
        assert 0.5 <= m[key] / p[key] <= 2.0, (key, m[key], p[key])
    # measured 0.39 % / 0.29 %; OpenCV's pipeline on the same folds 0.92 % / 1.05 %: the goal is spread <= 0.5x
    assert m["pose_to_pose_spread"] < 0.5 * 0.0105 and m["scale_error_rms"] < 0.0055
