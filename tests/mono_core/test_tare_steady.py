"""The tare's steadiness check and the plausible-strain rule (issue 13, items 5 and 6), shared by mono and
stereo (``mono_core.strain``). Lengths in any unit with a known per-frame Gaussian sigma; seeded."""

import numpy as np
import pytest

from mono_core.errors import InputError
from mono_core.strain import (
    PLAUSIBLE_STRAIN,
    Tare,
    VisibleStrainMeter,
    check_strain_window,
    check_tare,
    plausibility_reason,
)
from mono_core.tracker import MonoObservation

L0, SIGMA = 40.0, 0.004       # mm: a 40 mm span measured to 4 um (1e-4 strain) per frame


def _lengths(rng, n, *, ramp_from=None, rate=0.0005, outlier=None):
    """n tare lengths with noise SIGMA; a load ramp (``rate`` strain per frame) from frame ``ramp_from``."""
    x = L0 + rng.normal(0.0, SIGMA, n)
    if ramp_from is not None:
        k = np.arange(n) - ramp_from + 1
        x += L0 * rate * np.clip(k, 0, None)
    if outlier is not None:
        x[outlier] += 12 * SIGMA
    return x


def test_steady_tares_are_accepted_at_the_stated_rate():
    """Honest sigmas: each test wrongly fires with probability 4.7e-4 (3.5 sigma two-sided). Over 4000 steady
    tares of 10 frames: a good frame dropped as an outlier in ~10 x 4.7e-4 = 0.5 % of them (harmless: nine
    frames), the tare cut or rejected in < 0.2 % (measured: 0.6 % and 0.01 % over 20000)."""
    rng = np.random.default_rng(1)
    dropped = cut = 0
    for _ in range(4000):
        chk = check_tare(_lengths(rng, 10), np.full(10, SIGMA))
        dropped += chk.steady and chk.keep.sum() == 9
        cut += not chk.steady or chk.keep.sum() < 9
    assert dropped / 4000 < 0.012
    assert cut / 4000 < 0.002


@pytest.mark.parametrize("ramp_from", [5, 6, 7])
def test_a_load_starting_during_the_tare_keeps_the_frames_before_it(ramp_from):
    """The issue's case: a load ramp of 0.05 % per frame (5 sigma) starting at frame ``ramp_from`` of 10: the
    reference is the mean of the frames before, not an average over the ramp (which is off by ~0.05-0.1 %)."""
    rng = np.random.default_rng(ramp_from)
    x = _lengths(rng, 10, ramp_from=ramp_from)
    chk = check_tare(x, np.full(10, SIGMA), unit="mm")
    assert chk.steady
    k = int(chk.keep.sum())
    assert chk.keep[:k].all() and ramp_from - 1 <= k <= ramp_from + 1  # the first frames, up to the ramp
    ref = x[chk.keep].mean()
    assert abs(ref / L0 - 1) < 4 * SIGMA / L0 / np.sqrt(k)       # unbiased: within the noise of the mean
    bias = 0.0005 * np.clip(np.arange(10) - ramp_from + 1, 0, None).mean()   # of averaging all ten: 1.5e-4 ..
    assert abs(ref / L0 - 1) < bias / 2
    assert "drift" in chk.reason and "load" in chk.reason and f"first {k}" in chk.reason


def test_a_tare_on_a_ramp_is_not_steady_and_says_why():
    rng = np.random.default_rng(3)
    x = _lengths(rng, 10, ramp_from=1)
    chk = check_tare(x, np.full(10, SIGMA), unit="mm")
    assert not chk.steady and not chk.keep.any()
    assert chk.reason.startswith("tare not steady: lengths spread") and "trend" in chk.reason


def test_one_highlight_frame_is_dropped_not_the_tare():
    rng = np.random.default_rng(4)
    x = _lengths(rng, 10, outlier=3)
    chk = check_tare(x, np.full(10, SIGMA), unit="mm")
    assert chk.steady and chk.keep.sum() == 9 and not chk.keep[3]
    assert "tare frame 4/10 dropped" in chk.reason
    assert abs(x[chk.keep].mean() - L0) < 4 * SIGMA / 3


def test_the_noise_is_each_frames_own():
    """The same scatter is steady for frames that say they are noisy and not for frames that say they are
    precise: the test uses the propagated sigmas, not a fixed tolerance."""
    rng = np.random.default_rng(5)
    x = L0 + rng.normal(0.0, 0.02, 10)
    assert check_tare(x, np.full(10, 0.02)).steady
    assert not check_tare(x, np.full(10, 0.002)).steady
    with pytest.raises(InputError, match="sigmas"):
        check_tare(x, np.zeros(10))


def test_tare_class_collects_on_until_steady():
    """Mono's Tare with sigmas: a ramp through the first frames is not taken; the tare slides on until ten
    consecutive frames agree (a hold), and says why meanwhile."""
    rng = np.random.default_rng(6)
    t = Tare(n_frames=10, unit="px")
    ramp = L0 * (1 + 0.0005 * np.minimum(np.arange(30), 12)) + rng.normal(0, SIGMA, 30)  # ramp, then a hold
    ready_at = None
    for i, v in enumerate(ramp):
        if t.add(float(v), sigma=SIGMA):
            ready_at = i
            break
        if i >= 9:
            assert "tare not steady" in t.note or "drift" in t.note
    assert ready_at is not None and ready_at >= 12
    assert t.reference_length == pytest.approx(L0 * 1.006, abs=4 * SIGMA)


def test_plausibility_reason_names_reference_and_length():
    assert plausibility_reason(0.004, length=40.16, reference=40.0, unit="mm", given=True) is None
    why = plausibility_reason(9.0, length=40.0, reference=4.0, unit="mm", given=True)
    assert "given reference length 4 mm" in why and "measured length 40 mm" in why and "+900 %" in why
    assert "-5 % .. +30 %" in why
    why = plausibility_reason(-0.9, length=40.0, reference=400.0, unit="mm", given=True)
    assert "400 mm" in why and "-90 %" in why
    why = plausibility_reason(0.5, length=60.0, reference=40.0, unit="mm", given=False)
    assert "tare reference 40 mm" in why and "re-tare" in why
    assert plausibility_reason(float("nan"), length=1.0, reference=1.0, unit="px", given=True) is not None
    assert PLAUSIBLE_STRAIN == (-0.05, 0.30)
    assert check_strain_window(["-0.1", 1]) == (-0.1, 1.0)
    for bad in [(0.1, 0.3), (-0.1, -0.01), (-1.5, 0.3), (float("nan"), 0.3), (1,)]:
        with pytest.raises(InputError, match="plausible"):
            check_strain_window(bad)


def _obs(markers, sigma=0.02):
    m = np.asarray(markers, dtype=float)
    return MonoObservation("ok", "", m, np.arange(len(m), dtype=np.int64), np.full(len(m), sigma),
                           np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0]), 0.0, 1, 0)


def test_mono_given_reference_that_disagrees_is_refused():
    base = np.array([[100.0, 200.0], [500.0, 200.0]])  # 400 px
    meter = VisibleStrainMeter(reference_length_px=40.0, plausible_strain=PLAUSIBLE_STRAIN,
                               reference_source="4 mm at 60 mm")
    r = meter.update(_obs(base))
    assert r.status == "lost" and r.strain is None
    assert "40 px" in r.reason and "400 px" in r.reason and "4 mm at 60 mm" in r.reason
    ok = VisibleStrainMeter(reference_length_px=399.0, plausible_strain=PLAUSIBLE_STRAIN).update(_obs(base))
    assert ok.status == "ok" and ok.strain == pytest.approx(400 / 399 - 1)


def test_mono_tare_with_a_ramp_and_an_outlier():
    """The meter feeds each tare length's sigma: a highlight in one tare frame is dropped and said so."""
    rng = np.random.default_rng(8)
    meter = VisibleStrainMeter(tare_frames=6)
    sig_len = np.hypot(0.02, 0.02)
    statuses = []
    for i in range(6):
        x1 = 500.0 + rng.normal(0, 0.02) + (30 * sig_len if i == 2 else 0.0)
        r = meter.update(_obs([[100.0 + rng.normal(0, 0.02), 200.0], [x1, 200.0]]))
        statuses.append(r.status)
    assert statuses == ["tare"] * 5 + ["ok"]
    assert "tare frame 3/6 dropped" in r.reason
    assert meter.reference.reference_length == pytest.approx(400.0, abs=4 * sig_len)
