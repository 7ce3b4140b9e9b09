"""The compiled kernels of the partial-visibility step (issue 10) against their plain-numpy references
(``mono_core._reference``), on the inputs the tracker really gives them: rendered frames with an occluder
sweeping along the thread (markers hidden, coming back), a glare spot and a false dip, so every gate branch that
these frames reach is compared. Floating-point sums are in a different order (normal equations vs lstsq), hence
the relative tolerances (1e-7 on positions of ~100 px is 1e-5 px, far below the 0.01 px noise)."""

from __future__ import annotations

import cv2
import numpy as np

from mono_core import _kernels, _reference
from mono_core.noise import ExcessNoise
from mono_core.profile import Centreline, kernel_line_args
from mono_core.tracker import SutureTracker
from service.synthetic import Occluder, render_frame


class _Recording(SutureTracker):
    """A tracker that records the compiled calls' inputs and outputs of every tracking step."""

    def __init__(self):
        self.gate_calls = []
        super().__init__()

    def _gate_codes(self, args):  # noqa: D102 - recording
        out = _kernels.gate_markers(*args)
        self.gate_calls.append((args, out))
        return out


def _frames(make_scene):
    n = 12
    sc0 = make_scene("paper", n_frames=n, seed=31, n_markers=5)
    m = render_frame(sc0, 0).truth.markers_px_left
    occ = tuple(Occluder(first_frame=2 + 2 * j, last_frame=3 + 2 * j, center_px=(float(m[j, 0]), float(m[j, 1]) + 2),
                         radius_px=14.0, views=("left",)) for j in range(4))
    sc = make_scene("paper", n_frames=n, seed=31, n_markers=5, occluders=occ)
    frames = []
    for i in range(n):
        img = render_frame(sc, i).left.copy()
        if i == 10:  # glare at marker 4's edge
            u = (m[4] - m[3]) / np.linalg.norm(m[4] - m[3])
            c = m[4] + 7.0 * u
            cv2.circle(img, (int(round(c[0])), int(round(c[1]))), 3, (255, 255, 255), -1)
        frames.append(img)
    return frames


def test_gate_state_view_and_saturation_kernels_match_their_references(make_scene, monkeypatch):
    frames = _frames(make_scene)
    state_calls, view_calls, sat_calls = [], [], []
    k_state, k_view, k_sat = _kernels.track_state, _kernels.markers_in_view, _kernels.saturated_counts

    def rec(store, fn):
        def wrapped(*a):
            out = fn(*a)
            store.append((a, out))
            return out
        return wrapped

    monkeypatch.setattr(_kernels, "track_state", rec(state_calls, k_state))
    monkeypatch.setattr(_kernels, "markers_in_view", rec(view_calls, k_view))
    monkeypatch.setattr(_kernels, "saturated_counts", rec(sat_calls, k_sat))
    trk = _Recording()
    statuses = [trk.update(f) for f in frames]
    assert all(o.ok for o in statuses), [o.reason for o in statuses]
    codes = np.concatenate([out[0] for _, out in trk.gate_calls])
    assert (codes == 0).any() and (codes != 0).any()  # accepted and rejected markers both compared
    assert len(trk.gate_calls) == len(frames) - 1
    for args, (code, val, val2) in trk.gate_calls:
        r_code, r_val, r_val2 = _reference.gate_markers(*args)
        np.testing.assert_array_equal(code, r_code)
        np.testing.assert_allclose(val, r_val, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(val2, r_val2, rtol=1e-7, atol=1e-9)
    for a, out in state_calls:
        ref = _reference.track_state(*a)
        for x, y in zip(out[:-1], ref[:-1]):
            np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-7)
        assert abs(out[-1] - ref[-1]) < 1e-9
    for a, out in view_calls:
        ox, oy, ux, uy, q0, q1, q2, pred, lengths, L, W, margin, w, h = a
        line = Centreline(np.array([ox, oy]), np.array([ux, uy]), np.array([q0, q1, q2]))
        np.testing.assert_array_equal(out, _reference.markers_in_view(line, pred, lengths, L, W, margin, w, h))
    for a, out in sat_calls:
        img3, ch, ox, oy, ux, uy, q0, q1, q2, s_m, mlen, hw, level = a
        line = Centreline(np.array([ox, oy]), np.array([ux, uy]), np.array([q0, q1, q2]))
        np.testing.assert_array_equal(out, _reference.saturated_counts(img3[..., ch], 0, line, s_m, mlen, hw, level))
    assert max(out.max() for _, out in sat_calls) > 0  # the glare frame


def test_markers_in_view_at_the_border(paper_frames):
    """A line running out of the image: the kernel's out-of-view test is the reference's."""
    sc, frames = paper_frames
    h, w = frames[0].left.shape[:2]
    line = Centreline(np.array([20.0, 0.5 * h]), np.array([0.995, 0.0998]), np.array([0.3, -0.01, 1e-5]))
    pred = np.linspace(-60.0, 700.0, 9)
    lengths = np.linspace(8.0, 20.0, 9)
    _, _, ox, oy, ux, uy, q0, q1, q2 = kernel_line_args(frames[0].left, 0, line)
    out = _kernels.markers_in_view(ox, oy, ux, uy, q0, q1, q2, pred, lengths, 12.0, 10.0, 4.0, w, h)
    np.testing.assert_array_equal(out, _reference.markers_in_view(line, pred, lengths, 12.0, 10.0, 4.0, w, h))
    assert out.any() and not out.all()


def test_lattice_and_noise_kernels_match_their_references():
    rng = np.random.default_rng(4)
    for n in (2, 3, 4, 6, 9):
        for _ in range(20):
            ids = np.sort(rng.choice(np.arange(12), n, replace=False)).astype(np.float64)
            s = (rng.uniform(60, 120) * ids + rng.uniform(-50, 50)) / (rng.uniform(-0.05, 0.08) * ids + 1.0)
            s = s + rng.normal(0, 0.05, n)
            w = rng.uniform(0.5, 2.0, n)
            c_prior = float(rng.uniform(-0.02, 0.02))
            a = _kernels.lattice_fit(ids, s, w, c_prior, 2)
            b = _reference.lattice_fit(ids, s, w, c_prior, 2)
            assert a[0] == b[0]
            np.testing.assert_allclose(a[1:5], b[1:5], rtol=1e-7, atol=1e-9)
            if n >= 3:
                ok, r, q = _kernels.lattice_residuals(ids, s)
                rok, rr, rq = _reference.lattice_residuals(ids, s)
                assert ok == rok
                np.testing.assert_allclose(r, rr, atol=1e-8)
                np.testing.assert_allclose(q, rq, atol=1e-8)
    # the excess estimate from the rings: compiled vs array operations, on a jittering lattice
    en = ExcessNoise(60)
    ids = np.arange(5)
    for t in range(90):
        s = (90.0 * ids + 2.0 * t) / (0.04 * ids + 1.0) + rng.normal(0, 0.03, 5)
        if t == 40:
            en.break_sequence()
        en.update(ids if t % 17 else ids[1:], s if t % 17 else s[1:], np.full(5 if t % 17 else 4, 0.02))
    from mono_core.noise import _CLIP, _CLIPPED_MEAN, SCALE_MIN, SLOW_LAG
    got = _kernels.excess_from_ring(en._R, en._QV, en._Q, en._key, en._t, en._n, en.window, SLOW_LAG, _CLIP,
                                    _CLIPPED_MEAN, en.min_samples, SCALE_MIN ** 2)
    assert got[0] > 0.0 and got[1] == 1.0
    np.testing.assert_allclose(got, en.estimate_reference(), rtol=1e-9)
    # propagated sigmas 3x the jitter: no excess, a scale of ~1/3, the same both ways
    en = ExcessNoise(60, scale_min=SCALE_MIN)
    for t in range(90):
        s = (90.0 * ids + 2.0 * t) / (0.04 * ids + 1.0) + rng.normal(0, 0.01, 5)
        en.update(ids, s, np.full(5, 0.03))
    got = _kernels.excess_from_ring(en._R, en._QV, en._Q, en._key, en._t, en._n, en.window, SLOW_LAG, _CLIP,
                                    _CLIPPED_MEAN, en.min_samples, 0.04)
    assert got[0] == 0.0 and 0.25 < got[1] < 0.45
    got = _kernels.excess_from_ring(en._R, en._QV, en._Q, en._key, en._t, en._n, en.window, SLOW_LAG, _CLIP,
                                    _CLIPPED_MEAN, en.min_samples, SCALE_MIN ** 2)
    assert got[0] == 0.0 and got[1] == SCALE_MIN  # the floor
    np.testing.assert_allclose(got, en.estimate_reference(), rtol=1e-9)
    np.testing.assert_allclose(_kernels.scale_solve(d2 := rng.chisquare(1, 200) * 0.0002, np.full(200, 0.001),
                                                    12.25, 0.99, 0.04),
                               _reference.scale_solve(d2, np.full(200, 0.001), 12.25, 0.99, 0.04), rtol=1e-12)
    d2 = rng.chisquare(1, 200) * 0.002
    A, B = np.full(200, 0.001), np.full(200, 1.0)
    np.testing.assert_allclose(_kernels.excess_solve(d2, A, B, 12.25, 0.99),
                               _reference.excess_solve(d2, A, B, 12.25, 0.99), rtol=1e-12)


def test_profile_line_kernels_match_their_references(make_scene, monkeypatch):
    """The weighted profile lines (``profile_lines`` / ``profile_weighted``) as the tracking step calls them, on
    the rendered frames above: the lines' weights are the reference's for the followed width, the profile the
    reference's (bilinear samples, array operations)."""
    frames = _frames(make_scene)[:6]
    calls = []
    k_fit = _kernels.track_markers_fit

    def wrapped(*a):
        calls.append(a)
        return k_fit(*a)

    monkeypatch.setattr(_kernels, "track_markers_fit", wrapped)
    trk = SutureTracker()
    assert all(trk.update(f).ok for f in frames)
    assert len(calls) >= len(frames) - 1
    from mono_core.profile import EDGE_MARGIN_PX
    for a in calls:
        img3, ch, inv, ox, oy, ux, uy, q0, q1, q2, s0, s1, pred, L, search, t, wt = a[:17]
        half = float(wt[-1] + t[-1] + EDGE_MARGIN_PX)  # the width the weights were made for
        rt, rw = _reference.profile_lines(2.0 * half, -1, EDGE_MARGIN_PX)
        np.testing.assert_array_equal(t, rt)
        np.testing.assert_allclose(wt, rw, atol=1e-12)
        line = Centreline(np.array([ox, oy]), np.array([ux, uy]), np.array([q0, q1, q2]))
        s = np.arange(np.floor(s0), np.ceil(s1) + 1.0)
        got = _kernels.profile_weighted(img3, ch, ox, oy, ux, uy, q0, q1, q2, s, t, wt, inv)
        ref = _reference.profile_weighted(img3[..., ch], 0, line, s, t, wt, inv)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
