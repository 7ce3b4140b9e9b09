"""The ChArUco renderer, partial-view poses and glare (service.synthetic.charuco / .chessboard)."""

import cv2
import numpy as np
import pytest

from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard
from service.synthetic.camera import transform
from service.synthetic.charuco import charuco_corners_mm, render_charuco_pair
from service.synthetic.chessboard import Glare, chessboard_corners_mm

SQUARES = (10, 7)


@pytest.fixture(scope="module")
def rig():
    return SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)


def test_partial_poses_cut_the_board_in_some_view(rig):
    rng = np.random.default_rng(1)
    poses = chessboard_poses(rig, 6, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng, min_visible_fraction=0.4)
    c = chessboard_corners_mm((9, 6), 3.0)
    for T in poses:
        fr = []
        for q in rig.project(transform(T, c)):
            inside = (q[:, 0] > 15) & (q[:, 0] < 624) & (q[:, 1] > 15) & (q[:, 1] < 464)
            fr.append(inside.mean())
        assert min(fr) >= 0.4 and min(fr) < 1.0


def test_charuco_corners_detected_where_projected_with_their_ids(rig):
    """OpenCV's own detector finds the rendered board's corners at their projections, each with the right id: a
    render whose layout (dark squares, marker ids) differed from OpenCV's board would give no corners or wrong
    ids (errors of whole squares, ~27 px here)."""
    from calib.boards import charuco_board

    board = charuco_board(SQUARES, 3.0, 2.2, "DICT_4X4_50")
    det = cv2.aruco.CharucoDetector(board)
    rng = np.random.default_rng(2)
    poses = chessboard_poses(rig, 3, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng, min_visible_fraction=0.4)
    errs, n_seen = [], []
    for T in poses:
        left, right, ql, qr = render_charuco_pair(rig, T, squares=SQUARES, noise_grey=1.0, rng=rng)
        for img, q in ((left, ql), (right, qr)):
            cc, ids, _, _ = det.detectBoard(img)
            assert ids is not None and len(ids) >= 8
            e = cc.reshape(-1, 2) - q[ids.ravel()]
            errs.append(e)
            n_seen.append(len(ids))
    e = np.concatenate(errs)
    assert np.abs(e).max() < 1.5  # px: every id right (a wrong id is off by a square, 27 px)
    assert np.sqrt(np.mean(e ** 2)) < 0.15  # OpenCV's own refinement on 1 grey level of noise
    assert min(n_seen) < (SQUARES[0] - 1) * (SQUARES[1] - 1)  # partial views
    assert charuco_corners_mm(SQUARES, 3.0).shape == (54, 3)


def test_glare_saturates_and_hides_corners(rig):
    rng = np.random.default_rng(3)
    T = chessboard_poses(rig, 1, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng)[0]
    q = rig.left.project(transform(T, chessboard_corners_mm((9, 6), 3.0)))
    centre = q.mean(axis=0)
    plain = render_chessboard(rig.left, T, board=(9, 6), square_mm=3.0, noise_grey=1.0, rng=np.random.default_rng(0))
    glared = render_chessboard(rig.left, T, board=(9, 6), square_mm=3.0, noise_grey=1.0,
                               rng=np.random.default_rng(0), glare=[Glare(centre[0], centre[1], 25.0)])
    x, y = (int(round(v)) for v in centre)
    assert glared[y - 5:y + 5, x - 5:x + 5].min() == 255  # saturated
    assert np.array_equal(glared[:40, :40], plain[:40, :40])  # far from it: unchanged
    assert cv2.findChessboardCornersSB(plain, (9, 6))[0]
    assert not cv2.findChessboardCornersSB(glared, (9, 6))[0]
