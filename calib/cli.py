"""``suture-strain calibrate``: board captures -> RIGDIR with two mrcal models + a report.

Thin over :mod:`calib.boards`, :mod:`calib.detect`, :mod:`calib.solve`, :mod:`calib.quality`,
:mod:`calib.crossval`, :mod:`calib.io`, :mod:`calib.report`, :mod:`calib.video`. ``service.cli`` wires it in
with :func:`add_arguments` and :func:`run`; :func:`main` runs it stand-alone.

Exit codes: 0 success; 2 bad input (``InputError``: empty glob, unreadable image, board size mismatch or a
board found nowhere, a ChArUco board of another dictionary, counts differ, corrupt cache, differing image
sizes, a non-empty ``--out`` that is not a rig); 3 the calibration failed its gate (``CalibrationError``: too
few valid pairs, RMS above ``--max-rms-px``, every board at one depth, a predicted rigid-motion false strain
above ``--max-false-strain``, solver failure). On any failure nothing is written to ``--out``.
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mono_core.errors import CalibrationError, InputError

from . import io as cio
from .args import add_arguments
from .boards import (BoardSpec, ViewDetection, empty_grid, make_detector, markers_of_other_dictionaries,
                     parse_board)
from .detect import (OrientationError, align_pair, bigger_board_present,
                     board_present_lowres)
from .report import PairRecord, RunInfo, calibration_dict, imported_dict, write_json, write_report_png
from .solve import SolveOptions, calibrate_stereo, view_present

logger = logging.getLogger(__name__)

EXIT_INPUT = 2
EXIT_GATE = 3
PROG = "suture-strain calibrate"
#: the corners of all boards must span at least this fraction of their median depth (left camera)
MIN_DEPTH_RANGE = 0.15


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


@dataclass
class Captures:
    """What the captures gave: records of the used and the rejected ones, the corner grids of the used ones
    (a view not seen: every weight -1), the image size, where they came from."""

    used: list
    rejected: list
    cl: list
    cr: list
    size: tuple[int, int]
    source: str


def _assemble(spec: BoardSpec, index: int, left: str, right: str, dl: ViewDetection, dr: ViewDetection,
              out: Captures, *, gray_left=None, gray_right=None) -> None:
    """Add one capture to ``out``: both views (consistent corner order), one view (that camera only) or none."""
    if not dl.ok and not dr.ok:
        why = "; ".join(f"{side}: {d.reason}" for side, d in (("left", dl), ("right", dr)))
        out.rejected.append(PairRecord(index, left, right, why))
        return
    if (dl.ok and not dl.identified) or (dr.ok and not dr.identified):
        # a partial chessboard: its corners' identities are unknown, so each usable view is a capture alone
        for side, d in (("left", dl), ("right", dr)):
            if d.ok:
                note = ("partial chessboard (cut by the image border; its corners' identities unknown): this view "
                        "alone" if not d.identified else "the other view shows a partial chessboard: this view alone")
                out.used.append(PairRecord(index, left, right, views=side, note=note))
                out.cl.append(d.grid if side == "left" else empty_grid(spec))
                out.cr.append(d.grid if side == "right" else empty_grid(spec))
        return
    gl, gr = (dl.grid if dl.ok else empty_grid(spec)), (dr.grid if dr.ok else empty_grid(spec))
    if dl.ok and dr.ok and spec.kind == "chessboard":
        try:
            gr, flipped = align_pair(gl, gr, gray_left=gray_left, gray_right=gray_right)
        except OrientationError as e:
            out.rejected.append(PairRecord(index, left, right, f"corner order of the views cannot be matched: {e}"))
            return
        if flipped:
            logger.info("pair %d: right corners re-labelled to match the left order", index)
    views = "both" if dl.ok and dr.ok else ("left" if dl.ok else "right")
    other, d_other = ("right", dr) if views == "left" else ("left", dl)
    why = "" if views == "both" else f"{other}: {d_other.reason}"
    out.used.append(PairRecord(index, left, right, views=views, note=why))
    out.cl.append(gl)
    out.cr.append(gr)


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


def _charuco_none_found(spec: BoardSpec, dets: list, pairs: list, read) -> InputError:
    """The error for a ChArUco board found in no view: the wrong dictionary, layout or board size."""
    n_markers = sum(d.n_markers for pair in dets for d in pair)
    first = pairs[0][0]
    if n_markers == 0:
        other = markers_of_other_dictionaries(read(first), spec)
        hint = (f"; {first!r} shows markers of {', '.join(f'{n} ({k})' for n, k in other[:3])}: --dictionary?"
                if other else "; no ArUco marker of any predefined dictionary either: is it a ChArUco board?")
        return InputError(f"ChArUco board: no marker of --dictionary {spec.dictionary} in any of the {len(pairs)} "
                          f"pairs{hint}")
    reasons = sorted({d.reason for pair in dets for d in pair if d.reason})
    return InputError(f"ChArUco board {spec.describe()}: {n_markers} markers found but no usable view in any of the "
                      f"{len(pairs)} pairs ({'; '.join(reasons[:3])}); check --board (squares, not inner corners), "
                      "--dictionary and --charuco-legacy")


def _detect_pairs(pairs: list[tuple[str, str]], spec: BoardSpec, detector: str, *, read) -> list:
    """Detect the board in every pair; ``read(path)`` gives a grey image. Returns per pair
    ``(detection_left, detection_right, gray_left, gray_right)`` (the images only where both views were found,
    for the corner-order check; else None).

    Chessboards, fast on a wrong ``--board``: the sector-based search for the exact size fails in 0.2-0.6 s per
    view; the slow classic search (7-20 s per failed 1280x1024 view) is tried only once some view confirmed
    the size, or when the size is found in the first image shrunk to 800 px.
    """
    det = make_detector(spec, detector=detector)
    out, fb = [], []
    confirmed = spec.kind == "charuco"
    first_ok = None
    for a, b in pairs:
        ia, ib = read(a), read(b)
        da, db = det(ia, fallback=confirmed), det(ib, fallback=confirmed)
        keep = da.ok and db.ok
        out.append([da, db, ia if keep else None, ib if keep else None])
        fb.append(confirmed)
        if not confirmed and (da.ok or db.ok):
            confirmed = True
            first_ok = (a, ia) if da.ok else (b, ib)
    if spec.kind == "charuco":
        if not any(d.ok for pair in out for d in pair[:2]):
            raise _charuco_none_found(spec, [p[:2] for p in out], pairs, read)
        return [tuple(p) for p in out]
    board = (spec.cols, spec.rows)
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
        if not fb[k] and detector == "classic" and not (out[k][0].ok and out[k][1].ok):
            ia, ib = read(a), read(b)
            for v, im in ((0, ia), (1, ib)):
                if not out[k][v].ok:
                    out[k][v] = det(im, fallback=True)
            if out[k][0].ok and out[k][1].ok:
                out[k][2], out[k][3] = ia, ib
    return [tuple(p) for p in out]


def _from_images(args, spec: BoardSpec) -> Captures:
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

    dets = _detect_pairs(list(zip(lf, rf)), spec, args.detector, read=read)
    out = Captures([], [], [], [], (0, 0), "images")
    for i, ((a, b), (da, db, ga, gb)) in enumerate(zip(zip(lf, rf), dets)):
        _assemble(spec, i, a, b, da, db, out, gray_left=ga, gray_right=gb)
    out.size = size
    n_both = sum(r.views == "both" for r in out.used)
    logger.info("detected the board in both views of %d of %d pairs (%d more in one view)", n_both, len(lf),
                len(out.used) - n_both)
    return out


def _from_cache(args, spec: BoardSpec) -> Captures:
    cache = cio.read_corners_cache(args.corners_cache, board=(spec.cols, spec.rows))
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
    out = Captures([], [], [], [], tuple(size), "corners-cache")

    def view(c) -> ViewDetection:
        if c is None:
            return ViewDetection(False, "no detection in the cache", None)
        if spec.kind == "chessboard" and not np.all(c[..., 2] > 0):
            return ViewDetection(False, "a chessboard view in the cache with corners missing", None)
        if not view_present(c[None])[0]:
            return ViewDetection(False, "too few corners in the cache", None)
        return ViewDetection(True, "", np.asarray(c, dtype=np.float64))

    for i, (a, b) in enumerate(zip(ln, rn)):
        _assemble(spec, i, a, b, view(cache[a]), view(cache[b]), out)
    return out


def _from_video(args, spec: BoardSpec) -> Captures:
    from .video import select_pairs_from_video

    if args.sbs:
        pairs, size = select_pairs_from_video(args.sbs, None, spec=spec, detector=args.detector, stride=args.stride,
                                              max_pairs=args.max_pairs)
        name_l = name_r = args.sbs
    else:
        if not (args.left_video and args.right_video):
            raise InputError("--left-video and --right-video go together")
        pairs, size = select_pairs_from_video(args.left_video, args.right_video, spec=spec, detector=args.detector,
                                              stride=args.stride, max_pairs=args.max_pairs)
        name_l, name_r = args.left_video, args.right_video
    out = Captures([], [], [], [], size, "video")
    for p in pairs:
        rec = PairRecord(p.frame, f"{name_l}#{p.frame}", f"{name_r}#{p.frame}", p.reason)
        if p.reason:
            out.rejected.append(rec)
        else:
            out.used.append(rec)
            out.cl.append(p.corners_left_px)
            out.cr.append(p.corners_right_px)
    return out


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
    print(f"{PROG}: imported {args.import_opencv[0]}: baseline {d['baseline_mm']:.3f} mm; strain quality unknown (an "
          f"imported calibration carries no uncertainty)", file=sys.stderr)
    return 0


def _board_depths_mm(sol, spec: BoardSpec) -> np.ndarray:
    """(Ncaptures, rows*cols) depth of every board corner in the left camera frame, mm (solved board poses)."""
    import mrcal

    obj = spec.object_points_mm().reshape(-1, 3)
    return np.array([mrcal.transform_point_rt(rt, obj)[:, 2] for rt in sol.optimization_inputs["rt_ref_frame"]])


def _check_depths(sol, spec: BoardSpec, caps: Captures, args) -> None:
    """Refuse a capture set whose boards are all at one depth (the focal length and the distance are then
    confounded: every length's scale is unknown)."""
    z = _board_depths_mm(sol, spec)
    med = float(np.median(z))
    lo, hi = float(np.percentile(z, 2)), float(np.percentile(z, 98))
    if (hi - lo) < MIN_DEPTH_RANGE * med:
        per = ", ".join(f"#{r.index} {r.left if r.views != 'right' else r.right} {np.mean(zz):.0f} mm"
                        for r, zz in zip(caps.used, z))
        src = args.left or args.sbs or args.left_video or args.corners_cache
        raise CalibrationError(
            f"every board of the capture set {src!r} is at one depth: their corners span {lo:.1f}-{hi:.1f} mm from "
            f"the left camera ({100 * (hi - lo) / med:.0f} % of {med:.0f} mm, need >= {100 * MIN_DEPTH_RANGE:.0f} %; "
            f"boards: {per}): capture boards nearer and farther than the working distance and tilted 30-45 deg"
        )


def _guidance(args) -> str:
    return (f"capture more boards at the working distance (~{args.working_distance_mm:g} mm), tilted 30-45 deg "
            "towards and away from the cameras, filling the corners of both views (a ChArUco board survives "
            "partial views), and some nearer and farther")


def _summary_lines(d: dict, out: str) -> list[str]:
    n_both = sum(1 for p in d["pairs"]["used"] if p.get("views", "both") == "both")
    n_one = d["pairs"]["n_used"] - n_both
    lines = [f"{PROG}: {n_both} pairs{f' + {n_one} one-view captures' if n_one else ''} ({d['pairs']['n_rejected']} "
             f"rejected), {d['lensmodel'][10:]}{' + board warp' if d['board_warp_mm'] else ''}: RMS "
             f"{d['rms_per_point_px']:.3f} px/point, baseline {d['baseline_mm']:.3f} mm, "
             f"rotation {d['rotation_deg']:.3f} deg"]
    ps = d.get("pixel_shear_right") or {}
    if ps.get("tested"):
        z = f"{abs(ps['z']):.1f} sigma, keep above {ps['z_keep']:g}"
        lines.append(f"{PROG}: right-camera pixel shear "
                     + (f"k = {ps['k']:+.5f} px/px ({z}{', forced' if ps['forced'] else ''}): applied by measure/serve "
                        "from calibration.json" if ps["kept"] else f"not kept (fitted {ps['fitted_k']:+.5f} px/px, {z})"))
    q = d.get("strain_quality")
    if q:
        lines.append(f"{PROG}: strain precision of this rig ({q['span_mm']:g} mm span at "
                     f"{q['working_distance_mm']:g} mm, 1-sigma): absolute length error "
                     f"{100 * q['abs_length_error_1sigma']:.3f} %, rigid-motion false strain "
                     f"{100 * q['rigid_false_strain_1sigma']:.3f} % (gate {100 * d['gate']['max_false_strain']:.2f} %)")
    cv = d.get("cross_validation")
    if cv:
        m, p = cv["measured"], cv["predicted"]
        lines.append(f"{PROG}: cross-validation ({cv['k']} folds, {len(cv['held_out'])} held-out boards): scale "
                     f"error {100 * m['scale_error_rms']:.2f} % RMS (predicted {100 * p['scale_error_rms']:.2f} %), "
                     f"pose-to-pose spread {100 * m['pose_to_pose_spread']:.2f} % "
                     f"(predicted {100 * p['pose_to_pose_spread']:.2f} %)")
    lines.append(f"{PROG}: wrote {out}")
    return lines


def _run_calibrate(args) -> int:
    if args.board is None or args.square_mm is None:
        raise InputError("--board COLSxROWS and --square-mm are required to calibrate")
    spec = parse_board(args.board, square_mm=args.square_mm, marker_mm=args.marker_mm, dictionary=args.dictionary,
                       legacy=args.charuco_legacy)
    if args.min_pairs < 1:
        raise InputError(f"--min-pairs must be >= 1, got {args.min_pairs}")
    if args.cross_validate < 0 or args.cross_validate == 1:
        raise InputError(f"--cross-validate: K must be 0 (off) or >= 2, got {args.cross_validate}")
    n_src = sum(x is not None for x in (args.corners_cache, args.sbs, args.left_video or args.right_video))
    if n_src > 1:
        raise InputError("give only one of --corners-cache, --sbs, --left-video/--right-video")
    t0 = time.perf_counter()
    if args.corners_cache:
        caps = _from_cache(args, spec)
    elif args.sbs or args.left_video or args.right_video:
        caps = _from_video(args, spec)
    else:
        if not args.left or not args.right:
            raise InputError("give --left and --right globs (or --sbs, --left-video/--right-video, --corners-cache, --import-opencv)")
        caps = _from_images(args, spec)
    if not caps.used:
        listed = "; ".join(f"#{r.index} {r.left}: {r.reason}" for r in caps.rejected[:8])
        more = f"; ... ({len(caps.rejected)} pairs)" if len(caps.rejected) > 8 else ""
        raise InputError(f"no usable capture of the board ({spec.describe()}) in the {len(caps.rejected)} pairs: "
                         f"{listed}{more}")
    n_both = sum(r.views == "both" for r in caps.used)
    if n_both < args.min_pairs:
        raise CalibrationError(
            f"too few valid pairs: {n_both} < --min-pairs {args.min_pairs}; rejected: "
            + "; ".join(f"#{r.index} {r.reason}" for r in caps.rejected)
        )
    size = caps.size
    focal = args.focal_estimate_px or 0.7 * size[0]
    opts = SolveOptions(lensmodel=args.lensmodel, focal_estimate_px=focal, outlier_rejection=not args.no_outlier_rejection, board_warp=not args.no_board_warp,
                        pixel_shear=args.pixel_shear)
    cl, cr = np.array(caps.cl), np.array(caps.cr)
    sol = calibrate_stereo(cl, cr, imagersize=size, square_mm=spec.square_mm, options=opts)
    info = RunInfo(source=caps.source, board=(spec.cols, spec.rows), square_mm=spec.square_mm, detector=args.detector,
                   used=tuple(caps.used), rejected=tuple(caps.rejected), min_pairs=args.min_pairs,
                   max_rms_per_point_px=args.max_rms_px, working_distance_mm=args.working_distance_mm,
                   span_mm=args.span_mm, max_false_strain=args.max_false_strain, board_spec=spec.to_dict())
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
    _check_depths(sol, spec, caps, args)
    q = d["strain_quality"]
    if q is None:
        raise CalibrationError("the strain quality of the rig could not be computed (see the warning above)")
    if q["rigid_false_strain_1sigma"] > args.max_false_strain:
        raise CalibrationError(
            f"predicted rigid-motion false strain {100 * q['rigid_false_strain_1sigma']:.3f} % (1-sigma, a "
            f"{args.span_mm:g} mm span at {args.working_distance_mm:g} mm moved by +-5 mm, +-15 deg after a tare) "
            f"exceeds --max-false-strain {args.max_false_strain:g} ({100 * args.max_false_strain:.2f} %); absolute "
            f"length error {100 * q['abs_length_error_1sigma']:.3f} %: {_guidance(args)}"
        )
    if args.cross_validate:
        from .crossval import cross_validate

        d["cross_validation"] = cross_validate(cl, cr, k=args.cross_validate, imagersize=size, square_mm=spec.square_mm,
                                               obj_mm=spec.object_points_mm(), options=opts)
    d["run_time_s"] = time.perf_counter() - t0

    def writer(tmp: Path) -> None:
        note = f"suture-strain calibrate: {n_both} pairs, RMS {d['rms_per_point_px']:.3f} px/point"
        sol.left.write(str(tmp / "left.cameramodel"), note=note)
        shear_note = ""
        if sol.pixel_shear_right:
            shear_note = (f"; NOT this model alone: the observed right pixels first go through x' = x + "
                          f"{sol.pixel_shear_right:.6g} (y - {d['pixel_shear_right']['y0_px']:g}) "
                          "(calibration.json pixel_shear_right)")
        sol.right.write(str(tmp / "right.cameramodel"), note=note + shear_note)
        write_json(tmp / "calibration.json", d)
        write_report_png(tmp / "report.png", sol, calibration=d)
        dets: dict[str, np.ndarray | None] = {}
        for rec, a, b in zip(caps.used, cl, cr):
            for name, g, seen in ((rec.left, a, rec.views != "right"), (rec.right, b, rec.views != "left")):
                name = name.replace(" ", "_")
                if seen or name not in dets:
                    dets[name] = g if seen else None
        cio.write_corners_cache(tmp / "corners.vnl", list(dets.items()))

    cio.write_rig_atomically(args.out, writer, force=args.force)
    for line in _summary_lines(d, args.out):
        print(line, file=sys.stderr)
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
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
