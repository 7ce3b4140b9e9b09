"""Interlaced frames: corners refined on the two fields (calib.detect.refine_corners(fields=True)).

A hand-held board moves between the two exposures of an interlaced frame (the real laparoscope pairs: fields
0.1-3.5 px apart); cornerSubPix on the frame fits one saddle to the comb of two boards. The renders here
interleave the lines of two renders of the board 2-4 px apart; the truth is the mean of the two exposures'
exact corners (mid-exposure). The detector must flag these views and no progressive one (the renders, the 26
real sample views), and its field corners must be near the truth.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.detect import INTERLACE_COMB_RATIO, comb_ratio, detect_corners, is_interlaced
from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard_pair

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "tests" / "data" / "opencv-stereo-samples"
LAP = next((d / "shared" / "data" / "laparoscope-chessboard" for d in REPO.parents
            if (d / "shared" / "data" / "laparoscope-chessboard").is_dir()), None)


def _match(g, truth):
    return truth if np.abs(g - truth).mean() < np.abs(g - truth[::-1, ::-1]).mean() else truth[::-1, ::-1]


@pytest.fixture(scope="module")
def interlaced_views():
    """3 poses: (progressive frame, its exact corners, interlaced frame, mid-exposure corners)."""
    rig = SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)
    rng = np.random.default_rng(11)
    out = []
    for T in chessboard_poses(rig, 3, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng):
        T1 = T.copy()
        T1[:3, 3] += np.array([0.2, 0.4, 0.0]) * np.sign(rng.standard_normal(3))  # 2-4 px apart
        T1[:3, :3] = cv2.Rodrigues(np.radians(0.3) * rng.standard_normal(3))[0] @ T[:3, :3]
        a0, _, q0, _ = render_chessboard_pair(rig, T, board=(9, 6), square_mm=3.0, noise_grey=2.0, rng=rng)
        a1, _, q1, _ = render_chessboard_pair(rig, T1, board=(9, 6), square_mm=3.0, noise_grey=2.0, rng=rng)
        inter = a0.copy()
        inter[1::2] = a1[1::2]
        out.append((a0, q0.reshape(6, 9, 2), inter, (0.5 * (q0 + q1)).reshape(6, 9, 2)))
    return out


def test_comb_tells_interlaced_from_progressive_renders(interlaced_views):
    for prog, _, inter, _ in interlaced_views:
        assert comb_ratio(prog) < INTERLACE_COMB_RATIO < comb_ratio(inter)


def test_field_corners_are_the_mid_exposure_corners(interlaced_views):
    e_fields, e_frame = [], []
    for _, _, inter, truth in interlaced_views:
        d = detect_corners(inter, (9, 6))
        f = detect_corners(inter, (9, 6), interlaced=False)
        assert d.ok and d.interlaced and f.ok and not f.interlaced
        e_fields.append(d.corners_px - _match(d.corners_px, truth))
        e_frame.append(f.corners_px - _match(f.corners_px, truth))
    rms_fields = float(np.sqrt(np.mean(np.square(e_fields))))
    rms_frame = float(np.sqrt(np.mean(np.square(e_frame))))
    # measured 0.016 px/coord (0.015 on the progressive renders) against the frame's 0.030
    assert rms_fields < 0.04 and rms_fields < 0.7 * rms_frame, (rms_fields, rms_frame)
    assert np.all(np.abs(np.mean(np.concatenate([e.reshape(-1, 2) for e in e_fields]), axis=0)) < 0.01)  # no bias


def test_progressive_views_keep_the_frame_refinement(interlaced_views):
    for prog, truth, _, _ in interlaced_views:
        d = detect_corners(prog, (9, 6))
        assert d.ok and not d.interlaced
        np.testing.assert_array_equal(d.corners_px, detect_corners(prog, (9, 6), interlaced=False).corners_px)
        assert np.sqrt(np.mean((d.corners_px - _match(d.corners_px, truth)) ** 2)) < 0.03


def test_no_real_sample_view_is_taken_as_interlaced():
    views = sorted(SAMPLES.glob("*.jpg"))
    assert len(views) == 26
    ratios = [comb_ratio(cv2.imread(str(v), cv2.IMREAD_GRAYSCALE)) for v in views]
    assert max(ratios) < INTERLACE_COMB_RATIO  # measured 1.04-1.27 (JPEG)


@pytest.mark.skipif(LAP is None, reason="the laparoscope images are not in ../shared/data")
def test_every_laparoscope_view_is_interlaced():
    views = sorted(LAP.glob("*.png"))
    assert len(views) == 18
    assert all(is_interlaced(cv2.imread(str(v), cv2.IMREAD_GRAYSCALE)) for v in views)  # measured 1.83-3.02
