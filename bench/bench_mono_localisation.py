"""Marker centre localisation error vs ground truth: the paper's eq. 3 (``quadratic5``) vs ``fit`` (default)
and ``centroid``, for noise 0-5 grey levels, thread width 3-10 px, high and low marker contrast.

Scene: the ``paper`` preset (suture perpendicular to the optical axis, 60 mm, 1280x1024, f 1100 px) rendered
*without lens distortion* so that the projected 3D marker centre is exactly the centre of the marker's image
(with distortion or an oblique suture the two differ by up to ~0.02-0.05 px: a property of the scene, not
of the estimator). Error = along-line distance between the tracked and the true centre, px, over all markers
of ``--frames`` still frames (independent noise per frame). Goal: <= 0.03 px RMS at noise 2.5, width 6 px.

Usage: ``.venv/bin/python bench/bench_mono_localisation.py [--frames N]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import SyntheticRig, preset, render_frame

METHODS = ("quadratic5", "fit", "centroid")
F_PX, DEPTH_MM = 1100.0, 60.0
CONTRAST = {"high": (40.0, 30.0, 25.0), "low": (120.0, 68.0, 34.0)}  # marker BGR; thread (175, 95, 45)


def run(noise: float, width_px: float, contrast: str, frames: int, seed: int) -> dict[str, tuple[float, float, int]]:
    rig = SyntheticRig.endoscope(dist=(0.0, 0.0, 0.0, 0.0, 0.0))
    sc = preset("paper", rig=rig, n_frames=frames, noise_grey=noise, diameter_mm=width_px * DEPTH_MM / F_PX,
                marker_bgr=CONTRAST[contrast], seed=seed)
    rendered = [render_frame(sc, i) for i in range(frames)]
    out = {}
    for m in METHODS:
        trk = SutureTracker(TrackerConfig(subpixel=m))
        errs, sig, n_bad = [], [], 0
        for fr in rendered:
            obs = trk.update(fr.left)
            if not obs.ok:
                n_bad += 1
                continue
            d = obs.markers_px - fr.truth.markers_px_left[obs.marker_ids]
            errs.append(d @ obs.direction_px)
            sig.append(obs.sigma_px)
        e = np.concatenate(errs) if errs else np.array([np.nan])
        s = np.concatenate(sig) if sig else np.array([np.nan])
        out[m] = (float(np.sqrt(np.mean(e ** 2))), float(np.sqrt(np.mean(s ** 2))), n_bad)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--noise", type=float, nargs="*", default=[0.0, 1.0, 2.5, 5.0])
    ap.add_argument("--width", type=float, nargs="*", default=[3.0, 6.0, 10.0])
    args = ap.parse_args()
    t0 = time.perf_counter()
    print("marker centre RMS error along the suture, px (sigma = RMS of the reported sigma_px; "
          "'bad' = frames not ok)")
    print(f"{'contrast':8s} {'width':>5s} {'noise':>5s} | " + " | ".join(f"{m:>10s} rms" for m in METHODS)
          + f" | {'fit sigma':>9s} | {'q5/fit':>6s} | bad")
    goal = None
    for contrast in CONTRAST:
        for w in args.width:
            for k, n in enumerate(args.noise):
                r = run(n, w, contrast, args.frames, seed=10 + k)
                q5, fit = r["quadratic5"][0], r["fit"][0]
                bad = max(v[2] for v in r.values())
                print(f"{contrast:8s} {w:5.1f} {n:5.1f} | " + " | ".join(f"{r[m][0]:14.4f}" for m in METHODS)
                      + f" | {r['fit'][1]:9.4f} | {q5 / fit if fit > 0 else float('nan'):6.2f} | {bad}")
                if contrast == "high" and w == 6.0 and n == 2.5:
                    goal = fit
    if goal is not None:
        print(f"goal: fit RMS at noise 2.5, width 6 px, high contrast = {goal:.4f} px (goal <= 0.03 px): "
              f"{'met' if goal <= 0.03 else 'MISSED'}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
