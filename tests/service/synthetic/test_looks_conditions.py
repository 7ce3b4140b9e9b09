"""Looks and conditions of the synthetic renderer (issue 10): seeded, the default look unchanged, every condition
doing what it says, and a ground truth of visible markers consistent with the images."""

import hashlib
import json
import math

import cv2
import numpy as np
import pytest

from service.synthetic import frame_truth, preset, render_view, transform
from service.synthetic.conditions import (CONDITION_NAMES, Defocus, Exposure, MotionBlur, _disc_kernel,
                                          _line_kernel, condition_scenario)
from service.synthetic.evaluate import (ConditionResult, _score_arrays, check_goals, encode_mjpg, make_scenario,
                                        run_condition, scaled_rig)
from service.synthetic.look import Look

HALF = scaled_rig(0.5)  # 640x512, f 550 px: the same scene in mm, smaller images

# sha256 (first 32 hex digits) of views rendered by the renderer before looks existed (commit dc1d777)
BEFORE_LOOKS = {("oblique", 0, "left"): "d19c89f0cedaca3f152320d31746e1df",
                ("oblique", 150, "right"): "f659d564ad136861baf248f487277e4a",
                ("paper", 50, "left"): "bc0b41d098defde7f924cdc54b9c6566",
                ("rigid", 10, "right"): "ad56496bd19cd45e20237aa1d9de8d5b"}


def _sha(img):
    return hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()[:32]


# ------------------------------------------------------------------------------------------------ looks


@pytest.mark.parametrize("key", sorted(BEFORE_LOOKS))
def test_default_look_is_pixel_identical_to_before(key):
    name, frame, view = key
    assert _sha(render_view(preset(name), frame, view)) == BEFORE_LOOKS[key]
    # the explicit default look takes the same path
    assert _sha(render_view(preset(name, look=Look.default()), frame, view)) == BEFORE_LOOKS[key]


def test_random_looks_are_seeded_and_reproducible():
    assert Look.random(7) == Look.random(7)
    assert Look.random(7) != Look.random(8)
    assert Look.default().is_default and not Look.random(0).is_default
    sc = preset("oblique", rig=HALF, n_frames=3, look=Look.random(7))
    a, b = render_view(sc, 2, "left"), render_view(preset("oblique", rig=HALF, n_frames=3, look=Look.random(7)),
                                                   2, "left")
    assert np.array_equal(a, b)
    other = render_view(preset("oblique", rig=HALF, n_frames=3, look=Look.random(8)), 2, "left")
    default = render_view(preset("oblique", rig=HALF, n_frames=3), 2, "left")
    assert np.abs(a.astype(int) - other).mean() > 5 and np.abs(a.astype(int) - default).mean() > 5
    assert "look 7" in Look.random(7).describe() and "\n" not in Look.random(7).describe()
    json.dumps(Look.random(7).to_dict())


def test_random_looks_cover_the_families():
    looks = [Look.random(s) for s in range(60)]
    names = " ".join(lk.name for lk in looks)
    for material in ("white braided", "blue monofilament", "violet monofilament", "green"):
        assert material in names
    striped = [lk for lk in looks if lk.stripe > 0]
    assert striped and any(lk.stripe == 0 for lk in looks)
    assert all(abs(lk.stripe_offset) >= 0.25 for lk in striped)  # the stripe is off-centre
    assert any(lk.edge_mm > 0 for lk in looks) and any(lk.ragged_mm > 0 for lk in looks)
    assert min(lk.ink for lk in looks) < 0.7 < max(lk.ink for lk in looks)
    assert all(lk.crossing_vessels >= 1 for lk in looks)
    assert len({lk.texture_sigma_px for lk in looks}) >= 3 and any(lk.blood for lk in looks)
    assert min(lk.gamma for lk in looks) < 0.9 and max(lk.gamma for lk in looks) > 1.1


def _marker_centroids(sc, frame, view):
    """Centroid of each marker's own signal: the render with ink 0 minus the render (no noise, no rounding)."""
    plain = sc.with_(look=sc.look.replace(ink=0.0))
    sig = (render_view(plain, frame, view, quantize=False) - render_view(sc, frame, view, quantize=False)).sum(2)
    truth = frame_truth(sc, frame)
    q_true = truth.markers_px_left if view == "left" else truth.markers_px_right
    out = []
    for q in q_true:
        x0, y0 = int(round(q[0])), int(round(q[1]))
        ys, xs = np.mgrid[y0 - 45: y0 + 46, x0 - 45: x0 + 46]  # the whole band and its soft ends
        w = sig[y0 - 45: y0 + 46, x0 - 45: x0 + 46]
        out.append(np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum())
    return np.array(out), q_true


@pytest.mark.parametrize("changes", [{"ragged_mm": 0.12}, {"length_jitter_mm": 0.15, "edge_mm": 0.2},
                                     {"shading": 0.4, "stripe": 80.0, "stripe_offset": 0.45, "stripe_mottle": 0.0}])
def test_a_look_does_not_move_the_markers(changes):
    """Ragged ends, length jitter, soft edges, shading and a continuous off-centre stripe leave each marker's
    centroid along the thread on the projection of its centre (the renderer's own accuracy: 0.004 px for a
    fronto-parallel marker without distortion, 0.011 px with it; the shading of the blurred skirt of the thread
    adds up to 0.02 px, a ragged end ~0.01 px). A broken (mottled) stripe or a braid do move the apparent centre:
    that is the point."""
    plain = dict(noise_grey=0.0, braid=0.0, vignetting=0.0, exposure=1.0, gamma=1.0, ragged_mm=0.0,
                 length_jitter_mm=0.0, edge_mm=0.0, stripe=0.0, shading=0.0)
    look = Look.random(5).replace(**{**plain, **changes})
    sc = preset("paper", n_frames=1, flicker=0.0, look=look)  # full size: ~6 px across the thread
    c, q = _marker_centroids(sc, 0, "left")
    e = sc.direction[0][:2] / np.linalg.norm(sc.direction[0][:2])
    assert np.abs((c - q) @ e).max() < 0.03


# ------------------------------------------------------------------------------------------------ conditions


def _without(sc):
    return sc.with_(condition=None)


def test_occlusion_hides_markers_as_the_truth_says():
    sc = condition_scenario("occlusion", n_frames=60, rig=HALF)
    inst = sc.condition
    n_both = np.array([frame_truth(sc, f).n_visible_both for f in range(sc.n_frames)])
    assert np.all(n_both[: inst.f0 - inst.move] == 5) and np.all(n_both[inst.f1 + inst.move:] == 5)
    during = n_both[inst.f0: inst.f1]
    assert during.min() >= 2 and during.max() <= 4 and np.mean(during <= 4) > 0.9  # 1-2 markers at a time
    checked = 0
    for f in range(inst.f0, inst.f1, 3):
        tr = frame_truth(sc, f)
        for view, vis in (("left", tr.visible_left), ("right", tr.visible_right)):
            a = render_view(sc, f, view).astype(int)
            b = render_view(_without(sc), f, view).astype(int)  # the same noise: differs only under the shaft
            changed = np.abs(a - b).sum(axis=2) > 0
            cam = getattr(sc.rig, view)
            T = np.eye(4) if view == "left" else sc.rig.T_right_left
            for k, uk in enumerate(sc.spec.u_markers_mm):
                u = uk + np.linspace(-0.5, 0.5, 9) * sc.spec.marker_length_mm
                q = cam.project(transform(T, sc.material_points_mm(f, u)))
                near = [changed[int(round(y)) - 3: int(round(y)) + 4, int(round(x)) - 3: int(round(x)) + 4].any()
                        for x, y in q]
                on = [changed[int(round(y)), int(round(x))] for x, y in q]
                if vis[k]:  # visible: the shaft touches no point of its band
                    assert not any(on)
                else:  # hidden: the shaft is over (or within the 1.5 px margin of) its band
                    assert any(near)
                    checked += 1
    assert checked >= 5


def test_leave_view_markers_leave_one_then_both_views():
    sc = condition_scenario("leave_view", n_frames=90, rig=HALF)
    W, H = HALF.left.width_px, HALF.left.height_px
    one_view_only = both_out = 0
    for f in range(sc.n_frames):
        tr = frame_truth(sc, f)
        for vis, q in ((tr.visible_left, tr.markers_px_left), (tr.visible_right, tr.markers_px_right)):
            inside = (q[:, 0] >= 0) & (q[:, 0] <= W - 1) & (q[:, 1] >= 0) & (q[:, 1] <= H - 1)
            assert np.all(vis <= inside)  # visible implies inside the image
        one_view_only += int(np.any(tr.visible_left != tr.visible_right))
        both_out += int(np.any(~tr.visible_left & ~tr.visible_right))
        assert tr.n_visible_both == int(np.count_nonzero(tr.visible_left & tr.visible_right))
    assert one_view_only > 0 and both_out > 0
    assert frame_truth(sc, 0).n_visible_both == 5 and frame_truth(sc, sc.n_frames - 1).n_visible_both == 5
    assert min(frame_truth(sc, f).n_visible_both for f in range(sc.n_frames)) >= 2


def _edge_width(img_row):
    """10-90 % width (px) of a rising step in a 1D profile."""
    p = (img_row - img_row.min()) / (img_row.max() - img_row.min())
    x = np.arange(len(p))
    return float(np.interp(0.9, p, x) - np.interp(0.1, p, x))


def test_motion_blur_widens_edges_by_its_length():
    sc = condition_scenario("motion_blur", n_frames=60, rig=scaled_rig(1.0))
    mb = sc.condition
    assert isinstance(mb, MotionBlur)
    on = mb.length > 0
    assert 0.4 < on.mean() < 0.95 and mb.length[on].min() >= 5 - 1e-9 and mb.length[on].max() <= 15 + 1e-9
    for L in (5.0, 10.0, 15.0):
        step = np.zeros((41, 81, 3), np.float32)
        step[:, 40:] = 200.0
        k = _line_kernel(L, 0.0)  # horizontal motion across a vertical edge
        assert abs(k.sum() - 1) < 1e-5
        blurred = cv2.filter2D(step, -1, k, borderType=cv2.BORDER_REFLECT)
        assert _edge_width(blurred[20, :, 0]) == pytest.approx(0.8 * L, abs=1.0)
        along = cv2.filter2D(step, -1, _line_kernel(L, math.pi / 2), borderType=cv2.BORDER_REFLECT)
        assert _edge_width(along[20, :, 0]) < 1.5  # motion along the edge does not blur it
    # on rendered frames: the thread's image is smeared (less high-frequency energy) in a burst
    f = int(np.flatnonzero(mb.length > 12)[0]) if np.any(mb.length > 12) else int(np.argmax(mb.length))
    a = render_view(sc.with_(noise_grey=0.0), f, "left").astype(np.float32)
    b = render_view(_without(sc).with_(noise_grey=0.0), f, "left").astype(np.float32)
    assert cv2.Laplacian(a, cv2.CV_32F).var() < 0.5 * cv2.Laplacian(b, cv2.CV_32F).var()


def test_defocus_edge_width_grows_with_radius():
    widths = []
    for R in (2.0, 4.0, 6.0):
        step = np.zeros((41, 81, 3), np.float32)
        step[:, 40:] = 200.0
        k = _disc_kernel(R)
        assert abs(k.sum() - 1) < 1e-5
        w = _edge_width(cv2.filter2D(step, -1, k, borderType=cv2.BORDER_REFLECT)[20, :, 0])
        assert R < w < 2.0 * R
        widths.append(w)
    assert widths == sorted(widths)
    d = condition_scenario("defocus", n_frames=60, rig=HALF).condition
    assert isinstance(d, Defocus) and d.radius.min() >= 2 - 1e-9 and d.radius.max() > 5.5


def test_smoke_lowers_contrast():
    sc = condition_scenario("smoke", n_frames=60, rig=HALF, noise_grey=0.0)
    f = int(np.argmax(sc.condition.density))
    assert sc.condition.density[f] > 0.4 and sc.condition.density[0] == 0.0
    a = render_view(sc, f, "left").astype(np.float32)
    b = render_view(_without(sc), f, "left").astype(np.float32)
    # the haze's own spatial variation adds some: the tissue's grey-level spread still drops by > 20 %
    assert a.mean(2).std() < 0.8 * b.mean(2).std()
    # and the thread's own contrast against the tissue next to it
    tr = frame_truth(sc, f)
    q = (tr.markers_px_left[1] + tr.markers_px_left[2]) / 2
    x, y = int(round(q[0])), int(round(q[1]))
    assert np.ptp(a[y - 6: y + 7, x - 6: x + 7].mean(2)) < 0.7 * np.ptp(b[y - 6: y + 7, x - 6: x + 7].mean(2))


def test_exposure_steps_gain_and_gamma():
    sc = condition_scenario("exposure", n_frames=90, rig=HALF, noise_grey=0.0, flicker=0.0)
    ex = sc.condition
    assert isinstance(ex, Exposure)
    assert ex.gain.min() < 0.85 and ex.gain.max() > 1.15 and 0.6 <= ex.gain.min() and ex.gain.max() <= 1.4
    assert np.ptp(ex.gamma) > 0.1 and 0.8 <= ex.gamma.min() and ex.gamma.max() <= 1.25
    # steps, not drifts: most frames equal their predecessor
    assert np.mean(np.diff(ex.gain) == 0) > 0.6
    f = int(np.argmax(ex.gain))
    assert ex.gain[f] > 1.0
    a = render_view(sc, f, "left", quantize=False)
    b = render_view(_without(sc), f, "left", quantize=False)
    expect = 255.0 * np.clip(b * ex.gain[f] / 255.0, 0, 1) ** (1.0 / ex.gamma[f])
    assert np.abs(a - expect).max() < 0.01  # float32


def test_glare_saturates_the_thread():
    sc = condition_scenario("glare", n_frames=30, rig=HALF)
    for f in (0, 15, 29):  # from the first frame on (the tare too)
        tr = frame_truth(sc, f)
        img = render_view(sc, f, "left")
        plain = render_view(_without(sc), f, "left")
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.polylines(mask, [np.round(tr.markers_px_left).astype(np.int32)], False, 255, 15)
        q = tr.markers_px_left
        ext = np.round(np.vstack([q[0] - 0.7 * (q[1] - q[0]), q, q[-1] + 0.7 * (q[-1] - q[-2])])).astype(np.int32)
        cv2.polylines(mask, [ext], False, 255, 15)
        sat = (img.min(axis=2) >= 250) & (mask > 0)
        assert sat.sum() >= 5
        assert ((plain.min(axis=2) >= 250) & (mask > 0)).sum() < sat.sum()
        assert tr.n_visible_both == 5  # glare hides nothing geometrically


def test_compress_really_changes_bytes(tmp_path):
    sc = condition_scenario("compress", n_frames=3, rig=HALF, noise_grey=0.0)  # noise would hide the artefacts
    assert sc.condition.jpeg_quality == 20
    lo = encode_mjpg(sc, tmp_path / "q20.avi", 20)
    hi = encode_mjpg(sc, tmp_path / "q95.avi", 95)
    assert lo.stat().st_size < 0.5 * hi.stat().st_size
    orig = np.hstack([render_view(sc, 1, "left"), render_view(sc, 1, "right")]).astype(int)
    errs = []
    for path in (lo, hi):
        cap = cv2.VideoCapture(str(path))
        cap.read()
        ok, img = cap.read()
        cap.release()
        assert ok and img.shape == orig.shape
        errs.append(np.abs(img.astype(int) - orig).mean())
    assert errs[0] > 1.25 * errs[1] and errs[0] > 1.0  # (4:2:0 chroma costs both ~1 grey level already)


def test_every_condition_renders_with_a_consistent_truth():
    for name in CONDITION_NAMES:
        sc = condition_scenario(name, n_frames=24, rig=scaled_rig(0.25), seed=3)
        for f in (0, 12, 23):
            img = render_view(sc, f, "right")
            assert img.shape == (256, 320, 3) and img.dtype == np.uint8
            d = frame_truth(sc, f).to_dict()
            json.dumps(d)
            assert d["n_visible_both"] == sum(a and b for a, b in zip(d["visible_left"], d["visible_right"]))
        assert sc.condition.describe().startswith(name)
    with pytest.raises(Exception, match="unknown condition"):
        condition_scenario("rain")


def test_a_smaller_rig_renders_the_same_scene():
    full, half = make_scenario("occlusion", n_frames=60), make_scenario("occlusion", n_frames=60, scale=0.5)
    for f in (0, 30):
        a, b = frame_truth(full, f), frame_truth(half, f)
        assert np.allclose(a.markers_mm, b.markers_mm)
        assert np.array_equal(a.visible_left, b.visible_left) or f == 30  # margins scale; borderline allowed
        c_half = np.array([half.rig.left.cx_px, half.rig.left.cy_px])
        c_full = np.array([full.rig.left.cx_px, full.rig.left.cy_px])
        assert np.allclose((b.markers_px_left - c_half) * 2, a.markers_px_left - c_full, atol=1e-6)


# ------------------------------------------------------------------------------------------------ evaluation


def _arrays(status, strain, truth, sigma, nvis=None, after=None):
    n = len(status)
    return _score_arrays("glare", seed=0, scale=1.0, look="default look", condition="c", status=status,
                         reason=[""] * n, strain=np.asarray(strain, float), sigma=np.asarray(sigma, float),
                         truth=np.asarray(truth, float),
                         n_visible_both=np.asarray(nvis if nvis is not None else [5] * n),
                         after=np.asarray(after if after is not None else [True] * n), run_id=np.zeros(n, int),
                         processing_fps=1.0, render_s=0.0, tare_end=0, counts={})


def test_scoring_definitions():
    nan = float("nan")
    r = _arrays(["tare", "ok", "ok", "ok", "lost"], [nan, 0.001, 0.0035, 0.002, nan], [0, 0.001, 0.001, 0.0021, 0.0],
                [nan, 0.0001, 0.0001, 0.0001, nan], after=[False, True, True, True, True])
    assert r.coverage == pytest.approx(3 / 4)
    err = np.array([0.0, 0.0025, -0.0001])
    assert r.rmse == pytest.approx(np.sqrt(np.mean(err ** 2))) and r.max_error == pytest.approx(0.0025)
    assert r.wrong_ok == 1
    assert r.within_2sigma == pytest.approx(2 / 3) and r.beyond_4sigma == pytest.approx(1 / 3)
    goals = check_goals(r)
    assert any("wrong_ok 1" in g for g in goals) and any("coverage 75.0 %" in g for g in goals)


def test_run_condition_uses_the_pipeline_and_returns_per_frame_arrays():
    r = run_condition("random", seed=2, n_frames=24, scale=0.5)
    assert isinstance(r, ConditionResult) and r.frames == 24
    assert sum(r.counts.values()) == 24 and len(r.status) == len(r.reason) == 24
    assert r.strain.shape == r.truth.shape == r.sigma.shape == r.n_visible_both.shape == (24,)
    assert r.tare_end is not None and r.counts.get("tare", 0) >= 10  # tare_frames 10, as measure
    ok = np.array([s == "ok" for s in r.status])
    assert np.all(np.isfinite(r.strain[ok])) and np.all(np.isnan(r.strain[~ok]))
    assert 0.0 <= r.coverage <= 1.0 and isinstance(check_goals(r), list)
    assert "look 2" in r.look
    json.dumps(r.summary())
