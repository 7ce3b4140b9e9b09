"""Per-view localisation error of the tracked markers against their projected truth (issue 10, mono half).

For each scenario (a random look, ``Look.random(seed)`` on ``oblique``, or a condition of
:mod:`service.synthetic.conditions`), both views are rendered and tracked by :class:`mono_core.tracker.SutureTracker`
alone (no stereo). Each tracked marker centre is compared with the image centre of its band: the midpoint of the
projections of the band's two 3D ends (the perspective shift of an oblique band is thus not counted as an error;
``stereo.geometry.band_centre_correction`` handles it). The along-thread error ``e[t, k]`` (px) of marker ``k`` in
frame ``t`` is split into

- ``const``: the per-marker mean over the frames (the tare removes it), RMS over the markers;
- ``drift``: the per-marker running mean (``--smooth`` frames) minus the constant: slow, does not cancel under the
  tare (perspective, shape-dependent bias);
- ``jitter``: the rest (frame to frame);

each after removing the frame's mean over its markers (a common shift along the thread does not change a length).
``sigma``: the median ``sigma_px`` the tracker reports (with its excess noise); ``jit/sig``: the jitter over it (1:
honest). ``scale``: the RMS over the frames of the apparent strain of the view (the slope of ``e`` against the
marker abscissa; its mean removed, as by the tare), % - what a view's localisation alone does to the strain; split
into its slow and fast parts (running mean). Figures are printed (not a test).

Usage: ``./dev run python bench/bench_mono_precision.py --scale 1 --frames 40 --only random0,random1,defocus``
"""

from __future__ import annotations

import argparse
import collections
import logging
import time
from pathlib import Path

import cv2
import numpy as np


def band_centres_px(sc, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) image centres of the marker bands in the left and right views: the midpoints of their projected
    ends."""
    u = np.asarray(sc.spec.u_markers_mm, dtype=np.float64)
    half = 0.5 * sc.spec.marker_length_mm
    a = sc.material_points_mm(frame, u - half)
    b = sc.material_points_mm(frame, u + half)
    (al, ar), (bl, br) = sc.rig.project(a), sc.rig.project(b)
    return 0.5 * (al + bl), 0.5 * (ar + br)


def smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Running mean along axis 0 over ``n`` frames, NaN-aware (NaN where no sample)."""
    m = np.isfinite(x)
    v = np.where(m, x, 0.0)
    k = np.ones(n)
    num = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, v)
    den = np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, m.astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den >= max(2, n // 3), num / den, np.nan)


def decompose(e: np.ndarray, s: np.ndarray, sig: np.ndarray, n_smooth: int) -> dict:
    """Split the along-thread errors ``e`` (T, N) (NaN: not measured) at abscissae ``s`` (T, N)."""
    ec = e - np.nanmean(e, axis=1, keepdims=True)
    const = np.nanmean(ec, axis=0)
    sm = smooth(ec, n_smooth)
    drift = sm - const[None, :]
    jit = ec - sm
    # apparent strain of the view per frame: slope of e against s (least squares), relative to px per px
    slope = np.full(e.shape[0], np.nan)
    for t in range(e.shape[0]):
        m = np.isfinite(e[t]) & np.isfinite(s[t])
        if m.sum() >= 2:
            ss = s[t, m] - s[t, m].mean()
            slope[t] = float(ss @ (e[t, m] - e[t, m].mean()) / (ss @ ss))
    slope = slope - np.nanmean(slope)
    ssm = smooth(slope[:, None], n_smooth)[:, 0]

    def rms(x):
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")

    return dict(const=rms(const - np.nanmean(const)), drift=rms(drift), jitter=rms(jit),
                sigma=float(np.nanmedian(sig)), scale=100 * rms(slope), scale_slow=100 * rms(ssm),
                scale_fast=100 * rms(slope - ssm), per_marker_const=const, measured=float(np.mean(np.isfinite(e))))


def scenario(name: str, scale: float, frames: int):
    from service.synthetic.evaluate import make_scenario
    from service.synthetic.look import Look

    if name.startswith("random"):
        seed = int(name[6:] or 0)
        return make_scenario("random", seed=seed, n_frames=frames, scale=scale, look=Look.random(seed)), None
    if name == "default":
        return make_scenario("oblique", n_frames=frames, scale=scale), None
    if name == "compress":
        return make_scenario("compress", n_frames=frames, scale=scale), 20
    return make_scenario(name, n_frames=frames, scale=scale), None


def frames_of(name: str, sc, jpeg_q: int | None, scale: float, cache: str | None):
    """The (left, right) images of every frame of ``sc``; cached as one .npy per view under ``cache`` if given."""
    from service.synthetic.render import render_view

    path = None if cache is None else Path(cache) / f"{name}_x{scale:g}_n{sc.n_frames}.npy"
    if path is not None and path.exists():
        arr = np.load(path, mmap_mode="r")
        for i in range(arr.shape[0]):
            yield arr[i, 0], arr[i, 1]
        return
    keep = []
    for i in range(sc.n_frames):
        pair = []
        for v in ("left", "right"):
            img = render_view(sc, i, v)
            if jpeg_q is not None:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_q])
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            pair.append(img)
        if path is not None:
            keep.append(np.stack(pair))
        yield pair[0], pair[1]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, np.stack(keep))


def run(name: str, *, scale: float, frames: int, n_smooth: int, config=None, cache: str | None = None) -> dict:
    from mono_core.tracker import SutureTracker, TrackerConfig

    sc, jpeg_q = scenario(name, scale, frames)
    cfg = config or TrackerConfig()
    out = {}
    views = ("left", "right")
    trk = {v: SutureTracker(cfg) for v in views}
    n = sc.spec.n_markers
    E = {v: np.full((sc.n_frames, n), np.nan) for v in views}
    S = {v: np.full((sc.n_frames, n), np.nan) for v in views}
    SG = {v: np.full((sc.n_frames, n), np.nan) for v in views}
    EX = {v: [] for v in views}
    statuses = {v: collections.Counter() for v in views}
    reasons = {v: collections.Counter() for v in views}
    t_track = 0.0
    for i, pair in enumerate(frames_of(name, sc, jpeg_q, scale, cache)):
        truth = dict(zip(views, band_centres_px(sc, i)))
        for v, img in zip(views, pair):
            t0 = time.perf_counter()
            o = trk[v].update(img)
            t_track += time.perf_counter() - t0
            statuses[v][o.status] += 1
            if o.status != "ok":
                reasons[v][o.reason[:60]] += 1
                continue
            u = o.direction_px
            q = truth[v][o.marker_ids]
            E[v][i, o.marker_ids] = (o.markers_px - q) @ u
            S[v][i, o.marker_ids] = (q - truth[v][0]) @ u
            SG[v][i, o.marker_ids] = o.sigma_px
            EX[v].append(o.excess_sigma_px)
    for v in views:
        d = decompose(E[v][10:], S[v][10:], SG[v][10:], n_smooth)
        d.update(statuses=dict(statuses[v]), reasons=reasons[v].most_common(2),
                 excess=float(np.nanmedian(EX[v])) if EX[v] else float("nan"))
        out[v] = d
    out["track_ms"] = 1e3 * t_track / (2 * sc.n_frames)
    out["look"] = sc.look.describe() if sc.look is not None else "default look"
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="random0,random1,random2,defocus,motion_blur,compress,default")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--smooth", type=int, default=9, help="frames of the running mean (drift vs jitter)")
    ap.add_argument("--cache", default=None, help="directory to cache the rendered frames in (.npy)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    print(f"scale {args.scale}, {args.frames} frames (first 10 left out), running mean {args.smooth} frames; px, "
          f"scale in % strain")
    print(f"{'row':12s} {'view':5s} {'meas':>5s} {'const':>6s} {'drift':>6s} {'jitter':>6s} {'sigma':>6s} "
          f"{'jit/sig':>7s} {'excess':>6s} {'scale':>6s} {'slow':>6s} {'fast':>6s}  per-marker const / statuses")
    for name in args.only.split(","):
        r = run(name, scale=args.scale, frames=args.frames, n_smooth=args.smooth, cache=args.cache)
        for v in ("left", "right"):
            d = r[v]
            print(f"{name:12s} {v:5s} {d['measured']:5.0%} {d['const']:6.3f} {d['drift']:6.3f} {d['jitter']:6.3f} "
                  f"{d['sigma']:6.3f} {d['jitter'] / d['sigma']:7.2f} {d['excess']:6.3f} "
                  f"{d['scale']:6.3f} {d['scale_slow']:6.3f} "
                  f"{d['scale_fast']:6.3f}  {np.array2string(d['per_marker_const'], precision=2)} "
                  f"{d['statuses']} {d['reasons']}")
        print(f"{'':12s} {r['look']}; tracking {r['track_ms']:.1f} ms/view", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
