"""Calibration boards: chessboards (whole views) and ChArUco boards (partial views too), one detection API.

``--board COLSxROWS`` is a chessboard of COLS x ROWS **inner corners** (OpenCV's ``patternSize``);
``--board charuco:COLSxROWS`` a ChArUco board of COLS x ROWS **squares** (OpenCV's ``CharucoBoard`` size, as
printed by board generators), with ``--marker-mm`` and ``--dictionary``. Either way a view's detection is a
``(rows, cols, 3)`` grid of ``(x, y, weight)`` over the board's inner corners in mrcal's layout (object point
``(i, j)`` at ``(j, i, 0) * square_mm``): weight 1 for a corner seen, -1 (and x = y = -1) for one not seen.

A chessboard view is usable only whole (its corners are identified up to the board's symmetry, made
consistent between the views by :func:`calib.detect.align_pair`); a ChArUco view is usable from
:data:`MIN_CHARUCO_CORNERS` corners on, every corner identified by the markers around it, so partial views
(the normal case in a small endoscopic field of view) calibrate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .detect import DEFAULT_DETECTOR, detect_corners, detect_partial_chessboard, to_gray

logger = logging.getLogger(__name__)

#: fewest ChArUco corners for a usable view; they must also span two rows and two columns (a pose needs a plane)
MIN_CHARUCO_CORNERS = 8
DEFAULT_DICTIONARY = "DICT_4X4_50"


def charuco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name (``"DICT_4X4_50"``, ...).

    Raises
    ------
    InputError
        For a name that is not one of OpenCV's predefined dictionaries.
    """
    key = name.upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    if not hasattr(cv2.aruco, key):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
        raise InputError(f"unknown ArUco dictionary {name!r}; one of {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def charuco_board(squares: tuple[int, int], square_mm: float, marker_mm: float, dictionary: str,
                  *, legacy: bool = False):
    """The ``cv2.aruco.CharucoBoard`` of ``squares = (SX, SY)`` squares (``legacy``: OpenCV < 4.6's layout for
    an even number of rows, also calib.io's).

    Raises
    ------
    InputError
        Fewer than 3x3 squares, a marker not smaller than the square, too few markers in the dictionary.
    """
    sx, sy = int(squares[0]), int(squares[1])
    if sx < 3 or sy < 3:
        raise InputError(f"ChArUco board: need at least 3x3 squares, got {sx}x{sy}")
    if not (0 < marker_mm < square_mm):
        raise InputError(f"ChArUco board: the marker ({marker_mm} mm) must be smaller than the square ({square_mm} mm)")
    d = charuco_dictionary(dictionary)
    n_markers = (sx * sy) // 2
    n_dict = int(d.bytesList.shape[0])
    if n_markers > n_dict:
        raise InputError(f"ChArUco board {sx}x{sy} needs {n_markers} markers, {dictionary} has {n_dict}")
    b = cv2.aruco.CharucoBoard((sx, sy), float(square_mm), float(marker_mm), d)
    b.setLegacyPattern(bool(legacy))
    return b


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    kind : {"chessboard", "charuco"}
    cols, rows : int
        Inner corners along the board's width and height.
    square_mm : float
        Side of a square, mm (lengths in the rig come out in this unit).
    marker_mm : float or None
        ChArUco: side of a marker, mm.
    dictionary : str or None
        ChArUco: OpenCV's predefined ArUco dictionary (``DICT_4X4_50``, ...).
    legacy : bool
        ChArUco: OpenCV < 4.6's layout for an even number of rows (also calib.io's).
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the corner grid."""
        return (self.rows, self.cols)

    @property
    def squares(self) -> tuple[int, int]:
        """Squares along the width and height."""
        return (self.cols + 1, self.rows + 1)

    @property
    def square(self) -> bool:
        """A chessboard with as many inner corners per row as per column (its corner order is ambiguous)."""
        return self.kind == "chessboard" and self.cols == self.rows

    def describe(self) -> str:
        if self.kind == "charuco":
            return (f"ChArUco {self.cols + 1}x{self.rows + 1} squares of {self.square_mm:g} mm, markers "
                    f"{self.marker_mm:g} mm, {self.dictionary}{' (legacy layout)' if self.legacy else ''}")
        return f"chessboard {self.cols}x{self.rows} inner corners, squares {self.square_mm:g} mm"

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "cols": self.cols, "rows": self.rows, "square_mm": self.square_mm}
        if self.kind == "charuco":
            d.update(squares=list(self.squares), marker_mm=self.marker_mm, dictionary=self.dictionary,
                     legacy=self.legacy)
        return d

    def object_points_mm(self) -> NDArray[np.float64]:
        """``(rows, cols, 3)`` corners in the board frame, mm (mrcal's layout)."""
        jj, ii = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([ii * self.square_mm, jj * self.square_mm, np.zeros(ii.shape)], axis=-1).astype(np.float64)


def parse_board(text: str, *, square_mm: float, marker_mm: float | None = None, dictionary: str | None = None,
                legacy: bool = False) -> BoardSpec:
    """``COLSxROWS`` (chessboard, inner corners) or ``charuco:COLSxROWS`` (squares) -> :class:`BoardSpec`.

    Raises
    ------
    InputError
        A malformed size, a ChArUco board without ``marker_mm`` or with a marker not smaller than the square,
        an unknown dictionary, options of one kind given for the other.
    """
    t = text.strip().lower()
    kind = "chessboard"
    if t.startswith("charuco:"):
        kind, t = "charuco", t[len("charuco:"):]
    try:
        a, b = t.split("x")
        w, h = int(a), int(b)
    except ValueError:
        raise InputError(f"--board: expected COLSxROWS or charuco:COLSxROWS like 9x6, got {text!r}") from None
    if not square_mm > 0:
        raise InputError(f"--square-mm: must be > 0, got {square_mm!r}")
    if kind == "chessboard":
        if w < 2 or h < 2:
            raise InputError(f"--board {text}: need at least 2x2 inner corners")
        if marker_mm is not None or dictionary is not None:
            raise InputError(f"--marker-mm / --dictionary are for ChArUco boards (--board charuco:{w + 1}x{h + 1}); "
                             f"--board {text} is a chessboard")
        return BoardSpec("chessboard", w, h, float(square_mm))
    if w < 3 or h < 3:
        raise InputError(f"--board {text}: a ChArUco board needs at least 3x3 squares")
    if marker_mm is None:
        raise InputError(f"--board {text}: a ChArUco board needs --marker-mm (the side of a marker, mm)")
    if not 0 < marker_mm < square_mm:
        raise InputError(f"--marker-mm {marker_mm:g}: must be > 0 and smaller than --square-mm {square_mm:g}")
    name = (dictionary or DEFAULT_DICTIONARY).upper()
    name = name if name.startswith("DICT_") else "DICT_" + name
    charuco_board((w, h), square_mm, marker_mm, name, legacy=legacy)  # validates the dictionary and its size
    return BoardSpec("charuco", w - 1, h - 1, float(square_mm), float(marker_mm), name, bool(legacy))


@dataclass(frozen=True)
class ViewDetection:
    """The board in one view.

    Attributes
    ----------
    ok : bool
        Usable: a whole chessboard, or enough ChArUco corners.
    reason : str
        Why not, when not ``ok``.
    grid : (rows, cols, 3) float64 or None
        ``(x, y, weight)``: weight 1 seen, -1 not seen (x = y = -1).
    n_markers : int
        ChArUco markers found (0 for a chessboard).
    identified : bool
        False for a partial chessboard (the image border cuts it): which of the board's corners these are is
        unknown, so the view is a board of its own, usable alone (:func:`calib.detect.detect_partial_chessboard`).
    """

    ok: bool
    reason: str
    grid: NDArray[np.float64] | None
    n_markers: int = 0
    identified: bool = True

    @property
    def n_corners(self) -> int:
        return 0 if self.grid is None else int(np.sum(self.grid[..., 2] > 0))


def empty_grid(spec: BoardSpec) -> NDArray[np.float64]:
    """A grid with no corner seen."""
    g = np.full((spec.rows, spec.cols, 3), -1.0)
    return g


def with_weights(corners_px: NDArray) -> NDArray[np.float64]:
    """``(rows, cols, 2)`` px -> ``(rows, cols, 3)`` with weight 1."""
    c = np.asarray(corners_px, dtype=np.float64)
    return np.dstack([c, np.ones(c.shape[:2])])


class CharucoDetector:
    """ChArUco detection (OpenCV's ``CharucoDetector``), corners refined by ``cornerSubPix`` in a window that
    stays inside the white margin around the markers (a window reaching a marker's edge pulls the corner:
    measured on renders, RMS error 0.046 px with a 2 px half-window against 0.07 px for OpenCV's own refinement
    and 0.09 px with a 6 px half-window)."""

    def __init__(self, spec: BoardSpec) -> None:
        if spec.kind != "charuco":
            raise InputError(f"CharucoDetector: {spec.describe()} is not a ChArUco board")
        self.spec = spec
        self.board = charuco_board(spec.squares, spec.square_mm, spec.marker_mm, spec.dictionary, legacy=spec.legacy)
        self._det = cv2.aruco.CharucoDetector(self.board)
        self.n_markers_board = len(self.board.getIds())

    def detect(self, image: NDArray) -> ViewDetection:
        """Detect the board's corners in ``image`` ((H, W) or (H, W, 3) uint8)."""
        spec = self.spec
        gray = to_gray(image)
        try:
            cc, ids, _, mids = self._det.detectBoard(gray)
        except cv2.error as e:
            return ViewDetection(False, f"ChArUco detection failed: {str(e).strip().splitlines()[-1]}", None)
        n_markers = 0 if mids is None else len(mids)
        if ids is None or len(ids) == 0:
            why = (f"no ArUco marker of {spec.dictionary} found" if n_markers == 0 else
                   f"{n_markers} markers but no ChArUco corner (another board layout? --charuco-legacy for "
                   "boards made by OpenCV < 4.6 or calib.io with an even number of rows)")
            return ViewDetection(False, why, None, n_markers)
        ids = ids.ravel().astype(int)
        q = cc.reshape(-1, 2).astype(np.float64)
        i, j = ids // spec.cols, ids % spec.cols
        rows_seen, cols_seen = len(set(i.tolist())), len(set(j.tolist()))
        if len(ids) < MIN_CHARUCO_CORNERS or rows_seen < 2 or cols_seen < 2:
            return ViewDetection(False, f"{len(ids)} ChArUco corners in {rows_seen} row(s) x {cols_seen} column(s) "
                                 f"(need >= {MIN_CHARUCO_CORNERS} over 2 rows and 2 columns)", None, n_markers)
        w = self._half_window(q, i, j)
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        q = cv2.cornerSubPix(gray, q.reshape(-1, 1, 2).astype(np.float32), (w, w), (-1, -1), criteria)
        g = empty_grid(spec)
        g[i, j, :2] = q.reshape(-1, 2)
        g[i, j, 2] = 1.0
        return ViewDetection(True, "", g, n_markers)

    def _half_window(self, q: NDArray, i: NDArray, j: NDArray) -> int:
        """0.6 x the white margin between a corner and the nearest marker, px (2..11)."""
        pos = {(a, b): k for k, (a, b) in enumerate(zip(i.tolist(), j.tolist()))}
        d = [np.linalg.norm(q[k] - q[pos[(a, b + 1)]]) for (a, b), k in pos.items() if (a, b + 1) in pos]
        d += [np.linalg.norm(q[k] - q[pos[(a + 1, b)]]) for (a, b), k in pos.items() if (a + 1, b) in pos]
        square_px = float(np.min(d)) if d else 10.0
        margin_px = 0.5 * (self.spec.square_mm - self.spec.marker_mm) / self.spec.square_mm * square_px
        return int(np.clip(np.floor(0.6 * margin_px), 2, 11))


def markers_of_other_dictionaries(image: NDArray, spec: BoardSpec) -> list[tuple[str, int]]:
    """Which other predefined ArUco dictionaries find markers in ``image`` (name, count), most first: the hint
    for a ChArUco board given with the wrong ``--dictionary``."""
    gray = to_gray(image)
    names = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000", "DICT_ARUCO_ORIGINAL",
             "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11",
             "DICT_ARUCO_MIP_36h12")
    family = (spec.dictionary or "")[:8]
    out = []
    for n in names:
        if n.startswith(family) and family.startswith("DICT_") and family[5].isdigit():
            continue  # the given family (4X4_50 is the first 50 of 4X4_1000)
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, n)))
        _, ids, _ = det.detectMarkers(gray)
        if ids is not None and len(ids) >= 3:
            out.append((n.replace("_1000", "_*"), len(ids)))
    return sorted(out, key=lambda t: -t[1])


def make_detector(spec: BoardSpec, *, detector: str = DEFAULT_DETECTOR, partial: bool = True,
                  interlaced: bool | None = None):
    """A callable ``(image, fallback=True) -> ViewDetection`` for ``spec``; chessboards: a view the image border
    cuts gives its part (``identified=False``) when ``partial``; refined on the two fields of an interlaced frame
    when ``interlaced`` (None: when the view looks interlaced, :func:`calib.detect.is_interlaced`)."""
    if spec.kind == "charuco":
        cd = CharucoDetector(spec)
        return lambda image, fallback=True: cd.detect(image)

    def chess(image, fallback: bool = True) -> ViewDetection:
        d = detect_corners(image, (spec.cols, spec.rows), detector=detector, fallback=fallback, interlaced=interlaced)
        if d.ok:
            return ViewDetection(True, "", with_weights(d.corners_px))
        if not (partial and fallback):  # before the board's size is confirmed, no partial search either
            return ViewDetection(False, d.reason, None)
        g, why = detect_partial_chessboard(image, (spec.cols, spec.rows), interlaced=interlaced)
        if g is None:
            return ViewDetection(False, f"{d.reason}; {why}", None)
        seen = np.isfinite(g[..., 0])
        grid = empty_grid(spec)
        grid[seen, :2] = g[seen]
        grid[seen, 2] = 1.0
        return ViewDetection(True, "", grid, identified=False)

    return chess
