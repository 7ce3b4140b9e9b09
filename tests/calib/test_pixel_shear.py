"""The relative pixel shear of the right camera (``SolveOptions(pixel_shear="auto")``, the default; calib.solve).

``x' = x + k (y - (H - 1) / 2)`` on the right pixels, kept when ``|k|`` exceeds 3 of its capture-robust sigma. On
exact corners + known noise: a true shear is recovered and kept, none is kept where there is none (8 seeds:
|z| <= 1.7). On the real laparoscope pairs the shear is kept (k ~ 0.0022, z 5.8; every fold's 4.8-5.5:
tests/calib/test_laparoscope.py) and the 3-fold pose-to-pose spread falls to about 0.3 % (docs/calibration.md).
The rig written by ``calibrate`` holds it in ``calibration.json`` and ``stereo.rig`` reads it; the quality figures
see the right pixels as ``measure`` does.
"""

import json

import mrcal
import numpy as np
import pytest

from calib.cli import main
from calib.io import write_corners_cache
from calib.quality import (
    IN_PLANE_DEG,
    TILT_DEG,
    of_solution,
    rig_centre_ray,
    rig_uncertainty,
    span_endpoints,
    strain_figures,
    triangulate,
)
from calib.solve import SolveOptions, apply_pixel_shear, calibrate_stereo, pixel_shear_column
from mono_core.errors import InputError
from service.synthetic import SyntheticRig
from stereo.rig import Rig

from .conftest import exact_corners

W, H = 640, 480


def _rig():
    return SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)


def _solve(cl, cr, mode="auto"):
    return calibrate_stereo(cl, cr, imagersize=(W, H), square_mm=3.0,
                            options=SolveOptions(focal_estimate_px=450.0, pixel_shear=mode))


def test_apply_pixel_shear_keeps_weights_and_centre_row():
    q = np.array([[10.0, (H - 1) / 2.0, 1.0], [10.0, 0.0, -1.0]])
    out = apply_pixel_shear(q, 0.01, H)
    np.testing.assert_allclose(out[:, 1:], q[:, 1:])
    np.testing.assert_allclose(out[:, 0], [10.0, 10.0 - 0.01 * (H - 1) / 2.0])
    np.testing.assert_array_equal(apply_pixel_shear(q, 0.0, H), q)


@pytest.mark.parametrize("seed,n", [(3, 12), (4, 12), (8, 12), (9, 12), (41, 6), (42, 6)])
def test_no_shear_is_not_kept(seed, n):
    """True shear 0: not kept (|z| 0.05-1.7 on seeds 3-10), and the fitted value is ~0 (within 4 sigma); with 6
    captures too, where the capture-clustered sigma is noisy (it may fall below the plain one: the larger is used;
    a rendered set of 6 stereo captures read z 9 on the robust sigma alone)."""
    cl, cr = exact_corners(_rig(), seed, n=n, sigma_px=0.025)
    sol = _solve(cl, cr)
    t = sol.model_tests["pixel_shear"]
    assert not t["kept"] and sol.pixel_shear_right == 0.0, t
    assert abs(t["shear"]) < 4 * t["sigma"] and abs(t["z"]) < t["z_keep"], t
    assert t["sigma_used"] == max(t["sigma"], t["sigma_robust"])
    # the robust sigma is the independent-noise one when the noise is independent (within the spread of n captures)
    assert 0.3 < t["sigma_robust"] / t["sigma"] < 2.0, t


def test_off_fits_nothing_and_on_keeps_the_fit():
    cl, cr = exact_corners(_rig(), 3, n=12, sigma_px=0.025)
    off = _solve(cl, cr, "off")
    assert "pixel_shear" not in off.model_tests and off.pixel_shear_right == 0.0
    on = _solve(cl, cr, "on")
    t = on.model_tests["pixel_shear"]
    assert t["kept"] and t["forced"] and on.pixel_shear_right == t["shear"]
    with pytest.raises(InputError, match="pixel_shear"):
        _solve(cl, cr, True)


def test_the_shear_column_is_the_measurements_derivative():
    """pixel_shear_column (the uncertainty's extra column) against finite differences of mrcal's measurements."""
    cl, cr = exact_corners(_rig(), 4, n=8, sigma_px=0.025)
    oi = _solve(cl, cr, "off").optimization_inputs
    x0 = np.asarray(mrcal.optimizer_callback(**oi)[1])
    o2 = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in oi.items()}
    right = oi["indices_frame_camintrinsics_camextrinsics"][:, 1] == 1
    o2["observations_board"][right] = apply_pixel_shear(oi["observations_board"][right], 1e-6, H)
    nb = oi["observations_board"][..., :2].size
    fd = (np.asarray(mrcal.optimizer_callback(**o2)[1])[:nb] - x0[:nb]) / 1e-6
    col = pixel_shear_column(oi, H)
    assert np.abs(fd - col).max() < 1e-6 * np.abs(col).max()


@pytest.mark.parametrize("seed", [5, 6])
def test_a_true_shear_is_recovered(seed):
    k_true = 0.002
    cl, cr = exact_corners(_rig(), seed, n=12, sigma_px=0.025)
    cr = apply_pixel_shear(cr, -k_true, H)  # the observed right pixels; the solve's shear undoes it
    sol = _solve(cl, cr)
    t = sol.model_tests["pixel_shear"]
    assert t["kept"] and not t["forced"], t
    assert abs(sol.pixel_shear_right - k_true) < 4 * t["sigma"], t  # sigma ~2.5e-5
    assert sol.stats[1].rms_per_point_px < 0.05  # the noise (0.035 px/point), not the shear (up to 0.5 px)


def test_quality_figures_see_the_right_pixels_as_measure_does():
    """A true rig whose right camera shears its pixels: spans projected through it (as observed) and triangulated
    through the solved rig's uncertainty model (its shear applied, k one more parameter): the errors over the
    predicted 1-sigma have an RMS z within 0.4..2; the same rig without the shear applied is off by far more."""
    k_true = 0.002
    rig = _rig()
    z, z_plain = [], []
    for seed in (21, 22, 23):
        cl, cr = exact_corners(rig, seed, n=10, sigma_px=0.025)
        sol = _solve(cl, apply_pixel_shear(cr, -k_true, H))
        ru = of_solution(sol)
        assert ru.pixel_shear and ru.theta[-1] == sol.pixel_shear_right
        # the shear's own variance is in the covariance: its sigma is the solve's independent-noise one
        assert np.sqrt(ru.cov[-1, -1]) == pytest.approx(sol.model_tests["pixel_shear"]["sigma"], rel=0.02)
        plain = rig_uncertainty(sol.optimization_inputs)
        c = rig_centre_ray(ru, 60.0)
        for a in IN_PLANE_DEG:
            e = span_endpoints(c + np.array([0.0, 8.0, 0.0]), 20.0, a, TILT_DEG)
            ql, qr = rig.project(e)
            qr = apply_pixel_shear(qr, -k_true, H)  # what the right camera sees
            f = strain_figures(ru, (c + np.array([0.0, 8.0, 0.0]))[None], span_mm=20.0, tilts=(TILT_DEG,),
                               in_plane=(a,))
            s = f["abs_length_error_1sigma"][0]
            z.append((np.linalg.norm(np.diff(triangulate(ru, ql, qr), axis=0)) / 20.0 - 1.0) / s)
            z_plain.append((np.linalg.norm(np.diff(triangulate(plain, ql, qr), axis=0)) / 20.0 - 1.0) / s)
    z, z_plain = np.array(z), np.array(z_plain)
    assert 0.4 < np.sqrt(np.mean(z ** 2)) < 2.0, z
    assert np.sqrt(np.mean(z_plain ** 2)) > 5 * np.sqrt(np.mean(z ** 2)), (z, z_plain)


def test_calibrate_writes_the_shear_and_the_rig_applies_it(tmp_path):
    """End to end: ``calibrate`` on corners of a sheared right camera writes ``pixel_shear_right`` into
    calibration.json (and says so in right.cameramodel's note); ``stereo.rig.Rig.load`` reads it; a rig calibrated
    without a shear holds k = 0 and loads as before."""
    k_true = 0.002
    rig = _rig()
    for name, k in (("sheared", k_true), ("plain", 0.0)):
        cl, cr = exact_corners(rig, 31, n=12, sigma_px=0.025)
        cr = apply_pixel_shear(cr, -k, H)
        cache = tmp_path / f"{name}.vnl"
        write_corners_cache(cache, [(f"{side}{i:02d}.png", g) for i in range(len(cl))
                                    for side, g in (("left", cl[i]), ("right", cr[i]))])
        out = tmp_path / name
        rc = main(["--corners-cache", str(cache), "--left", "left*", "--right", "right*", "--imagersize", f"{W}x{H}",
                   "--board", "9x6", "--square-mm", "3", "--focal-estimate-px", "450", "--out", str(out)])
        assert rc == 0
        d = json.loads((out / "calibration.json").read_text())
        ps = d["pixel_shear_right"]
        loaded = Rig.load(out)
        if k:
            assert ps["kept"] and abs(ps["k"] - k_true) < 4 * ps["sigma"] and ps["y0_px"] == (H - 1) / 2, ps
            assert loaded.pixel_shear_right == ps["k"] and loaded.pixel_shear_y0_px == ps["y0_px"]
            assert "pixel_shear_right" in (out / "right.cameramodel").read_text()
        else:
            assert ps["tested"] and not ps["kept"] and ps["k"] == 0.0, ps
            assert loaded.pixel_shear_right == 0.0
