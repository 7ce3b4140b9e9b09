"""The per-camera tracker under image conditions, end to end through the stereo estimator (issue 10, mono half).

Rendered stereo scenes (``oblique``, ``rigid``; cached as PNG pairs in ``/tmp/mono_cache`` by
``--render``) are perturbed by simple image operations - defocus (Gaussian blur), motion blur (a line kernel),
exposure steps (gain 0.6-1.4 and gamma every 20 frames), JPEG compression, extra noise, an instrument disc sweeping
along the suture (occluding 1-2 markers at a time, both views), the end markers leaving one view (a black band
sliding in) - then both trackers and ``stereo.estimator.StereoStrainEstimator`` on the true rig (``model_sigma_px``
0: the tracker's own ``sigma_px``, which holds the excess noise estimated from the data, is the only per-marker
sigma) measure them. Per condition: frames, coverage (ok / frames after the tare), RMSE and max error over the ok
frames, ``wrong_ok`` (ok frames off by > 0.2 % strain), fraction within 2 and beyond 4 strain_sigma, the mean
excess sigma of the left tracker, and the statuses. Figures are printed (not a test).

Usage: ``.venv/bin/python bench/bench_mono_conditions.py [--scene oblique_s1_f15] [--conditions a,b] [--base DIR]``
(``--base DIR``: import ``mono_core`` from DIR instead, e.g. an exported older release, for the same table).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

CACHE = Path("/tmp/mono_cache")


def perturb(name: str, i: int, img: np.ndarray, rng: np.random.Generator, truth: dict) -> np.ndarray:
    """Condition ``name`` applied to the side-by-side frame ``img`` (frame ``i``)."""
    if name == "default":
        return img
    if name == "defocus":
        return cv2.GaussianBlur(img, (0, 0), 1.6)
    if name == "motion_blur":
        k = np.zeros((9, 9), np.float32)
        cv2.line(k, (0, 2), (8, 6), 1.0, 1)
        return cv2.filter2D(img, -1, k / k.sum())
    if name == "exposure":
        step = i // 20
        gain = (1.0, 0.6, 1.4, 0.8, 1.2, 0.7)[step % 6]
        gamma = (1.0, 1.2, 0.85, 1.0, 0.9, 1.15)[step % 6]
        lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma * gain, 0, 255).astype(np.uint8)
        return cv2.LUT(img, lut)
    if name == "jpeg":
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 35])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if name == "noise":
        return np.clip(img + rng.normal(0, 6.0, img.shape), 0, 255).astype(np.uint8)
    if name == "occlusion":
        out = img.copy()
        w = img.shape[1] // 2
        ph = (i % 60) / 60.0  # the disc sweeps the suture every 2 s (at 30 fps)
        for v, key in ((0, "markers_px_left"), (1, "markers_px_right")):
            m = np.asarray(truth[key], dtype=float)
            p = m[0] + ph * 1.2 * (m[-1] - m[0]) - 0.1 * (m[-1] - m[0])
            gap = np.linalg.norm(m[1] - m[0])
            cv2.circle(out, (int(p[0]) + v * w, int(p[1])), int(0.45 * gap), (150, 150, 155), -1, cv2.LINE_AA)
        return out
    if name == "leave_view":
        out = img.copy()
        w = img.shape[1] // 2
        m = np.asarray(truth["markers_px_left"], dtype=float)
        ph = 0.5 * (1.0 - np.cos(2.0 * np.pi * i / 90.0))  # in and out every 3 s
        x_first = m[:, 0].min()
        edge = int(ph * (x_first + 0.3 * (m[:, 0].max() - x_first)))
        out[:, :edge] = 0  # the left view's border slides over the first markers
        return out
    raise ValueError(name)


CONDITIONS = ("default", "defocus", "motion_blur", "exposure", "jpeg", "noise", "occlusion", "leave_view")


def run(scene: str, condition: str, *, model_sigma_px: float, frames: int | None) -> dict:
    from mono_core.tracker import SutureTracker
    from service.synthetic import preset
    from stereo.estimator import StereoStrainEstimator
    from stereo.rig import Rig

    d = CACHE / scene
    truth = json.loads((d / "truth.json").read_text())
    n = len(truth) if frames is None else min(frames, len(truth))
    sc = preset(scene.split("_")[0])
    with tempfile.TemporaryDirectory(dir="/tmp") as td:
        sc.rig.write_cameramodels(td)
        rig = Rig.load(Path(td))
    est = StereoStrainEstimator(rig, tare_frames=10, model_sigma_px=model_sigma_px)
    tl, tr = SutureTracker(), SutureTracker()
    rng = np.random.default_rng(5)
    errs, sig, statuses, excess = [], [], collections.Counter(), []
    reasons = collections.Counter()
    after_tare = 0
    for i in range(n):
        img = cv2.imread(str(d / f"{i:04d}.png"))
        img = perturb(condition, i, img, rng, truth[i])
        w = img.shape[1] // 2
        ol, orr = tl.update(img[:, :w]), tr.update(img[:, w:])
        ex = getattr(ol, "excess_sigma_px", float("nan"))  # an older mono_core (--base) has none
        if np.isfinite(ex):
            excess.append(ex)
        m = est.update(ol, orr, i / 30.0)
        statuses[m.status] += 1
        if m.status != "tare":
            after_tare += 1
        if m.status == "ok":
            errs.append(m.strain - truth[i]["strain"])
            sig.append(m.strain_sigma)
        elif m.status != "tare":
            reasons[m.reason[:70]] += 1
    e, s = np.asarray(errs), np.asarray(sig)
    res = dict(scene=scene, condition=condition, frames=n, ok=int(e.size),
               coverage=e.size / max(after_tare, 1),
               rmse=float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan"),
               max=float(np.abs(e).max()) if e.size else float("nan"),
               wrong_ok=int(np.sum(np.abs(e) > 0.002)),
               within2=float(np.mean(np.abs(e) < 2 * s)) if e.size else float("nan"),
               beyond4=float(np.mean(np.abs(e) > 4 * s)) if e.size else float("nan"),
               excess=float(np.mean(excess)) if excess else float("nan"),
               statuses=dict(statuses), reasons=reasons.most_common(3))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", action="append", help="cached scene(s) (default: every one in /tmp/mono_cache)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--model-sigma-px", type=float, default=0.0)
    ap.add_argument("--base", default=None, help="import mono_core from this directory")
    ap.add_argument("--render", nargs=4, metavar=("PRESET", "SEED", "FPS", "FRAMES"),
                    help="render a scene into the cache first")
    args = ap.parse_args()
    if args.base:
        sys.path.insert(0, args.base)
    logging.basicConfig(level=logging.ERROR)
    if args.render:
        from service.synthetic import preset, render_frame
        name, seed, fps, nf = args.render
        sc = preset(name, seed=int(seed), fps=float(fps))
        d = CACHE / f"{name}_s{seed}_f{int(float(fps))}"
        d.mkdir(parents=True, exist_ok=True)
        tr = []
        for i in range(min(int(nf), sc.n_frames)):
            fr = render_frame(sc, i)
            cv2.imwrite(str(d / f"{i:04d}.png"), np.concatenate([fr.left, fr.right], axis=1))
            tr.append(fr.truth.to_dict())
        (d / "truth.json").write_text(json.dumps(tr))
    import mono_core
    print(f"mono_core from {Path(mono_core.__file__).parent}; model_sigma_px {args.model_sigma_px}")
    scenes = args.scene or sorted(p.name for p in CACHE.iterdir() if (p / "truth.json").exists())
    print(f"{'scene':16s} {'condition':12s} {'frames':>6s} {'cover':>6s} {'RMSE %':>7s} {'max %':>7s} "
          f"{'wrong':>5s} {'in2s':>5s} {'>4s':>5s} {'excess':>7s}  statuses / reasons")
    for scene in scenes:
        for cond in args.conditions.split(","):
            r = run(scene, cond, model_sigma_px=args.model_sigma_px, frames=args.frames)
            print(f"{scene:16s} {cond:12s} {r['frames']:6d} {r['coverage']:6.1%} {100 * r['rmse']:7.4f} "
                  f"{100 * r['max']:7.4f} {r['wrong_ok']:5d} {r['within2']:5.0%} {r['beyond4']:5.1%} "
                  f"{r['excess']:7.4f}  {r['statuses']} {r['reasons']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
