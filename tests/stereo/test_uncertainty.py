"""stereo.estimator (issue 10): honest uncertainty from the data, single-marker rejection, partial visibility, a tare
that cannot be poisoned. Ground truth: straight sutures projected through the renderer's rig (distorting lenses),
Gaussian pixel noise of known sigma, seeded; the noise the estimator is told about is deliberately wrong where
the test says so. Tolerances: binomial sd of a coverage over N frames, sqrt(p (1 - p) / N)."""

import math

import numpy as np
import pytest

from stereo.estimator import StereoStrainEstimator
from stereo.noise import ExcessNoise


def _noisy(q, rng, along, across):
    d = q[-1] - q[0]
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    return q + rng.normal(0, along, (len(q), 1)) * d + rng.normal(0, across, (len(q), 1)) * n


def _pair(h, synth_rig, P, rng, *, told, along, across, keep_left=None, keep_right=None):
    ql, qr = synth_rig.project(P)
    ql, qr = _noisy(ql, rng, along, across), _noisy(qr, rng, along, across)
    ids = np.arange(len(P))
    kl = ids if keep_left is None else np.asarray(keep_left)
    kr = ids if keep_right is None else np.asarray(keep_right)
    return (h.make_obs(ql[kl], told, ids=ids[kl]), h.make_obs(qr[kr], told, ids=ids[kr]))


def _scene(h, i, rng, strain=0.0):
    """A moving, oblique suture (35-50 deg, 58-66 mm), 5 markers 10 mm apart."""
    return h.suture_points(angle_deg=35.0 + 15.0 * math.sin(0.05 * i), depth_mm=62.0 + 4.0 * math.sin(0.031 * i),
                           azimuth_deg=60.0 + 10.0 * math.sin(0.02 * i), strain=strain,
                           centre_xy_mm=(2.0 * math.sin(0.04 * i), 1.0 * math.cos(0.03 * i)))


def _run(h, rig, synth_rig, *, seed, n, told, along, across, **kw):
    rng = np.random.default_rng(seed)
    est = StereoStrainEstimator(rig, tare_frames=10, **kw)
    rows = []
    for i in range(n):
        strain = 0.0 if i < 15 else 0.004 * (1.0 + math.sin(0.07 * i))
        m = est.update(*_pair(h, synth_rig, _scene(h, i, rng, strain), rng, told=told, along=along, across=across),
                       t_s=0.04 * i)
        if i >= 10:
            rows.append((m, strain))
    ok = [(m.strain - s, m.strain_sigma) for m, s in rows if m.status == "ok"]
    e, sg = np.array(ok).T if ok else (np.zeros(0), np.zeros(0))
    return est, rows, e, sg


@pytest.mark.parametrize(("seed", "along"), [(31, 0.025), (32, 0.04)])
def test_excess_noise_is_estimated_from_the_data(h, rig, synth_rig, seed, along):
    """The tracker says 0.01 px, the markers really move 0.025-0.04 px along the suture (a look it was not tuned
    on): with the data-driven scale >= 97 % of the frames are ok and 90-98 % of the errors within 2 sigma; with
    the fixed model (adaptive_noise=False) the gate throws frames away and the sigma is too small."""
    n = 400
    est, rows, e, sg = _run(h, rig, synth_rig, seed=seed, n=n, told=0.01, along=along, across=0.02)
    n_ok = len(e)
    cover = float(np.mean(np.abs(e) < 2 * sg))
    tol = 3 * math.sqrt(0.95 * 0.05 / n_ok)  # binomial, 3 sd
    assert n_ok >= 0.97 * len(rows), {m.status for m, _ in rows}
    assert 0.90 - tol <= cover <= 0.98 + tol, cover
    assert float(np.mean(np.abs(e) > 4 * sg)) <= 0.005 + 3 * math.sqrt(0.005 / n_ok)
    assert est.noise.scale > 1.5  # told 0.01 (+ 0.008 model) px, really 0.025+
    _, rows0, e0, sg0 = _run(h, rig, synth_rig, seed=seed, n=n, told=0.01, along=along, across=0.02,
                             adaptive_noise=False)
    assert float(np.mean(np.abs(e0) < 2 * sg0)) < cover - 0.1
    assert len(e0) < len(e)


def test_honest_noise_keeps_the_sigma(h, rig, synth_rig):
    """Told the truth (and the prior model error), the scale stays near 1 and the coverage honest."""
    est, rows, e, sg = _run(h, rig, synth_rig, seed=33, n=300, told=0.012, along=0.012, across=0.02)
    assert 0.7 < est.noise.scale < 1.3
    assert len(e) >= 0.97 * len(rows)
    cover = float(np.mean(np.abs(e) < 2 * sg))
    assert 0.90 - 0.04 <= cover <= 0.995, cover


@pytest.mark.parametrize("seed", [34, 35])
def test_overstated_noise_narrows_the_sigma(h, rig, synth_rig, seed):
    """The tracker says 0.02 px, the markers really move 0.012 px along and 0.02 px across the suture (a blurred
    image whose profile noise the tracker over-states): the data-driven scale narrows the sigma (k ~ 0.6, above
    the 0.5 bound) and 90-98 % of the errors are within 2 sigma; the fixed model's sigma is too wide (all of them
    within 2 sigma). The bound was chosen on rendered defocus (stereo/noise.py), checked here on another noise."""
    n = 300
    est, rows, e, sg = _run(h, rig, synth_rig, seed=seed, n=n, told=0.02, along=0.012, across=0.02)
    n_ok = len(e)
    assert n_ok >= 0.97 * len(rows), {m.status for m, _ in rows}
    assert 0.5 <= est.noise.scale < 0.85, est.noise.scale
    cover = float(np.mean(np.abs(e) < 2 * sg))
    tol = 3 * math.sqrt(0.95 * 0.05 / n_ok)
    assert 0.90 - tol <= cover <= 0.98 + tol, cover
    assert float(np.mean(np.abs(e) > 4 * sg)) <= 0.005 + 3 * math.sqrt(0.005 / n_ok)
    _, _, e0, sg0 = _run(h, rig, synth_rig, seed=seed, n=n, told=0.02, along=0.012, across=0.02,
                         adaptive_noise=False)
    assert float(np.mean(np.abs(e0) < 2 * sg0)) > cover
    assert float(np.median(sg0)) > 1.2 * float(np.median(sg))


def test_excess_noise_window_is_robust():
    """The window's scale: k^2 from chi-squares of known scale, a fifth of them wild (inconsistent frames)."""
    rng = np.random.default_rng(5)
    noise = ExcessNoise(window=200)
    for _ in range(200):
        c2 = 4.0 * rng.chisquare(3)
        noise.add(c2 * (50.0 if rng.random() < 0.2 else 1.0), 3)
    assert noise.scale2 == pytest.approx(4.0 * 1.2, rel=0.3)  # the median moves by the contamination, not more
    fresh = ExcessNoise()
    assert fresh.scale2 == 1.0  # the prior
    assert fresh.frame_scale2(30.0, 3) > 1.0 and fresh.frame_scale2(0.0, 3) == 1.0  # widened, never narrowed
    fixed = ExcessNoise(fixed=True)
    fixed.add(100.0, 3)
    assert fixed.scale2 == 1.0


def test_a_single_inconsistent_marker_is_dropped_and_named(h, rig, synth_rig):
    """A highlight moves marker 2 by 0.3 px along the suture in the left view (~15 sigma): the frame stays ok,
    without that marker, which the reason names; the strain is still right."""
    rng = np.random.default_rng(41)
    est = StereoStrainEstimator(rig, tare_frames=10)
    n_drop = 0
    for i in range(60):
        P = _scene(h, i, rng, 0.003 if i >= 12 else 0.0)
        ol, orr = _pair(h, synth_rig, P, rng, told=0.012, along=0.012, across=0.02)
        if i >= 30:
            q = ol.markers_px.copy()
            q[2] += 0.3 * ol.direction_px
            ol = h.make_obs(q, 0.012)
        m = est.update(ol, orr, t_s=0.04 * i)
        if i >= 30:
            assert m.status == "ok", m.reason
            assert m.rejected_ids == (2,) and "marker id 2 dropped" in m.reason
            assert abs(m.strain - 0.003) < 4 * m.strain_sigma
            assert 2 not in m.marker_ids.tolist()
            assert m.segment_strains[1] is None and m.segment_strains[2] is None  # segments 1-2 and 2-3
            assert m.segment_strains[0] is not None and m.segment_strains[3] is not None
            n_drop += 1
    assert n_drop == 30


def test_two_inconsistent_markers_are_a_mismatch(h, rig, synth_rig):
    rng = np.random.default_rng(42)
    est = StereoStrainEstimator(rig, tare_frames=10)
    for i in range(12):
        m = est.update(*_pair(h, synth_rig, _scene(h, i, rng), rng, told=0.012, along=0.012, across=0.02), t_s=i)
    ol, orr = _pair(h, synth_rig, _scene(h, 12, rng), rng, told=0.012, along=0.012, across=0.02)
    q = ol.markers_px.copy()
    q[1] += 0.4 * ol.direction_px
    q[3] -= 0.4 * ol.direction_px
    m = est.update(h.make_obs(q, 0.012), orr, t_s=12)
    assert m.status == "mismatch" and m.strain is None
    assert "not uniformly spaced" in m.reason or "no single marker explains it" in m.reason


@pytest.mark.parametrize(("left", "right", "n_common"), [
    ([1, 2, 3], [1, 2, 3], 3),            # an instrument hides both ends
    ([0, 1, 2, 3], [1, 2, 3, 4], 3),      # each view loses a different end
    ([2, 3, 4], [0, 1, 2, 3, 4], 3),
    ([0, 1], [0, 1, 2], 2),               # two markers: the chord, no uniformity test
    ([0, 4], [0, 2, 4], 2),
])
def test_partial_visibility_keeps_identities_and_reference(h, rig, synth_rig, left, right, n_common):
    """After a full tare, frames with a subset of the markers (ids) in each view: ok from the markers seen in
    both, a wider sigma, segment_strains null where hidden; back to all markers: the same reference."""
    rng = np.random.default_rng(51)
    est = StereoStrainEstimator(rig, tare_frames=10)
    kw = dict(told=0.012, along=0.012, across=0.02)
    full_sigma = []
    for i in range(30):
        m = est.update(*_pair(h, synth_rig, _scene(h, i, rng, 0.002 if i >= 12 else 0.0), rng, **kw), t_s=i)
        if m.status == "ok":
            full_sigma.append(m.strain_sigma)
    ref = est._ref_abs.copy()
    errs = []
    for i in range(30, 60):
        m = est.update(*_pair(h, synth_rig, _scene(h, i, rng, 0.002), rng, keep_left=left, keep_right=right, **kw),
                       t_s=i)
        assert m.status == "ok", m.reason
        common = sorted(set(left) & set(right))
        assert m.marker_ids.tolist() == common
        assert m.strain_sigma > np.median(full_sigma)
        errs.append((m.strain - 0.002) / m.strain_sigma)
        seen = [a in common and b in common for a, b in m.segment_ids]
        assert [s is not None for s in m.segment_strains] == seen
        assert len(m.segment_strains) == 4
    assert np.sqrt(np.mean(np.square(errs))) < 2.0  # honest within a wide margin over 30 frames
    for i in range(60, 65):
        m = est.update(*_pair(h, synth_rig, _scene(h, i, rng, 0.002), rng, **kw), t_s=i)
        assert m.status == "ok" and m.marker_ids.tolist() == [0, 1, 2, 3, 4], m.reason
        assert abs(m.strain - 0.002) < 4 * m.strain_sigma
    assert est._ref_abs == ref


def test_fewer_than_two_common_markers_is_lost_and_says_so(h, rig, synth_rig):
    rng = np.random.default_rng(52)
    est = StereoStrainEstimator(rig, tare_frames=5)
    kw = dict(told=0.012, along=0.012, across=0.02)
    for i in range(6):
        est.update(*_pair(h, synth_rig, _scene(h, i, rng), rng, **kw), t_s=i)
    m = est.update(*_pair(h, synth_rig, _scene(h, 6, rng), rng, keep_left=[0, 1], keep_right=[2, 3], **kw), t_s=6)
    assert m.status in ("mismatch", "lost") and m.strain is None and m.reason


def test_one_common_marker_is_lost_not_a_mismatch(h, rig, synth_rig):
    """Smoke hides the near markers in the left view and the far ones in the right (seen under ``smoke``): one
    marker in both views is too few, and the identities still pair: ``lost`` saying what each view sees, not a
    ``mismatch`` from a search over shifted pairings that the epipolar gate refutes."""
    rng = np.random.default_rng(53)
    est = StereoStrainEstimator(rig, tare_frames=5)
    kw = dict(told=0.012, along=0.012, across=0.02)
    for i in range(6):
        est.update(*_pair(h, synth_rig, _scene(h, i, rng), rng, **kw), t_s=i)
    m = est.update(*_pair(h, synth_rig, _scene(h, 6, rng), rng, keep_left=[2, 3, 4], keep_right=[1, 2], **kw), t_s=6)
    assert m.status == "lost" and m.strain is None, (m.status, m.reason)
    assert "1 marker(s) seen in both views" in m.reason and "in both [2]" in m.reason, m.reason
    m = est.update(*_pair(h, synth_rig, _scene(h, 7, rng), rng, keep_left=[1, 2, 3, 4], keep_right=[1, 2], **kw),
                   t_s=7)
    assert m.status == "ok", m.reason  # two in both again: measured with the same identities


def test_a_highlight_sliding_along_the_thread_does_not_poison_the_tare(h, rig, synth_rig):
    """During the 10 tare frames a highlight moves along the thread, shifting one marker after another by 0.5 px
    (in one view): the reference is still right (the strain after it within 4 sigma of the truth), and the
    tare says what it rejected."""
    rng = np.random.default_rng(61)
    est = StereoStrainEstimator(rig, tare_frames=10)
    kw = dict(told=0.012, along=0.012, across=0.02)
    tare_reason = ""
    for i in range(40):
        strain = 0.0 if i < 10 else 0.003
        ol, orr = _pair(h, synth_rig, _scene(h, i, rng, strain), rng, **kw)
        if i < 10:
            q = ol.markers_px.copy()
            q[(i // 2) % 5] += 0.5 * ol.direction_px
            ol = h.make_obs(q, 0.012)
        m = est.update(ol, orr, t_s=i)
        if m.status == "tare":
            tare_reason = m.reason
        if i >= 12:
            assert m.status == "ok", m.reason
            assert abs(m.strain - 0.003) < 4 * m.strain_sigma, (i, m.strain, m.strain_sigma)
    assert "rejected" in tare_reason or "dropped" in tare_reason, tare_reason
    L = max(est._ref_abs.values())
    assert L == pytest.approx(40.0, abs=0.01)


def test_a_false_marker_in_the_tare_is_said_and_the_tare_retried(h, rig, synth_rig):
    """A false marker (a specular spot on the thread) between markers 1 and 2 during the first frames: the tare is
    inconsistent (not regularly spaced), says so and collects again; once it is gone the tare is taken."""
    rng = np.random.default_rng(62)
    est = StereoStrainEstimator(rig, tare_frames=5)
    kw = dict(told=0.012, along=0.012, across=0.02)
    reasons = []
    for i in range(14):
        P = _scene(h, i, rng)
        if i < 8:
            P = np.insert(P, 2, 0.5 * (P[1] + P[2]), axis=0)  # 6 "markers", ids 0..5
        m = est.update(*_pair(h, synth_rig, P, rng, **kw), t_s=i)
        reasons.append((m.status, m.reason))
    assert any(s == "tare" and "tare inconsistent" in r and "regularly spaced" in r for s, r in reasons[4:8])
    assert all(s != "ok" for s, _ in reasons[:8])
    assert reasons[-1][0] == "ok", reasons[-1]
    assert sorted(est._ref_abs) == [0, 1, 2, 3, 4]


def test_markers_a_tracker_did_not_measure_are_named(h, rig, synth_rig):
    """The trackers' per-marker rejections (``rejected_ids``/``rejected_reasons``) are named in the stereo reason,
    in the reference's identities."""
    import dataclasses

    rng = np.random.default_rng(71)
    est = StereoStrainEstimator(rig, tare_frames=5)
    kw = dict(told=0.012, along=0.012, across=0.02)
    for i in range(6):
        est.update(*_pair(h, synth_rig, _scene(h, i, rng), rng, **kw), t_s=i)
    ol, orr = _pair(h, synth_rig, _scene(h, 6, rng), rng, keep_left=[0, 1, 3, 4], keep_right=[0, 1, 2, 3], **kw)
    ol = dataclasses.replace(ol, rejected_ids=np.array([2]), rejected_reasons=("hidden: correlation 0.41 < 0.6",))
    orr = dataclasses.replace(orr, rejected_ids=np.array([4]), rejected_reasons=("out of view",))
    m = est.update(ol, orr, t_s=6)
    assert m.status == "ok", m.reason
    assert "left view: marker ids 2 (hidden: correlation 0.41 < 0.6) not measured" in m.reason
    assert "right view: marker ids 4 (out of view) not measured" in m.reason
    assert m.marker_ids.tolist() == [0, 1, 3]
