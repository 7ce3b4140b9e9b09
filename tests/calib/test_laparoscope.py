"""The real stereo laparoscope pairs (tests/data/laparoscope-corners: their detected corners, README there).

The board is the ground truth (rigid, 3 mm squares): 3-fold cross-validation measures the scale error and the
pose-to-pose spread of held-out boards triangulated through a rig solved without them. Measured (docs/
calibration.md; the corners refined on the two fields of these interlaced frames, the right pixel shear kept by
its rule): 0.39 % RMS and 0.29 % (predicted 0.47 % and 0.46 %); OpenCV's pipeline on the same folds 0.92 % and
1.05 %. ~15 s (4 solves of 9 x 280
corners at 1920x1080 and the report): the only real data at an endoscope's scale, and the figures the issue asks
for.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.cli import main
from calib.io import read_corners_cache

DATA = Path(__file__).resolve().parents[1] / "data" / "laparoscope-corners"
REPO = Path(__file__).resolve().parents[2]
# ../shared/data relative to the repo (or to a directory above it: a worktree under /work/wt)
IMAGES = next((d / "shared" / "data" / "laparoscope-chessboard" for d in REPO.parents
               if (d / "shared" / "data" / "laparoscope-chessboard").is_dir()),
              REPO.parent / "shared" / "data" / "laparoscope-chessboard")


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("lap") / "rig"
    rc = main(["--corners-cache", str(DATA / "corners.vnl"), "--left", "left-*", "--right", "right-*",
               "--imagersize", "1920x1080", "--board", "14x10", "--square-mm", "3", "--working-distance-mm", "100",
               "--cross-validate", "3", "--out", str(out)])
    assert rc == 0
    return out


def test_cross_validated_scale_on_real_laparoscope_pairs(rig_dir):
    j = json.loads((rig_dir / "calibration.json").read_text())
    assert j["pairs"]["n_used"] == 9 and j["board_warp_mm"] is not None  # a real paper board sags
    assert j["rms_per_point_px"] < 0.7  # 0.562 measured (0.571 without the shear): hand-held, interlaced
    assert j["pixel_shear_right"]["kept"] and 0.0015 < j["pixel_shear_right"]["k"] < 0.003  # 0.00218, z 5.8
    assert j["baseline_mm"] == pytest.approx(4.68, abs=0.05)
    cv = j["cross_validation"]
    m, p = cv["measured"], cv["predicted"]
    assert len(cv["held_out"]) == 9
    ks = [f["pixel_shear_right"] for f in cv["folds"]]
    assert all(0.001 < k < 0.004 for k in ks), ks  # each fold's own shear, kept by its rule: 0.0022-0.0027
    # the goal: predicted and measured within a factor 2 in both directions
    for key in ("scale_error_rms", "pose_to_pose_spread"):
        assert 0.5 <= m[key] / p[key] <= 2.0, (key, m[key], p[key])
    # no regression: measured 0.39 % / 0.29 % (shear off 0.55 % / 0.60 %; OpenCV 0.92 % / 1.05 %); the issue's
    # goal, spread <= 0.5x OpenCV's (0.0105), with a margin for the fold-to-fold noise
    assert m["scale_error_rms"] < 0.0055 and m["pose_to_pose_spread"] < 0.004
    q = j["strain_quality"]
    assert q["in_view"] and q["rigid_false_strain_1sigma"] < j["gate"]["max_false_strain"]
    assert 5e-4 < q["abs_length_error_1sigma"] < 2e-3  # 0.092 % for a 40 mm span at 100 mm


@pytest.mark.skipif(not IMAGES.is_dir(), reason=f"the laparoscope images are not at {IMAGES}")
def test_corners_artefact_matches_the_images():
    """The committed corners are what the detector finds in the images today (one pair re-detected)."""
    from calib.boards import BoardSpec, make_detector
    from calib.detect import align_pair

    cache = read_corners_cache(DATA / "corners.vnl", board=(14, 10))
    det = make_detector(BoardSpec("chessboard", 14, 10, 3.0))
    ia = cv2.imread(str(IMAGES / "left-1095.png"), cv2.IMREAD_GRAYSCALE)
    ib = cv2.imread(str(IMAGES / "right-1095.png"), cv2.IMREAD_GRAYSCALE)
    da, db = det(ia), det(ib)
    gr, _ = align_pair(da.grid, db.grid, gray_left=ia, gray_right=ib)
    np.testing.assert_allclose(da.grid, cache["left-1095.png"], atol=2e-4)
    np.testing.assert_allclose(gr, cache["right-1095.png"], atol=2e-4)
