"""Chessboard captures through the synthetic cameras (for the calibration workflow's tests and benchmarks).

The board lies in its own frame's z = 0 plane; inner corner (i, j) is at ``(i * square_mm, j * square_mm, 0)``,
``i < cols``, ``j < rows``; the printed board has one more square on each side plus a white margin. Each pixel is
traced back to the board (exact inverse of the distortion, then the plane's homography) and the checker is
anti-aliased in closed form with the optics blur (erf of the pixel distance to the nearest edges).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.special import erf

from mono_core.errors import InputError

from .camera import Camera, SyntheticRig, transform


def chessboard_corners_mm(board: tuple[int, int], square_mm: float) -> NDArray[np.float64]:
    """(cols*rows, 3) inner corners in the board frame, row-major (x fastest), mm."""
    cols, rows = board
    jj, ii = np.mgrid[0:rows, 0:cols]
    return np.stack([ii.ravel() * square_mm, jj.ravel() * square_mm, np.zeros(cols * rows)], axis=1)


@lru_cache(maxsize=4)
def _undistorted_grid(cam: Camera) -> NDArray[np.float64]:
    """(H*W, 2) undistorted normalised coordinates of every pixel centre of ``cam`` (same for every board)."""
    ys, xs = np.mgrid[0:cam.height_px, 0:cam.width_px]
    xy = cam.undistort_px(np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64))
    xy.setflags(write=False)
    return xy


def render_chessboard(cam: Camera, T_cam_board: NDArray[np.float64], *, board: tuple[int, int],
                      square_mm: float, blur_sigma_px: float = 0.7, noise_grey: float = 1.0,
                      rng: np.random.Generator | None = None, dark: float = 30.0, light: float = 220.0,
                      background: float = 110.0) -> NDArray[np.uint8]:
    """Render the board seen by ``cam`` (pose ``T_cam_board``): (H, W) uint8 grey."""
    cols, rows = board
    if cols < 2 or rows < 2 or not square_mm > 0:
        raise InputError(f"bad chessboard {board} / square {square_mm} mm")
    rng = rng or np.random.default_rng(0)
    H, W = cam.height_px, cam.width_px
    # pixel -> undistorted normalised coordinates -> board plane (homography [r1 r2 t]^-1)
    xy = _undistorted_grid(cam)
    Hb = np.linalg.inv(np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]]))
    bh = np.column_stack([xy, np.ones(len(xy))]) @ Hb.T
    front = bh[:, 2] > 0  # the ray meets the plane in front of the camera (w > 0 for a board in front)
    bx = (bh[:, 0] / bh[:, 2]).reshape(H, W)
    by = (bh[:, 1] / bh[:, 2]).reshape(H, W)
    # local scale: board mm per pixel, for anti-aliasing in pixel units
    gx = np.hypot(*np.gradient(bx)) + 1e-12
    gy = np.hypot(*np.gradient(by)) + 1e-12
    sigma = math.sqrt(blur_sigma_px ** 2 + 1.0 / 12.0)

    def signed_edge(v: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        ph = np.mod(v / square_mm, 2.0)
        d = np.where(ph < 1.0, np.minimum(ph, 1.0 - ph), -np.minimum(ph - 1.0, 2.0 - ph)) * square_mm
        return erf(d / g / (math.sqrt(2.0) * sigma))

    check = 0.5 + 0.5 * signed_edge(bx, gx) * signed_edge(by, gy)  # 1 = light square
    # the squares cover [-sq, cols*sq] x [-sq, rows*sq]; a white margin of half a square around them
    def inside(v: NDArray[np.float64], g: NDArray[np.float64], lo: float, hi: float) -> NDArray[np.float64]:
        s = math.sqrt(2.0) * sigma
        return 0.5 * (erf((v - lo) / g / s) - erf((v - hi) / g / s))

    sq = square_mm
    in_sq = inside(bx, gx, -sq, cols * sq) * inside(by, gy, -sq, rows * sq)
    in_board = inside(bx, gx, -1.5 * sq, (cols + 0.5) * sq) * inside(by, gy, -1.5 * sq, (rows + 0.5) * sq)
    board_val = in_sq * (dark + (light - dark) * check) + (1 - in_sq) * light
    img = in_board * board_val + (1 - in_board) * background
    img = np.where(front.reshape(H, W), img, background)
    img = img + noise_grey * rng.standard_normal(img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_chessboard_pair(rig: SyntheticRig, T_left_board: NDArray[np.float64], *, board: tuple[int, int] = (9, 6),
                           square_mm: float = 2.0, noise_grey: float = 1.0, blur_sigma_px: float = 0.7,
                           rng: np.random.Generator | None = None):
    """Render the board in both views.

    Returns
    -------
    left, right : (H, W) uint8
    corners_left_px, corners_right_px : (cols*rows, 2) float
        True projections of the inner corners (order of :func:`chessboard_corners_mm`).
    """
    rng = rng or np.random.default_rng(0)
    T_right_board = rig.T_right_left @ T_left_board
    kw = dict(board=board, square_mm=square_mm, blur_sigma_px=blur_sigma_px, noise_grey=noise_grey, rng=rng)
    left = render_chessboard(rig.left, T_left_board, **kw)
    right = render_chessboard(rig.right, T_right_board, **kw)
    c = chessboard_corners_mm(board, square_mm)
    ql, qr = rig.project(transform(T_left_board, c))
    return left, right, ql, qr


def _rodrigues(r: NDArray[np.float64]) -> NDArray[np.float64]:
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.eye(3)
    k = r / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def chessboard_poses(rig: SyntheticRig, n: int, *, board: tuple[int, int] = (9, 6), square_mm: float = 2.0,
                     distance_mm: float = 60.0, max_tilt_deg: float = 35.0, margin_px: float = 15.0,
                     rng: np.random.Generator | None = None) -> list[NDArray[np.float64]]:
    """``n`` varied board poses ``T_left_board`` (4x4) at about ``distance_mm``, tilted up to ``max_tilt_deg``,
    spread over the image, with every inner corner at least ``margin_px`` inside both views."""
    rng = rng or np.random.default_rng(0)
    cols, rows = board
    c = chessboard_corners_mm(board, square_mm)
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2, 0.0])
    W, H = rig.left.width_px, rig.left.height_px
    poses: list[NDArray[np.float64]] = []
    for _ in range(200 * n):
        if len(poses) == n:
            break
        tilt = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, size=2))
        R = _rodrigues(np.array([tilt[0], tilt[1], rng.uniform(-0.5, 0.5)]))
        z = distance_mm * rng.uniform(0.8, 1.25)
        half_w, half_h = 0.5 * W / rig.left.fx_px * z, 0.5 * H / rig.left.fy_px * z
        target = np.array([rng.uniform(-0.55, 0.55) * half_w + rig.baseline_mm / 2,
                           rng.uniform(-0.55, 0.55) * half_h, z])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = target - R @ centre
        ql, qr = rig.project(transform(T, c))
        okv = all(np.isfinite(q).all() and (q[:, 0] > margin_px).all() and (q[:, 0] < W - 1 - margin_px).all()
                  and (q[:, 1] > margin_px).all() and (q[:, 1] < H - 1 - margin_px).all() for q in (ql, qr))
        if okv:
            poses.append(T)
    if len(poses) < n:
        raise InputError(f"could not place {n} chessboards of {board} x {square_mm} mm in view at {distance_mm} mm")
    return poses
