"""stereo.lens: the compiled OpenCV-family lens kernels against mrcal, and mrcal's path for other models."""

from __future__ import annotations

import mrcal
import numpy as np
import pytest

from stereo.lens import Lens

# realistic endoscope-like distortion (strong barrel), and every extra term of the bigger models
MODELS = [
    ("LENSMODEL_PINHOLE", []),
    ("LENSMODEL_OPENCV4", [-0.2, 0.05, 1e-3, -2e-3]),
    ("LENSMODEL_OPENCV5", [-0.25, 0.1, 1e-3, -2e-3, -0.02]),
    ("LENSMODEL_OPENCV8", [-0.25, 0.1, 1e-3, -2e-3, -0.02, 0.05, 0.01, 0.002]),
    ("LENSMODEL_OPENCV12", [-0.25, 0.1, 1e-3, -2e-3, -0.02, 0.05, 0.01, 0.002, 1e-3, -1e-4, 2e-3, 3e-4]),
]


def _model(name, dist):
    intr = np.array([1100.0, 1105.0, 640.5, 511.2] + dist)
    return mrcal.cameramodel(intrinsics=(name, intr), imagersize=(1280, 1024)), intr


@pytest.mark.parametrize("name,dist", MODELS, ids=[m[0] for m in MODELS])
def test_compiled_lens_matches_mrcal(name, dist):
    model, intr = _model(name, dist)
    lens = Lens.of(model)
    assert lens.coeffs is not None  # the compiled path
    rng = np.random.default_rng(3)
    q = rng.uniform([0.0, 0.0], [1279.0, 1023.0], (300, 2))  # the whole image, corners included
    xy, J = lens.undistort(q)
    v = mrcal.unproject(q, name, intr)
    xy_m = v[:, :2] / v[:, 2:]
    # mrcal's own unprojection is converged to ~1e-11 (1e-8 px); ours reprojects to 1e-12 px
    assert np.abs(xy - xy_m).max() < 1e-10
    assert np.abs(lens.project(np.c_[xy, np.ones(len(q))]) - q).max() < 1e-9
    _, dq_dp, _ = mrcal.project(np.c_[xy, np.ones(len(q))], name, intr, get_gradients=True)
    assert np.abs(J - dq_dp[:, :, :2]).max() < 1e-9 * np.abs(dq_dp).max()
    P = np.c_[rng.uniform(-30.0, 30.0, (300, 2)), rng.uniform(40.0, 80.0, 300)]
    assert np.abs(lens.project(P) - mrcal.project(P, name, intr)).max() < 1e-9


def test_other_lens_models_use_mrcal():
    intr = np.array([1100.0, 1100.0, 640.0, 512.0, 0.01, 0.02, 0.03, 0.0, 0.0])  # CAHVOR: fx fy cx cy + 5
    model = mrcal.cameramodel(intrinsics=("LENSMODEL_CAHVOR", intr), imagersize=(1280, 1024))
    lens = Lens.of(model)
    assert lens.coeffs is None
    q = np.array([[100.0, 200.0], [640.0, 512.0], [1200.0, 900.0]])
    xy, J = lens.undistort(q)
    assert np.abs(lens.project(np.c_[xy, np.ones(3)]) - q).max() < 1e-6
    h = 1e-6  # the Jacobian by central differences of mrcal's projection
    for a in range(2):
        d = np.zeros(2)
        d[a] = h
        num = (lens.project(np.c_[xy + d, np.ones(3)]) - lens.project(np.c_[xy - d, np.ones(3)])) / (2 * h)
        assert np.allclose(J[:, :, a], num, rtol=1e-5, atol=1e-3)


def test_undistort_reports_nan_where_the_lens_has_no_inverse():
    # x_d = x (1 - 0.5 r^2) peaks at |x_d| = 0.544 (x = 0.816): a pixel further out has no undistorted point
    model, _ = _model("LENSMODEL_OPENCV4", [-0.5, 0.0, 0.0, 0.0])
    q = np.array([[640.5, 511.2], [640.5 + 1100.0 * 0.5, 511.2], [640.5 + 1100.0 * 0.8, 511.2]])
    xy, _ = Lens.of(model).undistort(q)
    assert np.allclose(xy[0], 0.0, atol=1e-15)
    assert abs(xy[1, 0] * (1 - 0.5 * xy[1, 0] ** 2) - 0.5) < 1e-12  # inside the fold: solved
    assert np.isnan(xy[2]).all()


def test_estimator_reports_a_marker_the_lens_cannot_undistort(tmp_path):
    """A marker beyond the lens model's fold-over radius: a ``mismatch`` naming the view and the marker, no
    strain (never a strain from a NaN position)."""
    from types import SimpleNamespace

    from stereo.estimator import StereoStrainEstimator
    from stereo.rig import Rig

    left, _ = _model("LENSMODEL_OPENCV4", [-0.5, 0.0, 0.0, 0.0])  # no inverse past |x_d| = 0.544
    right, _ = _model("LENSMODEL_OPENCV4", [-0.5, 0.0, 0.0, 0.0])
    rt = np.array([0.0, 0.0, 0.0, -5.5, 0.0, 0.0])  # right camera 5.5 mm along +x of the left
    right.extrinsics_rt_fromref(rt)
    left.write(str(tmp_path / "left.cameramodel"))
    right.write(str(tmp_path / "right.cameramodel"))
    rig = Rig.load(tmp_path)
    q = np.array([[600.0, 500.0], [700.0, 500.0], [1240.0, 500.0]])  # the last: x_d = 0.545
    u = np.array([1.0, 0.0])

    def obs(qq):
        return SimpleNamespace(status="ok", reason="", markers_px=qq, marker_ids=np.arange(3), sigma_px=np.full(3, 0.05),
                               direction_px=u, epoch=1)

    m = StereoStrainEstimator(rig, reference_length_mm=20.0).update(obs(q), obs(q - [30.0, 0.0]), 0.0)
    assert m.status == "mismatch" and m.strain is None
    assert "left marker 2" in m.reason and "lens model" in m.reason
