"""Chessboard corner detection for the calibration workflow.

Two detectors are offered, both from OpenCV:

- ``"classic"``: the board found by ``cv2.findChessboardCornersSB`` for its exact size (fast, whether found or
  not), else by ``cv2.findChessboardCorners``, then refined by ``cv2.cornerSubPix`` with a search window
  sized to the squares seen in the image (a window much larger than a square pulls the corner
  towards neighbouring edges; OpenCV's own stereo sample with a fixed 11x11 half-window gets
  about 3x the reprojection error of a window sized to the squares on the real sample captures).
- ``"sb"``: ``cv2.findChessboardCornersSB`` (the sector-based detector, with its accuracy flag).

Which is better was measured on the 13 real sample pairs (see ``docs/calibration.md``): the
default is the measured winner.

Corners are returned as an ``(rows, cols, 2)`` grid of ``(x, y)`` pixels (conventions:
``docs/conventions.md``; pixel (0, 0) is the centre of the top-left pixel), in the layout mrcal
expects for ``observations_board`` (object point ``(i, j)`` at ``(j * spacing, i * spacing, 0)``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

logger = logging.getLogger(__name__)

DETECTORS = ("classic", "sb")
DEFAULT_DETECTOR = "classic"


@dataclass(frozen=True)
class Detection:
    """The result of looking for the board in one image.

    Attributes
    ----------
    ok : bool
        True when all corners were found.
    reason : str
        Empty when ``ok``; otherwise why the board was not found.
    corners_px : (rows, cols, 2) float64 or None
        Corner pixels ``(x, y)``, row-major over the board's inner corners. None unless ``ok``.
    subpix_half_window_px : int
        The ``cornerSubPix`` half-window used (0 for the ``sb`` detector).
    """

    ok: bool
    reason: str
    corners_px: NDArray[np.float64] | None
    subpix_half_window_px: int = 0


def to_gray(image: NDArray) -> NDArray[np.uint8]:
    """Convert an ``(H, W)`` or ``(H, W, 3)`` BGR uint8 image to ``(H, W)`` uint8 grey.

    Raises
    ------
    InputError
        If the image is not 2-D grey or 3-channel uint8.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"image: expected dtype uint8, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    raise InputError(f"image: expected shape (H, W) or (H, W, 3), got {image.shape}")


def subpix_half_window(corners_px: NDArray, *, fraction: float = 0.3, lo: int = 2, hi: int = 11) -> int:
    """Choose a ``cornerSubPix`` half-window from the smallest square side seen in the image.

    Parameters
    ----------
    corners_px : (rows, cols, 2) float
        Coarse corner pixels.
    fraction : float
        Half-window as a fraction of the smallest distance between neighbouring corners.
    lo, hi : int
        Clamp of the half-window in pixels.

    Returns
    -------
    int
        Half-window in pixels (the window side is ``2 * w + 1``).
    """
    c = np.asarray(corners_px, dtype=np.float64)
    d_row = np.linalg.norm(np.diff(c, axis=1), axis=-1).ravel()
    d_col = np.linalg.norm(np.diff(c, axis=0), axis=-1).ravel()
    dists = np.concatenate([d_row, d_col])
    side = float(np.min(dists)) if dists.size else 2.0 * hi
    return int(np.clip(np.floor(fraction * side), lo, hi))


def _consistent_orientation(corners_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """Order a detected grid so its first corner is left of its last one (a deterministic rule)."""
    first = corners_px[0, 0]
    last = corners_px[-1, -1]
    if first[0] > last[0]:
        return corners_px[::-1, ::-1].copy()
    return corners_px


def align_pair(corners_left_px: NDArray, corners_right_px: NDArray) -> tuple[NDArray[np.float64], bool]:
    """Make corner (i, j) of the right view the same physical corner as in the left view.

    OpenCV may return the grid starting from either end (a 180 degree ambiguity of the pattern).
    For a stereo pair with roughly parallel cameras the board's diagonal (first -> last corner)
    points the same way in both views; if it does not, the right grid is reversed.

    Parameters
    ----------
    corners_left_px, corners_right_px : (rows, cols, 2) float
        Corners of the same board in the two views, px.

    Returns
    -------
    corners_right_px : (rows, cols, 2) float64
        The right corners in the left view's order.
    flipped : bool
        Whether they were reversed.
    """
    cl = np.asarray(corners_left_px, dtype=np.float64)
    cr = np.asarray(corners_right_px, dtype=np.float64)
    dl = cl[-1, -1] - cl[0, 0]
    dr = cr[-1, -1] - cr[0, 0]
    if float(np.dot(dl, dr)) < 0.0:
        return cr[::-1, ::-1].copy(), True
    return cr, False


def detect_corners(
    image: NDArray,
    board: tuple[int, int],
    *,
    detector: str = DEFAULT_DETECTOR,
    half_window_px: int | None = None,
    fallback: bool = True,
) -> Detection:
    """Find the inner corners of a chessboard in one image.

    ``"classic"``: the board is looked for with ``findChessboardCornersSB`` for exactly ``board`` (0.2-0.6 s
    per view whether found or not, and never a sub-board), then with ``findChessboardCorners`` when that
    fails and ``fallback`` (a failed search of a wrong size takes it 7-20 s on a 1280x1024 view); the corners
    are refined with ``cornerSubPix`` in a window sized to the squares (identical to within 1e-4 px
    whichever search found them, on the 26 real sample views).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8
        Grey or BGR image.
    board : (cols, rows)
        Number of inner corners along the board's width and height (OpenCV's ``patternSize``).
    detector : {"classic", "sb"}
        Which OpenCV detector to use (see module docstring).
    half_window_px : int or None
        ``cornerSubPix`` half-window for ``"classic"``; None sizes it to the squares seen.
    fallback : bool
        ``"classic"``: also try ``findChessboardCorners`` when the sector-based search fails.

    Returns
    -------
    Detection
        ``ok=False`` with a reason when the board is not (completely) found.

    Raises
    ------
    InputError
        On a bad image, board size or detector name.
    """
    cols, rows = (int(board[0]), int(board[1]))
    if cols < 2 or rows < 2:
        raise InputError(f"board: need at least 2x2 inner corners, got {board!r}")
    if detector not in DETECTORS:
        raise InputError(f"detector: expected one of {DETECTORS}, got {detector!r}")
    gray = to_gray(image)
    if detector == "sb":
        flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCornersSB(gray, (cols, rows), flags=flags)
        if not found or corners is None or len(corners) != cols * rows:
            return Detection(False, f"board {cols}x{rows} not found (findChessboardCornersSB)", None)
        grid = corners.reshape(rows, cols, 2).astype(np.float64)
        return Detection(True, "", _consistent_orientation(grid), 0)

    found, corners = cv2.findChessboardCornersSB(gray, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    searched = "findChessboardCornersSB"
    if (not found or corners is None) and fallback:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
        searched += ", findChessboardCorners"
    if not found or corners is None or len(corners) != cols * rows:
        return Detection(False, f"board {cols}x{rows} not found ({searched})", None)
    grid = corners.reshape(rows, cols, 2).astype(np.float64)
    w = subpix_half_window(grid) if half_window_px is None else int(half_window_px)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, grid.reshape(-1, 1, 2).astype(np.float32), (w, w), (-1, -1), criteria)
    grid = refined.reshape(rows, cols, 2).astype(np.float64)
    return Detection(True, "", _consistent_orientation(grid), w)


def board_present_lowres(image: NDArray, board: tuple[int, int], *, max_width_px: int = 800) -> bool:
    """Whether ``findChessboardCorners`` finds ``board`` in ``image`` shrunk to at most ``max_width_px`` wide.

    The last check before a set is declared board-less: at full resolution a failed search for a wrong
    size takes 7-20 s per 1280x1024 view, on the shrunk image 0.1-2.5 s.
    """
    gray = to_gray(image)
    scale = min(1.0, max_width_px / gray.shape[1])
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    return bool(cv2.findChessboardCorners(small, (int(board[0]), int(board[1])), flags=flags)[0])


def bigger_board_present(image: NDArray, board: tuple[int, int]) -> tuple[int, int] | None:
    """A board one corner wider or taller than ``board`` found in ``image`` (``findChessboardCornersSB``, exact
    sizes: 0.2-0.6 s each), or None. ``findChessboardCorners`` happily finds an 8x6 sub-board in a 9x6 board."""
    gray = to_gray(image)
    for bigger in ((board[0] + 1, board[1]), (board[0], board[1] + 1)):
        if cv2.findChessboardCornersSB(gray, bigger, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)[0]:
            return bigger
    return None


def sharpness(image: NDArray) -> float:
    """Variance of the Laplacian of the grey image: a focus / motion-blur score (higher is sharper)."""
    gray = to_gray(image)
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())
