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
from service.synthetic.camera import transform  # noqa: E402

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
                warp=bool(sol.model_tests.get("board_warp", {}).get("kept")), shear=_shear_of(sol))


def _shear_of(sol) -> tuple[bool, float, float]:
    """(kept, fitted k, z) of the right pixel shear test (calib.solve; true shear 0 on every render)."""
    t = sol.model_tests.get("pixel_shear") or {}
    return bool(t.get("kept")), float(t.get("shear", 0.0)), float(t.get("z", 0.0))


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
    ap.add_argument("--sections", default="laparoscope,real,boards,synthetic",
                    help="comma-separated: laparoscope, real, boards, synthetic (default all)")
    ap.add_argument("--board-seeds", type=int, default=4, help="capture sets per board type in 'boards'")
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
    sections = [x.strip() for x in a.sections.split(",") if x.strip()]
    unknown = set(sections) - {"laparoscope", "real", "boards", "synthetic"}
    if unknown:
        ap.error(f"unknown section(s) {sorted(unknown)}")
    if "laparoscope" in sections:
        laparoscope_section()
    if "real" in sections:
        real_samples_section()
    if "boards" in sections:
        boards_section(a.board_seeds, a.noise)
    if "synthetic" in sections:
        synthetic_section(a)
    print(f"bench run time {time.perf_counter() - t_start:.0f} s")
    return 0


def synthetic_section(a) -> None:
    """The 12-seed comparison (a)-(c) of the module docstring (9x6 board, whole views)."""
    rig = make_rig(a.toe_in_deg)
    print(f"{a.seeds} capture sets x {a.pairs} pairs, {W}x{H}, board {BOARD[0]}x{BOARD[1]} x {a.square_mm} mm at ~60 mm, "
          f"noise {a.noise} grey; truth: f 550 px, baseline {rig.baseline_mm:.2f} mm, toe-in {a.toe_in_deg} deg, "
          f"true model OPENCV5; ours: {a.lensmodel}")
    E = {k: [] for k in ("a_ours", "a_cv", "b_cv", "c_ours", "c_cv")}
    S = {k: [] for k in ("a", "c")}
    T = {k: [] for k in ("a_ours", "a_cv", "b_cv")}
    det_err, det_err_cv, rms_fit, sig_px, proj, shears = [], [], [], [], [], []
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
              f"ours chose {o['model']}{' + warp' if o['warp'] else ''} ({ot['model']}{' + warp' if ot['warp'] else ''} on exact); "
              f"pixel shear z {o['shear'][2]:+.2f}{' KEPT' if o['shear'][0] else ''} "
              f"({ot['shear'][2]:+.2f}{' KEPT' if ot['shear'][0] else ''} on exact)")
        shears.append((o["shear"], ot["shear"]))

    for j, name in ((0, "detected"), (1, "exact + noise")):
        z = np.array([x[j][2] for x in shears])
        print(f"right pixel shear (true 0), {name}: kept on {sum(x[j][0] for x in shears)} of {len(shears)} sets; "
              f"|z| max {np.max(np.abs(z)):.2f}, RMS {np.sqrt(np.mean(z ** 2)):.2f}; |k| max "
              f"{max(abs(x[j][1]) for x in shears):.6f} px/px")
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



# ------------------------------------------------------------------------------------------- laparoscope
REPO = Path(__file__).resolve().parents[1]
LAP_CORNERS = REPO / "tests" / "data" / "laparoscope-corners" / "corners.vnl"
LAP_BOARD, LAP_SQUARE, LAP_SIZE = (14, 10), 3.0, (1920, 1080)


def _lap_images() -> Path | None:
    for d in REPO.parents:
        if (d / "shared" / "data" / "laparoscope-chessboard").is_dir():
            return d / "shared" / "data" / "laparoscope-chessboard"
    return None


def _opencv_folds(CL, CR, obj, k: int, size):
    """OpenCV's pipeline (calibrateCamera per camera, stereoCalibrate with CALIB_USE_INTRINSIC_GUESS,
    undistortPoints + triangulatePoints) on the same interleaved folds; the same board-scale figures."""
    from calib.crossval import _pooled_spread, _rows_cols_errors, similarity_scale

    objs = obj.reshape(-1, 3).astype(np.float32)
    n = len(CL)
    folds = np.arange(n) % k
    s, fo, rc = [], [], []
    for f in range(k):
        idx = np.flatnonzero(folds != f)
        il = [CL[i].reshape(-1, 1, 2).astype(np.float32) for i in idx]
        ir = [CR[i].reshape(-1, 1, 2).astype(np.float32) for i in idx]
        o = [objs] * len(idx)
        _, K1, D1, _, _ = cv2.calibrateCamera(o, il, size, None, None)
        _, K2, D2, _, _ = cv2.calibrateCamera(o, ir, size, None, None)
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
        _, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(o, il, ir, K1, D1, K2, D2, size,
                                                            flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
        P1, P2 = np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, T.reshape(3, 1)])
        for i in np.flatnonzero(folds == f):
            ul = cv2.undistortPoints(CL[i].reshape(-1, 1, 2), K1, D1).reshape(-1, 2)
            ur = cv2.undistortPoints(CR[i].reshape(-1, 1, 2), K2, D2).reshape(-1, 2)
            X = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
            pts = (X[:3] / X[3]).T
            s.append(similarity_scale(pts, obj.reshape(-1, 3))[0])
            fo.append(f)
            rc.append(_rows_cols_errors(pts.reshape(obj.shape), np.ones(obj.shape[:2], bool), obj))
    s, fo = np.array(s), np.array(fo)
    rcc = np.concatenate(rc)
    return {"scale_error_rms": float(np.sqrt(np.mean((s - 1) ** 2))), "pose_to_pose_spread": _pooled_spread(s, fo),
            "rows_cols_error_rms": float(np.sqrt(np.mean(rcc ** 2))), "scales": s - 1}


def laparoscope_section(k: int = 3) -> None:
    """The 9 real stereo laparoscope pairs, K-fold: ours (calib detection + staged mrcal solve) and OpenCV's
    pipeline (its stereo_calib sample's detection, cornerSubPix winSize 11), same interleaved folds."""
    from calib.boards import BoardSpec, make_detector
    from calib.crossval import cross_validate
    from calib.detect import align_pair
    from calib.io import read_corners_cache

    print(f"\n== real stereo laparoscope, 9 pairs 1920x1080, 14x10 x 3 mm board at 90-300 mm, {k}-fold "
          "(interleaved) cross-validation, board-scale method")
    spec = BoardSpec("chessboard", *LAP_BOARD, LAP_SQUARE)
    obj = spec.object_points_mm()
    images = _lap_images()
    t0 = time.perf_counter()
    cl, cr, cvl, cvr = [], [], [], []
    if images is not None:
        det = make_detector(spec)
        for a in sorted(images.glob("left-*.png")):
            ia = cv2.imread(str(a), cv2.IMREAD_GRAYSCALE)
            ib = cv2.imread(str(a).replace("left-", "right-"), cv2.IMREAD_GRAYSCALE)
            da, db = det(ia), det(ib)
            gr, _ = align_pair(da.grid, db.grid, gray_left=ia, gray_right=ib)
            cl.append(da.grid)
            cr.append(gr)
            found = [cv2.findChessboardCorners(im, LAP_BOARD, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                               | cv2.CALIB_CB_NORMALIZE_IMAGE) for im in (ia, ib)]
            sub = [cv2.cornerSubPix(im, f[1], (11, 11), (-1, -1),
                                    (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 0.01))
                   .reshape(LAP_BOARD[1], LAP_BOARD[0], 2).astype(np.float64) for im, f in zip((ia, ib), found)]
            cvl.append(sub[0])
            cvr.append(align_pair(sub[0], sub[1])[0])
        print(f"images: {images} (detection {time.perf_counter() - t0:.1f} s)")
    else:
        cache = read_corners_cache(LAP_CORNERS, board=LAP_BOARD)
        for n in sorted(x for x in cache if x.startswith("left")):
            cl.append(cache[n])
            cr.append(cache[n.replace("left", "right")])
        print(f"images not found (../shared/data): our corners from {LAP_CORNERS}; OpenCV's pipeline skipped")
    cl, cr = np.array(cl), np.array(cr)
    from dataclasses import replace

    opts = SolveOptions(focal_estimate_px=0.7 * LAP_SIZE[0])  # the default: pixel_shear="auto"
    rows, preds = [], {}
    for label, o_ in (("ours (default: right pixel shear auto)", opts),
                      ("ours, pixel shear off (the former default)", replace(opts, pixel_shear="off"))):
        t1 = time.perf_counter()
        cv_ = cross_validate(cl, cr, k=k, imagersize=LAP_SIZE, square_mm=LAP_SQUARE, obj_mm=obj, options=o_)
        m_ = cv_["measured"]
        rows.append((label, m_["scale_error_rms"], m_["pose_to_pose_spread"], m_["rows_cols_error_rms"],
                     time.perf_counter() - t1))
        preds[label] = cv_
    cv_ours, cv_off = preds[rows[0][0]], preds[rows[1][0]]
    if cvl:
        t1 = time.perf_counter()
        o = _opencv_folds(np.array(cvl), np.array(cvr), obj, k, LAP_SIZE)
        rows.append(("OpenCV pipeline (its corners)", o["scale_error_rms"], o["pose_to_pose_spread"],
                     o["rows_cols_error_rms"], time.perf_counter() - t1))
        o2 = _opencv_folds(cl[..., :2], cr[..., :2], obj, k, LAP_SIZE)
        rows.append(("OpenCV solver on our corners", o2["scale_error_rms"], o2["pose_to_pose_spread"],
                     o2["rows_cols_error_rms"], float("nan")))
        for name, kw in (("ours, refined on the frame (not the fields)", dict(interlaced=False)),
                         ("ours, frame, corners without presmoothing", dict(interlaced=False, presmooth_px=0.0)),
                         ("ours, fields, corners without presmoothing", dict(interlaced=True, presmooth_px=0.0))):
            v = cross_validate(*_lap_corners(images, spec, **kw), k=k, imagersize=LAP_SIZE, square_mm=LAP_SQUARE,
                               obj_mm=obj, options=opts)["measured"]
            rows.append((name, v["scale_error_rms"], v["pose_to_pose_spread"], v["rows_cols_error_rms"], float("nan")))
    print(f"{'pipeline':46s}{'scale err RMS':>14s}{'spread':>9s}{'rows/cols':>11s}{'time s':>8s}")
    for name, a_, b_, c_, t_ in rows:
        print(f"{name:46s}{100 * a_:13.2f}%{100 * b_:8.2f}%{100 * c_:10.2f}%{t_:8.1f}")
    for label, cv_ in ((rows[0][0], cv_ours), (rows[1][0], cv_off)):
        pr_ = cv_["predicted"]
        print(f"{label + ', predicted':46s}{100 * pr_['scale_error_rms']:13.2f}%{100 * pr_['pose_to_pose_spread']:8.2f}%")
    print("right pixel shear per fold (k px/px, kept by the rule): " + ", ".join(
        f"({f['pixel_shear_right']:+.5f})" for f in cv_ours["folds"]))
    print("ours per held-out board (index, depth mm, scale error %, predicted 1-sigma %): "
          + ", ".join(f"({h['index']}, {h['depth_mm']:.0f}, {100 * h['scale_error']:+.2f}, "
                      f"{100 * h['predicted_scale_error_1sigma']:.2f})" for h in cv_ours["held_out"]))
    for label, cv_ in ((rows[0][0], cv_ours), (rows[1][0], cv_off)):
        m_, pr_ = cv_["measured"], cv_["predicted"]
        r1 = m_["scale_error_rms"] / pr_["scale_error_rms"]
        r2 = m_["pose_to_pose_spread"] / pr_["pose_to_pose_spread"]
        print(f"measured / predicted, {label}: scale error {r1:.2f}, spread {r2:.2f} (goal within 0.5..2: "
              f"{'met' if 0.5 <= r1 <= 2 and 0.5 <= r2 <= 2 else 'NOT met'})")
    if cvl:
        for label, mm in ((rows[0][0], cv_ours["measured"]), (rows[1][0], cv_off["measured"])):
            ratio = mm["pose_to_pose_spread"] / rows[2][2]
            print(f"spread {label} / OpenCV pipeline: {ratio:.2f} (goal <= 0.5: {'met' if ratio <= 0.5 else 'NOT met'}); "
                  f"scale error / OpenCV: {mm['scale_error_rms'] / rows[2][1]:.2f}")
    sol9, ru_sq = _lap_strain_quality(cl, cr, opts)
    t9 = sol9.model_tests["pixel_shear"]
    print(f"9-pair rig: right pixel shear fitted {t9['shear']:+.5f} px/px, sigma {t9['sigma']:.5f}, robust "
          f"{t9['sigma_robust']:.5f} (z {t9['z']:.1f}): {'kept' if t9['kept'] else 'not kept'}; fit "
          f"{np.sqrt(np.mean(np.concatenate([np.sum(st.residuals_px ** 2, 1) for st in sol9.stats]))):.3f} px/point")
    print("strain quality of the 9-pair rig (40 mm span, 1-sigma): " + ", ".join(
        f"at {z:g} mm abs {100 * q['abs_length_error_1sigma']:.3f} % / "
        f"rigid {100 * q['rigid_false_strain_1sigma']:.3f} %"
        f"{'' if q['in_view'] else ' (leaves the view)'}" for z, q in ru_sq))


def _lap_corners(images: Path, spec, **detect_kwargs):
    """Our corners of the laparoscope pairs with other settings of :func:`calib.detect.detect_corners`."""
    from calib.detect import align_pair, detect_corners

    cl, cr = [], []
    for a in sorted(images.glob("left-*.png")):
        ia = cv2.imread(str(a), cv2.IMREAD_GRAYSCALE)
        ib = cv2.imread(str(a).replace("left-", "right-"), cv2.IMREAD_GRAYSCALE)
        da = detect_corners(ia, (spec.cols, spec.rows), **detect_kwargs)
        db = detect_corners(ib, (spec.cols, spec.rows), **detect_kwargs)
        gr, _ = align_pair(da.corners_px, db.corners_px, gray_left=ia, gray_right=ib)
        cl.append(np.dstack([da.corners_px, np.ones(gr.shape[:2])]))
        cr.append(np.dstack([gr, np.ones(gr.shape[:2])]))
    return np.array(cl), np.array(cr)


def _lap_strain_quality(cl, cr, opts):
    from calib.quality import of_solution, strain_quality

    sol = calibrate_stereo(cl, cr, imagersize=LAP_SIZE, square_mm=LAP_SQUARE, options=opts)
    ru = of_solution(sol)
    return sol, [(z, strain_quality(ru, distance_mm=z, span_mm=40.0)) for z in (60.0, 100.0, 150.0)]


# ------------------------------------------------------------------------------------------- real samples
def real_samples_section() -> None:
    """OpenCV's 13 real sample pairs: our fit RMS and left focal length (published 532.8 px) vs OpenCV's."""
    from calib.boards import BoardSpec, make_detector
    from calib.detect import align_pair

    data = REPO / "tests" / "data" / "opencv-stereo-samples"
    det = make_detector(BoardSpec("chessboard", 9, 6, 1.0))
    cl, cr = [], []
    for f in sorted(data.glob("left*.jpg")):
        ia = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        ib = cv2.imread(str(f).replace("left", "right"), cv2.IMREAD_GRAYSCALE)
        da, db = det(ia), det(ib)
        cl.append(da.grid)
        cr.append(align_pair(da.grid, db.grid, gray_left=ia, gray_right=ib)[0])
    from dataclasses import replace

    from calib.boards import BoardSpec as _BS
    from calib.crossval import cross_validate

    cl, cr = np.array(cl), np.array(cr)
    opts = SolveOptions(focal_estimate_px=450.0)
    sol = calibrate_stereo(cl, cr, imagersize=(640, 480), square_mm=1.0, options=opts)
    print(f"\n== OpenCV's 13 real sample pairs: RMS/point left {sol.stats[0].rms_per_point_px:.3f}, right "
          f"{sol.stats[1].rms_per_point_px:.3f} px (before this work 0.190 / 0.192; OpenCV's best 0.216); left f "
          f"{sol.left.intrinsics()[1][0]:.2f} px (published 532.8); baseline {sol.baseline_mm:.3f} squares")
    t = sol.model_tests["pixel_shear"]
    print(f"right pixel shear: fitted {t['shear']:+.5f} px/px, sigma {t['sigma']:.5f}, robust {t['sigma_robust']:.5f} "
          f"(z {t['z']:.1f}, chi2 drop {t['chi2_drop']:.1f}): {'kept' if t['kept'] else 'not kept'}")
    obj = _BS("chessboard", 9, 6, 1.0).object_points_mm()
    for label, o_ in (("pixel shear auto (default)", opts), ("pixel shear off", replace(opts, pixel_shear="off"))):
        r = cross_validate(cl, cr, k=3, imagersize=(640, 480), square_mm=1.0, obj_mm=obj, options=o_)
        m, p = r["measured"], r["predicted"]
        print(f"3-fold, {label}: scale error {100 * m['scale_error_rms']:.3f} % (predicted "
              f"{100 * p['scale_error_rms']:.3f} %), spread {100 * m['pose_to_pose_spread']:.3f} % (predicted "
              f"{100 * p['pose_to_pose_spread']:.3f} %); k per fold "
              + ", ".join(f"{f['pixel_shear_right']:+.5f}" for f in r["folds"]))


# ------------------------------------------------------------------------------------------- board types
def _true_errors(sol, rig, distance_mm: float = 60.0, span_mm: float = 40.0) -> tuple[float, float]:
    """The actual errors behind ``strain_quality``'s two figures: the spans of its definition (8 orientations at
    ``distance_mm`` between the axes, 12 rigid motions each; ``calib.quality``) projected through the TRUE rig and
    triangulated through the solved one. Returns (RMS relative length error, RMS false strain)."""
    from calib.quality import IN_PLANE_DEG, TILT_DEG, of_solution, rig_centre_ray, rigid_motions, span_endpoints, triangulate

    ru = of_solution(sol)
    c = rig_centre_ray(ru, distance_mm)
    e_abs, e_rig = [], []
    for tilt in (0.0, TILT_DEG):
        for a in IN_PLANE_DEG:
            e = span_endpoints(c, span_mm, a, tilt)
            L = []
            for pose in [e] + [(R @ (e - c).T).T + c + t for R, t in rigid_motions()]:
                ql, qr = rig.project(pose)
                L.append(np.linalg.norm(np.diff(triangulate(ru, ql, qr), axis=0)))
            e_abs.append(L[0] / span_mm - 1.0)
            e_rig += [x / L[0] - 1.0 for x in L[1:]]
    return float(np.sqrt(np.mean(np.square(e_abs)))), float(np.sqrt(np.mean(np.square(e_rig))))


def boards_section(n_seeds: int, noise: float, n_pairs: int = 12) -> None:
    """Rendered captures of each board type through one known rig (640x480, f 550 px, 5.5 mm, 2 deg toe-in):
    errors of the calibrated rig against the truth, per board type, over ``n_seeds`` capture sets. The square
    boards are also run through the former corner-order rule (a 180-degree check only) with the right views
    labelled from another corner, as OpenCV's detector may."""
    from calib.boards import make_detector, parse_board
    from calib.cli import Captures, _assemble
    from calib.quality import of_solution, strain_quality
    from service.synthetic.charuco import render_charuco_pair

    rig = make_rig(2.0)
    kinds = [("rectangular 9x6, whole views", "9x6", None), ("square 7x7, whole views", "7x7", None),
             ("square 8x8, whole views", "8x8", None), ("rectangular 9x6, partial views", "9x6", 0.5),
             ("ChArUco 10x7 (9x6 inner), partial views", "charuco:10x7", 0.35)]
    print(f"\n== board types: {n_seeds} rendered capture sets x {n_pairs} pairs each, noise {noise} grey, blur 0.7 px "
          "(errors against the true rig; RMS over the sets)")
    print("abs / rigid: the length error of a 40 mm span at 60 mm and the false strain after a rigid motion "
          "(calib.quality's definition), actual (true pixels through the solved rig) and predicted (1-sigma); "
          "RMS over the sets")
    print(f"{'board':42s}{'pairs':>6s}{'1-view':>7s}{'RMS px':>8s}{'fx err':>7s}{'base mm':>8s}{'rot deg':>8s}"
          f"{'abs':>8s}{'pred':>8s}{'rigid':>8s}{'pred':>8s}  right pixel shear (true 0)")
    for name, text, partial in kinds:
        spec = parse_board(text, square_mm=3.0, marker_mm=2.2 if text.startswith("charuco") else None)
        det = make_detector(spec)
        res = []
        for seed in range(n_seeds):
            rng = np.random.default_rng(5000 + seed)
            board = (spec.cols, spec.rows)
            if partial is None:
                poses = chessboard_poses(rig, n_pairs, board=board, square_mm=3.0, distance_mm=60.0, rng=rng)
            else:  # half whole, half partial
                poses = (chessboard_poses(rig, n_pairs // 2, board=board, square_mm=3.0, distance_mm=60.0, rng=rng)
                         + chessboard_poses(rig, n_pairs - n_pairs // 2, board=board, square_mm=3.0,
                                            distance_mm=60.0, rng=rng, min_visible_fraction=partial))
            caps = Captures([], [], [], [], (W, H), "bench")
            for i, T in enumerate(poses):
                if spec.kind == "charuco":
                    a, b, _, _ = render_charuco_pair(rig, T, squares=spec.squares, square_mm=3.0, marker_mm=2.2,
                                                     noise_grey=noise, rng=rng)
                else:
                    a, b, _, _ = render_chessboard_pair(rig, T, board=board, square_mm=3.0, noise_grey=noise, rng=rng)
                _assemble(spec, i, f"l{i}", f"r{i}", det(a), det(b), caps, gray_left=a, gray_right=b)
            sol = calibrate_stereo(np.array(caps.cl), np.array(caps.cr), imagersize=(W, H), square_mm=3.0,
                                   options=SolveOptions(focal_estimate_px=450.0))
            q = strain_quality(of_solution(sol), distance_mm=60.0, span_mm=40.0)
            e = errors(dict(i=[sol.left.intrinsics()[1][:4], sol.right.intrinsics()[1][:4]],
                            R=sol.T_right_left[:3, :3], t=sol.T_right_left[:3, 3]), rig)
            t_abs, t_rig = _true_errors(sol, rig)
            res.append((sum(r.views == "both" for r in caps.used), sum(r.views != "both" for r in caps.used),
                        sol.stats[0].rms_per_point_px, e[0], e[8], e[9], t_abs, q["abs_length_error_1sigma"],
                        t_rig, q["rigid_false_strain_1sigma"], *_shear_of(sol)))
        r = np.array(res)
        rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
        print(f"{name:42s}{r[:, 0].mean():6.1f}{r[:, 1].mean():7.1f}{r[:, 2].mean():8.3f}{rms(r[:, 3]):7.3f}"
              f"{rms(r[:, 4]):8.4f}{rms(r[:, 5]):8.4f}" + "".join(f"{100 * rms(r[:, k]):7.4f}%" for k in (6, 7, 8, 9))
              + f"  shear kept {int(r[:, 10].sum())}/{len(r)}, |z| max {np.max(np.abs(r[:, 12])):.2f}")
    # the former rule on square boards: right views labelled from another corner -> 18-20 px RMS before
    q_l, q_r = [], []
    rng = np.random.default_rng(77)
    obj = mrcal.ref_calibration_object(7, 7, 3.0).reshape(-1, 3)
    for k, T in enumerate(chessboard_poses(rig, 10, board=(7, 7), square_mm=3.0, distance_mm=60.0, rng=rng)):
        ql, qr = (q.reshape(7, 7, 2) + 0.025 * rng.standard_normal((7, 7, 2)) for q in rig.project(transform(T, obj)))
        q_l.append(ql)
        q_r.append(np.rot90(qr, 1 + k % 3, axes=(0, 1)))
    w1 = lambda c: np.dstack([c, np.ones(c.shape[:2])])  # noqa: E731
    old = [w1(r if np.dot(l[-1, -1] - l[0, 0], r[-1, -1] - r[0, 0]) >= 0 else r[::-1, ::-1]) for l, r in zip(q_l, q_r)]
    new = [w1(align_pair(l, r)[0]) for l, r in zip(q_l, q_r)]
    for label, right in (("former 180-degree rule", old), ("now (the board's symmetries)", new)):
        try:
            sol = calibrate_stereo(np.array([w1(x) for x in q_l]), np.array(right), imagersize=(W, H), square_mm=3.0,
                                   options=SolveOptions(focal_estimate_px=450.0))
            print(f"square 7x7, right views labelled from another corner, {label}: RMS/point "
                  f"{sol.stats[1].rms_per_point_px:.3f} px, baseline {sol.baseline_mm:.3f} mm")
        except Exception as e:  # the former rule may not even converge
            print(f"square 7x7, right views labelled from another corner, {label}: solve failed ({e})")


if __name__ == "__main__":
    sys.exit(main())
