"""``suture-strain calibrate``: checkerboard captures -> RIGDIR with two mrcal models + a report.

Thin over :mod:`calib.detect`, :mod:`calib.solve`, :mod:`calib.io`, :mod:`calib.report`,
:mod:`calib.video`. ``service.cli`` wires it in with :func:`add_arguments` and :func:`run`;
:func:`main` runs it stand-alone.

Exit codes: 0 success; 2 bad input (``InputError``: empty glob, unreadable image, board size
mismatch, counts differ, corrupt cache, differing image sizes); 3 the calibration failed its gate
(``CalibrationError``: too few valid pairs, RMS above ``--max-rms-px``, solver failure). On any
failure nothing is written to ``--out``.
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from mono_core.errors import CalibrationError, InputError

from . import io as cio
from .detect import DEFAULT_DETECTOR, DETECTORS, align_pair, bigger_board_present, board_present_lowres, detect_corners
from .report import PairRecord, RunInfo, calibration_dict, imported_dict, write_json, write_report_png
from .solve import DEFAULT_LENSMODEL, SolveOptions, calibrate_stereo

logger = logging.getLogger(__name__)

EXIT_INPUT = 2
EXIT_GATE = 3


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
    if not (v > 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``calibrate`` options to ``parser``."""
    src = parser.add_argument_group("captures (one of)")
    src.add_argument("--left", metavar="GLOB", help="left-camera images, e.g. 'DIR/left*.png' (quote it); with --corners-cache, a glob over the cache's file names")
    src.add_argument("--right", metavar="GLOB", help="right-camera images (same count and order as --left)")
    src.add_argument("--sbs", metavar="VIDEO", help="side-by-side stereo video of the board (left view = left half)")
    src.add_argument("--left-video", metavar="VIDEO", help="left-camera video of the board (with --right-video)")
    src.add_argument("--right-video", metavar="VIDEO", help="right-camera video, frame-synchronous with --left-video")
    src.add_argument("--corners-cache", metavar="FILE.vnl", help="mrcal corners cache ('filename x y [weight]', 'filename - -' = no board); --left/--right select the two cameras' names")
    src.add_argument("--imagersize", type=_wxh, metavar="WxH", help="image size in px when the images are absent (--corners-cache, --import-opencv)")
    src.add_argument("--import-opencv", nargs="+", metavar="FILE", help="convert an OpenCV stereo calibration (.yml/.xml with K1 D1 K2 D2 R T; R, T map left-camera points into the right camera: p_right = R p_left + T)")
    b = parser.add_argument_group("board and solve")
    b.add_argument("--board", type=_wxh, metavar="COLSxROWS", help="inner corners of the chessboard, e.g. 9x6")
    b.add_argument("--square-mm", type=_positive, help="side of one square, mm (lengths in the rig come out in this unit)")
    b.add_argument("--out", required=True, metavar="RIGDIR", help="output directory: new, empty or a rig directory; only the rig's files (left/right.cameramodel, calibration.json, report.png, corners.vnl) are written, on success only")
    b.add_argument("--force", action="store_true", help="write the rig's files into a non-empty directory that is not a rig (its other files are never touched)")
    b.add_argument("--lensmodel", default=DEFAULT_LENSMODEL, help="mrcal lens model, or auto (default): LENSMODEL_OPENCV5, upgraded to LENSMODEL_OPENCV8 when its rational terms lower the fit significantly (see docs/calibration.md)")
    b.add_argument("--focal-estimate-px", type=_positive, help="rough focal length for the seed, px (default 0.7 x image width, a ~70 deg field of view)")
    b.add_argument("--detector", choices=DETECTORS, default=DEFAULT_DETECTOR, help="corner detector (default %(default)s: measured better on the real samples)")
    b.add_argument("--no-outlier-rejection", action="store_true", help="keep every corner")
    b.add_argument("--no-board-warp", action="store_true", help="assume a perfectly flat board")
    b.add_argument("--working-distance-mm", type=_positive, default=60.0, help="distance for the uncertainty figures (default %(default)s mm)")
    g = parser.add_argument_group("gate and video")
    g.add_argument("--min-pairs", type=int, default=6, help="fail with fewer valid pairs (default %(default)s)")
    g.add_argument("--max-rms-px", type=_positive, default=1.0, help="fail when the per-point RMS reprojection error (OpenCV convention) exceeds this, px (default %(default)s)")
    g.add_argument("--max-pairs", type=int, default=30, help="video: keep at most this many frames (default %(default)s)")
    g.add_argument("--stride", type=int, default=1, help="video: look at every N-th frame (default %(default)s)")


def _read_gray(path: str):
    im = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if im is None:
        raise InputError(f"cannot read image {path!r} (missing, unreadable or not an image)")
    return im


def _glob(pattern: str, opt: str) -> list[str]:
    files = sorted(glob.glob(os.path.expanduser(pattern)))
    if not files:
        raise InputError(f"{opt} {pattern!r} matches no files")
    return files


def _with_weights(c):
    return np.dstack([c, np.ones(c.shape[:2])])


def _board_hint(images: list[tuple[str, np.ndarray]], board: tuple[int, int]) -> str:
    """A hint for a board found nowhere: the largest chessboard grid in the first images, whatever its size."""
    best = None
    for name, im in images[:3]:
        flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
        found, _, meta = cv2.findChessboardCornersSBWithMeta(im, (3, 3), flags)
        if found and meta is not None and meta.ndim == 2 and (best is None or meta.size > best[0].size):
            best = (meta, name)
    if best is None:
        return "no chessboard at all was found in the first images"
    a, b = sorted(best[0].shape)
    a, b = (b, a) if board[0] >= board[1] else (a, b)
    return (f"the largest chessboard grid found in the first images has {a}x{b} inner corners ({best[1]!r}; "
            "a grid cut by the image border or by glare shows fewer)")


def _detect_pairs(pairs, board: tuple[int, int], detector: str, *, read) -> list:
    """Detect the board in every pair; ``read(path)`` gives a grey image. Returns ``(da, db)`` per pair.

    Fast on a wrong ``--board``: the sector-based search for the exact size fails in 0.2-0.6 s per view; the
    slow classic search (7-20 s per failed 1280x1024 view) is tried only once some view confirmed the size, or
    when the size is found in the first image shrunk to 800 px.
    """
    dets, fb = [], []
    confirmed = False
    first_ok = None
    for a, b in pairs:
        ia, ib = read(a), read(b)
        da = detect_corners(ia, board, detector=detector, fallback=confirmed)
        db = detect_corners(ib, board, detector=detector, fallback=confirmed)
        dets.append([da, db])
        fb.append(confirmed)
        if not confirmed and (da.ok or db.ok):
            confirmed = True
            first_ok = (a, ia) if da.ok else (b, ib)
    if first_ok is not None:
        bigger = bigger_board_present(first_ok[1], board)
        if bigger is not None:
            raise InputError(
                f"board size mismatch: --board {board[0]}x{board[1]} but {first_ok[0]!r} shows a board with at least "
                f"{bigger[0]}x{bigger[1]} inner corners (--board counts INNER corners)"
            )
    if not confirmed and detector == "classic" and pairs and board_present_lowres(read(pairs[0][0]), board):
        confirmed = True
    if not confirmed:
        raise InputError(
            f"board size mismatch? --board {board[0]}x{board[1]} was found in none of the {len(pairs)} pairs "
            f"(--board counts INNER corners); {_board_hint([(a, read(a)) for a, _ in pairs[:3]], board)}"
        )
    for k, (a, b) in enumerate(pairs):
        if not fb[k] and detector == "classic" and not (dets[k][0].ok and dets[k][1].ok):
            for v, path in ((0, a), (1, b)):
                if not dets[k][v].ok:
                    dets[k][v] = detect_corners(read(path), board, detector=detector, fallback=True)
    return [tuple(d) for d in dets]


def _from_images(args) -> tuple[list, list, list, list, tuple[int, int], str]:
    lf, rf = _glob(args.left, "--left"), _glob(args.right, "--right")
    if len(lf) != len(rf):
        raise InputError(f"--left matches {len(lf)} files but --right matches {len(rf)}: they must pair up one to one")
    size = None

    def read(path: str):
        nonlocal size
        im = _read_gray(path)
        s = (im.shape[1], im.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise InputError(f"image sizes differ: {path!r} is {s[0]}x{s[1]}, earlier images are {size[0]}x{size[1]}")
        return im

    used, rejected, cl, cr = [], [], [], []
    for i, ((a, b), (da, db)) in enumerate(zip(zip(lf, rf), _detect_pairs(list(zip(lf, rf)), args.board, args.detector, read=read))):
        if not (da.ok and db.ok):
            why = "; ".join(x for x in ((("left: " + da.reason) if not da.ok else ""), (("right: " + db.reason) if not db.ok else "")) if x)
            rejected.append(PairRecord(i, a, b, why))
            continue
        crr, flipped = align_pair(da.corners_px, db.corners_px)
        if flipped:
            logger.info("pair %d: right corners reversed to match the left order", i)
        used.append(PairRecord(i, a, b))
        cl.append(_with_weights(da.corners_px))
        cr.append(_with_weights(crr))
    logger.info("detected the board in both views of %d of %d pairs", len(used), len(lf))
    return used, rejected, cl, cr, size, "images"


def _from_cache(args) -> tuple[list, list, list, list, tuple[int, int], str]:
    cache = cio.read_corners_cache(args.corners_cache, board=args.board)
    if not args.left or not args.right:
        raise InputError("--corners-cache needs --left and --right globs selecting each camera's file names")
    ln, rn = cio.select_names(list(cache), args.left), cio.select_names(list(cache), args.right)
    if not ln:
        raise InputError(f"--left {args.left!r} matches no file name in --corners-cache {args.corners_cache!r}")
    if not rn:
        raise InputError(f"--right {args.right!r} matches no file name in --corners-cache {args.corners_cache!r}")
    if len(ln) != len(rn):
        raise InputError(f"--corners-cache: --left matches {len(ln)} names but --right matches {len(rn)}")
    size = args.imagersize
    if size is None:
        sizes = set()
        for n in ln + rn:
            im = cv2.imread(n, cv2.IMREAD_GRAYSCALE)
            if im is None:
                raise InputError(f"--corners-cache: image {n!r} not readable to get its size; give --imagersize WxH")
            sizes.add((im.shape[1], im.shape[0]))
        if len(sizes) != 1:
            raise InputError(f"image sizes differ: {sorted(sizes)}")
        size = sizes.pop()
    used, rejected, cl, cr = [], [], [], []
    for i, (a, b) in enumerate(zip(ln, rn)):
        ca, cb = cache[a], cache[b]
        if ca is None or cb is None:
            why = "; ".join(x for x in (("left: no detection in the cache" if ca is None else ""), ("right: no detection in the cache" if cb is None else "")) if x)
            rejected.append(PairRecord(i, a, b, why))
            continue
        crr, _ = align_pair(ca[..., :2], cb[..., :2])
        flipped = not np.array_equal(crr, cb[..., :2])
        wb = cb[::-1, ::-1, 2:] if flipped else cb[..., 2:]
        used.append(PairRecord(i, a, b))
        cl.append(ca)
        cr.append(np.dstack([crr, wb]))
    return used, rejected, cl, cr, tuple(size), "corners-cache"


def _from_video(args) -> tuple[list, list, list, list, tuple[int, int], str]:
    from .video import select_pairs_from_video

    if args.sbs:
        pairs, size = select_pairs_from_video(args.sbs, None, board=args.board, detector=args.detector, stride=args.stride, max_pairs=args.max_pairs)
        name_l = name_r = args.sbs
    else:
        if not (args.left_video and args.right_video):
            raise InputError("--left-video and --right-video go together")
        pairs, size = select_pairs_from_video(args.left_video, args.right_video, board=args.board, detector=args.detector, stride=args.stride, max_pairs=args.max_pairs)
        name_l, name_r = args.left_video, args.right_video
    used, rejected, cl, cr = [], [], [], []
    for p in pairs:
        rec = PairRecord(p.frame, f"{name_l}#{p.frame}", f"{name_r}#{p.frame}", p.reason)
        if p.reason:
            rejected.append(rec)
        else:
            used.append(rec)
            cl.append(_with_weights(p.corners_left_px))
            cr.append(_with_weights(p.corners_right_px))
    return used, rejected, cl, cr, size, "video"


def _run_import(args) -> int:
    cal = cio.read_opencv_stereo(args.import_opencv, imagersize=args.imagersize)
    left, right = cio.models_from_opencv(cal)
    d = imported_dict(left, right, source_files=[str(p) for p in args.import_opencv], working_distance_mm=args.working_distance_mm)

    def writer(tmp: Path) -> None:
        note = "imported from OpenCV stereo calibration (R, T: p_right = R p_left + T)"
        left.write(str(tmp / "left.cameramodel"), note=note)
        right.write(str(tmp / "right.cameramodel"), note=note)
        write_json(tmp / "calibration.json", d)

    cio.write_rig_atomically(args.out, writer, force=args.force)
    logger.info("imported %s -> %s (baseline %.3f mm, rotation %.3f deg)", args.import_opencv, args.out, d["baseline_mm"], d["rotation_deg"])
    return 0


def _run_calibrate(args) -> int:
    if args.board is None or args.square_mm is None:
        raise InputError("--board COLSxROWS and --square-mm are required to calibrate")
    if args.min_pairs < 1:
        raise InputError(f"--min-pairs must be >= 1, got {args.min_pairs}")
    n_src = sum(x is not None for x in (args.corners_cache, args.sbs, args.left_video or args.right_video))
    if n_src > 1:
        raise InputError("give only one of --corners-cache, --sbs, --left-video/--right-video")
    t0 = time.perf_counter()
    if args.corners_cache:
        used, rejected, cl, cr, size, source = _from_cache(args)
    elif args.sbs or args.left_video or args.right_video:
        used, rejected, cl, cr, size, source = _from_video(args)
    else:
        if not args.left or not args.right:
            raise InputError("give --left and --right globs (or --sbs, --left-video/--right-video, --corners-cache, --import-opencv)")
        used, rejected, cl, cr, size, source = _from_images(args)
    if not used:
        reasons = sorted({r.reason for r in rejected})
        raise InputError(
            f"the board {args.board[0]}x{args.board[1]} was found in both views of none of the "
            f"{len(rejected)} pairs (is --board right? it counts INNER corners); reasons: {reasons}"
        )
    if len(used) < args.min_pairs:
        raise CalibrationError(
            f"too few valid pairs: {len(used)} < --min-pairs {args.min_pairs}; rejected: "
            + "; ".join(f"#{r.index} {r.reason}" for r in rejected)
        )
    focal = args.focal_estimate_px or 0.7 * size[0]
    opts = SolveOptions(lensmodel=args.lensmodel, focal_estimate_px=focal, outlier_rejection=not args.no_outlier_rejection, board_warp=not args.no_board_warp)
    sol = calibrate_stereo(np.array(cl), np.array(cr), imagersize=size, square_mm=args.square_mm, options=opts)
    info = RunInfo(source=source, board=tuple(args.board), square_mm=args.square_mm, detector=args.detector,
                   used=tuple(used), rejected=tuple(rejected), min_pairs=args.min_pairs,
                   max_rms_per_point_px=args.max_rms_px, working_distance_mm=args.working_distance_mm)
    d = calibration_dict(sol, info)
    if d["rms_per_point_px"] > args.max_rms_px:
        raise CalibrationError(
            f"RMS reprojection error {d['rms_per_point_px']:.3f} px per point (OpenCV convention) exceeds "
            f"--max-rms-px {args.max_rms_px}: check the board size, focus and the rejected pairs"
        )
    if d["baseline_mm"] < cio.MIN_BASELINE_MM:
        raise InputError(
            f"baseline {d['baseline_mm']:.4g} mm: lengths come out in the unit of --square-mm, which must be "
            f"millimetres (--square-mm {args.square_mm:g}: in metres? a 3 mm square is --square-mm 3)"
        )
    d["run_time_s"] = time.perf_counter() - t0

    def writer(tmp: Path) -> None:
        note = f"suture-strain calibrate: {len(used)} pairs, RMS {d['rms_per_point_px']:.3f} px/point"
        sol.left.write(str(tmp / "left.cameramodel"), note=note)
        sol.right.write(str(tmp / "right.cameramodel"), note=note)
        write_json(tmp / "calibration.json", d)
        write_report_png(tmp / "report.png", sol)
        dets = []
        for rec, a, b in zip(used, cl, cr):
            dets.append((rec.left.replace(" ", "_"), a))
            dets.append((rec.right.replace(" ", "_"), b))
        cio.write_corners_cache(tmp / "corners.vnl", dets)

    cio.write_rig_atomically(args.out, writer, force=args.force)
    logger.info(
        "calibrated %d pairs (%d rejected): RMS %.3f px/point (%.3f px/coord), baseline %.3f mm, rotation %.3f deg -> %s",
        len(used), len(rejected), d["rms_per_point_px"], d["rms_per_coord_px"], d["baseline_mm"], d["rotation_deg"], args.out,
    )
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``calibrate`` with parsed ``args``; returns the exit code (messages go to the log)."""
    try:
        cio.check_rig_out(args.out, force=args.force)  # before any work: a refused --out costs nothing
        if args.import_opencv:
            return _run_import(args)
        return _run_calibrate(args)
    except InputError as e:
        logger.error("calibrate: %s", e)
        return EXIT_INPUT
    except CalibrationError as e:
        logger.error("calibrate: calibration rejected: %s", e)
        return EXIT_GATE


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m calib.cli ...``."""
    parser = argparse.ArgumentParser(prog="suture-strain calibrate", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
