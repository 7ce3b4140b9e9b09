"""Chessboard captures through the synthetic cameras (for the calibration workflow's tests and benchmarks).

The board lies in its own frame's z = 0 plane; inner corner (i, j) is at ``(i * square_mm, j * square_mm, 0)``,
``i < cols``, ``j < rows``; the printed board has one more square on each side plus a white margin. Each pixel is
traced back to the board (exact inverse of the distortion, then the plane's homography) and the checker is
anti-aliased in closed form with the optics blur (erf of the pixel distance to the nearest edges).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Glare:
    """A specular highlight added to a rendered view: ``gain_grey * exp(-r^2 / (2 radius_px^2))``, then clipped
    at 255 (it saturates, washing out the board's contrast near its centre)."""

    x_px: float
    y_px: float
    radius_px: float
    gain_grey: float = 400.0

    def apply(self, img: NDArray[np.float64]) -> NDArray[np.float64]:
        """``img`` (H, W) float grey levels with the highlight added (not yet clipped)."""
        H, W = img.shape
        ys, xs = np.mgrid[0:H, 0:W]
        r2 = (xs - self.x_px) ** 2 + (ys - self.y_px) ** 2
        return img + self.gain_grey * np.exp(-r2 / (2.0 * self.radius_px ** 2))


def board_plane_coords(cam: Camera, T_cam_board: NDArray[np.float64]):
    """Where each pixel of ``cam`` meets the board plane ``z = 0`` (pose ``T_cam_board``).

    Returns
    -------
    bx, by : (H, W) float64
        Board-frame coordinates of each pixel centre's ray on the plane, mm.
    gx, gy : (H, W) float64
        Board mm per pixel along x and y (the local scale, for anti-aliasing in pixel units).
    front : (H, W) bool
        The ray meets the plane in front of the camera.
    """
    H, W = cam.height_px, cam.width_px
    # pixel -> undistorted normalised coordinates -> board plane (homography [r1 r2 t]^-1)
    xy = _undistorted_grid(cam)
    Hb = np.linalg.inv(np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]]))
    bh = np.column_stack([xy, np.ones(len(xy))]) @ Hb.T
    front = (bh[:, 2] > 0).reshape(H, W)  # the ray meets the plane in front of the camera
    bx = (bh[:, 0] / bh[:, 2]).reshape(H, W)
    by = (bh[:, 1] / bh[:, 2]).reshape(H, W)
    gx = np.hypot(*np.gradient(bx)) + 1e-12
    gy = np.hypot(*np.gradient(by)) + 1e-12
    return bx, by, gx, gy, front


def checker_image(bx, by, gx, gy, *, board: tuple[int, int], square_mm: float, sigma_px: float, dark: float,
                  light: float, background: float, first_square_light: bool = True) -> NDArray[np.float64]:
    """The checker (anti-aliased in closed form: erf of the pixel distance to the nearest edges) with a white
    margin of half a square, on the background; float grey levels. ``board`` = inner corners (cols, rows); the
    square between inner corners (0, 0) and (1, 1) is light when ``first_square_light``."""
    cols, rows = board

    def signed_edge(v: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
        ph = np.mod(v / square_mm, 2.0)
        d = np.where(ph < 1.0, np.minimum(ph, 1.0 - ph), -np.minimum(ph - 1.0, 2.0 - ph)) * square_mm
        return erf(d / g / (math.sqrt(2.0) * sigma_px))

    check = 0.5 + 0.5 * signed_edge(bx, gx) * signed_edge(by, gy)  # 1 = light square
    if not first_square_light:
        check = 1.0 - check

    # the squares cover [-sq, cols*sq] x [-sq, rows*sq]; a white margin of half a square around them
    def inside(v: NDArray[np.float64], g: NDArray[np.float64], lo: float, hi: float) -> NDArray[np.float64]:
        s = math.sqrt(2.0) * sigma_px
        return 0.5 * (erf((v - lo) / g / s) - erf((v - hi) / g / s))

    sq = square_mm
    in_sq = inside(bx, gx, -sq, cols * sq) * inside(by, gy, -sq, rows * sq)
    in_board = inside(bx, gx, -1.5 * sq, (cols + 0.5) * sq) * inside(by, gy, -1.5 * sq, (rows + 0.5) * sq)
    board_val = in_sq * (dark + (light - dark) * check) + (1 - in_sq) * light
    return in_board * board_val + (1 - in_board) * background


def finish_view(img: NDArray[np.float64], front: NDArray[np.bool_], *, background: float, noise_grey: float,
                rng: np.random.Generator, glare: Sequence[Glare] = ()) -> NDArray[np.uint8]:
    """Background behind the camera, glare, sensor noise, clipping: the (H, W) uint8 view."""
    img = np.where(front, img, background)
    for g in glare:
        img = g.apply(img)
    img = img + noise_grey * rng.standard_normal(img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_chessboard(cam: Camera, T_cam_board: NDArray[np.float64], *, board: tuple[int, int],
                      square_mm: float, blur_sigma_px: float = 0.7, noise_grey: float = 1.0,
                      rng: np.random.Generator | None = None, dark: float = 30.0, light: float = 220.0,
                      background: float = 110.0, glare: Sequence[Glare] = ()) -> NDArray[np.uint8]:
    """Render the board seen by ``cam`` (pose ``T_cam_board``): (H, W) uint8 grey.

    ``blur_sigma_px`` is the optics blur (Gaussian, px); ``glare`` specular highlights (see :class:`Glare`).
    """
    cols, rows = board
    if cols < 2 or rows < 2 or not square_mm > 0:
        raise InputError(f"bad chessboard {board} / square {square_mm} mm")
    rng = rng or np.random.default_rng(0)
    bx, by, gx, gy, front = board_plane_coords(cam, T_cam_board)
    sigma = math.sqrt(blur_sigma_px ** 2 + 1.0 / 12.0)
    img = checker_image(bx, by, gx, gy, board=board, square_mm=square_mm, sigma_px=sigma, dark=dark, light=light,
                        background=background)
    return finish_view(img, front, background=background, noise_grey=noise_grey, rng=rng, glare=glare)


def render_chessboard_pair(rig: SyntheticRig, T_left_board: NDArray[np.float64], *, board: tuple[int, int] = (9, 6),
                           square_mm: float = 2.0, noise_grey: float = 1.0, blur_sigma_px: float = 0.7,
                           rng: np.random.Generator | None = None,
                           glare: tuple[Sequence[Glare], Sequence[Glare]] = ((), ())):
    """Render the board in both views (``glare``: highlights of the left and of the right view).

    Returns
    -------
    left, right : (H, W) uint8
    corners_left_px, corners_right_px : (cols*rows, 2) float
        True projections of the inner corners (order of :func:`chessboard_corners_mm`).
    """
    rng = rng or np.random.default_rng(0)
    T_right_board = rig.T_right_left @ T_left_board
    kw = dict(board=board, square_mm=square_mm, blur_sigma_px=blur_sigma_px, noise_grey=noise_grey, rng=rng)
    left = render_chessboard(rig.left, T_left_board, glare=glare[0], **kw)
    right = render_chessboard(rig.right, T_right_board, glare=glare[1], **kw)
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
                     rng: np.random.Generator | None = None, min_visible_fraction: float | None = None,
                     distance_range: tuple[float, float] = (0.8, 1.25)) -> list[NDArray[np.float64]]:
    """``n`` varied board poses ``T_left_board`` (4x4) at about ``distance_mm``, tilted up to ``max_tilt_deg``,
    spread over the image.

    With ``min_visible_fraction`` None every inner corner is at least ``margin_px`` inside both views; with a
    fraction (partial views, the normal case in a small endoscopic field of view) the board centre is spread
    to the image borders and a pose is kept when at least that fraction of the inner corners is inside each
    view and some corner is outside one of them. ``distance_range`` scales ``distance_mm`` (uniform).
    """
    rng = rng or np.random.default_rng(0)
    cols, rows = board
    c = chessboard_corners_mm(board, square_mm)
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2, 0.0])
    W, H = rig.left.width_px, rig.left.height_px
    spread = 0.55 if min_visible_fraction is None else 1.0
    poses: list[NDArray[np.float64]] = []
    for _ in range(200 * n):
        if len(poses) == n:
            break
        tilt = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, size=2))
        R = _rodrigues(np.array([tilt[0], tilt[1], rng.uniform(-0.5, 0.5)]))
        z = distance_mm * rng.uniform(*distance_range)
        half_w, half_h = 0.5 * W / rig.left.fx_px * z, 0.5 * H / rig.left.fy_px * z
        target = np.array([rng.uniform(-spread, spread) * half_w + rig.baseline_mm / 2,
                           rng.uniform(-spread, spread) * half_h, z])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = target - R @ centre
        ql, qr = rig.project(transform(T, c))
        inside = [np.isfinite(q).all(axis=1) & (q[:, 0] > margin_px) & (q[:, 0] < W - 1 - margin_px)
                  & (q[:, 1] > margin_px) & (q[:, 1] < H - 1 - margin_px) for q in (ql, qr)]
        if min_visible_fraction is None:
            okv = all(m.all() for m in inside)
        else:
            okv = (all(m.mean() >= min_visible_fraction for m in inside) and not all(m.all() for m in inside)
                   and all(np.isfinite(q).all() for q in (ql, qr)))
        if okv:
            poses.append(T)
    if len(poses) < n:
        raise InputError(f"could not place {n} chessboards of {board} x {square_mm} mm in view at {distance_mm} mm")
    return poses
