"""Partial visibility, false markers, per-marker gate and bad frames (issue 10, per view).

Small rendered scenes (640x512, noise 2 grey levels: sigma_px ~0.01 px); position tolerances are 0.1 px (about
10 sigma, the ~0.02 px lens-distortion difference between band centroid and projected centre included) unless
said otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mono_core.lattice import assign_lattice, fit_lattice
from mono_core.tracker import SutureTracker, TrackerConfig
from service.synthetic import Occluder, render_frame

TOL_PX = 0.1


def _along(obs, truth_px):
    d = obs.markers_px - truth_px[obs.marker_ids]
    return d @ obs.direction_px


def test_lattice_fits_projective_spacing_and_finds_false_and_missing_markers():
    k = np.arange(6, dtype=np.float64)
    s = (80.0 * k + 5.0) / (0.06 * k + 1.0)  # perspective: the gaps shrink along the thread
    lat = fit_lattice(k, s)
    np.testing.assert_allclose(lat(k), s, atol=1e-9)
    # a false candidate between markers 2 and 3 and marker 4 missing
    cand = np.sort(np.concatenate([np.delete(s, 4), [0.5 * (s[2] + s[3]) + 7.0]]))
    asg = assign_lattice(cand)
    assert not isinstance(asg, str)
    assert asg.keep.sum() == 5 and not asg.keep[3]
    assert asg.ids.tolist() == [0, 1, 2, 3, 5]
    assert "off the marker lattice" in asg.reason
    # fewer than 3 candidates cannot be checked
    assert isinstance(assign_lattice(s[:2]), str)


def test_occluder_sweeping_along_the_suture_keeps_identities(make_scene):
    """An instrument tip sweeps along the thread hiding one marker after another: every frame is ok with the
    others, in one epoch, and each marker that comes back is where it really is."""
    n = 14
    sc0 = make_scene("paper", n_frames=n, seed=11)
    m = render_frame(sc0, 0).truth.markers_px_left
    occ = tuple(Occluder(first_frame=1 + 3 * j, last_frame=3 + 3 * j, center_px=(float(m[j, 0]), float(m[j, 1]) + 3),
                         radius_px=16.0, views=("left",)) for j in range(4))
    sc = make_scene("paper", n_frames=n, seed=11, occluders=occ)
    trk = SutureTracker()
    epochs = set()
    for i in range(n):
        fr = render_frame(sc, i)
        obs = trk.update(fr.left)
        assert obs.ok, (i, obs.reason)
        epochs.add(obs.epoch)
        hidden = [j for j, o in enumerate(occ) if o.first_frame <= i <= o.last_frame]
        assert set(obs.rejected_ids.tolist()) == set(hidden), (i, obs.rejected_ids, obs.rejected_reasons)
        assert set(obs.marker_ids.tolist()) == set(range(4)) - set(hidden)
        assert np.abs(_along(obs, fr.truth.markers_px_left)).max() < TOL_PX, i
    assert epochs == {1}


def test_markers_leaving_and_reentering_the_view(paper_frames):
    """The image slides so that the first markers leave the view, then back: the others keep their ids, the
    leaving ones are 'out of view', and they come back with their own ids (no new epoch, no lost frame)."""
    sc, frames = paper_frames
    trk = SutureTracker()
    first = trk.update(frames[0].left)
    assert first.ok and first.marker_ids.tolist() == [0, 1, 2, 3]
    shifts = list(range(0, 200, 6)) + list(range(200, -1, -6))  # 6 px per frame, within search_px
    seen_out = False
    for k, dx in enumerate(shifts):
        fr = frames[k % len(frames)]
        img = np.zeros_like(fr.left)
        img[:, : img.shape[1] - dx] = fr.left[:, dx:]
        obs = trk.update(img)
        assert obs.ok, (dx, obs.reason)
        assert obs.epoch == first.epoch
        truth = fr.truth.markers_px_left - [dx, 0.0]
        assert np.abs(_along(obs, truth)).max() < TOL_PX, dx
        out = [int(i) for i, r in zip(obs.rejected_ids, obs.rejected_reasons) if r == "out of view"]
        seen_out |= bool(out)
        for i in out:
            assert truth[i, 0] < 60.0  # only markers near the left border are out of view
    assert seen_out and obs.marker_ids.tolist() == [0, 1, 2, 3]


def test_start_mid_occlusion_leaves_a_gap_then_the_marker_gets_its_id(make_scene):
    """A video that starts with marker 1 of 5 hidden: acquisition finds 0, 2, 3, 4 (the lattice tells the gap;
    a gap needs a fourth marker to check it), and marker 1 is id 1 once it shows."""
    sc0 = make_scene("paper", n_frames=5, seed=12, n_markers=5)
    m = render_frame(sc0, 0).truth.markers_px_left
    occ = Occluder(first_frame=0, last_frame=2, center_px=(float(m[1, 0]), float(m[1, 1])), radius_px=16.0,
                   views=("left",))
    sc = make_scene("paper", n_frames=5, seed=12, n_markers=5, occluders=(occ,))
    trk = SutureTracker()
    obs = [trk.update(render_frame(sc, i).left) for i in range(5)]
    assert obs[0].ok, obs[0].reason
    assert obs[0].marker_ids.tolist() == [0, 2, 3, 4] and obs[0].rejected_ids.tolist() == [1]
    assert obs[4].ok and obs[4].marker_ids.tolist() == [0, 1, 2, 3, 4] and obs[4].epoch == obs[0].epoch
    assert np.abs(_along(obs[4], render_frame(sc, 4).truth.markers_px_left)).max() < TOL_PX


def test_false_marker_never_becomes_an_identity(paper_frames):
    """A dark band on the thread between markers 1 and 2 (a knot, a vessel seen through a thin thread) at
    acquisition: not a marker (off the lattice); the four markers get ids 0..3 at their true positions."""
    sc, frames = paper_frames
    fr = frames[0]
    img = fr.left.copy()
    m = fr.truth.markers_px_left
    p = 0.4 * m[1] + 0.6 * m[2]
    u = (m[2] - m[1]) / np.linalg.norm(m[2] - m[1])
    a, b = p - 5 * u, p + 5 * u
    cv2.line(img, tuple(int(v) for v in np.rint(a)), tuple(int(v) for v in np.rint(b)), (40, 30, 25), 5)
    obs = SutureTracker().update(img)
    assert obs.ok, obs.reason
    assert obs.marker_ids.tolist() == [0, 1, 2, 3]
    assert np.abs(_along(obs, m)).max() < TOL_PX


def test_glare_on_one_marker_drops_that_marker_only(paper_frames):
    """A saturated highlight at one marker's edge: that marker is dropped and named (glare), the frame is ok."""
    sc, frames = paper_frames
    trk = SutureTracker()
    assert trk.update(frames[0].left).ok
    fr = frames[1]
    img = fr.left.copy()
    m = fr.truth.markers_px_left
    u = (m[2] - m[1]) / np.linalg.norm(m[2] - m[1])
    c = m[2] + 6.0 * u
    cv2.circle(img, (int(round(c[0])), int(round(c[1]))), 3, (255, 255, 255), -1)
    obs = trk.update(img)
    assert obs.ok, obs.reason
    assert obs.rejected_ids.tolist() == [2], (obs.rejected_ids, obs.rejected_reasons)
    assert obs.marker_ids.tolist() == [0, 1, 3]
    assert np.abs(_along(obs, m)).max() < TOL_PX
    back = trk.update(frames[2].left)
    assert back.ok and back.marker_ids.tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("kind", ["black", "saturated", "grey"])
def test_uniform_frames_are_lost_with_a_reason_and_keep_the_track(paper_frames, kind):
    sc, frames = paper_frames
    h, w = frames[0].left.shape[:2]
    img = {"black": np.zeros((h, w, 3), np.uint8), "saturated": np.full((h, w, 3), 255, np.uint8),
           "grey": np.full((h, w, 3), 128, np.uint8)}[kind]
    trk = SutureTracker()
    first = trk.update(frames[0].left)
    obs = trk.update(img)
    assert obs.status == "lost" and "frame is" in obs.reason and obs.marker_ids.size == 0
    again = trk.update(frames[1].left)
    assert again.ok and again.epoch == first.epoch and again.marker_ids.tolist() == [0, 1, 2, 3]
    # a tracker that never saw the suture: lost with the reason, no exception
    fresh = SutureTracker().update(img)
    assert fresh.status == "lost" and fresh.reason


def test_thread_never_visible_is_lost_with_a_reason(paper_frames):
    sc, frames = paper_frames
    h, w = frames[0].left.shape[:2]
    tissue = cv2.resize(frames[0].left[:100], (w, h), interpolation=cv2.INTER_LINEAR)  # tissue above the suture
    trk = SutureTracker()
    for _ in range(3):
        obs = trk.update(tissue)
        assert obs.status == "lost" and obs.reason


def test_too_few_markers_to_acquire(make_scene):
    """Only 2 markers visible at the first frame: not enough to check a lattice, so no identities yet."""
    sc0 = make_scene("paper", n_frames=1, seed=14)
    m = render_frame(sc0, 0).truth.markers_px_left
    occ = tuple(Occluder(first_frame=0, last_frame=0, center_px=(float(m[j, 0]), float(m[j, 1])), radius_px=16.0,
                         views=("left",)) for j in (1, 2))
    sc = make_scene("paper", n_frames=1, seed=14, occluders=occ)
    obs = SutureTracker().update(render_frame(sc, 0).left)
    assert obs.status == "lost" and "need 3" in obs.reason
    # min_markers=2 accepts them (unchecked)
    obs = SutureTracker(TrackerConfig(min_markers=2)).update(render_frame(sc, 0).left)
    assert obs.ok and obs.marker_ids.size == 2
