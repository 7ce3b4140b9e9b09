"""The excess localisation noise estimated from the data (mono_core.noise) makes sigma_px honest on looks the
dip fit's noise propagation does not model (compression), without a per-look constant.

The estimator's constants (difference orders, lag, clip, window) were chosen on full-size ``oblique``/``rigid``
scenes (seed 1) and small ``oblique`` ones under JPEG (seeds 33, 45); these tests use other seeds (21, 57, 68).
Against the image centre of each rendered band (the tracker's target):
the RMS of error / sigma_px of ~150 markers is 1 +- ~0.06 for honest sigmas; the bounds leave room for the
estimator's own scatter over a 60-frame window.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mono_core.noise import SCALE_MIN, ExcessNoise
from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import render_frame


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _z_scores(sc, frames, op, config: TrackerConfig, skip: int = 20):
    spec = sc.spec
    trk = SutureTracker(config)
    z, excess = [], []
    for i, fr in enumerate(frames):
        obs = trk.update(op(fr.left))
        assert obs.ok, (i, obs.reason)
        if i < skip:  # the window fills
            continue
        h = spec.marker_length_mm / 2
        qa = sc.rig.project(sc.material_points_mm(i, spec.u_markers_mm - h))[0]
        qb = sc.rig.project(sc.material_points_mm(i, spec.u_markers_mm + h))[0]
        band = 0.5 * (qa + qb)[obs.marker_ids]
        z.append(((obs.markers_px - band) @ obs.direction_px) / obs.sigma_px)
        excess.append(obs.excess_sigma_px)
    return np.concatenate(z), np.asarray(excess)


def test_excess_noise_estimator_recovers_a_known_excess():
    rng = np.random.default_rng(3)
    ids = np.arange(5)
    k = ids.astype(float)
    for true_e in (0.0, 0.01, 0.03):
        en = ExcessNoise(60)
        for t in range(80):
            s = (90.0 * k + 3.0 * t) / (0.05 * k + 1.0) + rng.normal(0.0, np.hypot(0.02, true_e), 5)
            est = en.update(ids, s, np.full(5, 0.02))
        # 60 frames x 5 markers: the estimate of the total variance is good to ~10 %
        assert abs(np.hypot(0.02, est) / np.hypot(0.02, true_e) - 1.0) < 0.15, (true_e, est)


@pytest.mark.parametrize("seed", [57, 68])
def test_sigma_is_honest_under_jpeg_compression(make_scene, seed):
    sc = make_scene("oblique", n_frames=60, fps=30.0, seed=seed)
    frames = [render_frame(sc, i) for i in range(sc.n_frames)]
    z, excess = _z_scores(sc, frames, lambda im: _jpeg(im, 25), TrackerConfig())
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.75 < rms < 1.3, rms
    assert np.mean(np.abs(z) < 2.0) >= 0.88
    assert np.max(excess) > 0.0  # compression is seen
    # without the data's excess the propagated sigma alone is too small here
    z0, _ = _z_scores(sc, frames, lambda im: _jpeg(im, 25), TrackerConfig(noise_window=0))
    assert np.sqrt(np.mean(z0 ** 2)) > rms


def test_clean_look_gets_little_excess(make_scene):
    sc = make_scene("oblique", n_frames=60, fps=30.0, seed=21)
    frames = [render_frame(sc, i) for i in range(sc.n_frames)]
    z, excess = _z_scores(sc, frames, lambda im: im, TrackerConfig())
    assert 0.7 < np.sqrt(np.mean(z ** 2)) < 1.3
    assert np.nanmax(excess) < 0.02  # px; the clean look's sigma_px is ~0.011 px


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5, 8])
def test_sigma_follows_the_jitter_on_random_looks(seed):
    """Random looks (braid, stripe, ragged ends): the propagated sigma is up to 4x the markers' jitter (their
    spatial texture moves with the thread); the data's scale (mono_core.noise.ExcessNoise.scale) brings it to
    the jitter. The scale's floor and the estimator were checked on looks 0-2 and the conditions
    (bench/bench_mono_precision.py); these are other looks. The per-marker constant (what the tare removes) is
    taken out of the errors first."""
    from service.synthetic.evaluate import make_scenario
    from service.synthetic.render import render_view

    sc = make_scenario("random", seed=seed, n_frames=70)
    errs, sig, sig0, ids = [], [], [], None
    trk, trk0 = SutureTracker(TrackerConfig(noise_scale_min=SCALE_MIN)), SutureTracker(TrackerConfig(noise_window=0))
    h = sc.spec.marker_length_mm / 2
    for i in range(sc.n_frames):
        img = render_view(sc, i, "left")
        obs, obs0 = trk.update(img), trk0.update(img)
        assert obs.ok and obs0.ok and obs.marker_ids.size >= 4, (i, obs.reason)
        if i == 0:
            ids = obs.marker_ids
        assert np.array_equal(obs.marker_ids, ids) and np.array_equal(obs0.marker_ids, ids)
        if i < 20:  # the window fills
            continue
        qa = sc.rig.project(sc.material_points_mm(i, sc.spec.u_markers_mm - h))[0]
        qb = sc.rig.project(sc.material_points_mm(i, sc.spec.u_markers_mm + h))[0]
        e = (obs.markers_px - 0.5 * (qa + qb)[ids]) @ obs.direction_px
        errs.append(e - e.mean())  # a common shift along the thread is no length
        sig.append(obs.sigma_px)
        sig0.append(obs0.sigma_px)
    e = np.asarray(errs)
    e -= e.mean(axis=0)  # the tare
    s, s0 = np.asarray(sig), np.asarray(sig0)
    assert np.median(s) < 0.8 * np.median(s0)  # the propagated sigma was too large
    rms = float(np.sqrt(np.mean((e / s) ** 2)))
    assert 0.6 < rms < 1.6, rms
