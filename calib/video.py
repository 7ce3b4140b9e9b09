"""Pick calibration pairs from a stereo video of the board.

Every ``stride``-th frame is scored for sharpness (variance of the Laplacian); the board is
looked for in both views; among the frames seen in both, blurred ones (sharpness below
``blur_fraction`` of the median) are dropped, then a greedy farthest-point selection over a pose /
coverage descriptor (board centre in the image, apparent size, apparent tilt) keeps up to
``max_pairs`` diverse frames, the sharpest first. Every frame not kept gets a reason.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .boards import BoardSpec, make_detector
from .detect import OrientationError, align_pair, sharpness, to_gray

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoPair:
    """A frame kept (``reason == ""``) or rejected, with its detections when found in both views."""

    frame: int
    sharpness: float
    reason: str
    corners_left_px: NDArray[np.float64] | None = None
    corners_right_px: NDArray[np.float64] | None = None


def _descriptor(g: NDArray, w: int, h: int, obj_xy: NDArray) -> NDArray[np.float64]:
    """(centre x / W, centre y / H, sqrt(area) / W, tilt x, tilt y) of a view's corners ``g`` ((rows, cols, 3),
    weight <= 0 = not seen): a pose / coverage descriptor. The tilt is the projective part of the board ->
    image homography (0 for a board facing the camera), scaled by the board's size."""
    seen = g[..., 2] > 0
    pts = g[..., :2][seen]
    cen = pts.mean(axis=0)
    hull = cv2.convexHull(pts.astype(np.float32))
    area = float(cv2.contourArea(hull))
    Hm, _ = cv2.findHomography(obj_xy[seen].astype(np.float64), pts.astype(np.float64))
    if Hm is None:
        return np.array([cen[0] / w, cen[1] / h, np.sqrt(area) / w, 0.0, 0.0])
    size = float(np.max(np.ptp(obj_xy[seen], axis=0)))
    tilt = Hm[2, :2] / Hm[2, 2] * size
    return np.array([cen[0] / w, cen[1] / h, np.sqrt(area) / w, 2.0 * tilt[0], 2.0 * tilt[1]])


def _frames(left_src: str, right_src: str | None):
    """Yield (index, left, right) from an SBS video (right_src None) or two videos."""
    cl = cv2.VideoCapture(left_src)
    if not cl.isOpened():
        raise InputError(f"video: cannot open {left_src!r}")
    cr = None
    if right_src is not None:
        cr = cv2.VideoCapture(right_src)
        if not cr.isOpened():
            cl.release()
            raise InputError(f"video: cannot open {right_src!r}")
    try:
        i = 0
        while True:
            ok, a = cl.read()
            if not ok:
                break
            if cr is None:
                if a.shape[1] % 2:
                    raise InputError(f"--sbs {left_src!r}: frame width {a.shape[1]} is odd, not side-by-side")
                half = a.shape[1] // 2
                yield i, a[:, :half], a[:, half:]
            else:
                ok2, b = cr.read()
                if not ok2:
                    raise InputError(f"--left-video/--right-video: {right_src!r} has fewer frames than {left_src!r} ({i})")
                yield i, a, b
            i += 1
        if cr is not None:
            ok2, _ = cr.read()
            if ok2:
                raise InputError(f"--left-video/--right-video: {right_src!r} has more frames than {left_src!r} ({i})")
    finally:
        cl.release()
        if cr is not None:
            cr.release()


def select_pairs_from_video(
    left_src: str,
    right_src: str | None = None,
    *,
    spec: BoardSpec,
    detector: str = "classic",
    stride: int = 1,
    max_pairs: int = 30,
    blur_fraction: float = 0.5,
    min_distance: float = 0.05,
) -> tuple[list[VideoPair], tuple[int, int]]:
    """Pick sharp, diverse frames where both views see the board (a chessboard whole; a ChArUco board enough).

    Parameters
    ----------
    left_src : str
        A side-by-side video (left view in the left half) when ``right_src`` is None; else the
        left-camera video.
    right_src : str or None
        The right-camera video.
    spec : BoardSpec
        The board.
    detector : str
        Chessboards: see :func:`calib.detect.detect_corners`.
    stride : int
        Look at every ``stride``-th frame.
    max_pairs : int
        At most this many frames are kept.
    blur_fraction : float
        Frames sharper than this fraction of the median sharpness (of frames with the board in both
        views) are eligible.
    min_distance : float
        Frames closer than this in descriptor space to a kept one are near-duplicates.

    Returns
    -------
    pairs : list of VideoPair
        Every looked-at frame, in frame order; kept ones have ``reason == ""`` and their corners
        ``(rows, cols, 3)`` (x, y, weight; the right view in the left view's corner order).
    imagersize : (W, H)
        Of one view.
    """
    if stride < 1 or max_pairs < 1:
        raise InputError(f"video selection: stride and max_pairs must be >= 1, got {stride}, {max_pairs}")
    det = make_detector(spec, detector=detector, partial=False)
    obj_xy = spec.object_points_mm()[..., :2]
    seen: list[VideoPair] = []
    size = None
    n = 0
    confirmed = spec.kind == "charuco"
    for i, a, b in _frames(left_src, right_src):
        n += 1
        if size is None:
            size = (a.shape[1], a.shape[0])
        if (b.shape[1], b.shape[0]) != size:
            raise InputError(f"video: left and right frame sizes differ: {size} vs {(b.shape[1], b.shape[0])}")
        if i % stride:
            continue
        sh = min(sharpness(a), sharpness(b))
        # the slow classic search (7-20 s per failed 1280x1024 view: a wrong --board) only once a frame
        # confirmed the board's size
        da = det(a, fallback=confirmed)
        if not da.ok:
            seen.append(VideoPair(i, sh, "left: " + da.reason))
            continue
        confirmed = True
        db = det(b, fallback=confirmed)
        if not db.ok:
            seen.append(VideoPair(i, sh, "right: " + db.reason))
            continue
        gr = db.grid
        if spec.kind == "chessboard":
            try:
                gr, _ = align_pair(da.grid, db.grid, gray_left=to_gray(a), gray_right=to_gray(b))
            except OrientationError as e:
                seen.append(VideoPair(i, sh, f"corner order of the views cannot be matched: {e}"))
                continue
        seen.append(VideoPair(i, sh, "", da.grid, gr))
    if n == 0:
        raise InputError(f"video: {left_src!r} has no readable frames")
    both = [p for p in seen if p.reason == ""]
    if not both:
        return seen, size
    med = float(np.median([p.sharpness for p in both]))
    final: dict[int, VideoPair] = {p.frame: p for p in seen}
    eligible = []
    for p in both:
        if p.sharpness < blur_fraction * med:
            final[p.frame] = VideoPair(p.frame, p.sharpness, f"blurred (sharpness {p.sharpness:.1f} < {blur_fraction} x median {med:.1f})")
        else:
            eligible.append(p)
    eligible.sort(key=lambda p: -p.sharpness)
    desc = np.array([_descriptor(p.corners_left_px, *size, obj_xy) for p in eligible]) if eligible else np.zeros((0, 5))
    kept: list[int] = []
    if eligible:
        kept.append(0)
        dmin = np.linalg.norm(desc - desc[0], axis=1)
        while len(kept) < min(max_pairs, len(eligible)):
            j = int(np.argmax(dmin))
            if dmin[j] < min_distance:
                break
            kept.append(j)
            dmin = np.minimum(dmin, np.linalg.norm(desc - desc[j], axis=1))
    kept_set = set(kept)
    for k, p in enumerate(eligible):
        if k not in kept_set:
            final[p.frame] = VideoPair(p.frame, p.sharpness, "near-duplicate pose / coverage (or over --max-pairs)")
    logger.info("video: %d frames looked at, %d with the board in both views, %d kept", len(seen), len(both), len(kept))
    return [final[k] for k in sorted(final)], size
