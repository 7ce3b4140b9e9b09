"""The options of ``suture-strain calibrate`` (:func:`add_arguments`) and the option values that the calibration
modules share with them (:data:`DETECTORS`, :data:`DEFAULT_DETECTOR`, :data:`DEFAULT_LENSMODEL`).

Standard library only, so that ``suture-strain calibrate --help`` and a usage error answer without loading numpy,
OpenCV or mrcal (``service.cli`` imports this module to build the parser, and :mod:`calib.cli` only to run).
"""

from __future__ import annotations

import argparse
import math

__all__ = ["DEFAULT_DETECTOR", "DEFAULT_LENSMODEL", "DETECTORS", "add_arguments"]

#: chessboard corner detectors (:func:`calib.detect.detect_corners`)
DETECTORS = ("classic", "sb")
DEFAULT_DETECTOR = "classic"
#: ``--lensmodel`` default: LENSMODEL_OPENCV5, upgraded to OPENCV8 when it fits significantly better (calib.solve)
DEFAULT_LENSMODEL = "auto"


def _wxh(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        w, h = int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS / WxH like 9x6, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"both numbers must be >= 1, got {text!r}")
    return w, h


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``calibrate`` options to ``parser``."""
    src = parser.add_argument_group("captures (one of)")
    src.add_argument(
        "--left",
        metavar="GLOB",
        help="left-camera images, e.g. 'DIR/left*.png' (quote it); with "
        "--corners-cache, a glob over the cache's file names",
    )
    src.add_argument("--right", metavar="GLOB", help="right-camera images (same count and order as --left)")
    src.add_argument("--sbs", metavar="VIDEO", help="side-by-side stereo video of the board (left view = left half)")
    src.add_argument("--left-video", metavar="VIDEO", help="left-camera video of the board (with --right-video)")
    src.add_argument("--right-video", metavar="VIDEO", help="right-camera video, frame-synchronous with --left-video")
    src.add_argument(
        "--corners-cache",
        metavar="FILE.vnl",
        help="mrcal corners cache ('filename x y [weight]', "
        "'filename - -' = no board); --left/--right select "
        "the two cameras' names",
    )
    src.add_argument(
        "--imagersize",
        type=_wxh,
        metavar="WxH",
        help="image size in px when the images are absent (--corners-cache, --import-opencv)",
    )
    src.add_argument(
        "--import-opencv",
        nargs="+",
        metavar="FILE",
        help="convert an OpenCV stereo calibration "
        "(.yml/.xml with K1 D1 K2 D2 R T; R, T map "
        "left-camera points into the right camera: "
        "p_right = R p_left + T)",
    )
    b = parser.add_argument_group("board and solve")
    b.add_argument(
        "--board",
        metavar="COLSxROWS",
        help="a chessboard's INNER corners, e.g. 9x6; or charuco:COLSxROWS, a ChArUco board's SQUARES "
        "(OpenCV's CharucoBoard size), e.g. charuco:10x7, with --marker-mm",
    )
    b.add_argument(
        "--square-mm", type=_positive, help="side of one square, mm (lengths in the rig come out in this unit)"
    )
    b.add_argument("--marker-mm", type=_positive, help="ChArUco: side of one ArUco marker, mm")
    b.add_argument(
        "--dictionary",
        metavar="DICT",
        help="ChArUco: OpenCV's predefined ArUco dictionary (default DICT_4X4_50; e.g. DICT_5X5_100, DICT_6X6_250)",
    )
    b.add_argument(
        "--charuco-legacy",
        action="store_true",
        help="ChArUco: the layout of boards made by OpenCV < 4.6 or calib.io with an even number of rows",
    )
    b.add_argument(
        "--out",
        required=True,
        metavar="RIGDIR",
        help="output directory: new, empty or a rig directory; only the rig's files "
        "(left/right.cameramodel, "
        "calibration.json, report.png, corners.vnl) are written, on success only",
    )
    b.add_argument(
        "--force",
        action="store_true",
        help="write the rig's files into a non-empty directory that is not a rig (its other files are never touched)",
    )
    b.add_argument(
        "--lensmodel",
        default=DEFAULT_LENSMODEL,
        help="mrcal lens model, or auto (default): "
        "LENSMODEL_OPENCV5, upgraded to LENSMODEL_OPENCV8 "
        "when its rational terms lower the fit "
        "significantly (see docs/calibration.md)",
    )
    b.add_argument(
        "--focal-estimate-px",
        type=_positive,
        help="rough focal length for the seed, px (default 0.7 x image width, a ~70 deg field of view)",
    )
    b.add_argument(
        "--detector",
        choices=DETECTORS,
        default=DEFAULT_DETECTOR,
        help="chessboard corner detector (default %(default)s: measured better on the real samples)",
    )
    b.add_argument("--no-outlier-rejection", action="store_true", help="keep every corner")
    b.add_argument("--no-board-warp", action="store_true", help="assume a perfectly flat board")
    b.add_argument(
        "--pixel-shear",
        choices=("auto", "on", "off"),
        default="auto",
        help="a shear of the right camera's pixels (x += k (y - (H-1)/2)), written to calibration.json and "
        "applied by measure/serve: auto (default) fits it and keeps it when |k| > 3 sigma (the "
        "larger of the plain and the capture-robust one); on: always kept; off: none (see "
        "docs/calibration.md)",
    )
    q = parser.add_argument_group("quality in strain units")
    q.add_argument(
        "--working-distance-mm",
        type=_positive,
        default=60.0,
        help="distance of the suture from the cameras for the quality figures (default %(default)s mm)",
    )
    q.add_argument(
        "--span-mm",
        type=_positive,
        default=40.0,
        help="length of the suture span of the quality figures (default %(default)s mm)",
    )
    q.add_argument(
        "--max-false-strain",
        type=_positive,
        default=0.002,
        help="fail (exit 3) when the predicted rigid-motion false strain (1-sigma, a fraction; span moved "
        "+-5 mm, +-15 deg after a tare) exceeds this (default %(default)s)",
    )
    q.add_argument(
        "--cross-validate",
        type=int,
        default=0,
        metavar="K",
        help="K folds: each held-out capture triangulated through the rig solved without it; measured "
        "scale error and pose-to-pose spread beside the predicted ones (default off)",
    )
    g = parser.add_argument_group("gate and video")
    g.add_argument(
        "--min-pairs",
        type=int,
        default=6,
        help="fail with fewer valid pairs (the board in both views) (default %(default)s)",
    )
    g.add_argument(
        "--max-rms-px",
        type=_positive,
        default=1.0,
        help="fail when the per-point RMS reprojection "
        "error (OpenCV convention) exceeds this, px "
        "(default %(default)s)",
    )
    g.add_argument(
        "--max-pairs", type=int, default=30, help="video: keep at most this many frames (default %(default)s)"
    )
    g.add_argument("--stride", type=int, default=1, help="video: look at every N-th frame (default %(default)s)")
