"""The stereo measurement under the conditions of issue 10, end to end at reduced size (the production pipeline on
rendered frames: ``service.synthetic.evaluate.run_condition``, 640x512 per eye, 80 frames, seed 7: a seed no
constant was chosen on).

Asserted for every condition (the stereo contract; tolerances from the noise: binomial sd of a fraction over the
ok frames, Poisson for counts):
- no ``error`` record, a reason on every frame that is not ok;
- a frame beyond 4 of its own sigma is rare (goal < 0.5 %);
- ``wrong_ok`` (ok frames off by > 0.2 % strain) no more than the frames' own sigmas predict (the precision at
  half size is ~2x worse than at full size: the 0.2 % goal itself is for full-size frames, bench_conditions);
- within 2 sigma 90-98 % where the thread is fully visible (the random looks, the degraded conditions);
- coverage >= 97 % (random look) and >= 90 % (blur, defocus, smoke, exposure, compression), with the production
  bound on an ok frame's sigma (0.05 % strain, scaled to the half-size rig); where that is not met today
  (``COVERAGE_SHORT``) the test is an expected failure naming why, after every other assertion has passed; so is a
  within-2-sigma shortfall diagnosed and named in ``HONESTY_SHORT`` (motion blur: a common bias of the markers).
Not asserted here (tracker shortfalls at the time of writing, reported by bench/bench_conditions.py): coverage under
``glare`` (the trackers lose the thread), ``occlusion`` and ``leave_view`` (trackers lose or re-acquire), and the
within-2-sigma band there (a bias of ~0.08 % at half size before the occlusion: see the report).
"""

import math

import numpy as np
import pytest

pytestmark = pytest.mark.slow

evaluate = pytest.importorskip("service.synthetic.evaluate")

SCALE, N_FRAMES, SEED = 0.5, 80, 7
FULLY_VISIBLE_HONEST = ("random", "motion_blur", "defocus", "smoke", "exposure", "compress")
COVERAGE = {"random": 0.97, "motion_blur": 0.90, "defocus": 0.90, "smoke": 0.90, "exposure": 0.90, "compress": 0.90}
#: coverage goals not met since an ok frame must be precise to 0.05 % strain (MAX_SIGMA_STRAIN; wrong_ok 0 instead
#: of up to 182 of 699 frames): the trackers' precision there gives a larger sigma, so those frames are lost
#: ("strain too uncertain"); measured in docs/conditions.md. Checked last, as an expected failure that says so.
COVERAGE_SHORT = {
    "random": "random look 7 at half size: its strain sigma > the 0.05 % bound (scaled to half size) in most frames",
    "motion_blur": "blurred frames' strain sigma > the 0.05 % bound (scaled to half size)",
    "defocus": "defocused frames' strain sigma > the 0.05 % bound (scaled to half size)",
    "compress": "MJPEG quality 20: strain sigma > the 0.05 % bound (scaled to half size)",
}
#: within-2-sigma shortfalls measured today (checked after every other assertion, an expected failure that says
#: why): under motion blur the trackers' positions carry a bias common to the markers of a burst (one blur
#: direction, the same kernel in both views: errors of ~0.1 % strain over 10 frames at half size with the
#: chi-squares at their expected values), which no residual shows; docs/conditions.md
HONESTY_SHORT = {
    "motion_blur": "a blur burst's common bias (invisible to the chi-squares) makes the sigma too narrow",
}


def _sd(p: float, n: int) -> float:
    return math.sqrt(p * (1.0 - p) / max(n, 1))


@pytest.mark.parametrize("name", ["random", "occlusion", "leave_view", "glare", "motion_blur", "defocus", "smoke",
                                  "exposure", "compress"])
def test_condition(name):
    # the production bound on an ok frame's sigma (0.05 %: 4 sigma = 0.2 % at full size) scaled to the half-size
    # rig, whose localisation in mm is 1/SCALE times worse: the same frames pass it as at full size
    from stereo.estimator import MAX_SIGMA_STRAIN

    r = evaluate.run_condition(name, seed=SEED, n_frames=N_FRAMES, scale=SCALE,
                               max_strain_sigma=MAX_SIGMA_STRAIN / SCALE)
    assert "error" not in r.counts, [x for s, x in zip(r.status, r.reason) if s == "error"][:3]
    assert all(x for s, x in zip(r.status, r.reason) if s != "ok"), "a frame that is not ok without a reason"
    ok = np.array([s == "ok" for s in r.status]) & np.isfinite(r.strain)
    if r.tare_end is not None:
        ok[:r.tare_end] = False
    n_ok = int(ok.sum())
    short = _check_honesty(name, r, ok, n_ok) if n_ok >= 20 else None
    if name in COVERAGE:
        lo = (COVERAGE[name] - 3 * _sd(COVERAGE[name], r.frames - r.tare_end)) if r.tare_end is not None else 1.0
        if name in COVERAGE_SHORT and (r.tare_end is None or r.coverage < lo):
            pytest.xfail(f"{name}: coverage {r.coverage:.1%} < {lo:.1%}: {COVERAGE_SHORT[name]}")
        assert r.tare_end is not None, f"{name}: the tare never completed ({r.counts})"
        assert r.coverage >= lo, (name, r.coverage, r.counts)
    if short is not None:
        pytest.xfail(short)


def _check_honesty(name, r, ok, n_ok):
    err, sig = r.strain[ok] - r.truth[ok], r.sigma[ok]
    beyond4 = float(np.mean(np.abs(err) > 4 * sig))
    assert beyond4 <= 0.005 + 3 * math.sqrt(0.005 / n_ok), (name, beyond4)
    from scipy.special import ndtr

    expected = float(np.sum(2.0 * ndtr(-evaluate.WRONG_STRAIN / sig)))  # from each frame's own sigma
    assert r.wrong_ok <= expected + 3.0 * math.sqrt(expected) + 1.0, (name, r.wrong_ok, expected)
    if name in FULLY_VISIBLE_HONEST:
        within = float(np.mean(np.abs(err) < 2 * sig))
        tol = 3 * _sd(0.94, n_ok)
        if name in HONESTY_SHORT and not 0.90 - tol <= within <= 0.98 + tol:
            return f"{name}: within 2 sigma {within:.1%} over {n_ok} ok frames: {HONESTY_SHORT[name]}"
        assert 0.90 - tol <= within <= 0.98 + tol, (name, within, n_ok)
    return None
