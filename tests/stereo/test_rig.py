"""stereo.rig: loading, validation, image-size check."""

import json

import mrcal
import numpy as np
import pytest

from mono_core.errors import InputError
from stereo.rig import Rig


def test_load_matches_truth(rig, synth_rig):
    np.testing.assert_allclose(rig.T_left_right, synth_rig.T_left_right, atol=1e-9)
    assert rig.baseline_mm == pytest.approx(synth_rig.baseline_mm, abs=1e-9)
    assert rig.imagersize == (synth_rig.left.width_px, synth_rig.left.height_px)
    np.testing.assert_allclose(rig.T_left_right @ rig.T_right_left, np.eye(4), atol=1e-12)


def test_load_reads_calibration_json(synth_rig, tmp_path):
    synth_rig.write_cameramodels(tmp_path)
    (tmp_path / "calibration.json").write_text(json.dumps({"rms_px": 0.12}))
    assert Rig.load(tmp_path).calibration == {"rms_px": 0.12}


def test_missing_dir_and_files(synth_rig, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        Rig.load(tmp_path / "nope")
    synth_rig.write_cameramodels(tmp_path)
    (tmp_path / "right.cameramodel").unlink()
    with pytest.raises(InputError, match="right.cameramodel"):
        Rig.load(tmp_path)


def test_invalid_files(synth_rig, tmp_path):
    synth_rig.write_cameramodels(tmp_path)
    (tmp_path / "calibration.json").write_text("{not json")
    with pytest.raises(InputError, match="calibration.json"):
        Rig.load(tmp_path)
    (tmp_path / "calibration.json").unlink()
    (tmp_path / "left.cameramodel").write_text("garbage{")
    with pytest.raises(InputError, match="left.cameramodel"):
        Rig.load(tmp_path)


def test_refuses_non_identity_left_and_size_mismatch(synth_rig, tmp_path):
    synth_rig.write_cameramodels(tmp_path)
    right = mrcal.cameramodel(str(tmp_path / "right.cameramodel"))
    right.write(str(tmp_path / "left.cameramodel"))  # left with the right camera's (non-identity) pose
    with pytest.raises(InputError, match="identity extrinsics"):
        Rig.load(tmp_path)
    synth_rig.write_cameramodels(tmp_path)
    left = mrcal.cameramodel(str(tmp_path / "left.cameramodel"))
    small = mrcal.cameramodel(intrinsics=right.intrinsics(), imagersize=(640, 512), rt_cam_ref=right.rt_cam_ref())
    with pytest.raises(InputError, match="image sizes differ"):
        Rig.from_models(left, small)


def test_check_image_size(rig):
    rig.check_image_size(*rig.imagersize, source="video.avi")
    with pytest.raises(InputError, match=r"video.avi: view size 1279x1024"):
        rig.check_image_size(1279, 1024, source="video.avi")


def test_projection_sigma_from_the_calibration_report(synth_rig, tmp_path):
    synth_rig.write_cameramodels(tmp_path)
    assert Rig.load(tmp_path).projection_sigma_px() is None  # no report: unknown, not zero
    cams = {v: {"projection_uncertainty_px": {"centre": s, "top_left": 1.0}} for v, s in (("left", 0.02),
                                                                                           ("right", 0.035))}
    (tmp_path / "calibration.json").write_text(json.dumps({"cameras": cams}))
    assert Rig.load(tmp_path).projection_sigma_px() == pytest.approx(0.035)
