"""Speed of the per-camera tracker at 1280x1024 vs decoding the same frames with cv2.VideoCapture.

Writes a short MJPG video of the ``paper`` (and ``oblique``) scene to /tmp with the synthetic renderer, times
``VideoCapture.read()`` per frame, then the tracker on the decoded frames: steady tracking (median over many
updates) and a full acquisition (``reset()`` + ``update()``). Goals: tracking <= 3.3 ms (>= 300 fps) and <= 0.25x
the decode time; acquisition <= 20 ms.

Stereo pair: the ``oblique`` scene as a side-by-side 2560x1024 video (MJPG and FFV1); both trackers on the two
halves (views, not copies) plus the stereo stage (``stereo.estimator.StereoStrainEstimator`` on the true rig),
against decoding the side-by-side frame. Goal: pair <= 0.25x the sbs decode. Also the production loop (read a
frame, measure it, next), both timed in the same pass. All figures are medians of
``time.perf_counter`` around the update only; the machine is shared, so compare within one run. Figures are
printed (not a test).

Usage: ``.venv/bin/python bench/bench_mono_speed.py [--frames N] [--repeat R]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import preset, write_scenario


def decode_all(path: Path) -> tuple[list[np.ndarray], list[float]]:
    """The decoded frames (for the trackers) and the per-frame ``read()`` times of a SEPARATE pass that keeps
    no frame: keeping every frame makes each read allocate fresh memory, which measured ~2x slower than a frame
    loop's steady-state decode (5.2 vs 2.5-3.0 ms for 1280x1024 MJPG) and would flatter the ratios."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    cap = cv2.VideoCapture(str(path))
    cap.read()  # open / first-frame cost excluded
    times = []
    while True:
        t0 = time.perf_counter()
        ok, _ = cap.read()
        dt = time.perf_counter() - t0
        if not ok:
            break
        times.append(dt)
    cap.release()
    return frames, times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="frames rendered per scene")
    ap.add_argument("--repeat", type=int, default=5, help="passes over the frames for the tracking timing")
    ap.add_argument("--loop-frames", type=int, default=120, help="frames of the decode-then-measure loop")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"cv2 {cv2.__version__}, numpy {np.__version__}; cv2 threads 1")
    print(f"{'scene':8s} {'decode ms':>10s} {'track ms':>9s} {'p90':>6s} {'fps':>6s} {'track/decode':>12s} "
          f"{'acquire ms':>10s} {'p90':>6s} {'ok':>5s}")
    with tempfile.TemporaryDirectory(prefix="bench_mono_speed_", dir="/tmp") as tmp:
        for name in ("paper", "oblique"):
            sc = preset(name, n_frames=args.frames, seed=1)
            paths = write_scenario(sc, Path(tmp) / name, layout="pair", codec="MJPG", views=("left",))
            frames, dec = decode_all(paths["left"])
            trk = SutureTracker(TrackerConfig())
            trk.update(frames[0])
            track_t, n_ok, n_all = [], 0, 0
            for rep in range(args.repeat):
                for img in (frames if rep % 2 == 0 else frames[::-1]):  # ping-pong: no jump at the wrap
                    t0 = time.perf_counter()
                    obs = trk.update(img)
                    track_t.append(time.perf_counter() - t0)
                    n_ok += obs.ok
                    n_all += 1
            acq_t = []
            for img in frames:
                trk.reset()
                t0 = time.perf_counter()
                trk.update(img)
                acq_t.append(time.perf_counter() - t0)
            d, t, a = (np.median(dec) * 1e3, np.median(track_t) * 1e3, np.median(acq_t) * 1e3)
            print(f"{name:8s} {d:10.2f} {t:9.2f} {np.percentile(track_t, 90) * 1e3:6.2f} {1e3 / t:6.0f} "
                  f"{t / d:12.2f} {a:10.1f} {np.percentile(acq_t, 90) * 1e3:6.1f} {n_ok:>2d}/{n_all}")
        stereo_pair(Path(tmp), args.frames, args.repeat)
        stereo_loop(Path(tmp), args.loop_frames)
    print("goals: track <= 3.3 ms and track/decode <= 0.25; acquire <= 20 ms; pair/decode(sbs) <= 0.25 "
          "(medians; 2 shared cores)")
    return 0


def stereo_pair(tmp: Path, n_frames: int, repeat: int) -> None:
    """Both trackers on the halves of the side-by-side frame + the stereo stage vs decoding that frame."""
    from stereo.estimator import StereoStrainEstimator
    from stereo.rig import Rig

    sc = preset("oblique", n_frames=n_frames, seed=1)
    dec, frames = {}, None
    for codec in ("MJPG", "FFV1"):
        paths = write_scenario(sc, tmp / f"sbs_{codec}", layout="sbs", codec=codec)
        fr, t = decode_all(paths["video"])
        dec[codec] = float(np.median(t))
        frames = fr if frames is None else frames
    sc.rig.write_cameramodels(tmp / "rig")
    rig = Rig.load(tmp / "rig")
    W = frames[0].shape[1] // 2
    tl, tr = SutureTracker(TrackerConfig()), SutureTracker(TrackerConfig())
    est = StereoStrainEstimator(rig, tare_frames=10)
    t_trk, t_st, n_ok, n_all, k = [], [], 0, 0, 0
    for rep in range(repeat):
        for img in (frames if rep % 2 == 0 else frames[::-1]):
            left, right = img[:, :W], img[:, W:]
            t0 = time.perf_counter()
            ol, orr = tl.update(left), tr.update(right)
            t1 = time.perf_counter()
            m = est.update(ol, orr, k / sc.fps)
            t2 = time.perf_counter()
            k += 1
            if k > 12:  # after the first acquisition and the tare
                t_trk.append(t1 - t0)
                t_st.append(t2 - t1)
                n_ok += m.status == "ok"
                n_all += 1
    a, b = float(np.median(t_trk)), float(np.median(t_st))
    pair = a + b
    print(f"stereo pair (oblique, sbs {2 * W}x{frames[0].shape[0]}, {n_all} pairs, {n_ok} ok): both trackers "
          f"{a * 1e3:.2f} ms + stereo stage {b * 1e3:.2f} ms = {pair * 1e3:.2f} ms/pair ({1 / pair:.0f} pairs/s)")
    for codec, d in dec.items():
        print(f"  decode sbs {codec}: {d * 1e3:.2f} ms/frame; pair/decode = {pair / d:.2f}x (goal <= 0.25x); "
              f"trackers alone {a / d:.2f}x, stereo stage alone {b / d:.2f}x")


def stereo_loop(tmp: Path, n_frames: int) -> None:
    """The production loop, as ``measure``/``serve`` run it, on one sequence of ``n_frames`` side-by-side MJPG
    frames: (a) frames from ``service.sources.open_source`` (its reader thread decodes the next frame on the
    other core while this one is measured), (b) the same loop decoding in the caller's thread
    (``prefetch=0``), (c) the same frames decoded beforehand into memory. Each: both trackers + the stereo
    stage per frame, one pass in order; medians after the first acquisition and the tare. The decode time is
    a separate pass that keeps no frame."""
    from service.sources import Source, _open_stream, open_source
    from stereo.estimator import StereoStrainEstimator
    from stereo.rig import Rig

    sc = preset("oblique", n_frames=n_frames, seed=1)
    paths = write_scenario(sc, tmp / "loop", layout="sbs", codec="MJPG")
    sc.rig.write_cameramodels(tmp / "loop_rig")
    rig = Rig.load(tmp / "loop_rig")
    decoded, dec = decode_all(paths["video"])
    d = float(np.median(dec))
    W = decoded[0].shape[1] // 2

    def measure(frames) -> tuple[list[float], list[float], int]:
        tl, tr = SutureTracker(TrackerConfig()), SutureTracker(TrackerConfig())
        est = StereoStrainEstimator(rig, tare_frames=10)
        t_pair, t_frame, n_ok = [], [], 0
        t_prev = time.perf_counter()
        for k, (left, right) in enumerate(frames):
            t1 = time.perf_counter()
            m = est.update(tl.update(left), tr.update(right), k / sc.fps)
            t2 = time.perf_counter()
            if k >= 12:
                t_pair.append(t2 - t1)
                t_frame.append(t2 - t_prev)
                n_ok += m.status == "ok"
            t_prev = t2
        return t_pair, t_frame, n_ok

    runs, in_loop = {}, {}
    for label, prefetch in (("(a) reader thread", None), ("(b) decode in the loop", 0)):
        src = (open_source(sbs=str(paths["video"])) if prefetch is None else
               Source([_open_stream(str(paths["video"]), None)], sbs=True, realtime=False, prefetch=0))
        # the stream's own read() timed where it runs (the reader thread in (a)): the decode in the same loop
        stream, reads = src._streams[0], []
        plain_read = stream.read

        def timed_read(plain_read=plain_read, reads=reads):
            t0 = time.perf_counter()
            item = plain_read()
            reads.append(time.perf_counter() - t0)
            return item

        stream.read = timed_read
        with src:
            runs[label] = measure((fr.left, fr.right) for fr in src)
        in_loop[label] = float(np.median(reads[12:]))
    runs["(c) decoded beforehand"] = measure((img[:, :W], img[:, W:]) for img in decoded)
    print(f"production loop on one {n_frames}-frame sbs MJPG sequence (decode {d * 1e3:.2f} ms per frame in a "
          "separate pass):")
    for label, (t_pair, t_frame, n_ok) in runs.items():
        p = float(np.median(t_pair))
        rate = ("" if label.startswith("(c)") else
                f"; {1 / float(np.median(t_frame)):.0f} frames/s end to end (decode included)")
        same = ("" if label not in in_loop else
                f"; decode in this loop {in_loop[label] * 1e3:.2f} ms -> {p / in_loop[label]:.2f}x")
        print(f"  {label:24s} trackers + stereo {p * 1e3:.2f} ms (p90 {np.percentile(t_pair, 90) * 1e3:.2f}) = "
              f"{p / d:.2f}x the decode (goal <= 0.25x){same}; {n_ok}/{len(t_pair)} ok{rate}")


if __name__ == "__main__":
    raise SystemExit(main())
