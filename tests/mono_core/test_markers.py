import numpy as np
import pytest
from scipy.special import erf

from mono_core.errors import InputError
from mono_core.markers import (dark_runs, dip_template, dip_templates, local_maxima, ncc, ncc_at, profile_noise,
                               subpixel_centroid,
                               subpixel_fit, subpixel_quadratic5)


def dip_profile(x, centres, *, length, blur, light=200.0, depth=120.0):
    """Light thread with dark blurred-box markers, analytic (exact centres)."""
    p = np.full(x.shape, light)
    sg = blur * np.sqrt(2.0)
    for c in centres:
        p -= depth * 0.5 * (erf((x - c + length / 2) / sg) - erf((x - c - length / 2) / sg))
    return p


def test_ncc_is_one_on_the_template_and_gain_offset_invariant():
    t = dip_template(12.0, blur_sigma_px=1.0)
    prof = np.concatenate([np.full(30, 1.0), t, np.full(30, 1.0)])
    r = ncc(prof, t)
    assert int(np.argmax(r)) == 30
    assert r[30] == pytest.approx(1.0, abs=1e-12)
    r2 = ncc(3.0 * prof + 40.0, t)
    np.testing.assert_allclose(r2, r, atol=1e-9)
    assert np.all(np.abs(r) <= 1.0 + 1e-12)
    assert np.all(ncc(np.full(100, 7.0), t) == 0.0)  # flat: no correlation, no NaN


def test_template_rejects_bad_length():
    with pytest.raises(InputError, match="length_px"):
        dip_template(0.0)


def test_local_maxima_separation():
    r = np.zeros(100)
    r[[10, 13, 50, 90]] = [0.9, 0.8, 0.95, 0.5]
    np.testing.assert_array_equal(local_maxima(r, min_value=0.6, min_separation=5), [10, 50])


def test_quadratic5_is_exact_on_a_parabola():
    x = np.arange(40, dtype=float)
    for v in (11.3, 20.0, 25.77):
        r = 1.0 - 0.01 * (x - v) ** 2
        k = np.array([int(round(v))])
        assert subpixel_quadratic5(r, k)[0] == pytest.approx(v, abs=1e-9)
    # not a maximum -> NaN, never a made-up value
    assert np.isnan(subpixel_quadratic5(0.01 * (x - 20.0) ** 2, np.array([20]))[0])


@pytest.mark.parametrize("length,blur", [(8.0, 0.8), (17.0, 1.2), (27.0, 0.9)])
def test_estimators_without_noise(length, blur):
    rng = np.random.default_rng(1)
    x = np.arange(400, dtype=float)
    c_true = 60.0 + np.arange(5) * 70.0 + rng.uniform(-0.5, 0.5, 5)
    p = dip_profile(x, c_true, length=length, blur=blur)
    start = np.rint(c_true)
    c_fit, depth, _, _ = subpixel_fit(p, start, length_px=length, blur_px=1.0)
    c_cen, _, _ = subpixel_centroid(p, start, length_px=length)
    # model blur differs from the true blur: symmetry keeps both unbiased to far below 0.01 px
    np.testing.assert_allclose(c_fit, c_true, atol=2e-3)
    np.testing.assert_allclose(c_cen, c_true, atol=2e-3)
    np.testing.assert_allclose(depth, 120.0, rtol=0.1)
    t = dip_template(length, blur_sigma_px=1.0)
    r = ncc(p, t)
    k = np.rint(c_true).astype(int) - t.size // 2
    q5 = subpixel_quadratic5(r, k) + t.size // 2
    np.testing.assert_allclose(q5, c_true, atol=0.1)  # the paper's estimator: biased, but within 0.1 px


@pytest.mark.parametrize("noise", [1.0, 3.0])
def test_fit_sigma_is_honest(noise):
    """The fit's predicted 1-sigma (unit * profile noise) matches the actual scatter, and it beats eq. 3."""
    rng = np.random.default_rng(2)
    length, blur = 14.0, 1.0
    x = np.arange(240, dtype=float)
    n_trials = 300
    err_fit, err_q5, sig = [], [], []
    t = dip_template(length, blur_sigma_px=1.0)
    for _ in range(n_trials):
        c_true = np.array([60.0, 120.0, 180.0]) + rng.uniform(-0.5, 0.5, 3)
        p = dip_profile(x, c_true, length=length, blur=blur) + noise * rng.standard_normal(x.size)
        start = np.rint(c_true)
        c, _, unit, _ = subpixel_fit(p, start, length_px=length)
        excl = np.zeros(x.size, bool)
        for cc in c_true:
            excl[int(cc - 12): int(cc + 13)] = True
        est_noise = profile_noise(p, exclude=excl)
        sig.append(unit * est_noise)
        err_fit.append(c - c_true)
        k = start.astype(int) - t.size // 2
        err_q5.append(subpixel_quadratic5(ncc(p, t), k) + t.size // 2 - c_true)
    err_fit, sig = np.concatenate(err_fit), np.concatenate(sig)
    rms_fit = float(np.sqrt(np.mean(err_fit ** 2)))
    rms_q5 = float(np.sqrt(np.nanmean(np.concatenate(err_q5) ** 2)))
    ratio = rms_fit / float(np.sqrt(np.mean(sig ** 2)))
    # 900 samples: the RMS is known to ~ +-5 %; the noise estimate adds a little: accept 0.8 .. 1.25
    assert 0.8 < ratio < 1.25, ratio
    # Cramer-Rao bound for two Gaussian-blurred edges of depth 120: sigma_c = noise / sqrt(sum m'^2)
    g = 120.0 * np.exp(-0.5 * (np.arange(-10, 11) / blur) ** 2) / (blur * np.sqrt(2 * np.pi))
    crlb = noise / np.sqrt(2 * np.sum(g ** 2))
    assert rms_fit < 1.35 * crlb
    assert rms_fit < rms_q5


def test_profile_noise_long_run_sigma():
    rng = np.random.default_rng(4)
    e = rng.standard_normal(20001) * 2.0
    assert profile_noise(e) == pytest.approx(2.0, rel=0.06)
    # bilinear-like smoothing (weights 0.5, 0.5): per-sample sd 1.41, long-run sd 2.0
    sm = 0.5 * (e[1:] + e[:-1])
    assert profile_noise(sm) == pytest.approx(2.0, rel=0.1)


def test_dark_runs_lengths():
    x = np.arange(300, dtype=float)
    p = dip_profile(x, [50.3, 150.0, 250.6], length=16.0, blur=1.0)
    c, lengths, light, dark = dark_runs(p, 0, p.size)
    np.testing.assert_allclose(c, [50.3, 150.0, 250.6], atol=0.05)
    np.testing.assert_allclose(lengths, 16.0, atol=0.1)


def test_fit_recovers_per_marker_lengths():
    """Foreshortened markers (perspective): lengths 10..18 px from one start length; centres stay exact."""
    x = np.arange(400, dtype=float)
    c_true = np.array([60.3, 160.7, 260.1, 340.5])
    lengths = np.array([10.0, 13.0, 16.0, 18.0])
    p = np.full(x.shape, 200.0)
    for c, L in zip(c_true, lengths):
        p -= dip_profile(x, [c], length=L, blur=1.0, light=0.0, depth=-120.0)
    c, depth, _, L = subpixel_fit(p, np.rint(c_true), length_px=14.0, blur_px=1.0, iterations=5)
    np.testing.assert_allclose(c, c_true, atol=2e-3)
    np.testing.assert_allclose(L, lengths, atol=0.05)
    np.testing.assert_allclose(depth, 120.0, rtol=0.02)


def test_ncc_at_matches_ncc_and_per_row_templates():
    rng = np.random.default_rng(11)
    x = np.arange(300, dtype=float)
    p = dip_profile(x, [80.0, 200.0], length=12.0, blur=1.0) + rng.standard_normal(x.size)
    t = dip_template(12.0)
    r = ncc(p, t)
    k = np.array([[60, 61, 62], [180, 181, 190]])
    np.testing.assert_allclose(ncc_at(p, t, k), r[k], atol=1e-12)
    T = dip_templates(np.array([12.0, 12.0]), t.size)
    np.testing.assert_allclose(T[0], t, atol=1e-12)
    np.testing.assert_allclose(ncc_at(p, T, k), r[k], atol=1e-12)


def test_fit_residual_flags_clutter():
    """Where the dip model does not fit (clutter on the thread), the residual RMS exceeds the noise."""
    rng = np.random.default_rng(12)
    x = np.arange(300, dtype=float)
    c_true = np.array([80.0, 200.0])
    p = dip_profile(x, c_true, length=14.0, blur=1.0) + 1.0 * rng.standard_normal(x.size)
    p[190:212] += 6.0 * np.sin(np.arange(22) * 1.3)  # structured clutter on the second marker
    c, _, unit, _, resid = subpixel_fit(p, c_true, length_px=14.0, return_residual=True)
    assert resid[0] == pytest.approx(1.0, rel=0.35)
    assert resid[1] > 3.0
