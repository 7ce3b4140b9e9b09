"""--import-opencv: K1 D1 K2 D2 R T (p_right = R p_left + T) -> two mrcal models, round trip."""

import json

import cv2
import mrcal
import numpy as np
import pytest

from calib.cli import EXIT_INPUT, main
from calib.io import write_opencv_stereo


def _cal(rng):
    K1 = np.array([[1100.0, 0, 642.0], [0, 1100.5, 510.0], [0, 0, 1]])
    K2 = np.array([[1103.0, 0, 636.0], [0, 1102.0, 514.0], [0, 0, 1]])
    D1 = np.array([-0.12, 0.05, 2e-4, -1e-4, 0.0])
    D2 = np.array([-0.125, 0.047, -2e-4, -1.5e-4, 0.001])
    r = np.radians([0.3, -2.0, 0.1])
    R = cv2.Rodrigues(r)[0]
    T = np.array([-5.5, 0.02, 0.1])
    return dict(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, imagersize=(1280, 1024))


@pytest.mark.parametrize("ext", ["yml", "xml"])
def test_import_round_trip(tmp_path, ext):
    rng = np.random.default_rng(3)
    cal = _cal(rng)
    f = tmp_path / f"stereo.{ext}"
    write_opencv_stereo(f, **cal)
    out = tmp_path / "rig"
    assert main(["--import-opencv", str(f), "--out", str(out)]) == 0
    left = mrcal.cameramodel(str(out / "left.cameramodel"))
    right = mrcal.cameramodel(str(out / "right.cameramodel"))
    assert left.intrinsics()[0] == "LENSMODEL_OPENCV5"
    np.testing.assert_allclose(left.intrinsics()[1], [1100, 1100.5, 642, 510, *cal["D1"]])
    np.testing.assert_allclose(right.intrinsics()[1], [1103, 1102, 636, 514, *cal["D2"]])
    np.testing.assert_allclose(left.rt_cam_ref(), 0)
    # direction: a left-camera point maps into the right camera with R, T; it projects the same way
    # through mrcal (right model) as through OpenCV (R, T, K2, D2)
    p_left = rng.uniform([-10, -8, 50], [10, 8, 70], (20, 3))
    p_right = mrcal.transform_point_rt(right.rt_cam_ref(), p_left)
    q_mrcal = mrcal.project(p_right, *right.intrinsics())
    q_cv, _ = cv2.projectPoints(p_left, cv2.Rodrigues(cal["R"])[0], cal["T"], cal["K2"], cal["D2"])
    np.testing.assert_allclose(q_mrcal, q_cv.reshape(-1, 2), atol=1e-6)
    j = json.loads((out / "calibration.json").read_text())
    assert j["source"] == "opencv-import"
    assert j["baseline_mm"] == pytest.approx(np.linalg.norm(cal["T"]))
    assert j["rotation_deg"] == pytest.approx(np.linalg.norm([0.3, -2.0, 0.1]), rel=1e-9)
    np.testing.assert_allclose(np.array(j["T_right_left"])[:3, :3], cal["R"], atol=1e-12)
    np.testing.assert_allclose(np.array(j["T_right_left"])[:3, 3], cal["T"], atol=1e-12)


def test_import_missing_field(tmp_path, caplog):
    f = tmp_path / "bad.yml"
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_WRITE)
    fs.write("K1", np.eye(3))
    fs.release()
    rc = main(["--import-opencv", str(f), "--imagersize", "640x480", "--out", str(tmp_path / "rig")])
    assert rc == EXIT_INPUT
    assert "missing field" in caplog.text
    assert not (tmp_path / "rig").exists()


@pytest.mark.parametrize("T, match", [([-0.0055, 0.0, 0.0], "baseline 0.0055 mm"), ([0.0, 0.0, 0.0], "zero")])
def test_import_translation_in_metres_or_zero_is_refused(tmp_path, caplog, T, match):
    """An OpenCV file whose T is in metres (baseline 0.0055 mm) or zero: refused with a message about units."""
    cal = _cal(np.random.default_rng(0))
    cal["T"] = np.array(T)
    f = tmp_path / "stereo.yml"
    write_opencv_stereo(f, **cal)
    rc = main(["--import-opencv", str(f), "--out", str(tmp_path / "rig")])
    assert rc == EXIT_INPUT
    assert match in caplog.text and "millimetres" in caplog.text and "stereo.yml" in caplog.text
    assert not (tmp_path / "rig").exists()
