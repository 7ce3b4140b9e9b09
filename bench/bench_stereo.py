"""Benchmark of the stereo stage (issue 4): accuracy, invariance, uncertainty honesty, points vs line, speed.

Run:  .venv/bin/python bench/bench_stereo.py [--frames N] [--skip-render] [--calib-pairs 18 | --no-calib]

A. geometry only (no images): the renderer's ground-truth marker projections of the ``oblique`` and ``rigid``
   presets plus Gaussian noise of known sigma (along / across the suture, told to the estimator), per solver.
B. end to end: render ``oblique`` (421 frames) and ``rigid`` (181 frames) -> mono_core trackers -> estimator,
   against truth, on the TRUE rig; variants of the estimator on the same tracker observations (no band-centre
   correction, points only, chord strain); the mono visible strain of the same frames beside it.
C. the same tracker observations on a rig CALIBRATED by ``calib`` from rendered chessboards (1280x1024); also
   against an absolute reference length (no tare: the calibration's error is not cancelled).
D. speed: both trackers + the stereo stage per pair vs decoding the side-by-side frame with cv2.VideoCapture
   (MJPG and FFV1), measured in the same run.

Definitions (printed again with the figures):
- error = measured total strain - true strain, over the ``ok`` frames after the tare (first 10 ok frames);
- minimum detectable strain (MDS) = 3 x the pooled standard deviation of the measured strain during the holds
  (runs of >= 10 frames of constant true strain; each hold's own mean removed); 2 x RMSE is printed beside it;
- within 2 sigma = fraction of ok frames with |error| < 2 strain_sigma (honest: 90-98 %).
Strain is printed in percent (display only).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.synthetic import chessboard_poses, frame_truth, preset, render_chessboard_pair, render_frame, write_scenario
from service.synthetic.evaluate import holds
from stereo.estimator import StereoStrainEstimator
from stereo.rig import Rig


@dataclass(frozen=True)
class _Obs:
    status: str
    reason: str
    markers_px: np.ndarray
    marker_ids: np.ndarray
    sigma_px: np.ndarray
    line_px: np.ndarray
    direction_px: np.ndarray
    straightness_px: float = 0.0
    epoch: int = 0


def _obs(q, rng, s_along, s_perp):
    d = q[-1] - q[0]
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    qn = q + rng.normal(0, s_along, (len(q), 1)) * d + rng.normal(0, s_perp, (len(q), 1)) * n
    return _Obs("ok", "", qn, np.arange(len(q)), np.full(len(q), s_along), np.full(3, np.nan), d)


def _report(label: str, rows: list, *, extra: str = "") -> dict:
    """Print one line of figures for ``rows`` = [(measurement, truth), ...]; return them."""
    st = [m.status for m, _ in rows]
    counts = {s: st.count(s) for s in sorted(set(st))}
    ok = [(i, m, t) for i, (m, t) in enumerate(rows) if m.status == "ok"]
    if not ok:
        print(f"  {label:28s} statuses {counts}: no ok frame")
        return {}
    err = np.array([m.strain - t.strain for _, m, t in ok])
    sig = np.array([m.strain_sigma for _, m, _ in ok])
    true = np.array([t.strain for _, t in rows])
    meas = np.full(len(rows), np.nan)
    for i, m, _ in ok:
        meas[i] = m.strain
    var, n = 0.0, 0
    for h in holds(true):
        v = meas[h][np.isfinite(meas[h])]
        if v.size >= 5:
            var += float(np.sum((v - v.mean()) ** 2))
            n += v.size - 1
    mds = 3.0 * np.sqrt(var / n) if n else float("nan")
    ae = np.abs(err)
    r = dict(rmse=float(np.sqrt(np.mean(err ** 2))), p99=float(np.percentile(ae, 99)), max=float(ae.max()),
             mean_sigma=float(sig.mean()), cover=float(np.mean(ae < 2 * sig)), mds=float(mds), counts=counts,
             line=[m.method for _, m, _ in ok].count("line"), n_ok=len(ok))
    print(f"  {label:28s} {counts}\n      RMSE {100 * r['rmse']:.4f} %  p99 {100 * r['p99']:.4f} %  max {100 * r['max']:.4f} %"
          f"  MDS(3 std holds) {100 * mds:.4f} %  2xRMSE {200 * r['rmse']:.4f} %  mean sigma {100 * r['mean_sigma']:.4f} %"
          f"  within 2 sigma {100 * r['cover']:.1f} %  line used {r['line']}/{len(ok)}{extra}")
    return r


def part_a(rig: Rig, *, s_along: float, s_perp: float, seed: int = 0) -> None:
    print(f"\n== A. geometry only: truth projections + noise (along {s_along} px, across {s_perp} px, told) ==")
    for name in ("oblique", "rigid"):
        sc = preset(name)
        for method in ("points", "line", "auto"):
            rng = np.random.default_rng(seed)
            est = StereoStrainEstimator(rig, tare_frames=10, method=method, perp_sigma_px=s_perp, sigma_floor_px=0.0)
            rows = []
            for i in range(sc.n_frames):
                tr = frame_truth(sc, i)
                rows.append((est.update(_obs(tr.markers_px_left, rng, s_along, s_perp),
                                        _obs(tr.markers_px_right, rng, s_along, s_perp), tr.t_s), tr))
            _report(f"{name} {method}", rows)


def track(name: str, n_frames: int | None) -> tuple[list, float]:
    """Render and track a preset: [(obs_left, obs_right, truth)], mean tracker time per pair in steady tracking."""
    from mono_core.tracker import SutureTracker

    sc = preset(name) if n_frames is None else preset(name, n_frames=n_frames)
    tl, tr_ = SutureTracker(), SutureTracker()
    out, times = [], []
    for i in range(sc.n_frames):
        fr = render_frame(sc, i)
        t0 = time.perf_counter()
        ol, orr = tl.update(fr.left), tr_.update(fr.right)
        times.append(time.perf_counter() - t0)
        out.append((ol, orr, fr.truth))
    return out, float(np.median(times[1:]))


def run_estimator(rig: Rig, data: list, **kw) -> tuple[list, float]:
    est = StereoStrainEstimator(rig, tare_frames=10, **kw)
    rows, t = [], []
    for ol, orr, tr in data:
        t0 = time.perf_counter()
        m = est.update(ol, orr, tr.t_s)
        t.append(time.perf_counter() - t0)
        rows.append((m, tr))
    return rows, float(np.median(t[12:])) if len(t) > 20 else float(np.median(t))


VARIANTS = (("default (line/auto, fit, band)", {}),
            ("no band-centre correction", {"band_correction": False}),
            ("points only", {"method": "points"}),
            ("chord strain (outermost pair)", {"strain_estimator": "chord"}))


def part_b(rig: Rig, name: str, data: list, t_trk: float) -> dict:
    print(f"\n== B. end to end '{name}' ({len(data)} frames), true rig ==")
    res = {}
    for label, kw in VARIANTS:
        rows, t_st = run_estimator(rig, data, **kw)
        res[label] = _report(label, rows, extra=f"  stereo {1e3 * t_st:.3f} ms")
        if not kw:
            res["t_st"] = t_st
            base = rows
    ok = [(m, t) for m, t in base if m.status == "ok" and m.visible_strain_left is not None]
    vis = np.array([m.visible_strain_left - t.strain for m, t in ok])
    if vis.size:
        print(f"  mono visible strain (left, same frames) vs true strain: RMSE {100 * np.sqrt(np.mean(vis ** 2)):.3f} %, "
              f"max |err| {100 * np.max(np.abs(vis)):.3f} %")
    bins = ((10, 25), (25, 40), (40, 56))
    for lo, hi in bins:
        e = np.array([m.strain - t.strain for m, t in base if m.status == "ok" and lo <= t.angle_deg < hi])
        if e.size:
            print(f"  angle {lo}-{hi} deg: {e.size} ok frames, RMSE {100 * np.sqrt(np.mean(e ** 2)):.4f} %, "
                  f"max {100 * np.abs(e).max():.4f} %")
    bad = [(i, m.status, m.reason) for i, (m, _) in enumerate(base) if m.status not in ("ok", "tare")]
    for i, s, r in bad[:5]:
        print(f"  frame {i}: {s}: {r}")
    res["t_trk"] = t_trk
    return res


def calibrated_rig(true_rig_synth, n_pairs: int, out: Path) -> Rig | None:
    """Render chessboards through the true rig, calibrate with ``calib.cli.main``, load the result."""
    from calib.cli import main as calib_main

    rng = np.random.default_rng(2026)
    board, square = (9, 6), 3.0
    poses = chessboard_poses(true_rig_synth, n_pairs, board=board, square_mm=square, distance_mm=60.0, rng=rng)
    img = out / "boards"
    img.mkdir(parents=True)
    for i, T in enumerate(poses):
        a, b, _, _ = render_chessboard_pair(true_rig_synth, T, board=board, square_mm=square, noise_grey=2.0, rng=rng)
        cv2.imwrite(str(img / f"left{i:02d}.png"), a)
        cv2.imwrite(str(img / f"right{i:02d}.png"), b)
    rc = calib_main(["--left", str(img / "left*.png"), "--right", str(img / "right*.png"), "--board", "9x6",
                     "--square-mm", str(square), "--out", str(out / "rig")])
    if rc != 0:
        print(f"  calib failed (exit {rc})")
        return None
    return Rig.load(out / "rig")


def decode_time(sc, n: int, codec: str) -> float:
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        paths = write_scenario(sc, d, layout="sbs", codec=codec, frames=range(min(n, sc.n_frames)))
        cap = cv2.VideoCapture(str(paths["video"]))
        ok, _ = cap.read()  # open/first-frame cost excluded
        k, t = 0, []
        while True:
            t0 = time.perf_counter()
            ok, _ = cap.read()
            if not ok:
                break
            t.append(time.perf_counter() - t0)
            k += 1
        cap.release()
    return float(np.median(t))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=None, help="frames per end-to-end run (default: the presets' own)")
    ap.add_argument("--skip-render", action="store_true", help="only part A (no images)")
    ap.add_argument("--calib-pairs", type=int, default=18, help="chessboard pairs for part C")
    ap.add_argument("--no-calib", action="store_true", help="skip part C")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    sc = preset("oblique")
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        sc.rig.write_cameramodels(d)
        rig = Rig.load(Path(d))
    for s_along, s_perp in ((0.011, 0.02), (0.07, 0.01), (0.2, 0.2)):
        part_a(rig, s_along=s_along, s_perp=s_perp)
    if args.skip_render:
        return
    data = {}
    res = {}
    for name in ("oblique", "rigid"):
        data[name], t_trk = track(name, args.frames)
        res[name] = part_b(rig, name, *[data[name], t_trk])
    if not args.no_calib:
        print(f"\n== C. rig calibrated by calib from {args.calib_pairs} rendered chessboard pairs (1280x1024, ~60 mm) ==")
        with tempfile.TemporaryDirectory(dir="/tmp") as d:
            crig = calibrated_rig(sc.rig, args.calib_pairs, Path(d))
        if crig is not None:
            f_true = sc.rig.left.fx_px
            f_cal = float(crig.left.intrinsics()[1][0])
            print(f"  calibrated: baseline {crig.baseline_mm:.4f} mm (true {rig.baseline_mm:.4f}), left fx {f_cal:.2f} px "
                  f"(true {f_true:.2f})")
            cs = crig.projection_sigma_px() or 0.0
            for name in ("oblique", "rigid"):
                # as measure/serve: the calibration's projection uncertainty in strain_sigma
                rows, _ = run_estimator(crig, data[name], calibration_sigma_px=cs)
                _report(f"{name} calibrated rig (calibration sigma {cs:.4f} px)", rows)
            # an absolute reference (spacing x intervals) instead of the tare: the calibration's own error is no
            # longer cancelled; its projection uncertainty enters strain_sigma (as measure/serve set it)
            spec = preset("oblique").spec
            L_ref = spec.spacing_mm * (spec.n_markers - 1)
            rows, _ = run_estimator(crig, data["oblique"], reference_length_mm=L_ref, calibration_sigma_px=cs)
            err = [m.strain - t.strain for m, t in rows if m.status == "ok"]
            _report(f"oblique calibrated, --reference-length-mm {L_ref:g} (calibration sigma {cs:.4f} px)", rows,
                    extra=f"  mean error {100 * np.mean(err):+.4f} %")
    print("\n== D. speed (median per pair, steady tracking) ==")
    dec = {codec: decode_time(sc, 40, codec) for codec in ("MJPG", "FFV1")}
    t_pair = res["oblique"]["t_trk"] + res["oblique"]["t_st"]
    print(f"  trackers {1e3 * res['oblique']['t_trk']:.2f} ms + stereo stage {1e3 * res['oblique']['t_st']:.3f} ms = "
          f"{1e3 * t_pair:.2f} ms/pair ({1 / t_pair:.0f} pairs/s)")
    for codec, t in dec.items():
        print(f"  decode sbs 2560x1024 {codec}: {1e3 * t:.2f} ms/frame; pair / decode = {t_pair / t:.2f}x "
              f"(goal <= 0.25x); stereo stage alone {res['oblique']['t_st'] / t:.3f}x")


if __name__ == "__main__":
    main()
