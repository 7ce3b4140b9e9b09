"""Shared fixtures: synthetic chessboard captures of a known rig (rendered once per session)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv-stereo-samples"
BOARD = (9, 6)
SQUARE_MM = 3.0
NOISE_GREY = 2.0


@dataclass(frozen=True)
class Captures:
    rig: object
    left: list
    right: list
    dir: Path
    poses: list  # (4, 4) T_left_board per pair


@pytest.fixture(scope="session")
def synthetic_captures(tmp_path_factory) -> Captures:
    """14 pairs of a 9x6 board (3 mm squares) at ~60 mm, 640x480, grey noise 2 levels, written as PNG."""
    from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard_pair

    rig = SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)
    rng = np.random.default_rng(20240611)
    poses = chessboard_poses(rig, 14, board=BOARD, square_mm=SQUARE_MM, distance_mm=60.0, rng=rng)
    d = tmp_path_factory.mktemp("syncal")
    left, right = [], []
    for i, T in enumerate(poses):
        a, b, _, _ = render_chessboard_pair(rig, T, board=BOARD, square_mm=SQUARE_MM, noise_grey=NOISE_GREY, rng=rng)
        pa, pb = d / f"left{i:02d}.png", d / f"right{i:02d}.png"
        cv2.imwrite(str(pa), a)
        cv2.imwrite(str(pb), b)
        left.append(a)
        right.append(b)
    return Captures(rig=rig, left=left, right=right, dir=d, poses=poses)


def exact_corners(rig, seed: int, *, n: int, sigma_px: float, board=BOARD, square_mm: float = SQUARE_MM,
                  warp_mm=None, **pose_kw):
    """Exact projections of a board's corners through ``rig`` (optionally a warped board, mrcal's warp model)
    plus Gaussian noise of ``sigma_px`` per coordinate, for ``n`` poses of ``chessboard_poses`` (``pose_kw``).

    Returns (n, rows, cols, 3) ``(x, y, weight 1)`` per view (left, right), in the board frame's order.
    """
    import mrcal

    from service.synthetic import chessboard_poses
    from service.synthetic.camera import transform

    rng = np.random.default_rng(seed)
    poses = chessboard_poses(rig, n, board=board, square_mm=square_mm, distance_mm=60.0, rng=rng, **pose_kw)
    obj = mrcal.ref_calibration_object(board[0], board[1], square_mm, calobject_warp=warp_mm).reshape(-1, 3)
    cl, cr = [], []
    for T in poses:
        ql, qr = rig.project(transform(T, obj))
        for q, out in ((ql, cl), (qr, cr)):
            q = q.reshape(board[1], board[0], 2) + sigma_px * rng.standard_normal((board[1], board[0], 2))
            out.append(np.dstack([q, np.ones(q.shape[:2])]))
    return np.array(cl), np.array(cr)
