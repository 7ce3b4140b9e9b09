"""Benchmark of the stereo stage (issue 4): accuracy, invariance, uncertainty honesty, points vs line, speed.

Run:  .venv/bin/python bench/bench_stereo.py [--frames N] [--skip-render]

A. geometry only (no images): the renderer's ground-truth marker projections of the ``oblique`` and ``rigid``
   presets plus Gaussian noise of known sigma (along / across the suture) -> estimator, per solver.
B. end to end: render ``oblique`` (and ``rigid``) frames -> mono_core trackers -> estimator, against truth;
   the mono visible strain of the same frames beside it; per-pair time vs decoding the side-by-side frame.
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

from service.synthetic import frame_truth, preset, render_frame, write_scenario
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


def _stats(err, sig):
    err, sig = np.asarray(err), np.asarray(sig)
    return (100 * float(np.sqrt(np.mean(err**2))), 100 * float(np.max(np.abs(err))),
            float(np.mean(np.abs(err) < 2 * sig)), 100 * float(np.mean(sig)))


def part_a(rig: Rig, *, s_along: float, s_perp: float, seed: int = 0) -> None:
    print(f"\n== A. geometry only: truth projections + noise (along {s_along} px, across {s_perp} px) ==")
    for name in ("oblique", "rigid"):
        sc = preset(name)
        for method in ("points", "line", "auto"):
            rng = np.random.default_rng(seed)
            est = StereoStrainEstimator(rig, tare_frames=10, method=method, perp_sigma_px=s_perp,
                                        sigma_floor_px=0.0)
            err, sig, used = [], [], []
            for i in range(sc.n_frames):
                tr = frame_truth(sc, i)
                m = est.update(_obs(tr.markers_px_left, rng, s_along, s_perp),
                               _obs(tr.markers_px_right, rng, s_along, s_perp), tr.t_s)
                if m.status == "ok":
                    err.append(m.strain - tr.strain)
                    sig.append(m.strain_sigma)
                    used.append(m.method)
            rmse, mx, cov, msig = _stats(err, sig)
            print(f"{name:8s} {method:6s}: {len(err):4d} ok frames, RMSE {rmse:.4f} %, max |err| {mx:.4f} %, "
                  f"mean sigma {msig:.4f} %, within 2 sigma {100 * cov:.1f} %, line used {used.count('line')}")


def part_b(rig: Rig, *, name: str, n_frames: int, sigma_floor_px: float) -> dict:
    from mono_core.tracker import SutureTracker

    sc = preset(name, n_frames=n_frames)
    tl, tr_ = SutureTracker(), SutureTracker()
    est = StereoStrainEstimator(rig, tare_frames=10, sigma_floor_px=sigma_floor_px)
    rows = []
    t_trk = t_st = 0.0
    for i in range(sc.n_frames):
        fr = render_frame(sc, i)
        t0 = time.perf_counter()
        ol, orr = tl.update(fr.left), tr_.update(fr.right)
        t1 = time.perf_counter()
        m = est.update(ol, orr, fr.truth.t_s)
        t2 = time.perf_counter()
        t_trk += t1 - t0
        t_st += t2 - t1
        rows.append((m, fr.truth))
    st = [m.status for m, _ in rows]
    ok = [(m, t) for m, t in rows if m.status == "ok"]
    err = [m.strain - t.strain for m, t in ok]
    sig = [m.strain_sigma for m, _ in ok]
    vis = [(m.visible_strain_left - t.strain) for m, t in ok if m.visible_strain_left is not None]
    print(f"\n== B. end to end '{name}' ({sc.n_frames} frames, sigma floor {sigma_floor_px} px) ==")
    print("statuses:", {s: st.count(s) for s in sorted(set(st))})
    if ok:
        rmse, mx, cov, msig = _stats(err, sig)
        print(f"total strain: RMSE {rmse:.4f} %, max |err| {mx:.4f} %, mean sigma {msig:.4f} %, "
              f"within 2 sigma {100 * cov:.1f} %, minimum detectable (2 x RMSE) {2 * rmse:.4f} %")
        e = np.abs(np.array(err))
        print(f"  |err| percentiles 50/90/99: {100 * np.percentile(e, 50):.4f} / {100 * np.percentile(e, 90):.4f}"
              f" / {100 * np.percentile(e, 99):.4f} %")
        if vis:
            print(f"mono visible strain (left, same frames) vs true strain: RMSE "
                  f"{100 * float(np.sqrt(np.mean(np.square(vis)))):.3f} %, max |err| {100 * float(np.max(np.abs(vis))):.3f} %")
        print("methods used:", {k: [m.method for m, _ in ok].count(k) for k in ("points", "line")})
    n = sc.n_frames
    print(f"time per pair: trackers {1e3 * t_trk / n:.2f} ms, stereo stage {1e3 * t_st / n:.2f} ms")
    return dict(t_trk=t_trk / n, t_st=t_st / n, sc=sc)


def decode_time(sc, n: int) -> float:
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        paths = write_scenario(sc, d, layout="sbs", codec="FFV1", frames=range(min(n, sc.n_frames)))
        cap = cv2.VideoCapture(str(paths["video"]))
        k = 0
        t0 = time.perf_counter()
        while True:
            ok, _ = cap.read()
            if not ok:
                break
            k += 1
        dt = time.perf_counter() - t0
        cap.release()
    return dt / max(k, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150, help="frames rendered per end-to-end run")
    ap.add_argument("--skip-render", action="store_true", help="only part A (no images)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        sc = preset("oblique")
        sc.rig.write_cameramodels(d)
        rig = Rig.load(Path(d))
    for s_along, s_perp in ((0.07, 0.01), (0.2, 0.2)):
        part_a(rig, s_along=s_along, s_perp=s_perp)
    if args.skip_render:
        return
    r = part_b(rig, name="oblique", n_frames=args.frames, sigma_floor_px=0.05)
    part_b(rig, name="rigid", n_frames=args.frames, sigma_floor_px=0.05)
    t_dec = decode_time(r["sc"], 30)
    tot = r["t_trk"] + r["t_st"]
    print(f"\n== speed == decode sbs FFV1 {1e3 * t_dec:.2f} ms/frame; trackers+stereo {1e3 * tot:.2f} ms "
          f"({tot / t_dec:.2f}x decode; goal <= 0.25x); stereo stage alone {r['t_st'] / t_dec:.3f}x decode")


if __name__ == "__main__":
    main()
