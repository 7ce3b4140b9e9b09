import numpy as np
import pytest

from mono_core.errors import InputError
from mono_core.strain import VisibleStrainMeter
from mono_core.tracker import MonoObservation, SutureTracker, TrackerConfig
from service.synthetic import Occluder, render_frame

NOISE = 2.0  # grey levels, the small scenes' default


def _tracked_left_view(sc):
    """``(i, rendered frame, observation)`` of one tracker on the left view of every frame of ``sc``; every
    observation must be ``ok``."""
    trk = SutureTracker()
    for i in range(sc.n_frames):
        fr = render_frame(sc, i)
        obs = trk.update(fr.left)
        assert obs.ok, (i, obs.reason)
        yield i, fr, obs


def _along_errors(obs: MonoObservation, truth_px: np.ndarray) -> np.ndarray:
    d = obs.markers_px - truth_px[obs.marker_ids]
    return d @ obs.direction_px, d @ np.array([-obs.direction_px[1], obs.direction_px[0]])


@pytest.mark.parametrize("subpixel", ["fit", "quadratic5"])
def test_markers_against_truth(paper_frames, subpixel):
    sc, frames = paper_frames
    trk = SutureTracker(TrackerConfig(subpixel=subpixel))
    along, cross, sig = [], [], []
    for fr in frames:
        obs = trk.update(fr.left)
        assert obs.status == "ok", obs.reason
        np.testing.assert_array_equal(obs.marker_ids, np.arange(sc.spec.n_markers))
        a, c = _along_errors(obs, fr.truth.markers_px_left)
        along.append(a), cross.append(c), sig.append(obs.sigma_px)
        assert obs.line_px[0] ** 2 + obs.line_px[1] ** 2 == pytest.approx(1.0)
        assert obs.straightness_px < 0.2
    along, cross, sig = map(np.concatenate, (along, cross, sig))
    # sigma_px at noise 2 is ~0.012 px; the true projected centre and the image centroid of a band also differ
    # by up to ~0.02 px through the lens distortion: bound 0.02 + 4 sigma
    bound = 0.02 + 4.0 * float(np.sqrt(np.mean(sig ** 2)))
    if subpixel == "quadratic5":
        bound += 0.05  # eq. 3 on a sampled correlation peak is biased by up to ~0.05 px (see test_markers)
    assert np.abs(along).max() < bound
    assert np.abs(cross).max() < 0.1
    if subpixel == "fit":
        # honest uncertainty: the actual scatter about each marker's mean is sigma-sized
        scatter = (along.reshape(len(frames), -1) - along.reshape(len(frames), -1).mean(axis=0)).std()
        assert 0.6 < scatter / float(np.sqrt(np.mean(sig ** 2))) < 1.6


def test_grey_input_and_tracking_cost_is_a_strip(paper_frames):
    sc, frames = paper_frames
    trk = SutureTracker()
    grey = (frames[0].left.astype(float) @ [0.114, 0.587, 0.299]).astype(np.uint8)
    obs = trk.update(grey)
    assert obs.ok and obs.markers_px.shape == (sc.spec.n_markers, 2)
    a, _ = _along_errors(obs, frames[0].truth.markers_px_left)
    assert np.abs(a).max() < 0.1


def test_slack_is_reported_without_strain(make_scene):
    """A sagging thread: the straight model alone says slack; by default it is followed as a curve (markers
    on its centreline), and the single-camera visible strain (a chord) is still not given."""
    sc = make_scene("paper", n_frames=3, sag_mm=1.0, seed=4)
    trk = SutureTracker(TrackerConfig(curve=False))
    curved = SutureTracker()
    meter, meter_c = VisibleStrainMeter(tare_frames=1), VisibleStrainMeter(tare_frames=1)
    for i in range(3):
        img = render_frame(sc, i).left
        obs = trk.update(img)
        assert obs.status == "slack" and "sag" in obs.reason
        assert obs.straightness_px > 1.0
        vs = meter.update(obs)
        assert vs.status == "slack" and vs.strain is None
        obs = curved.update(img)
        assert obs.status == "ok" and len(obs.centreline_px) > 10
        q = sc.rig.project(sc.markers_mm(i))[0]
        np.testing.assert_allclose(obs.markers_px, q, atol=0.3)  # paper preset: fronto-parallel, px
        vs = meter_c.update(obs)
        assert vs.status == "slack" and vs.strain is None and "curve" in vs.reason


def test_slight_sag_is_not_slack(make_scene):
    sc = make_scene("paper", n_frames=1, sag_mm=0.1, seed=4)
    obs = SutureTracker().update(render_frame(sc, 0).left)
    assert obs.status == "ok"


def test_bad_frames_then_reacquisition_keeps_identities(paper_frames):
    sc, frames = paper_frames
    rng = np.random.default_rng(7)
    h, w = frames[0].left.shape[:2]
    bad = {
        "black": np.zeros((h, w, 3), np.uint8),
        "white": np.full((h, w, 3), 255, np.uint8),
        "noise": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "no suture": np.tile(frames[0].left[:120], (5, 1, 1))[:h],  # tissue rows above the suture
    }
    trk = SutureTracker()
    first = trk.update(frames[0].left)
    assert first.ok
    for k, (name, img) in enumerate(bad.items()):
        obs = trk.update(img)
        assert obs.status == "lost", name
        assert obs.reason
        assert obs.markers_px.shape == (0, 2) and obs.marker_ids.size == 0
        again = trk.update(frames[k + 1].left)
        assert again.ok, (name, again.reason)
        assert again.epoch == first.epoch
        np.testing.assert_array_equal(again.marker_ids, first.marker_ids)
        a, _ = _along_errors(again, frames[k + 1].truth.markers_px_left)
        assert np.abs(a).max() < 0.1


def test_abrupt_jump_is_lost_then_reacquired(paper_frames):
    sc, frames = paper_frames
    trk = SutureTracker(TrackerConfig(search_px=8.0))
    assert trk.update(frames[0].left).ok
    assert trk.update(frames[1].left).ok
    dy = 40
    jumped = np.roll(frames[2].left, dy, axis=0)
    obs = trk.update(jumped)
    assert obs.status == "lost" and "tracking" in obs.reason
    obs = trk.update(np.roll(frames[3].left, dy, axis=0))
    assert obs.ok, obs.reason
    truth = frames[3].truth.markers_px_left + [0.0, dy]
    a, c = _along_errors(obs, truth)
    assert np.abs(a).max() < 0.1 and np.abs(c).max() < 0.1


def test_marker_hidden_by_an_occluder(make_scene):
    """A marker hidden by an instrument is reported absent (named, with its reason) while the others keep their
    identities in the same epoch; when it comes back it has its own identity and position again."""
    sc0 = make_scene("paper", n_frames=4, seed=8)
    m = render_frame(sc0, 0).truth.markers_px_left
    occ = Occluder(first_frame=1, last_frame=2, center_px=(float(m[2, 0]), float(m[2, 1]) - 4.0),
                   radius_px=14.0, views=("left",))
    sc = make_scene("paper", n_frames=4, seed=8, occluders=(occ,))
    trk = SutureTracker()
    frames = [render_frame(sc, i) for i in range(4)]
    obs = [trk.update(fr.left) for fr in frames]
    assert obs[0].ok and obs[0].rejected_ids.size == 0
    for o in obs[1:3]:
        assert o.ok and o.epoch == obs[0].epoch, o.reason
        assert o.marker_ids.tolist() == [0, 1, 3]
        assert o.rejected_ids.tolist() == [2] and o.rejected_reasons[0]
    assert obs[3].ok and obs[3].epoch == obs[0].epoch
    np.testing.assert_array_equal(obs[3].marker_ids, np.arange(sc.spec.n_markers))
    for fr, o in zip(frames, obs):
        a, _ = _along_errors(o, fr.truth.markers_px_left)
        assert np.abs(a).max() < 0.1
    # with markers 0 and 2 required, the frames without marker 2 are lost, and say why
    trk = SutureTracker(TrackerConfig(marker_indices=(0, 2)))
    obs = [trk.update(fr.left) for fr in frames[:2]]
    assert obs[0].ok and obs[1].status == "lost" and "2" in obs[1].reason


def test_suture_leaving_the_frame(paper_frames):
    sc, frames = paper_frames
    trk = SutureTracker()
    assert trk.update(frames[0].left).ok
    shifted = np.zeros_like(frames[1].left)
    shifted[:, :-250] = frames[1].left[:, 250:]  # the first markers leave on the left
    obs = trk.update(shifted)
    assert obs.status == "lost" and obs.markers_px.size == 0
    obs = trk.update(shifted)  # re-acquisition sees fewer markers than the track had: still lost
    assert obs.status == "lost" and "expected" in obs.reason
    # ... until the new count has been seen reassign_after times: then new identities (a new epoch)
    trk = SutureTracker(TrackerConfig(reassign_after=3))
    first = trk.update(frames[0].left)
    n = first.marker_ids.size
    statuses = [trk.update(shifted) for _ in range(4)]
    assert [o.status for o in statuses[:3]] == ["lost"] * 3
    assert statuses[3].ok and statuses[3].epoch == first.epoch + 1
    assert 0 < statuses[3].marker_ids.size < n
    truth = frames[1].truth.markers_px_left - [250.0, 0.0]
    seen = truth[truth[:, 0] > 20]
    np.testing.assert_allclose(statuses[3].markers_px, seen[-statuses[3].marker_ids.size:], atol=0.1)


@pytest.mark.parametrize("bad,match", [
    (np.zeros((64, 64), np.float32), "uint8"),
    (np.zeros((64, 64, 4), np.uint8), "shape"),
    (np.zeros((8, 8), np.uint8), "too small"),
    ([[0, 1], [2, 3]], "numpy array"),
])
def test_bad_image_raises(bad, match):
    with pytest.raises(InputError, match=match):
        SutureTracker().update(bad)


@pytest.mark.parametrize("kw,match", [
    (dict(profile_half_width=-1), "profile_half_width"),
    (dict(marker_length_px=0.5), "marker_length_px"),
    (dict(marker_indices=(2, 1)), "marker_indices"),
    (dict(marker_indices=(0, 1.5)), "marker_indices"),
    (dict(subpixel="gauss"), "subpixel"),
    (dict(ncc_min=1.5), "ncc_min"),
    (dict(min_markers=1), "min_markers"),
    (dict(acquire_downsample=0), "acquire_downsample"),
    (dict(search_px=float("nan")), "search_px"),
    (dict(slack_sag_px=0), "slack_sag_px"),
    (dict(reassign_after=0), "reassign_after"),
])
def test_bad_config_raises(kw, match):
    with pytest.raises(InputError, match=match):
        TrackerConfig(**kw)


def test_bad_config_type():
    with pytest.raises(InputError, match="TrackerConfig"):
        SutureTracker({"subpixel": "fit"})


def test_side_by_side_view_is_tracked_without_copy(paper_frames):
    sc, frames = paper_frames
    fr = frames[0]
    sbs = np.concatenate([fr.left, fr.right], axis=1)
    w = fr.left.shape[1]
    a = SutureTracker().update(sbs[:, w:])  # the right view, a strided view of the frame
    b = SutureTracker().update(np.ascontiguousarray(sbs[:, w:]))
    assert a.ok and b.ok
    np.testing.assert_allclose(a.markers_px, b.markers_px, atol=1e-9)
    d = a.markers_px - fr.truth.markers_px_right[a.marker_ids]
    assert np.abs(d).max() < 0.1


def test_exposure_drop_keeps_the_track(paper_frames):
    """Gain changes (auto-exposure, flicker) cancel in the correlation and the dip fit."""
    sc, frames = paper_frames
    trk = SutureTracker()
    ref = trk.update(frames[0].left)
    dark = np.clip(frames[1].left * 0.55, 0, 255).astype(np.uint8)
    obs = trk.update(dark)
    assert obs.ok and obs.epoch == ref.epoch
    a, _ = _along_errors(obs, frames[1].truth.markers_px_left)
    assert np.abs(a).max() < 0.1


def test_tracking_a_moving_oblique_suture(make_scene):
    """Translation, rotation 15-55 deg out of the image plane, depth change: tracked without loss.

    The image centre of an oblique marker band is not the projection of its 3D centre (perspective): up to
    ~0.1 px here, so the bound is 0.15 px rather than a few sigma."""
    sc = make_scene("oblique", n_frames=12, fps=6.0, seed=13)
    for i, fr, obs in _tracked_left_view(sc):
        np.testing.assert_array_equal(obs.marker_ids, np.arange(sc.spec.n_markers))
        d = obs.markers_px - fr.truth.markers_px_left
        assert np.abs(d).max() < 0.15, (i, d)


def test_sigma_and_lengths_are_honest_on_a_moving_oblique_suture(make_scene):
    """Against the image centre and length of each rendered band (the projected band ends, renderer geometry):
    the along-line error over sigma_px has an RMS near 1 and |error| < 2 sigma_px for ~95 % of the markers;
    marker_lengths_px match the projected band lengths."""
    sc = make_scene("oblique", n_frames=24, fps=12.0, seed=21)
    spec = sc.spec
    z, len_err = [], []
    for i, fr, obs in _tracked_left_view(sc):
        h = spec.marker_length_mm / 2
        qa = sc.rig.project(sc.material_points_mm(i, spec.u_markers_mm - h))[0]
        qb = sc.rig.project(sc.material_points_mm(i, spec.u_markers_mm + h))[0]
        band = 0.5 * (qa + qb)[obs.marker_ids]
        z.append(((obs.markers_px - band) @ obs.direction_px) / obs.sigma_px)
        len_err.append(obs.marker_lengths_px - np.linalg.norm(qb - qa, axis=1)[obs.marker_ids])
    z = np.concatenate(z)
    # 96 markers: the RMS of a unit normal sample is 1 +- ~0.07; the tracker's model error adds a little
    assert 0.7 < np.sqrt(np.mean(z ** 2)) < 1.35, z
    assert 0.88 <= np.mean(np.abs(z) < 2.0) <= 1.0
    assert np.sqrt(np.mean(np.concatenate(len_err) ** 2)) < 0.3  # px, over ~10-20 px long bands


def test_thread_width_follows_the_depth(make_scene):
    """A suture receding from 50 to 70 mm gets thinner in the image as 1 / depth: the tracked width
    (FWHM, which the profile's lines across the thread follow) scales with it, not frozen at acquisition."""
    sc = make_scene("rigid", n_frames=30, fps=5.0, seed=5)  # the whole 6 s motion in 30 frames
    w, z = [], []
    for i, fr, obs in _tracked_left_view(sc):
        w.append(obs.width_px)
        z.append(float(np.median(fr.truth.markers_mm[:, 2])))
    w, z = np.array(w), np.array(z)
    assert z[-1] / z[0] > 1.3  # the scene really recedes
    # FWHM of a blurred band ~ its width for widths >> blur: the ratio to within 6 % (blur, sampling)
    ratio = (w[-1] / w[0]) / (z[0] / z[-1])
    assert abs(ratio - 1.0) < 0.06, (w, z)
