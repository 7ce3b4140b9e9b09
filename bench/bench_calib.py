"""Benchmark: this calibration workflow (mrcal, staged) vs OpenCV calibrateCamera + stereoCalibrate.

Same synthetic chessboard captures (service.synthetic, known rig), same detected corners; errors
against the truth in focal length, principal point, baseline and rotation, run time, and whether
the uncertainty estimate (calib.solve.parameter_sigmas, 1-sigma) covers the actual error (|err| <= 3 sigma).

Run: ``.venv/bin/python bench/bench_calib.py [--pairs 14] [--noise 2] [--seed 20240611]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.detect import align_pair, detect_corners  # noqa: E402
from calib.solve import SolveOptions, calibrate_stereo, parameter_sigmas  # noqa: E402
from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard_pair  # noqa: E402

BOARD = (9, 6)


def rot_err_deg(Ra, Rb):
    d = Ra @ Rb.T
    return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=14)
    ap.add_argument("--noise", type=float, default=2.0, help="grey-level noise sigma")
    ap.add_argument("--square-mm", type=float, default=3.0)
    ap.add_argument("--toe-in-deg", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=20240611)
    ap.add_argument("--lensmodel", default="LENSMODEL_OPENCV8")
    a = ap.parse_args(argv)

    rig = SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0, baseline_mm=5.5, toe_in_deg=a.toe_in_deg)
    rng = np.random.default_rng(a.seed)
    poses = chessboard_poses(rig, a.pairs, board=BOARD, square_mm=a.square_mm, distance_mm=60.0, rng=rng)
    cl, cr = [], []
    for T in poses:
        l, r, _, _ = render_chessboard_pair(rig, T, board=BOARD, square_mm=a.square_mm, noise_grey=a.noise, rng=rng)
        dl, dr = detect_corners(l, BOARD), detect_corners(r, BOARD)
        if dl.ok and dr.ok:
            cl.append(dl.corners_px)
            cr.append(align_pair(dl.corners_px, dr.corners_px)[0])
    n = len(cl)
    print(f"{n}/{a.pairs} pairs detected, 640x480, noise {a.noise} grey, truth baseline {rig.baseline_mm:.3f} mm, toe-in {rig.toe_in_deg:.2f} deg")
    truth = [np.array([c.fx_px, c.fy_px, c.cx_px, c.cy_px]) for c in (rig.left, rig.right)]
    R_true, t_true = rig.T_right_left[:3, :3], rig.T_right_left[:3, 3]

    # --- this workflow
    w1 = lambda c: np.dstack([c, np.ones(c.shape[:2])])  # noqa: E731
    t0 = time.perf_counter()
    sol = calibrate_stereo(np.array([w1(c) for c in cl]), np.array([w1(c) for c in cr]), imagersize=(640, 480),
                           square_mm=a.square_mm, options=SolveOptions(lensmodel=a.lensmodel, focal_estimate_px=450.0))
    t_ours = time.perf_counter() - t0
    ps = parameter_sigmas(sol)
    ours_i = [sol.left.intrinsics()[1][:4], sol.right.intrinsics()[1][:4]]
    ours = dict(R=sol.T_right_left[:3, :3], t=sol.T_right_left[:3, 3], i=ours_i, time=t_ours)

    # --- OpenCV
    obj = np.zeros((BOARD[1], BOARD[0], 3), np.float32)
    obj[..., 0], obj[..., 1] = np.meshgrid(np.arange(BOARD[0]), np.arange(BOARD[1]))
    obj = (obj * a.square_mm).reshape(-1, 3)
    objs = [obj] * n
    il = [c.reshape(-1, 1, 2).astype(np.float32) for c in cl]
    ir = [c.reshape(-1, 1, 2).astype(np.float32) for c in cr]
    t0 = time.perf_counter()
    _, K1, D1, _, _ = cv2.calibrateCamera(objs, il, (640, 480), None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objs, ir, (640, 480), None, None)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    rms_cv, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(objs, il, ir, K1, D1, K2, D2, (640, 480),
                                                             flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    t_cv = time.perf_counter() - t0
    cvr = dict(R=R, t=T.ravel(), i=[np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) for K in (K1, K2)], time=t_cv)

    def errs(res):
        f = [float(np.max(np.abs(res["i"][k][:2] - truth[k][:2]))) for k in (0, 1)]
        c = [float(np.linalg.norm(res["i"][k][2:] - truth[k][2:])) for k in (0, 1)]
        b = abs(float(np.linalg.norm(res["t"])) - rig.baseline_mm)
        r = rot_err_deg(res["R"], R_true)
        return f, c, b, r

    fo, co, bo, ro = errs(ours)
    fc, cc, bc, rc = errs(cvr)
    rows = [
        ("focal err left  [px]", fo[0], fc[0], 3 * float(np.max(ps.intrinsics[0][:2]))),
        ("focal err right [px]", fo[1], fc[1], 3 * float(np.max(ps.intrinsics[1][:2]))),
        ("princ. pt err left  [px]", co[0], cc[0], 3 * float(np.linalg.norm(ps.intrinsics[0][2:]))),
        ("princ. pt err right [px]", co[1], cc[1], 3 * float(np.linalg.norm(ps.intrinsics[1][2:]))),
        ("baseline err [mm]", bo, bc, 3 * ps.baseline_mm),
        ("rotation err [deg]", ro, rc, 3 * ps.rotation_deg),
        ("run time [s]", t_ours, t_cv, float("nan")),
    ]
    print(f"RMS per point: ours {sol.stats[0].rms_per_point_px:.4f}/{sol.stats[1].rms_per_point_px:.4f} px, OpenCV stereo {rms_cv:.4f} px")
    print(f"{'':28s}{'mrcal (ours)':>14s}{'OpenCV':>12s}{'ours 3-sigma':>14s}  ours<=CV  covered")
    all_ok = True
    for name, o, c, s3 in rows:
        better = o <= c
        cov = "" if np.isnan(s3) else ("yes" if o <= s3 else "NO")
        if not np.isnan(s3):
            all_ok &= better
        print(f"{name:28s}{o:14.5f}{c:12.5f}{s3:14.5f}  {'yes' if better else 'NO':>8s}  {cov:>7s}")
    print("goal every error <= OpenCV's:", "met" if all_ok else "NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
