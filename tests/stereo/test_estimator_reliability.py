"""stereo.estimator on the defects of issue 13: ``markers`` (a span I..J), impossible strains, an unsteady tare,
swapped views. Ground truth: straight sutures projected through the renderer's rig (distorting lenses) with
Gaussian pixel noise of known sigma, seeded."""

import re

import numpy as np
import pytest

from stereo.estimator import StereoStrainEstimator

SIGMA_PX = 0.01  # px, along and across the suture (the rendered scenes: 0.01-0.03)


def _obs(h, synth_rig, P, rng, sigma=SIGMA_PX):
    ql, qr = synth_rig.project(P)
    return (h.make_obs(ql + rng.normal(0, sigma, ql.shape), sigma),
            h.make_obs(qr + rng.normal(0, sigma, qr.shape), sigma))


def _non_uniform(h, *, strains, angle_deg=35.0, depth_mm=60.0, azimuth_deg=70.0):
    """Markers 10 mm apart at rest, segment k stretched by ``strains[k]`` (a knot, a local load)."""
    P0 = h.suture_points(angle_deg=angle_deg, depth_mm=depth_mm, azimuth_deg=azimuth_deg, n=len(strains) + 1)
    d = (P0[1] - P0[0]) / np.linalg.norm(P0[1] - P0[0])
    u = np.concatenate([[0.0], np.cumsum(10.0 * (1.0 + np.asarray(strains)))])
    return P0[0] + u[:, None] * d


@pytest.mark.parametrize(("span", "strain"), [((0, 1), 0.02), ((1, 3), 0.0), ((2, 4), 0.0), ((0, 4), 0.005)])
def test_markers_span_is_measured_with_its_own_reference(h, rig, synth_rig, span, strain):
    """Segment 0-1 stretched 2 %, the others not (the whole: +0.4 %). --markers I,J with a reference length
    of the I..J span (10 mm per interval) measures that span: its strain, its length, its segments. (The whole
    suture, not uniformly stretched, is measured by its chord: 40.2 / 40 - 1.)"""
    rng = np.random.default_rng(11)
    i, j = span
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, reference_length_mm=10.0 * (j - i), markers=span,
                                **(dict(segment_gate_n_sigma=None, strain_estimator="chord") if span == (0, 4) else {}))
    P = _non_uniform(h, strains=[0.02, 0.0, 0.0, 0.0])
    errs = []
    for t in range(20):
        m = est.update(*_obs(h, synth_rig, P, rng), t_s=t)
        assert m.status == "ok", m.reason
        assert m.reference_length_mm == pytest.approx(10.0 * (j - i))
        assert m.length_mm == pytest.approx(np.linalg.norm(P[j] - P[i]), abs=5 * m.length_sigma_mm)
        assert len(m.segment_strains) == j - i and len(m.markers_mm) == j - i + 1
        assert m.marker_ids.tolist() == list(range(i, j + 1))
        np.testing.assert_allclose(m.markers_mm, P[i:j + 1], atol=0.2)   # mm (depth sigma ~0.03 mm)
        errs.append((m.strain - strain) / m.strain_sigma)
    assert np.sqrt(np.mean(np.square(errs))) < 2.0   # errors consistent with the stated sigma


def test_markers_span_with_a_tare(h, rig, synth_rig):
    rng = np.random.default_rng(12)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=5, markers=(1, 2))
    rest = _non_uniform(h, strains=[0.0] * 4)
    loaded = _non_uniform(h, strains=[0.0, 0.01, 0.03, 0.0])
    statuses = [est.update(*_obs(h, synth_rig, rest, rng), t_s=t).status for t in range(5)]
    assert statuses == ["tare"] * 5
    m = est.update(*_obs(h, synth_rig, loaded, rng), t_s=5)
    assert m.status == "ok", m.reason
    assert abs(m.strain - 0.01) < 4 * m.strain_sigma
    assert m.reference_length_mm == pytest.approx(10.0, abs=0.01)


def test_markers_span_not_matched_is_lost(h, rig, synth_rig):
    rng = np.random.default_rng(13)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, reference_length_mm=10.0, markers=(3, 4))
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0, n=3)    # only markers 0..2
    m = est.update(*_obs(h, synth_rig, P, rng), t_s=0)
    assert m.status == "lost" and "markers 3 and 4" in m.reason and m.strain is None


@pytest.mark.parametrize("reference_mm", [4.0, 400.0, 1e308, 1e-300, 39.0 / 1.31])
def test_a_given_reference_that_disagrees_is_refused(h, rig, synth_rig, reference_mm):
    """40 mm measured: a reference of 4 mm (+900 %), 400 mm (-90 %), absurd ones, or just beyond +30 %: lost
    with a reason naming both lengths, never ok, never an exception."""
    rng = np.random.default_rng(14)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, reference_length_mm=reference_mm)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0)
    for t in range(3):
        m = est.update(*_obs(h, synth_rig, P, rng), t_s=t)
        assert m.status == "lost" and m.strain is None, m.reason
        assert f"given reference length {reference_mm:.6g} mm" in m.reason
        assert re.search(r"measured length (39\.9|40\.0)\d* mm", m.reason), m.reason
        assert "outside the plausible -5 % .. +30 %" in m.reason


def test_the_plausible_window_is_configurable(h, rig, synth_rig):
    rng = np.random.default_rng(15)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, reference_length_mm=20.0, plausible_strain=(-0.5, 2.0))
    m = est.update(*_obs(h, synth_rig, P, rng), t_s=0)
    assert m.status == "ok" and m.strain == pytest.approx(1.0, abs=1e-3)
    # a tare reference: a later strain beyond the window (a misidentified marker, say) is not ok either
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=2, plausible_strain=(-0.05, 0.01))
    for t in range(2):
        est.update(*_obs(h, synth_rig, P, rng), t_s=t)
    m = est.update(*_obs(h, synth_rig, h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0,
                                                       strain=0.02), rng), t_s=2)
    assert m.status == "lost" and re.search(r"tare reference (39\.9|40\.0)", m.reason) and "+1 %" in m.reason


def _ramp(t, start, rate=0.0005, top=0.005):
    return float(np.clip((t - start + 1) * rate, 0.0, top))


def test_a_load_starting_during_the_tare_does_not_offset_the_strain(h, rig, synth_rig):
    """The issue's case: tare of 10 frames, the load ramps from frame 6 at 0.05 % per frame (~5 sigma of one
    frame's length). Before: the ramp was averaged into the reference and every later strain was off by about
    -0.05 %; now the frames before the ramp are the reference, and the record says so."""
    rng = np.random.default_rng(16)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=10)
    ms, truth = [], []
    for t in range(30):
        e = _ramp(t, 6)
        P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0, strain=e)
        ms.append(est.update(*_obs(h, synth_rig, P, rng), t_s=t))
        truth.append(e)
    assert [m.status for m in ms[:10]] == ["tare"] * 10 and all(m.status == "ok" for m in ms[10:])
    assert "drift" in ms[9].reason and "reference from the first" in ms[9].reason
    assert ms[10].reference_length_mm == pytest.approx(40.0, abs=0.004)
    z = np.array([(m.strain - e) / m.strain_sigma for m, e in zip(ms[10:], truth[10:])])
    assert abs(z.mean()) < 1.5 and np.sqrt(np.mean(z ** 2)) < 2.0


def test_a_tare_on_a_ramp_is_not_taken_until_steady(h, rig, synth_rig):
    """The load ramps from frame 1 to +0.5 % at frame 10 and holds: no reference is taken on the ramp (status
    tare, 'tare not steady ... collecting again'); it is taken on the hold."""
    rng = np.random.default_rng(17)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=6)
    ms = []
    for t in range(24):
        P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0, strain=_ramp(t, 1))
        ms.append(est.update(*_obs(h, synth_rig, P, rng), t_s=t))
    first_ok = next(k for k, m in enumerate(ms) if m.status == "ok")
    assert all(m.status == "tare" for m in ms[:first_ok]) and first_ok >= 12
    assert any("tare not steady" in m.reason and "collecting again" in m.reason for m in ms[:first_ok])
    assert ms[first_ok].reference_length_mm == pytest.approx(40.0 * 1.005, abs=0.006)


def test_one_highlight_in_the_tare_is_dropped(h, rig, synth_rig):
    rng = np.random.default_rng(18)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=10)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0)
    for t in range(11):
        ol, orr = _obs(h, synth_rig, P, rng)
        if t == 4:  # a highlight shifts the last marker 0.8 px along the epipolar line in the left view
            q = ol.markers_px.copy()
            q[-1, 0] += 0.8
            ol = h.make_obs(q, SIGMA_PX)
        m = est.update(ol, orr, t_s=t)
        if t == 4:  # the marker, not the frame: it is inconsistent between the views (issue 10)
            assert m.status == "tare" and "marker id 4 dropped" in m.reason and "between the views" in m.reason
    assert m.status == "ok" and m.reference_length_mm == pytest.approx(40.0, abs=0.004)
    assert est._ref_n[4] == 9 and est._ref_n[0] == 10  # marker 4's reference from the 9 frames without it


def test_swapped_views_are_named(h, rig, synth_rig):
    rng = np.random.default_rng(19)
    est = StereoStrainEstimator(rig, perp_sigma_px=SIGMA_PX, tare_frames=1)
    P = h.suture_points(angle_deg=30.0, depth_mm=60.0, azimuth_deg=70.0)
    ol, orr = _obs(h, synth_rig, P, rng)
    m = est.update(orr, ol, t_s=0)
    assert m.status == "mismatch" and "the views look swapped" in m.reason
    # an ordinary mismatch (the right markers 25 px off their epipolar lines) gets no such hint
    bad = h.make_obs(orr.markers_px + [0.0, 25.0], SIGMA_PX)
    m = est.update(ol, bad, t_s=1)
    assert m.status == "mismatch" and "swapped" not in m.reason
    assert est.update(ol, orr, t_s=2).status == "tare"
