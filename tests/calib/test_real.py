"""The workflow on OpenCV's 13 real stereo sample pairs (see tests/data/opencv-stereo-samples/README.md)."""

import json

import mrcal
import numpy as np
import pytest

from calib.cli import main

from .conftest import DATA


@pytest.fixture(scope="module")
def real_rig(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "rig"
    rc = main(["--left", str(DATA / "left*.jpg"), "--right", str(DATA / "right*.jpg"),
               "--board", "9x6", "--square-mm", "1", "--out", str(out)])
    assert rc == 0
    return out


def test_real_samples_meet_the_reference(real_rig):
    d = json.loads((real_rig / "calibration.json").read_text())
    assert d["schema"] == "suture_strain/calibration/v1"
    assert d["pairs"]["n_used"] == 13 and d["pairs"]["n_rejected"] == 0
    # OpenCV's best measured per-point stereo RMS on these images is 0.216 px
    assert d["rms_per_point_px"] <= 0.22
    assert d["rms_per_coord_px"] == pytest.approx(d["rms_per_point_px"] / np.sqrt(2), rel=1e-9)
    for cam in ("left", "right"):
        assert d["cameras"][cam]["rms_per_point_px"] <= 0.22
    # published left focal length 532.8 px, within 0.5 %
    assert d["cameras"]["left"]["fx_px"] == pytest.approx(532.8, rel=0.005)
    assert d["cameras"]["left"]["fy_px"] == pytest.approx(532.8, rel=0.005)
    # README: T = (-3.327, 0.037, -0.005) squares, 0.51 deg between the cameras (OpenCV)
    T = np.array(d["T_right_left"])
    np.testing.assert_allclose(T[:3, 3], [-3.327, 0.037, -0.005], atol=0.02)
    assert d["baseline_mm"] == pytest.approx(3.327, abs=0.02)
    assert d["rotation_deg"] == pytest.approx(0.51, abs=0.1)
    unc = d["cameras"]["left"]["projection_uncertainty_px"]
    assert set(unc) == {"centre", "top_left", "top_right", "bottom_left", "bottom_right"}
    assert 0 < unc["centre"] < 0.5
    # Z^2 / (f B) * 0.1 px
    assert d["depth_sigma_mm"] == pytest.approx(60.0**2 / (d["cameras"]["left"]["fx_px"] * d["baseline_mm"]) * 0.1)


def test_real_models_direction_and_files(real_rig):
    left = mrcal.cameramodel(str(real_rig / "left.cameramodel"))
    right = mrcal.cameramodel(str(real_rig / "right.cameramodel"))
    np.testing.assert_allclose(left.rt_cam_ref(), np.zeros(6), atol=1e-12)
    d = json.loads((real_rig / "calibration.json").read_text())
    T = np.array(d["T_right_left"])
    np.testing.assert_allclose(right.Rt_cam_ref()[3], T[:3, 3], atol=1e-9)
    assert right.optimization_inputs() is not None
    assert (real_rig / "report.png").stat().st_size > 10_000
    assert (real_rig / "corners.vnl").is_file()
