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

from .args import DEFAULT_DETECTOR, DETECTORS  # one home, light: the command line reads them

logger = logging.getLogger(__name__)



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
    interlaced : bool
        Whether the corners were refined on the two fields of an interlaced frame (:func:`refine_corners`).
    """

    ok: bool
    reason: str
    corners_px: NDArray[np.float64] | None
    subpix_half_window_px: int = 0
    interlaced: bool = False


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


def min_square_px(corners_px: NDArray) -> float:
    """The smallest distance between neighbouring corners of a ``(rows, cols, 2)`` grid, px (NaN corners
    skipped; inf when there is no pair)."""
    c = np.asarray(corners_px, dtype=np.float64)
    d = np.concatenate([np.linalg.norm(np.diff(c, axis=1), axis=-1).ravel(),
                        np.linalg.norm(np.diff(c, axis=0), axis=-1).ravel()])
    d = d[np.isfinite(d)]
    return float(np.min(d)) if d.size else float("inf")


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
    side = min_square_px(corners_px)
    side = side if np.isfinite(side) else 2.0 * hi
    return int(np.clip(np.floor(fraction * side), lo, hi))


#: a view's grid axes may differ from the other view's by at most this in-plane angle after alignment (a stereo
#: rig's views differ by a few degrees; a square board turned by 45 degrees between the views is ambiguous)
MAX_PAIR_ROTATION_DEG = 30.0
#: the colour cue (first inner square dark or light) is read only when the two squares differ by this fraction
#: of the board's local contrast
_MIN_CUE_CONTRAST = 0.25


def _grid_symmetries(rows: int, cols: int) -> list[tuple[str, object]]:
    """Re-labellings of a ``(rows, cols)`` grid that keep its shape and handedness (rotations of the labels)."""
    ops = [("0", lambda g: g), ("180", lambda g: g[::-1, ::-1])]
    if rows == cols:
        ops += [("90", lambda g: np.rot90(g, 1, axes=(0, 1))), ("270", lambda g: np.rot90(g, -1, axes=(0, 1)))]
    return ops


def _handedness(g: NDArray[np.float64]) -> float:
    """Sign of (row direction) x (column direction) in the image (x right, y down): > 0 like the board frame
    seen from its printed side (x along a row, y down the columns)."""
    a = g[0, -1] - g[0, 0]
    b = g[-1, 0] - g[0, 0]
    return float(a[0] * b[1] - a[1] * b[0])


def _square_level(gray: NDArray[np.uint8], g: NDArray[np.float64], i: int, j: int) -> float:
    """Mean grey level around the centre of the square between corners (i, j) and (i+1, j+1)."""
    quad = np.array([g[i, j], g[i, j + 1], g[i + 1, j + 1], g[i + 1, j]])
    c = quad.mean(axis=0)
    h, w = gray.shape
    vals = []
    for f in (0.0, 0.15, -0.15):
        for k in range(4):
            q = c + f * (quad[k] - c)
            x, y = int(round(q[0])), int(round(q[1]))
            if 0 <= x < w and 0 <= y < h:
                vals.append(float(gray[y, x]))
    return float(np.mean(vals)) if vals else float("nan")


def first_square_cue(gray: NDArray[np.uint8] | None, g: NDArray[np.float64]) -> float:
    """The colour cue of a labelled grid, in about [-1, 1]: > 0 when its first inner square is light.

    ``(s00 + s11 - s01 - s10) / 2`` of the four first inner squares' grey levels, over the board's contrast (the
    spread between its light and dark squares, 90th - 10th percentile over every inner square): about +-1 when
    readable, near 0 when glare or blur washes the squares out. NaN without an image.
    """
    rows, cols = g.shape[:2]
    if gray is None or rows < 3 or cols < 3:
        return float("nan")
    levels = np.array([[_square_level(gray, g, i, j) for j in range(cols - 1)] for i in range(rows - 1)])
    if not np.all(np.isfinite(levels[:2, :2])):
        return float("nan")
    fin = levels[np.isfinite(levels)]
    contrast = float(np.percentile(fin, 90) - np.percentile(fin, 10))
    cue = (levels[0, 0] + levels[1, 1] - levels[0, 1] - levels[1, 0]) / 2.0
    return float(cue / max(contrast, 1.0))


def canonical_orientation(corners_px: NDArray,
                          gray: NDArray[np.uint8] | None = None) -> tuple[NDArray[np.float64], str]:
    """Label a detected chessboard grid the same way in every view and capture, as far as the pattern allows.

    1. Handedness: the labels run like the board frame seen from its printed side (reversed rows otherwise:
       OpenCV may return either).
    2. Colour: where the pattern tells the labellings apart (a board whose inner squares at opposite corners,
       or, for a square board, at adjacent corners, differ in colour), the first inner square is light (as in the
       synthetic renderer's board frame, :mod:`service.synthetic.chessboard`).
    3. Geometry, for what the pattern cannot tell (a square board with an even number of inner corners per side
       is the same turned by 90 degrees; a board with an even number of rows + columns, turned by 180): the
       first row runs closest to the image's +x direction.

    For a flat board every labelling left is physically equivalent (each capture has its own pose); what must
    agree are the two views of a capture: :func:`align_pair`.

    Parameters
    ----------
    corners_px : (rows, cols, 2) float
        A detected grid, px.
    gray : (H, W) uint8 or None
        The image (for the colour cue; None: geometry only).

    Returns
    -------
    corners_px : (rows, cols, 2) float64
        Re-labelled.
    how : str
        ``"colour"`` when the colour decided, ``"geometry"`` otherwise.
    """
    g = np.asarray(corners_px, dtype=np.float64)
    if _handedness(g) < 0:
        g = g[::-1].copy()
    cands = [op(g) for _, op in _grid_symmetries(*g.shape[:2])]
    how = "geometry"
    cues = [first_square_cue(gray, c) for c in cands]
    if all(np.isfinite(cues)):
        dark = [c for c, q in zip(cands, cues) if q < -_MIN_CUE_CONTRAST]
        light = [c for c, q in zip(cands, cues) if q > _MIN_CUE_CONTRAST]
        if dark and light and len(dark) + len(light) == len(cands):
            cands, how = light, "colour"

    def angle(c):
        d = c[0, -1] - c[0, 0]
        return abs(np.degrees(np.arctan2(d[1], d[0])))

    best = min(cands, key=angle)
    return np.ascontiguousarray(best), how


def _consistent_orientation(corners_px: NDArray[np.float64],
                            gray: NDArray[np.uint8] | None = None) -> NDArray[np.float64]:
    return canonical_orientation(corners_px, gray)[0]


class OrientationError(ValueError):
    """The two views of a capture cannot be labelled consistently (the message says why)."""


def _axis_angle_deg(a: NDArray, b: NDArray) -> float:
    """Angle between the grid axes (row and column directions) of two labelled grids, deg (the larger one)."""
    out = []
    for da, db in ((a[0, -1] - a[0, 0], b[0, -1] - b[0, 0]), (a[-1, 0] - a[0, 0], b[-1, 0] - b[0, 0])):
        c = float(np.dot(da, db) / (np.linalg.norm(da) * np.linalg.norm(db) + 1e-12))
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return float(max(out))


def align_pair(corners_left_px: NDArray, corners_right_px: NDArray, *, gray_left: NDArray | None = None,
               gray_right: NDArray | None = None) -> tuple[NDArray[np.float64], bool]:
    """Make corner (i, j) of the right view the same physical corner as in the left view.

    The right grid is re-labelled (handedness, then the rotation of the labels: 180 degrees, and 90 / 270 for a
    square board) so that its grid axes run closest to the left grid's: the views of a stereo rig differ by a
    few degrees in the image. With both images given, the colour cue (:func:`first_square_cue`) must agree.

    Parameters
    ----------
    corners_left_px, corners_right_px : (rows, cols, 2) float, or (rows, cols, 3) with weights
        Corners of the same board in the two views, px (only x, y are looked at).
    gray_left, gray_right : (H, W) uint8 or None
        The views (for the colour check).

    Returns
    -------
    corners_right_px : (rows, cols, 2 or 3) float64
        The right corners (and weights) in the left view's order.
    flipped : bool
        Whether they were re-labelled.

    Raises
    ------
    OrientationError
        When the best labelling leaves the axes more than :data:`MAX_PAIR_ROTATION_DEG` apart (a square board
        turned by ~45 degrees between the views: ambiguous), or the colour cues of the views disagree.
    """
    cl = np.asarray(corners_left_px, dtype=np.float64)[..., :2]
    cr0 = np.asarray(corners_right_px, dtype=np.float64)
    cr = cr0[::-1].copy() if _handedness(cr0[..., :2]) * _handedness(cl) < 0 else cr0
    cands = [(_axis_angle_deg(cl, op(cr)[..., :2]), name, op(cr)) for name, op in _grid_symmetries(*cr.shape[:2])]
    cands.sort(key=lambda t: t[0])
    ang, _, best = cands[0]
    if ang > MAX_PAIR_ROTATION_DEG:
        raise OrientationError(
            f"the board's grid axes differ by {ang:.0f} degrees between the views in the best labelling (at most "
            f"{MAX_PAIR_ROTATION_DEG:.0f}): its corner order cannot be matched between the views"
            + (" (a square board turned by ~45 degrees is the same in every labelling)"
               if cr.shape[0] == cr.shape[1] else "")
        )
    ql, qr = first_square_cue(gray_left, cl), first_square_cue(gray_right, best[..., :2])
    if abs(ql) > _MIN_CUE_CONTRAST and abs(qr) > _MIN_CUE_CONTRAST and (ql > 0) != (qr > 0):  # NaN: no check
        raise OrientationError(
            "the views disagree on the board's orientation: the first square is dark in one matched view and "
            "light in the other (a view detected on another board, or glare?)"
        )
    flipped = not np.array_equal(best, cr0)
    return np.ascontiguousarray(best), flipped


#: Gaussian sigma of the image cornerSubPix refines on, px (at most 0.1 x the smallest square, px). Chosen on the
#: real laparoscope pairs (3-fold pose-to-pose spread 0.92 % -> 0.65 % at 1.5 px), checked on the others: the
#: renders' corner error vs the truth 0.0229 -> 0.0151 px/coord, the 13 real sample pairs' fit 0.190 -> 0.182 px
DEFAULT_PRESMOOTH_PX = 1.5

#: a view is taken as interlaced when its line-to-line comb (mean |second difference| down the columns) is this
#: many times the column-to-column one (along the rows). A progressive image has no preferred direction at the
#: pixel scale: 0.95-1.07 on the renders, 1.04-1.27 on the 26 real sample views (JPEG); an interlaced video frame
#: alternates between two exposures from line to line: 1.83-3.02 on the 18 laparoscope views (their two fields
#: 0.1-3.5 px apart: a hand-held board moves between the exposures)
INTERLACE_COMB_RATIO = 1.5


def comb_ratio(gray: NDArray[np.uint8]) -> float:
    """Line-to-line over column-to-column comb of a grey image: mean ``|g[y] - (g[y-1] + g[y+1]) / 2|`` over mean
    ``|g[:, x] - (g[:, x-1] + g[:, x+1]) / 2|`` (about 1 for a progressive image, 2-3 for an interlaced frame of a
    moving scene; NaN for an image smaller than 3x3 or flat)."""
    g = np.asarray(gray, dtype=np.int16)
    if g.ndim != 2 or min(g.shape) < 3:
        return float("nan")
    rows = np.abs(2 * g[1:-1] - g[:-2] - g[2:]).mean()
    cols = np.abs(2 * g[:, 1:-1] - g[:, :-2] - g[:, 2:]).mean()
    return float(rows / cols) if cols > 0 else float("nan")


def is_interlaced(gray: NDArray[np.uint8]) -> bool:
    """Whether a view looks like an interlaced frame (:func:`comb_ratio` above :data:`INTERLACE_COMB_RATIO`)."""
    r = comb_ratio(gray)
    return bool(np.isfinite(r) and r > INTERLACE_COMB_RATIO)


def refine_corners(gray: NDArray[np.uint8], q_px: NDArray, *, half_window_px: int,
                   presmooth_px: float | None = None, square_px: float | None = None,
                   fields: bool = False) -> NDArray[np.float64]:
    """``cornerSubPix`` of ``(N, 2)`` coarse corners on the image smoothed by a Gaussian (noise suppression before
    the gradient-based saddle fit: a symmetric blur keeps a corner where it is).

    With ``fields`` (an interlaced frame): each field (the even lines, the odd lines: two exposures) is refined
    on its own, the field smoothed the same way and the same half-window in field pixels (it spans twice the
    lines of the frame: a window of the frame's lines would hold 3 field lines on a far board's 20 px square);
    the corner is the mean of the two fields' corners (the board's mid-exposure position, the same in both
    views of a synchronised rig). Refining on the frame instead fits a saddle to the comb of two boards up to
    3.5 px apart (the real laparoscope pairs): 3-fold pose-to-pose spread 0.64 % against 0.30 % by the fields.

    Parameters
    ----------
    gray : (H, W) uint8
    q_px : (N, 2) float
        Coarse corners, px.
    half_window_px : int
        ``cornerSubPix`` half-window.
    presmooth_px : float or None
        Gaussian sigma, px (None: :data:`DEFAULT_PRESMOOTH_PX`); at most 0.1 x ``square_px``.
    square_px : float or None
        The smallest square side seen, px (caps the smoothing); None: no cap.
    fields : bool
        Refine on the two fields of an interlaced frame (see above).

    Returns
    -------
    (N, 2) float64
    """
    sigma = DEFAULT_PRESMOOTH_PX if presmooth_px is None else float(presmooth_px)
    if square_px is not None:
        sigma = min(sigma, 0.1 * float(square_px))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    q = np.asarray(q_px, dtype=np.float64).reshape(-1, 2)
    win = (int(half_window_px),) * 2

    def subpix(img, qq):
        img = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0.2 else img
        qq = np.ascontiguousarray(qq.astype(np.float32).reshape(-1, 1, 2))
        return cv2.cornerSubPix(img, qq, win, (-1, -1), criteria).reshape(-1, 2).astype(np.float64)

    if not fields:
        return subpix(gray, q)
    out = []
    for parity in (0, 1):  # frame line 2k + parity is field line k
        f = np.ascontiguousarray(gray[parity::2])
        qf = q.copy()
        qf[:, 1] = (qf[:, 1] - parity) / 2.0
        r = subpix(f, qf)
        r[:, 1] = 2.0 * r[:, 1] + parity
        out.append(r)
    return 0.5 * (out[0] + out[1])


def detect_corners(
    image: NDArray,
    board: tuple[int, int],
    *,
    detector: str = DEFAULT_DETECTOR,
    half_window_px: int | None = None,
    fallback: bool = True,
    presmooth_px: float | None = None,
    interlaced: bool | None = None,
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
    presmooth_px : float or None
        Gaussian sigma of the image the corners are refined on (:func:`refine_corners`); None: the default.
    interlaced : bool or None
        ``"classic"``: refine on the two fields of an interlaced frame; None: when :func:`is_interlaced`.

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
        return Detection(True, "", _consistent_orientation(grid, gray), 0)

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
    fields = is_interlaced(gray) if interlaced is None else bool(interlaced)
    grid = refine_corners(gray, grid.reshape(-1, 2), half_window_px=w, presmooth_px=presmooth_px,
                          square_px=min_square_px(grid), fields=fields).reshape(rows, cols, 2)
    return Detection(True, "", _consistent_orientation(grid, gray), w, fields)


#: a partial chessboard is used from this many corners along each direction on
MIN_PARTIAL_SIDE = 3
MIN_PARTIAL_CORNERS = 12


def detect_partial_chessboard(image: NDArray, board: tuple[int, int], *, presmooth_px: float | None = None,
                              interlaced: bool | None = None) -> tuple[NDArray[np.float64] | None, str]:
    """The part of a chessboard that a view shows when the image border cuts it.

    ``findChessboardCornersSB`` with ``CALIB_CB_LARGER`` grows the largest grid it can from a 3x3 seed. The
    grid is accepted only when it is smaller than ``board``, has at least :data:`MIN_PARTIAL_SIDE` corners
    along each direction and :data:`MIN_PARTIAL_CORNERS` in all, and the image border is what cuts it (one more
    row or column on some side would leave the image): a grid that stops inside the image is a detector
    failure or the board's outer edge, not a partial view. Which corners of the board these are is unknown
    (a chessboard has no markers), so the grid is a board of its own: usable in this one view only.

    Returns
    -------
    grid : (rows, cols, 2) float64 or None
        The corners in the board's layout (the grid placed at corner (0, 0), oriented to fit ``board``'s shape,
        positive handedness); NaN where the board has corners the grid does not.
    reason : str
        Why not, when None.
    """
    cols, rows = int(board[0]), int(board[1])
    gray = to_gray(image)
    flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
    try:
        found, corners, meta = cv2.findChessboardCornersSBWithMeta(gray, (3, 3), flags)
    except cv2.error:
        found = False
    if not found or corners is None or meta is None or meta.ndim != 2:
        return None, "no part of a chessboard found either"
    r, c = meta.shape
    g = np.asarray(corners, dtype=np.float64).reshape(r, c, 2)
    if not ((r <= rows and c <= cols) or (c <= rows and r <= cols)):
        return None, f"a grid of {c}x{r} corners, larger than the board"
    if (r, c) in ((rows, cols), (cols, rows)):
        return None, "the whole board's grid found only by the partial search (a detector failure)"
    if min(r, c) < MIN_PARTIAL_SIDE or r * c < MIN_PARTIAL_CORNERS:
        return None, f"a part of {c}x{r} corners only (need {MIN_PARTIAL_SIDE} per side, {MIN_PARTIAL_CORNERS} in all)"
    h, w = gray.shape
    out = []
    for edge, step in ((g[0], g[0] - g[1]), (g[-1], g[-1] - g[-2]), (g[:, 0], g[:, 0] - g[:, 1]),
                       (g[:, -1], g[:, -1] - g[:, -2])):
        nxt = edge + step  # one more row / column
        out.append(np.any((nxt[:, 0] < 0) | (nxt[:, 0] > w - 1) | (nxt[:, 1] < 0) | (nxt[:, 1] > h - 1)))
    if not any(out):
        return None, f"a part of {c}x{r} corners that the image border does not cut"
    w_sub = subpix_half_window(g)
    fields = is_interlaced(gray) if interlaced is None else bool(interlaced)
    g = refine_corners(gray, g.reshape(-1, 2), half_window_px=w_sub, presmooth_px=presmooth_px,
                       square_px=min_square_px(g), fields=fields).reshape(r, c, 2)
    # the partial grid must be a lattice seen in perspective: a homography from (j, i) fits it up to the lens's
    # bending (a few px over a partial grid); a wrong corner (the board's outer edge, a neighbour's) is off by more
    jj, ii = np.meshgrid(np.arange(c, dtype=np.float64), np.arange(r, dtype=np.float64))
    lattice = np.stack([jj.ravel(), ii.ravel()], axis=1)
    Hm, _ = cv2.findHomography(lattice, g.reshape(-1, 2), 0)
    spacing = min_square_px(g)
    if Hm is None:
        return None, f"a part of {c}x{r} corners that is not a lattice"
    pred = cv2.perspectiveTransform(lattice.reshape(-1, 1, 2), Hm).reshape(-1, 2)
    off = float(np.max(np.linalg.norm(pred - g.reshape(-1, 2), axis=1)))
    if off > max(3.0, 0.2 * spacing):
        return None, f"a part of {c}x{r} corners that is not a regular lattice (a corner {off:.1f} px off it)"
    if _handedness(g) < 0:
        g = g[::-1].copy()
    if not (r <= rows and c <= cols):
        g = np.rot90(g, 1, axes=(0, 1))  # a rotation of the labels keeps the handedness
    full = np.full((rows, cols, 2), np.nan)
    full[: g.shape[0], : g.shape[1]] = g
    return full, ""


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
