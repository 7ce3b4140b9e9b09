import numpy as np
import pytest

from mono_core.errors import InputError
from mono_core.strain import (
    Tare,
    VisibleStrainMeter,
    identities_changed_reason,
    length_sigma,
    retake_on_new_identities,
    strain_from_lengths,
    visible_length,
)
from mono_core.tracker import MonoObservation, SutureTracker
from service.synthetic import render_frame


def _obs(markers, *, status="ok", epoch=1, sigma=0.01):
    m = np.asarray(markers, dtype=float)
    return MonoObservation(status, "" if status == "ok" else "x", m, np.arange(len(m), dtype=np.int64),
                           np.full(len(m), sigma), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0]), 0.0, epoch, 0)


def test_tare_mean_and_reset():
    t = Tare(n_frames=3)
    assert [t.add(v) for v in (99.0, 100.0, 101.0)] == [False, False, True]
    assert t.reference_length == pytest.approx(100.0)
    assert t.add(500.0) and t.reference_length == pytest.approx(100.0)  # ready: further frames ignored
    t.reset()
    assert t.reference_length is None and t.n_collected == 0


def test_tare_given_length_and_anchor():
    t = Tare(n_frames=2, reference_length=250.0)
    assert t.ready()
    assert not t.ready(need_anchor=True)
    assert not t.add(240.0, anchor=np.array([1.0, 2.0]))
    assert t.add(240.0, anchor=np.array([3.0, 4.0]))
    np.testing.assert_allclose(t.anchor, [2.0, 3.0])
    assert t.reference_length == 250.0


@pytest.mark.parametrize("kw,match", [(dict(n_frames=0), "n_frames"), (dict(reference_length=-1.0), "reference_length"),
                                      (dict(n_frames=2.5), "n_frames")])
def test_tare_bad_values(kw, match):
    with pytest.raises(InputError, match=match):
        Tare(**kw)


def test_lengths_and_strain():
    m = np.array([[0.0, 0.0], [30.0, 40.0], [60.0, 80.0]])
    assert visible_length(m, i=0, j=2) == pytest.approx(100.0)
    assert visible_length(m, i=0, j=-1, anchor_px=np.array([-3.0, -4.0])) == pytest.approx(105.0)
    assert strain_from_lengths(100.2, 100.0) == pytest.approx(0.002)
    assert length_sigma(m, np.array([0.03, 0.0, 0.04]), i=0, j=2) == pytest.approx(0.05)
    assert length_sigma(m, np.array([0.03, 0.0, 0.04]), i=0, j=2, one_point=True) == pytest.approx(0.04)
    with pytest.raises(InputError, match="marker rows"):
        visible_length(m, i=1, j=1)
    with pytest.raises(InputError, match="reference_length"):
        strain_from_lengths(1.0, 0.0)


def test_meter_statuses_one_point_and_retare_on_new_epoch():
    meter = VisibleStrainMeter(tare_frames=2, one_point=True)
    base = np.array([[0.0, 0.0], [100.0, 0.0]])
    assert meter.update(_obs(base)).status == "tare"
    r = meter.update(_obs(base))
    assert r.status == "ok" and r.strain == pytest.approx(0.0)
    # one-point: the first marker is held at its tare position; moving it is ignored, the second one counts
    r = meter.update(_obs(base + [[5.0, 0.0], [0.2, 0.0]]))
    assert r.strain == pytest.approx(0.002)
    assert r.strain_sigma == pytest.approx(0.01 / 100.0)
    assert meter.update(_obs(base, status="lost")).strain is None
    # identities re-assigned: the old reference no longer applies, and a new one is not taken silently
    r = meter.update(_obs(base * 1.01, epoch=2))
    assert r.status == "lost" and "tare again" in r.reason and r.strain is None
    assert meter.update(_obs(base * 1.01, epoch=2)).status == "lost"
    meter.tare()
    assert [meter.update(_obs(base * 1.01, epoch=2)).status for _ in range(2)] == ["tare", "ok"]
    auto = VisibleStrainMeter(tare_frames=2, auto_retare=True)
    assert [auto.update(_obs(base)).status for _ in range(2)] == ["tare", "ok"]
    assert auto.update(_obs(base * 1.01, epoch=2)).status == "tare"  # auto_retare: a new reference


def test_meter_given_reference_on_new_epoch_and_on_a_tare_request():
    """The rule shared with the stereo estimator: new identities keep a given reference (it applies again at
    once); a tare request re-zeros from the next frames, the given length dropped (``StereoStrainEstimator.tare``)."""
    base = np.array([[0.0, 0.0], [100.0, 0.0]])
    meter = VisibleStrainMeter(tare_frames=2, reference_length_px=100.0)
    assert meter.update(_obs(base * 1.002)).strain == pytest.approx(0.002)
    r = meter.update(_obs(base * 1.003, epoch=2))  # re-acquired: the given 100 px applies again, no tare
    assert r.status == "ok" and r.strain == pytest.approx(0.003) and r.reference_length_px == 100.0
    meter.tare()
    assert meter.reference.reference_length is None
    assert [meter.update(_obs(base * 1.003, epoch=2)).status for _ in range(2)] == ["tare", "ok"]
    assert meter.reference.reference_length == pytest.approx(100.3)
    r = meter.update(_obs(base * 1.004, epoch=3))  # now a tare reference: new identities need a tare
    assert r.status == "lost" and r.reason == identities_changed_reason()
    assert [retake_on_new_identities(given_reference=g, auto_retare=a) for g in (False, True) for a in (False, True)
            ] == [False, True, True, True]
    assert "at t = 1.250 s" in identities_changed_reason(1.25)


def test_meter_two_point_with_ids_and_missing_marker():
    meter = VisibleStrainMeter(marker_ids=(0, 2), tare_frames=1)
    m = np.array([[0.0, 0.0], [50.0, 0.0], [200.0, 0.0]])
    assert meter.update(_obs(m)).strain == pytest.approx(0.0)
    r = meter.update(_obs(m * [1.003, 1.0]))
    assert r.strain == pytest.approx(0.003)
    o = _obs(m[:2])
    assert meter.update(o).status == "lost"
    with pytest.raises(InputError, match="marker_ids"):
        VisibleStrainMeter(marker_ids=(1, 1))


@pytest.mark.parametrize("one_point", [False, True])
def test_short_paper_sequence_strain(make_scene, one_point):
    """A paper-like ramp to 0.3 % and back: visible strain within noise of the applied strain.

    At 2 grey levels of noise the markers' sigma is ~0.012 px over a ~280 px span: per-frame strain sigma
    ~ 6e-5 two-point (4e-5 one-point); bound the RMS at 1.5e-4 and the worst frame at 4e-4 (0.04 %)."""
    sc = make_scene("paper", fps=8.0, levels=(0.003,), hold_s=0.5, rate_per_s=0.003, seed=9)
    trk = SutureTracker()
    meter = VisibleStrainMeter(tare_frames=4, one_point=one_point)
    errs, sig, tare_truth = [], [], []
    for i in range(sc.n_frames):
        fr = render_frame(sc, i)
        r = meter.update(trk.update(fr.left))
        m = fr.truth.markers_px_left
        if i < 4:
            assert r.status == "tare" or (i == 3 and r.status == "ok")
            tare_truth.append(m)
        if i == 3:
            m_tare = np.mean(tare_truth, axis=0)
            anchor = m_tare[0]
            ref = np.linalg.norm(m_tare[-1] - m_tare[0])
        if r.status == "ok":
            if one_point:
                # the one-point truth: the visible length from marker 0's tare position (marker 0 is clamped)
                expected = np.linalg.norm(m[-1] - anchor) / ref - 1.0
            else:
                expected = fr.truth.strain
            errs.append(r.strain - expected), sig.append(r.strain_sigma)
        else:
            assert r.strain is None and r.status == "tare"
    errs = np.asarray(errs)
    assert len(errs) >= sc.n_frames - 4
    assert np.max(sc.strain) == pytest.approx(0.003)
    assert np.sqrt(np.mean(errs ** 2)) < 1.5e-4
    assert np.abs(errs).max() < 4e-4
