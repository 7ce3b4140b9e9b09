"""The seed paper's loading test (``paper`` preset): visible strain RMSE and minimum detectable strain,
one-point and two-point tracking, single camera (left view), default tracker.

Definitions (printed with the results):
- RMSE: root-mean-square of (measured - true) strain over all ``ok`` frames after the tare, against two truths:
  "visible": what the mode measures with perfect markers, from the renderer's true projections (the tracker's
  own accuracy); "applied": the strain applied to the suture. They differ because (a) lens distortion
  (k1 = -0.12) changes the image scale along the suture (~0.03 % at 0.45 % strain; undistorting the marker
  pixels with the camera model removes it: column "undist."). The preset clamps the thread at marker 0, so
  one-point tracking (marker 0 fixed) measures the applied strain itself.
- Minimum detectable strain: 3 x the standard deviation of the measured strain about its mean within each
  hold (true strain constant for >= 1 s; the first 0.2 s after a ramp skipped), pooled over all holds.
Paper (Martell et al. 2011): minimum detectable 0.2 % (one-point) and 0.5 % (two-point), RMSE 0.04-0.06 %.
Goals here: minimum detectable <= 0.05 %, RMSE <= 0.01 %.

Usage: ``.venv/bin/python bench/bench_mono_paper.py [--fps 15] [--noise 2.0]``
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from mono_core.strain import VisibleStrainMeter
from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import preset, render_frame


def holds(strain: np.ndarray, fps: float, *, min_s: float = 1.0, skip_s: float = 0.2) -> list[np.ndarray]:
    """Index arrays of the hold segments (constant true strain)."""
    const = np.concatenate([[False], np.abs(np.diff(strain)) < 1e-12])
    out, i, n = [], 0, strain.size
    while i < n:
        if not const[i]:
            i += 1
            continue
        j = i
        while j < n and const[j]:
            j += 1
        seg = np.arange(i + int(skip_s * fps), j)
        if (j - i) / fps >= min_s and seg.size > 3:
            out.append(seg)
        i = j
    return out


def one_and_two_point(px: np.ndarray, tare_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Visible strain per frame from marker tracks ``px`` (n, N, 2): two-point and one-point, tare frames."""
    m_tare = px[tare_idx].mean(axis=0)
    L0 = np.linalg.norm(m_tare[-1] - m_tare[0])
    two = np.linalg.norm(px[:, -1] - px[:, 0], axis=1) / L0 - 1.0
    one = np.linalg.norm(px[:, -1] - m_tare[0], axis=1) / L0 - 1.0
    return two, one


def undistort(cam, px: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) -> undistorted pixels of the same pinhole camera."""
    K = np.array([[cam.fx_px, 0, cam.cx_px], [0, cam.fy_px, cam.cy_px], [0, 0, 1.0]])
    shp = px.shape
    q = cv2.undistortPoints(px.reshape(-1, 1, 2).astype(np.float64), K, np.asarray(cam.dist, float), P=K,
                            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    return q.reshape(shp)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--noise", type=float, default=2.0, help="sensor noise, grey levels (preset default 2)")
    ap.add_argument("--tare-frames", type=int, default=None,
                    help="default: the frames of the first 0.8 s (the preset holds zero strain for 1 s)")
    ap.add_argument("--subpixel", default="fit", choices=("fit", "quadratic5", "centroid"))
    args = ap.parse_args()
    if args.tare_frames is None:
        args.tare_frames = max(1, int(0.8 * args.fps))
    t0 = time.perf_counter()
    sc = preset("paper", fps=args.fps, noise_grey=args.noise, seed=5)
    n = sc.n_frames
    trk = SutureTracker(TrackerConfig(subpixel=args.subpixel))
    meters = {"two-point": VisibleStrainMeter(tare_frames=args.tare_frames),
              "one-point": VisibleStrainMeter(tare_frames=args.tare_frames, one_point=True)}
    meas = {k: np.full(n, np.nan) for k in meters}
    sig = {k: np.full(n, np.nan) for k in meters}
    applied = np.asarray(sc.strain, dtype=np.float64)
    truth_px, meas_px = [], np.full((n, sc.spec.n_markers, 2), np.nan)
    statuses: dict[str, int] = {}
    track_t = []
    for i in range(n):
        fr = render_frame(sc, i)
        truth_px.append(fr.truth.markers_px_left)
        ta = time.perf_counter()
        obs = trk.update(fr.left)
        track_t.append(time.perf_counter() - ta)
        statuses[obs.status] = statuses.get(obs.status, 0) + 1
        if obs.ok and obs.marker_ids.size == sc.spec.n_markers:
            meas_px[i] = obs.markers_px
        for k, m in meters.items():
            r = m.update(obs)
            if r.status == "ok":
                meas[k][i], sig[k][i] = r.strain, r.strain_sigma
    truth_px = np.asarray(truth_px)
    ok_any = np.flatnonzero(np.isfinite(meas["two-point"]))
    first_ok = ok_any[0] if ok_any.size else 0
    tare_idx = np.arange(max(0, first_ok - args.tare_frames + 1), first_ok + 1)
    vis = dict(zip(("two-point", "one-point"), one_and_two_point(truth_px, tare_idx)))
    und = dict(zip(("two-point", "one-point"), one_and_two_point(undistort(sc.rig.left, meas_px), tare_idx)))
    span = (sc.spec.n_markers - 1) * sc.spec.spacing_mm
    scale = {"two-point": 1.0, "one-point": 1.0}  # the paper preset clamps the thread at marker 0
    print(f"paper preset: {n} frames at {args.fps:g} fps, noise {args.noise:g} grey levels, 1280x1024, "
          f"{sc.spec.n_markers} markers over {span:g} mm, estimator {args.subpixel!r}")
    print(f"tracker statuses: {statuses}; median update {np.median(track_t) * 1e3:.2f} ms")
    print("strain figures in % (RMSE vs the visible truth / vs the applied strain / undistorted vs applied x "
          "clamp scale)")
    print(f"{'mode':10s} {'RMSE vis':>9s} {'max|err|':>9s} {'vs appl.':>9s} {'undist.':>9s} {'min.det.':>9s} "
          f"{'sigma':>7s} {'paper m.d.':>10s} {'n ok':>5s}")
    hs = holds(applied, args.fps)
    res = {}
    for k in meters:
        ok = np.isfinite(meas[k])
        err = meas[k][ok] - vis[k][ok]
        rmse = float(np.sqrt(np.mean(err ** 2)))
        rmse_appl = float(np.sqrt(np.mean((meas[k][ok] - applied[ok]) ** 2)))
        oku = ok & np.isfinite(und[k])
        rmse_und = float(np.sqrt(np.mean((und[k][oku] - scale[k] * applied[oku]) ** 2)))
        dev = [meas[k][h][np.isfinite(meas[k][h])] for h in hs]
        dev = np.concatenate([d - d.mean() for d in dev if d.size > 3])
        mds = 3.0 * float(np.std(dev))
        res[k] = (rmse, mds)
        paper = "0.2" if k == "one-point" else "0.5"
        print(f"{k:10s} {rmse * 100:9.4f} {np.abs(err).max() * 100:9.4f} {rmse_appl * 100:9.4f} "
              f"{rmse_und * 100:9.4f} {mds * 100:9.4f} {np.nanmean(sig[k]) * 100:7.4f} {paper:>10s} {ok.sum():5d}")
    print("definitions: RMSE over ok frames after the tare; minimum detectable (m.d.) = 3 x std of the strain "
          f"about its mean within each hold ({len(hs)} holds >= 1 s, first 0.2 s skipped), pooled; sigma = "
          "mean reported strain_sigma")
    for k, (rmse, mds) in res.items():
        print(f"goal {k}: min.det. {mds * 100:.4f} % (<= 0.05 %: {'met' if mds <= 5e-4 else 'MISSED'}), "
              f"RMSE vs visible truth {rmse * 100:.4f} % (<= 0.01 %: {'met' if rmse <= 1e-4 else 'MISSED'})")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
