"""Benchmark of curved sutures (issue 11): arc-length strain on the ``curved`` preset, the straight chord beside it,
and the straight presets unchanged.

Run:  .venv/bin/python bench/bench_curved.py [--frames N] [--shapes bow,s,edge] [--straight-frames N]

A. ``curved`` (bow 1.5 -> 0.15 mm at 1 %, S 1 -> 0.1 mm, a bend of radius 15 mm around an edge; oblique's motion,
   241 frames each): rendered stereo frames -> both trackers (curve model) -> the estimator (arc length), against
   the material truth (:func:`service.synthetic.curved.curve_truth`): total strain RMSE, per-segment RMSE, the
   fraction within 2 sigma, coverage (``ok`` frames of those after the tare), statuses; beside it the STRAIGHT
   CHORD strain (the 3D chord between the outermost markers over its tare mean) on the same frames, and what the
   straight-only pipeline (``TrackerConfig(curve=False)``) reports on them.
B. ``oblique`` and ``rigid``: the same frames tracked with the curve model allowed (default) and without it:
   strain RMSE and the time of both trackers + the stereo stage per pair, against decoding the side-by-side frame
   (FFV1), measured in the same run.

Strain is printed in percent (display only). Error = measured - true strain over the ``ok`` frames after the tare.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time

import cv2
import numpy as np

from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import preset, render_frame, write_scenario
from service.synthetic.curved import curve_truth
from stereo.estimator import MAX_SIGMA_STRAIN, StereoStrainEstimator
from stereo.rig import Rig


def _rig(sc) -> Rig:
    d = tempfile.mkdtemp(dir="/tmp")
    sc.rig.write_cameramodels(d)
    return Rig.load(d)


def run(sc, rig: Rig, curves: tuple[bool, ...] = (True, False)) -> list[tuple[list, float, float, float, float]]:
    """Render every frame once; for each ``TrackerConfig(curve=...)`` in ``curves``: track both views, estimate.
    Returns per config ([(measurement, frame)], median tracker time per pair, median stereo time, and the same two
    as this thread's CPU time: on the loaded shared machine the wall clock counts the waits for a core too)."""
    runs = []
    for curve in curves:
        cfg = TrackerConfig(curve=curve)
        runs.append((SutureTracker(cfg), SutureTracker(cfg), StereoStrainEstimator(rig, tare_frames=10), [], [], []))
    for i in range(sc.n_frames):
        fr = render_frame(sc, i)
        for tl, tr, est, rows, t_trk, t_st in runs:
            t0, c0 = time.perf_counter(), time.thread_time()
            ol, orr = tl.update(fr.left), tr.update(fr.right)
            t1, c1 = time.perf_counter(), time.thread_time()
            m = est.update(ol, orr, sc.t_s(i))
            t2, c2 = time.perf_counter(), time.thread_time()
            t_trk.append((t1 - t0, c1 - c0))
            t_st.append((t2 - t1, c2 - c1))
            rows.append((m, i))
    out = []
    for *_, rows, t_trk, t_st in runs:
        a, b = np.array(t_trk[1:]), np.array(t_st[12:])
        out.append((rows, float(np.median(a[:, 0])), float(np.median(b[:, 0])), float(np.median(a[:, 1])),
                    float(np.median(b[:, 1]))))
    return out


def curved_report(shape: str, n_frames: int | None) -> dict:
    sc = preset("curved", shape=shape, n_frames=n_frames)
    rig = _rig(sc)
    (rows, t_trk, t_st, c_trk, c_st), (rows0, *_) = run(sc, rig)
    statuses: dict[str, int] = {}
    err, seg_err, z, chord_err, sig = [], [], [], [], []
    after_tare = 0
    tare_chords = []
    methods: dict[str, int] = {}
    for m, i in rows:
        statuses[m.status] = statuses.get(m.status, 0) + 1
        ct = curve_truth(sc, i)
        if m.status == "tare":
            if m.chord_mm is not None:
                tare_chords.append(m.chord_mm)
            continue
        if not tare_chords:
            continue
        after_tare += 1
        if m.status != "ok":
            continue
        err.append(m.strain - ct.strain)
        sig.append(m.strain_sigma)
        z.append((m.strain - ct.strain) / m.strain_sigma)
        seg_err.extend(np.asarray(m.segment_strains, dtype=float) - ct.strain)  # uniform: every segment's
        methods[m.method] = methods.get(m.method, 0) + 1
        chord_err.append(m.chord_mm / np.mean(tare_chords) - 1.0 - ct.strain)
    st0: dict[str, int] = {}
    for m, _ in rows0:
        st0[m.status] = st0.get(m.status, 0) + 1
    rms = lambda a: float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")  # noqa: E731
    out = dict(shape=shape, frames=sc.n_frames, statuses=statuses, rmse=rms(err), seg_rmse=rms(seg_err),
               bias=float(np.mean(err)) if err else float("nan"), within2=float(np.mean(np.abs(z) < 2)) if z else 0.0,
               coverage=len(err) / max(after_tare, 1), chord_rmse=rms(chord_err),
               coverage_prod=float(np.sum(np.asarray(sig) <= MAX_SIGMA_STRAIN)) / max(after_tare, 1),
               sigma_median=float(np.median(sig)) if sig else float("nan"),
               chord_max=float(np.max(np.abs(chord_err))) if chord_err else float("nan"), straight_only=st0,
               t_trk=t_trk, t_st=t_st, c_trk=c_trk, c_st=c_st)
    print(f"\n== A. curved '{shape}' ({sc.n_frames} frames) ==")
    print(f"  statuses {statuses}; ok frames by 3D model {methods}")
    print(f"  total strain RMSE {100 * out['rmse']:.4f} % (bias {100 * out['bias']:+.4f} %), per-segment RMSE "
          f"{100 * out['seg_rmse']:.4f} %, within 2 sigma {100 * out['within2']:.1f} %, coverage "
          f"{100 * out['coverage']:.1f} % of {after_tare} frames after the tare")
    print(f"  strain_sigma median {100 * out['sigma_median']:.4f} %; coverage under the production bound "
          f"(--max-strain-sigma {100 * MAX_SIGMA_STRAIN:g} %): {100 * out['coverage_prod']:.1f} %")
    print(f"  straight chord on the same frames: RMSE {100 * out['chord_rmse']:.4f} %, worst "
          f"{100 * out['chord_max']:.4f} %")
    print(f"  straight-only pipeline (curve=False): {st0}")
    print(f"  time per pair: trackers {1e3 * t_trk:.1f} ms, stereo {1e3 * t_st:.2f} ms (CPU: {1e3 * c_trk:.2f} + "
          f"{1e3 * c_st:.2f} ms)")
    return out


def decode_time(sc, n: int = 40, codec: str = "FFV1") -> float:
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        paths = write_scenario(sc, d, layout="sbs", codec=codec, frames=range(min(n, sc.n_frames)))
        cap = cv2.VideoCapture(str(paths["video"]))
        cap.read()
        t = []
        while True:
            t0 = time.perf_counter()
            ok, _ = cap.read()
            if not ok:
                break
            t.append(time.perf_counter() - t0)
        cap.release()
    return float(np.median(t))


def straight_report(name: str, n_frames: int | None) -> None:
    sc = preset(name, n_frames=n_frames)
    rig = _rig(sc)
    dec = decode_time(sc)
    print(f"\n== B. '{name}' ({sc.n_frames} frames): curve model allowed vs straight only ==")
    for label, (rows, t_trk, t_st, c_trk, c_st) in zip(("curve allowed (default)", "straight only"), run(sc, rig)):
        err = [m.strain - sc.strain[i] for m, i in rows if m.status == "ok"]
        n_ok = len(err)
        rmse = float(np.sqrt(np.mean(np.square(err)))) if err else float("nan")
        print(f"  {label:26s} ok {n_ok}/{sc.n_frames}, strain RMSE {100 * rmse:.4f} %, trackers "
              f"{1e3 * t_trk:.2f} ms + stereo {1e3 * t_st:.2f} ms = {(t_trk + t_st) / dec:.3f}x decode "
              f"(FFV1 sbs {1e3 * dec:.2f} ms); CPU {1e3 * c_trk:.2f} + {1e3 * c_st:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="frames per curved shape (default: all, 241)")
    ap.add_argument("--shapes", default="bow,s,edge")
    ap.add_argument("--straight-frames", type=int, default=None, help="frames of oblique / rigid (default all)")
    ap.add_argument("--no-straight", action="store_true", help="skip part B")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    for shape in [s for s in args.shapes.split(",") if s]:
        curved_report(shape, args.frames)
    if not args.no_straight:
        for name in ("oblique", "rigid"):
            straight_report(name, args.straight_frames)


if __name__ == "__main__":
    main()
