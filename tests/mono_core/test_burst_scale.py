"""mono_core.noise.BurstScale: a frame's inflated sigmas narrowed to what the markers' scatter about their lattice
allows (motion blur bursts), never below the track's sharp level, 1 where the sigmas are not inflated or are
honest. Synthetic lattices (seeded): the tolerances are from the chi-square of the pooled frames."""

from __future__ import annotations

import numpy as np

from mono_core.noise import BURST_SCALE_MIN, BurstScale

IDS = np.arange(5)


def _s(t: int, rng, noise_px: float) -> np.ndarray:
    k = IDS.astype(np.float64)
    s = (150.0 * k + 300.0 + 0.5 * t) / (0.05 * k + 1.0)  # perspective lattice, sliding slowly
    pattern = np.array([0.6, -1.4, 0.3, 1.2, -0.7]) + 0.01 * t * np.array([-1.0, 1.0, 0.0, -1.0, 1.0])  # drifts
    return s + pattern + noise_px * rng.standard_normal(5)


def _run(sigma_burst: float, noise_burst: float, seed: int):
    rng = np.random.default_rng(seed)
    b = BurstScale()
    f_sharp, f_burst = [], []
    sharp = 0.01
    for t in range(40):
        f_sharp.append(b.factor(IDS, _s(t, rng, sharp), np.full(5, sharp)))
    for t in range(40, 70):
        f_burst.append(b.factor(IDS, _s(t, rng, noise_burst), np.full(5, sigma_burst)))
    return np.array(f_sharp), np.array(f_burst)


def test_sharp_frames_are_unchanged():
    f_sharp, _ = _run(0.1, 0.1, seed=11)
    assert np.all(f_sharp == 1.0)


def test_an_honest_inflated_sigma_stays():
    # the burst's errors are as large as its sigma: the factor stays near 1 (the bound is above the estimate)
    _, f = _run(0.1, 0.1, seed=12)
    assert np.median(f) >= 0.9, np.round(f, 2)
    assert f.min() >= 0.5  # 100 seeds: the smallest 0.55


def test_an_overstated_sigma_is_narrowed_but_not_below_the_scatter():
    # sigma 0.1 px, errors 0.02 px: the factor falls towards 0.2 but the narrowed sigma stays an upper bound of
    # the errors in most frames (80 % one-sided bound over 10 frames), and never below the floor
    _, f = _run(0.1, 0.02, seed=13)
    narrowed = 0.1 * f[10:]  # once 10 burst frames are pooled
    assert np.median(f) < 0.6, np.round(f, 2)
    assert np.mean(narrowed >= 0.02) >= 0.6, np.round(narrowed, 3)
    assert np.all(f >= BURST_SCALE_MIN)


def test_the_factor_never_goes_below_the_sharp_level():
    # a burst whose sigma is only 1.6x the sharp level: the narrowed sigma stays >= the sharp one
    _, f = _run(0.016, 0.001, seed=14)
    assert np.all(0.016 * f >= 0.01 - 1e-12)


def test_too_few_markers_or_bad_sigma_give_one():
    b = BurstScale()
    assert b.factor(IDS[:3], np.array([1.0, 2.0, 3.0]), np.full(3, 0.1)) == 1.0
    assert b.factor(IDS, np.arange(5.0) * 100, np.array([0.1, 0.1, np.nan, 0.1, 0.1])) == 1.0
