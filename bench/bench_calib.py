"""Benchmark: this calibration workflow (mrcal, staged) vs OpenCV calibrateCamera + stereoCalibrate.

Several independent synthetic capture sets (``service.synthetic``, one known rig, a fresh set of board
poses and sensor noise per seed). Per seed and per parameter: the error against the truth of the focal
lengths, principal points, baseline and rotation between the cameras, and the run time. Three
comparisons, each over all seeds:

(a) **same corners**: our detections (``calib.detect``) into both solvers -> isolates the solver;
(b) **whole workflows**: ours (our detection + mrcal staged solve) vs what a team gets from OpenCV
    alone (its ``stereo_calib`` sample: ``findChessboardCorners`` + ``cornerSubPix`` with
    ``winSize=(11, 11)`` (a half-size: a 23x23 window), ``calibrateCamera`` per camera, then
    ``stereoCalibrate`` with ``CALIB_USE_INTRINSIC_GUESS``);
(c) **exact corners + known noise**: the renderer's exact corner projections plus Gaussian noise of a
    known sigma into both solvers -> the solvers without any detector bias.

Reported per parameter: mean (signed bias) and RMS of the error over the seeds, per-seed wins of ours
(|err ours| <= |err OpenCV|), and the honesty of our uncertainty (``calib.solve.parameter_sigmas``):
RMS of err/sigma (1 if honest) and the fraction of errors within 2 sigma (~95 % if honest). Also the
detector's error against the exact projections (bias = mean, spread) and mrcal's projection
uncertainty at the working distance vs the actual projection error.

Run: ``.venv/bin/python bench/bench_calib.py [--seeds 12] [--pairs 14] [--noise 2] [--truth-sigma 0.025]``
(about 1.5-2 min on one core; ``--cache DIR`` keeps the renders for re-runs).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import mrcal
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calib.detect import align_pair, detect_corners  # noqa: E402
from calib.solve import SolveOptions, calibrate_stereo, corner_noise_px, parameter_sigmas  # noqa: E402
from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard_pair  # noqa: E402

BOARD = (9, 6)
W, H = 640, 480
PARAMS = ("fx_L", "fy_L", "cx_L", "cy_L", "fx_R", "fy_R", "cx_R", "cy_R", "baseline", "rotation")
UNITS = ("px",) * 8 + ("mm", "deg")
TIE = 0.01  # a difference below 1 % of the parameter's 1-sigma is a tie (solver tolerance, not statistics)


def make_rig(toe_in_deg: float) -> SyntheticRig:
    return SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=toe_in_deg)


def render_set(rig, seed: int, n_pairs: int, noise: float, square_mm: float, cache: Path | None):
    """Images and exact corner projections of one capture set (rendered, or loaded from ``cache``)."""
    f = None if cache is None else cache / f"set_{seed}_{n_pairs}_{noise}_{square_mm}.npz"
    if f is not None and f.is_file():
        z = np.load(f)
        return z["left"], z["right"], z["ql"], z["qr"], z["poses"]
    rng = np.random.default_rng(seed)
    poses = chessboard_poses(rig, n_pairs, board=BOARD, square_mm=square_mm, distance_mm=60.0, rng=rng)
    out = [render_chessboard_pair(rig, T, board=BOARD, square_mm=square_mm, noise_grey=noise, rng=rng) for T in poses]
    left, right, ql, qr = (np.array([o[k] for o in out]) for k in range(4))
    ql = ql.reshape(n_pairs, BOARD[1], BOARD[0], 2)
    qr = qr.reshape(n_pairs, BOARD[1], BOARD[0], 2)
    poses = np.array(poses)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(f, left=left, right=right, ql=ql, qr=qr, poses=poses)
    return left, right, ql, qr, poses


def detect_cv_sample(gray):
    """OpenCV's stereo_calib sample: findChessboardCorners + cornerSubPix(winSize (11, 11))."""
    found, c = cv2.findChessboardCorners(gray, BOARD, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    c = cv2.cornerSubPix(gray, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 0.01))
    return c.reshape(BOARD[1], BOARD[0], 2).astype(np.float64)


def match_truth(c, q):
    """The exact projections ``q`` in the order of detection ``c`` (OpenCV may start from either end)."""
    return q if np.abs(c - q).mean() < np.abs(c - q[::-1, ::-1]).mean() else q[::-1, ::-1]


def solve_ours(cl, cr, square_mm, lensmodel):
    w1 = lambda c: np.dstack([c, np.ones(c.shape[:2])])  # noqa: E731
    t0 = time.perf_counter()
    sol = calibrate_stereo(np.array([w1(c) for c in cl]), np.array([w1(c) for c in cr]), imagersize=(W, H),
                           square_mm=square_mm, options=SolveOptions(lensmodel=lensmodel, focal_estimate_px=450.0))
    dt = time.perf_counter() - t0
    ps = parameter_sigmas(sol)
    intr = [sol.left.intrinsics()[1][:4], sol.right.intrinsics()[1][:4]]
    sig = np.concatenate([ps.intrinsics[0], ps.intrinsics[1], [ps.baseline_mm, ps.rotation_deg]])
    return dict(i=intr, R=sol.T_right_left[:3, :3], t=sol.T_right_left[:3, 3], time=dt, sigma=sig, sol=sol,
                rms=sol.stats[0].rms_per_point_px, sigma_px=ps.sigma_px, model=sol.left.intrinsics()[0][10:],
                warp=bool(sol.model_tests.get("board_warp", {}).get("kept")))


def solve_cv(cl, cr, square_mm):
    obj = np.zeros((BOARD[1], BOARD[0], 3), np.float32)
    obj[..., 0], obj[..., 1] = np.meshgrid(np.arange(BOARD[0]), np.arange(BOARD[1]))
    objs = [(obj * square_mm).reshape(-1, 3)] * len(cl)
    il = [c.reshape(-1, 1, 2).astype(np.float32) for c in cl]
    ir = [c.reshape(-1, 1, 2).astype(np.float32) for c in cr]
    t0 = time.perf_counter()
    _, K1, D1, _, _ = cv2.calibrateCamera(objs, il, (W, H), None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objs, ir, (W, H), None, None)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(objs, il, ir, K1, D1, K2, D2, (W, H),
                                                          flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    dt = time.perf_counter() - t0
    return dict(i=[np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) for K in (K1, K2)], R=R, t=T.ravel(), time=dt, rms=rms)


def errors(res, rig):
    """Signed errors (PARAMS order); rotation: angle of R_est R_true^T (>= 0)."""
    truth = [np.array([c.fx_px, c.fy_px, c.cx_px, c.cy_px]) for c in (rig.left, rig.right)]
    e = np.concatenate([res["i"][0] - truth[0], res["i"][1] - truth[1]])
    db = float(np.linalg.norm(res["t"])) - rig.baseline_mm
    dR = res["R"] @ rig.T_right_left[:3, :3].T
    dr = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return np.concatenate([e, [db, dr]])


def projection_check(sol, rig, poses_used, distance_mm):
    """mrcal's projection 1-sigma at the image centre (left camera, ``distance_mm``) and the actual error there.

    The actual error is taken the way mrcal defines its uncertainty ("mean-pcam"): a point fixed in the
    solved left camera frame is carried into each solved board frame, from there through the TRUE board
    pose into the true camera frame, averaged over the boards and projected with the true intrinsics.
    """
    m = sol.left
    q = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    v = mrcal.unproject(q, *m.intrinsics(), normalize=False)
    p = v / v[2] * distance_mm
    # 1-sigma of the error's length: sqrt(trace of mrcal's 2x2 covariance) (RMS z = 1 if honest)
    cov = mrcal.projection_uncertainty(p, m, what="covariance", observed_pixel_uncertainty=corner_noise_px(m.optimization_inputs()))
    sig = float(np.sqrt(np.trace(cov)))
    rt_ref_frame = sol.optimization_inputs["rt_ref_frame"]
    pt = []
    for i, T in enumerate(poses_used):
        p_frame = mrcal.transform_point_rt(mrcal.invert_rt(rt_ref_frame[i]), p)
        pt.append(T[:3, :3] @ p_frame + T[:3, 3])
    q_true = rig.left.project(np.mean(pt, axis=0))
    return sig, float(np.linalg.norm(q_true - mrcal.project(p, *m.intrinsics())))


def summary(name, eo, ec, so, time_o=None, time_c=None, label_c="OpenCV"):
    """Print mean / RMS of the errors over the seeds, per-seed wins, and the uncertainty honesty.

    A per-seed comparison within ``TIE`` x the parameter's 1-sigma counts as a tie (two converged
    solutions of the same maximum-likelihood problem differ by the solvers' tolerances only); the
    goal "ours <= OpenCV" is met for a parameter when its RMS over the seeds is <= OpenCV's + ``TIE`` sigma.
    """
    eo, ec, so = np.asarray(eo), np.asarray(ec), np.asarray(so)
    n = len(eo)
    print(f"\n== {name} ({n} seeds)")
    print(f"{'param':10s}{'unit':>5s}{'ours mean':>11s}{'ours RMS':>10s}{label_c + ' mean':>12s}{label_c + ' RMS':>11s}"
          f"{'ratio':>7s}{'win/tie/loss':>13s}{'RMS z':>7s}{'<=2sig':>8s}")
    all_ok = True
    for k, (p, u) in enumerate(zip(PARAMS, UNITS)):
        ro, rc = np.sqrt(np.mean(eo[:, k] ** 2)), np.sqrt(np.mean(ec[:, k] ** 2))
        tol = TIE * so[:, k]
        d = np.abs(eo[:, k]) - np.abs(ec[:, k])
        win, tie = int(np.sum(d < -tol)), int(np.sum(np.abs(d) <= tol))
        ok = bool(ro <= rc + TIE * np.mean(so[:, k]))
        all_ok &= ok
        z = eo[:, k] / so[:, k]
        print(f"{p:10s}{u:>5s}{eo[:, k].mean():11.4f}{ro:10.4f}{ec[:, k].mean():12.4f}{rc:11.4f}{ro / rc:7.3f}"
              f"{f'{win}/{tie}/{n - win - tie}':>13s}{np.sqrt(np.mean(z**2)):7.2f}{np.mean(np.abs(z) <= 2):8.0%}"
              f"{'' if ok else '  ours > OpenCV'}")
    if time_o is not None:
        print(f"{'run time':10s}{'s':>5s}{np.mean(time_o):11.3f}{'':10s}{np.mean(time_c):12.3f}")
    z = np.abs(eo / so)
    print(f"our uncertainty, all parameters pooled: RMS z {np.sqrt(np.mean(z**2)):.2f} (1 if honest), "
          f"within 2 sigma {np.mean(z <= 2):.0%} (95 % if honest)")
    print(f"goal 'every RMS error <= {label_c}' (ties within {TIE:g} sigma): {'met' if all_ok else 'NOT met'}")
    return all_ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=12, help="number of independent capture sets")
    ap.add_argument("--first-seed", type=int, default=20240611)
    ap.add_argument("--pairs", type=int, default=14)
    ap.add_argument("--noise", type=float, default=2.0, help="grey-level noise sigma of the renders")
    ap.add_argument("--truth-sigma", type=float, default=0.025, help="px per coordinate added to the exact corners in (c)")
    ap.add_argument("--square-mm", type=float, default=3.0)
    ap.add_argument("--toe-in-deg", type=float, default=2.0)
    ap.add_argument("--lensmodel", default="auto")
    ap.add_argument("--working-distance-mm", type=float, default=60.0)
    ap.add_argument("--cache", type=Path, default=None, help="directory to keep/reuse the renders")
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    rig = make_rig(a.toe_in_deg)
    print(f"{a.seeds} capture sets x {a.pairs} pairs, {W}x{H}, board {BOARD[0]}x{BOARD[1]} x {a.square_mm} mm at ~60 mm, "
          f"noise {a.noise} grey; truth: f 550 px, baseline {rig.baseline_mm:.2f} mm, toe-in {a.toe_in_deg} deg, "
          f"true model OPENCV5; ours: {a.lensmodel}")
    E = {k: [] for k in ("a_ours", "a_cv", "b_cv", "c_ours", "c_cv")}
    S = {k: [] for k in ("a", "c")}
    T = {k: [] for k in ("a_ours", "a_cv", "b_cv")}
    det_err, det_err_cv, rms_fit, sig_px, proj = [], [], [], [], []
    for s in range(a.seeds):
        seed = a.first_seed + s
        left, right, ql, qr, poses = render_set(rig, seed, a.pairs, a.noise, a.square_mm, a.cache)
        ours_l, ours_r, cv_l, cv_r, tr_l, tr_r, used = [], [], [], [], [], [], []
        rng = np.random.default_rng(seed + 1000)
        for i in range(len(left)):
            dl, dr = detect_corners(left[i], BOARD), detect_corners(right[i], BOARD)
            if dl.ok and dr.ok:
                crr = align_pair(dl.corners_px, dr.corners_px)[0]
                ours_l.append(dl.corners_px)
                ours_r.append(crr)
                used.append(i)
                qlm, qrm = match_truth(dl.corners_px, ql[i]), match_truth(crr, qr[i])
                det_err += [dl.corners_px - qlm, crr - qrm]
                # (c): exact projections in the same order, plus known Gaussian noise
                tr_l.append(qlm + a.truth_sigma * rng.standard_normal(qlm.shape))
                tr_r.append(qrm + a.truth_sigma * rng.standard_normal(qrm.shape))
            sl, sr = detect_cv_sample(left[i]), detect_cv_sample(right[i])
            if sl is not None and sr is not None:
                srr = align_pair(sl, sr)[0]
                cv_l.append(sl)
                cv_r.append(srr)
                det_err_cv += [sl - match_truth(sl, ql[i]), srr - match_truth(srr, qr[i])]
        o = solve_ours(ours_l, ours_r, a.square_mm, a.lensmodel)
        c = solve_cv(ours_l, ours_r, a.square_mm)
        cs = solve_cv(cv_l, cv_r, a.square_mm)
        ot = solve_ours(tr_l, tr_r, a.square_mm, a.lensmodel)
        ct = solve_cv(tr_l, tr_r, a.square_mm)
        E["a_ours"].append(errors(o, rig))
        E["a_cv"].append(errors(c, rig))
        E["b_cv"].append(errors(cs, rig))
        E["c_ours"].append(errors(ot, rig))
        E["c_cv"].append(errors(ct, rig))
        S["a"].append(o["sigma"])
        S["c"].append(ot["sigma"])
        T["a_ours"].append(o["time"])
        T["a_cv"].append(c["time"])
        T["b_cv"].append(cs["time"])
        rms_fit.append((o["rms"], c["rms"], cs["rms"], ot["rms"]))
        sig_px.append((o["sigma_px"], ot["sigma_px"]))
        proj.append(projection_check(o["sol"], rig, poses[used], a.working_distance_mm)
                    + projection_check(ot["sol"], rig, poses[used], a.working_distance_mm))
        print(f"seed {seed}: {len(used)}/{len(left)} pairs (ours), {len(cv_l)} (OpenCV sample); "
              f"RMS/point ours {o['rms']:.4f}, CV same corners {c['rms']:.4f}, CV sample {cs['rms']:.4f} px; "
              f"ours chose {o['model']}{' + warp' if o['warp'] else ''} ({ot['model']}{' + warp' if ot['warp'] else ''} on exact)")

    de, dc = np.array(det_err).reshape(-1, 2), np.array(det_err_cv).reshape(-1, 2)
    print("\n== detectors vs the exact corner projections (all seeds, both cameras), px")
    for name, d in (("ours (window sized to the squares)", de), ("OpenCV sample (winSize 11)", dc)):
        print(f"{name:36s} mean ({d[:, 0].mean():+.4f}, {d[:, 1].mean():+.4f}), RMS/coord {np.sqrt(np.mean(d**2)):.4f}, "
              f"RMS/point {np.sqrt(np.mean(np.sum(d**2, 1))):.4f}")
    rf, sp = np.array(rms_fit), np.array(sig_px)
    print(f"fit RMS/point: ours {rf[:, 0].mean():.4f}, OpenCV same corners {rf[:, 1].mean():.4f}, OpenCV sample "
          f"{rf[:, 2].mean():.4f}, ours on exact+noise {rf[:, 3].mean():.4f} (noise {a.truth_sigma * np.sqrt(2):.4f}) px")
    print(f"sigma px/coord used for the uncertainty: ours {sp[:, 0].mean():.4f}, exact+noise {sp[:, 1].mean():.4f} "
          f"(true {a.truth_sigma})")

    ok_a = summary("(a) same corners (ours detected) -> mrcal (ours) vs OpenCV", E["a_ours"], E["a_cv"], S["a"], T["a_ours"], T["a_cv"])
    ok_b = summary("(b) whole workflows: ours vs OpenCV stereo_calib sample", E["a_ours"], E["b_cv"], S["a"], T["a_ours"], T["b_cv"])
    ok_c = summary(f"(c) exact corners + {a.truth_sigma} px noise -> mrcal vs OpenCV", E["c_ours"], E["c_cv"], S["c"])
    print("(a) and (c) are the same maximum-likelihood problem for both solvers (flat board and OPENCV5 chosen "
          "by the tests): equal errors are the best possible; only better corners (b) can beat OpenCV")
    pr = np.array(proj)
    for j, name in ((0, "ours detected"), (2, "exact + noise")):
        sg, er = pr[:, j], pr[:, j + 1]
        print(f"projection at the image centre, {a.working_distance_mm:g} mm ({name}): mrcal 1-sigma mean {sg.mean():.4f} px, "
              f"actual error RMS {np.sqrt(np.mean(er**2)):.4f} px, RMS z {np.sqrt(np.mean((er / sg) ** 2)):.2f}, "
              f"within 2 sigma {np.mean(er <= 2 * sg):.0%} (sigma = sqrt(trace cov))")
    print(f"\ngoal every error <= OpenCV's (RMS over seeds): same corners {'met' if ok_a else 'NOT met'}, "
          f"workflows {'met' if ok_b else 'NOT met'}, exact corners {'met' if ok_c else 'NOT met'}")
    print(f"bench run time {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
