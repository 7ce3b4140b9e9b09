"""The right camera's pixel shear (``calibration.json`` ``pixel_shear_right``) in ``stereo``: read by ``Rig.load``,
applied by ``stereo.lens`` (compiled kernels and mrcal's reference path) and ``stereo.geometry`` in both directions.

Ground truth: the renderer's rig, its right camera observing ``x_obs = x - k (y - y0)`` of its lens model's pixel
(the shear a calibration fits and ``measure`` must undo); markers projected through it plus Gaussian noise.
"""

import json
import math

import mrcal
import numpy as np
import pytest

from mono_core.errors import InputError
from stereo import geometry as geo
from stereo.estimator import StereoStrainEstimator
from stereo.lens import Lens
from stereo.rig import Rig

K_TRUE = 0.002  # px per px: the size fitted on the real laparoscope pairs (0.0022)
F_PX, B_MM = 1100.0, 5.5  # SyntheticRig.endoscope()


@pytest.fixture(scope="module")
def sheared(synth_rig, tmp_path_factory):
    """The renderer's rig written with a ``pixel_shear_right`` field, and the same files without it."""
    d = tmp_path_factory.mktemp("sheared")
    synth_rig.write_cameramodels(d)
    y0 = (synth_rig.right.height_px - 1) / 2.0
    (d / "calibration.json").write_text(json.dumps({"pixel_shear_right": {"k": K_TRUE, "y0_px": y0}}))
    plain = tmp_path_factory.mktemp("plain")
    synth_rig.write_cameramodels(plain)
    return Rig.load(d), Rig.load(plain)


def _observed(synth_rig, rig, P):
    """True pixels of left-frame points ``P`` as the sheared right camera sees them."""
    ql, qr = synth_rig.project(P)
    return ql, rig.right_observed_px(qr)


def test_a_rig_without_the_field_loads_as_today(rig, synth_rig, tmp_path):
    assert rig.pixel_shear_right == 0.0
    q = np.array([[10.0, 20.0], [700.0, 900.0]])
    np.testing.assert_array_equal(rig.right_model_px(q), q)
    a, b = Lens.right_of(rig), Lens.of(rig.right)
    np.testing.assert_array_equal(a.coeffs, b.coeffs)
    for lens in (a, b):
        assert lens.coeffs[16] == 0.0
    synth_rig.write_cameramodels(tmp_path)
    (tmp_path / "calibration.json").write_text(json.dumps({"pixel_shear_right": None, "rms_px": 0.1}))
    assert Rig.load(tmp_path).pixel_shear_right == 0.0  # null (an imported rig): none


@pytest.mark.parametrize("bad", [{"k": "x"}, {"k": 0.5}, {"k": float("nan")}, {"y0_px": 3.0}, 0.002])
def test_a_malformed_shear_is_refused_naming_the_file(synth_rig, tmp_path, bad):
    synth_rig.write_cameramodels(tmp_path)
    (tmp_path / "calibration.json").write_text(json.dumps({"pixel_shear_right": bad}))
    with pytest.raises(InputError, match=r"calibration\.json.*pixel_shear_right"):
        Rig.load(tmp_path)


def test_loaded_shear_and_its_inverse(sheared):
    rig, _ = sheared
    assert rig.pixel_shear_right == K_TRUE and rig.pixel_shear_y0_px == pytest.approx(511.5)
    q = np.array([[100.0, 11.5], [640.0, 511.5], [1200.0, 1011.5]])
    m = rig.right_model_px(q)
    np.testing.assert_allclose(m[:, 0], q[:, 0] + K_TRUE * np.array([-500.0, 0.0, 500.0]), atol=1e-12)
    np.testing.assert_array_equal(m[:, 1], q[:, 1])
    np.testing.assert_allclose(rig.right_observed_px(m), q, atol=1e-12)


@pytest.mark.parametrize("name,dist", [("LENSMODEL_OPENCV5", [-0.25, 0.1, 1e-3, -2e-3, -0.02]),
                                       ("LENSMODEL_OPENCV8", [-0.25, 0.1, 1e-3, -2e-3, -0.02, 0.05, 0.01, 0.002])])
def test_compiled_shear_matches_its_numpy_reference(name, dist):
    """The compiled kernels (shear in coefficients 16, 17) against mrcal's path with the shear applied in numpy
    (``Lens.reference``), both directions and the Jacobian; the reference's Jacobian against central differences."""
    model = mrcal.cameramodel(intrinsics=(name, np.array([1100.0, 1105.0, 640.5, 511.2] + dist)),
                              imagersize=(1280, 1024))
    lens = Lens.of(model, shear_px_per_px=0.003)
    ref = lens.reference()
    assert lens.coeffs is not None and ref.coeffs is None and lens.shear_y0_px == 511.5
    rng = np.random.default_rng(11)
    q = rng.uniform([0.0, 0.0], [1279.0, 1023.0], (300, 2))
    xy, J = lens.undistort(q)
    xy_r, J_r = ref.undistort(q)
    assert np.abs(xy - xy_r).max() < 1e-10
    assert np.abs(J - J_r).max() < 1e-9 * np.abs(J_r).max()
    P = np.c_[rng.uniform(-30.0, 30.0, (300, 2)), rng.uniform(40.0, 80.0, 300)]
    assert np.abs(lens.project(P) - ref.project(P)).max() < 1e-9
    assert np.abs(lens.project(np.c_[xy, np.ones(len(q))]) - q).max() < 1e-9  # the round trip
    # the shear changes the answer: the observed pixel is not the model's
    xy0, _ = Lens.of(model).undistort(q)
    assert np.abs(xy - xy0).max() > 1e-4
    h = 1e-6
    for a in range(2):
        d = np.zeros(2)
        d[a] = h
        num = (ref.project(np.c_[xy_r[:5] + d, np.ones(5)]) - ref.project(np.c_[xy_r[:5] - d, np.ones(5)])) / (2 * h)
        np.testing.assert_allclose(J_r[:5, :, a], num, rtol=1e-5, atol=1e-3)


def test_geometry_projects_and_unprojects_through_the_shear(sheared, synth_rig):
    rig, _ = sheared
    P = np.array([[-8.0, -20.0, 60.0], [5.0, 0.0, 55.0], [10.0, 22.0, 70.0]])
    ql, qr = _observed(synth_rig, rig, P)
    Pr = P @ rig.T_right_left[:3, :3].T + rig.T_right_left[:3, 3]
    q, J = geo.project_right(rig, Pr)
    np.testing.assert_allclose(q, qr, atol=1e-9)
    h = 1e-5
    num = np.stack([(geo.project_right(rig, Pr + h * e)[0] - geo.project_right(rig, Pr - h * e)[0]) / (2 * h)
                    for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-6)
    xyl, xyr = geo.unproject_xy(rig.left, ql), geo.unproject_right_xy(rig, qr)
    info = np.broadcast_to(np.eye(2), (3, 2, 2))
    X = geo.triangulate_points(rig, ql, qr, xy_left=xyl, xy_right=xyr, info_left=info, info_right=info)
    np.testing.assert_allclose(X, P, atol=1e-6)  # noise-free: exact


def test_markers_triangulate_right_only_with_the_shear(h, sheared, synth_rig):
    """The estimator (``measure``'s) on markers seen by the sheared right camera, 0.05 px noise: with the rig's
    shear the 3D error is the noise's (RMS < 1.5 sigma_z); without it the depth is biased (the disparity is off
    by k (y - y0): up to 0.8 px at 400 px from the centre row), far beyond the noise."""
    rig, plain = sheared
    sigma = 0.05
    P = h.suture_points(angle_deg=25.0, depth_mm=60.0, azimuth_deg=80.0, centre_xy_mm=(0.0, 6.0))
    out = {}
    for name, r in (("shear", rig), ("plain", plain)):
        rng = np.random.default_rng(7)
        est = StereoStrainEstimator(r, reference_length_mm=40.0, method="points")
        errs = []
        for i in range(20):
            ql, qr = _observed(synth_rig, rig, P)
            m = est.update(h.make_obs(ql + sigma * rng.standard_normal(ql.shape), sigma),
                           h.make_obs(qr + sigma * rng.standard_normal(qr.shape), sigma), t_s=i)
            assert m.status == "ok", m.reason
            if name == "shear":
                assert len(m.marker_ids) == len(P)
            # without the shear the segment gates may drop a marker: the others are compared
            errs += list(np.linalg.norm(m.markers_mm - P[m.marker_ids], axis=-1))
        out[name] = float(np.sqrt(np.mean(np.square(errs))))
    z = 60.0 + 20.0 * math.sin(math.radians(25.0))
    sigma_z = z ** 2 / (F_PX * B_MM) * math.sqrt(2) * sigma  # 0.07 mm
    assert out["shear"] < 1.5 * sigma_z, out
    assert out["plain"] > 5 * sigma_z, out


def test_a_tared_rigid_motion_reads_no_strain_only_with_the_shear(h, sheared, synth_rig):
    """Tare above the centre, move the suture 12 mm down the image (where the unmodelled shear changes the disparity
    along it): with the shear the strain is within 4 of its sigma; without, a false strain of many sigmas."""
    rig, plain = sheared
    sigma = 0.05
    res = {}
    for name, r in (("shear", rig), ("plain", plain)):
        rng = np.random.default_rng(8)
        est = StereoStrainEstimator(r, tare_frames=5, perp_sigma_px=0.02)
        strains, sigmas = [], []
        for i in range(15):
            dy = -6.0 if i < 5 else 6.0
            P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=80.0, centre_xy_mm=(0.0, dy))
            ql, qr = _observed(synth_rig, rig, P)
            m = est.update(h.make_obs(ql + sigma * rng.standard_normal(ql.shape), sigma),
                           h.make_obs(qr + sigma * rng.standard_normal(qr.shape), sigma), t_s=i)
            if i >= 5:
                assert m.status == "ok", m.reason
                strains.append(m.strain)
                sigmas.append(m.strain_sigma)
        # the mean of 10 frames after a 5-frame tare: sigma sqrt(1/10 + 1/5) of one frame's
        res[name] = (float(np.mean(strains)), float(np.mean(sigmas)) * math.sqrt(1 / 10 + 1 / 5))
    (s_ok, sig_ok), (s_bad, sig_bad) = res["shear"], res["plain"]
    assert abs(s_ok) < 3 * sig_ok, res
    assert abs(s_bad) > 10 * max(sig_bad, abs(s_ok)), res
