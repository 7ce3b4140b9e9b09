"""ChArUco board captures through the synthetic cameras (for the calibration workflow's tests and benchmarks).

A ChArUco board (OpenCV contrib ``aruco``) of ``squares = (SX, SY)`` squares is a chessboard whose light squares
carry ArUco markers, so every inner corner seen is identified: partial views (the normal case in a small
endoscopic field of view) still calibrate. The layout (which squares are dark, which marker sits where) is
OpenCV's own, taken from ``cv2.aruco.CharucoBoard.generateImage``.

Board frame as for :mod:`.chessboard`: inner corner ``k`` (OpenCV's ChArUco id, row-major over the
``(SX - 1) x (SY - 1)`` inner corners) is at ``(k % (SX - 1), k // (SX - 1)) * square_mm`` in the plane
``z = 0``; the squares cover ``[-square_mm, (SX - 1) * square_mm] x [-square_mm, (SY - 1) * square_mm]``.
The checker is anti-aliased in closed form (as the chessboard); the markers are sampled from OpenCV's image of
the board (3x3 samples per pixel) and blurred with the optics blur.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from calib.boards import charuco_board
from mono_core.errors import InputError

from .camera import Camera, SyntheticRig, transform
from .chessboard import Glare, board_plane_coords, checker_image, finish_view

#: texture pixels per square of the marker image
_TEXTURE_PX_PER_SQUARE = 60


def charuco_corners_mm(squares: tuple[int, int], square_mm: float) -> NDArray[np.float64]:
    """((SX-1)*(SY-1), 3) inner corners in the board frame in ChArUco id order (row-major), mm."""
    sx, sy = squares
    jj, ii = np.mgrid[0:sy - 1, 0:sx - 1]
    return np.stack([ii.ravel() * square_mm, jj.ravel() * square_mm, np.zeros((sx - 1) * (sy - 1))], axis=1)


@lru_cache(maxsize=8)
def _layout(squares: tuple[int, int], square_mm: float, marker_mm: float, dictionary: str, legacy: bool):
    """(marker darkness texture (Hs, Ws) float in [0, 1], first inner square light?) of a board."""
    b = charuco_board(squares, square_mm, marker_mm, dictionary, legacy=legacy)
    P = _TEXTURE_PX_PER_SQUARE
    img = b.generateImage((squares[0] * P, squares[1] * P), marginSize=0, borderBits=1)
    dark = 1.0 - img.astype(np.float64) / 255.0
    # the square between inner corners (0, 0) and (1, 1) is square (1, 1) of the image; its corner area (outside
    # any marker: the marker is centred, smaller than the square) tells its colour
    first_light = bool(img[P + 2, P + 2] > 127)
    # keep the marker bits only: light squares' markers; dark squares are drawn by the checker
    sq_light = np.zeros((squares[1], squares[0]), bool)
    for r in range(squares[1]):
        for c in range(squares[0]):
            sq_light[r, c] = img[r * P + 2, c * P + 2] > 127
    mask = np.kron(sq_light, np.ones((P, P), bool))
    dark = np.where(mask, dark, 0.0)
    dark.setflags(write=False)
    return dark, first_light


def render_charuco(cam: Camera, T_cam_board: NDArray[np.float64], *, squares: tuple[int, int], square_mm: float,
                   marker_mm: float, dictionary: str = "DICT_4X4_50", legacy: bool = False,
                   blur_sigma_px: float = 0.7, noise_grey: float = 1.0, rng: np.random.Generator | None = None,
                   dark: float = 30.0, light: float = 220.0, background: float = 110.0,
                   glare: Sequence[Glare] = ()) -> NDArray[np.uint8]:
    """Render a ChArUco board seen by ``cam`` (pose ``T_cam_board``, board frame in the module docstring):
    (H, W) uint8 grey, with the optics blur ``blur_sigma_px``, sensor noise and ``glare``."""
    rng = rng or np.random.default_rng(0)
    tex, first_light = _layout(tuple(int(v) for v in squares), float(square_mm), float(marker_mm), dictionary,
                               bool(legacy))
    bx, by, gx, gy, front = board_plane_coords(cam, T_cam_board)
    sigma = math.sqrt(blur_sigma_px ** 2 + 1.0 / 12.0)
    inner = (squares[0] - 1, squares[1] - 1)
    img = checker_image(bx, by, gx, gy, board=inner, square_mm=square_mm, sigma_px=sigma, dark=dark, light=light,
                        background=background, first_square_light=first_light)
    # markers: texture darkness averaged over 3x3 samples per pixel (local affine map pixel -> board), blurred
    P = _TEXTURE_PX_PER_SQUARE
    dbx_dx, dbx_dy = np.gradient(bx, axis=1), np.gradient(bx, axis=0)
    dby_dx, dby_dy = np.gradient(by, axis=1), np.gradient(by, axis=0)
    Ht, Wt = tex.shape
    m = np.zeros_like(bx)
    offs = (-1.0 / 3.0, 0.0, 1.0 / 3.0)
    for ox in offs:
        for oy in offs:
            u = (bx + ox * dbx_dx + oy * dbx_dy + square_mm) / square_mm * P - 0.5
            v = (by + ox * dby_dx + oy * dby_dy + square_mm) / square_mm * P - 0.5
            ok = front & (u >= 0) & (u <= Wt - 1) & (v >= 0) & (v <= Ht - 1)
            samp = cv2.remap(tex.astype(np.float32), np.where(ok, u, -10).astype(np.float32),
                             np.where(ok, v, -10).astype(np.float32), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            m += samp
    m /= len(offs) ** 2
    if blur_sigma_px > 0:
        m = cv2.GaussianBlur(m, (0, 0), blur_sigma_px)
    img = img - (light - dark) * m
    return finish_view(img, front, background=background, noise_grey=noise_grey, rng=rng, glare=glare)


def render_charuco_pair(rig: SyntheticRig, T_left_board: NDArray[np.float64], *, squares: tuple[int, int] = (10, 7),
                        square_mm: float = 3.0, marker_mm: float = 2.2, dictionary: str = "DICT_4X4_50",
                        legacy: bool = False, noise_grey: float = 1.0, blur_sigma_px: float = 0.7,
                        rng: np.random.Generator | None = None,
                        glare: tuple[Sequence[Glare], Sequence[Glare]] = ((), ())):
    """Render a ChArUco board in both views.

    Returns
    -------
    left, right : (H, W) uint8
    corners_left_px, corners_right_px : ((SX-1)*(SY-1), 2) float
        True projections of the inner corners, in ChArUco id order (:func:`charuco_corners_mm`), also those
        outside the image.
    """
    if len(squares) != 2:
        raise InputError(f"squares: expected (SX, SY), got {squares!r}")
    rng = rng or np.random.default_rng(0)
    T_right_board = rig.T_right_left @ T_left_board
    kw = dict(squares=squares, square_mm=square_mm, marker_mm=marker_mm, dictionary=dictionary, legacy=legacy,
              blur_sigma_px=blur_sigma_px, noise_grey=noise_grey, rng=rng)
    left = render_charuco(rig.left, T_left_board, glare=glare[0], **kw)
    right = render_charuco(rig.right, T_right_board, glare=glare[1], **kw)
    ql, qr = rig.project(transform(T_left_board, charuco_corners_mm(squares, square_mm)))
    return left, right, ql, qr
