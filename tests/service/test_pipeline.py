"""service.pipeline.Pipeline on rendered frames: statuses, tare, summary, bad frames, bad options."""

import numpy as np
import pytest

from mono_core.errors import InputError
from service.pipeline import Pipeline
from service.sources import Frame
from service.synthetic import SyntheticRig, preset, render_frame

SMALL = SyntheticRig.endoscope(width_px=640, height_px=512, f_px=550.0)


def _frames(sc, n, *, stereo):
    views = ("left", "right") if stereo else ("left",)
    for i in range(n):
        fr = render_frame(sc, i, views=views)
        yield Frame(index=i, t_s=sc.t_s(i), t_capture_ns=0, left=fr.left, right=fr.right), fr.truth


@pytest.fixture(scope="module")
def still_stereo():
    sc = preset("still", rig=SMALL, n_frames=14, seed=3)
    return list(_frames(sc, 14, stereo=True))


def test_mono_tare_and_retare():
    sc = preset("still", rig=SMALL, n_frames=12, seed=1)
    pipe = Pipeline(tare_frames=3)
    frames = list(_frames(sc, 12, stereo=False))
    recs = [pipe.process(f) for f, _ in frames[:6]]
    assert [r.status for r in recs] == ["tare", "tare", "ok", "ok", "ok", "ok"]
    truth_len = np.linalg.norm(frames[0][1].markers_px_left[-1] - frames[0][1].markers_px_left[0])
    assert pipe.reference == pytest.approx(truth_len, abs=0.2)         # px
    for r in recs[2:]:
        assert abs(r.strain) < 5 * r.strain_sigma + 1e-5 and r.visible_strain == r.strain
    assert pipe.tare() is None and pipe.reference is None
    recs = [pipe.process(f) for f, _ in frames[6:]]
    assert [r.status for r in recs] == ["tare", "tare", "ok", "ok", "ok", "ok"]
    s = pipe.summary()
    assert s.mode == "mono" and s.frames == 12 and s.counts == {"tare": 4, "ok": 8}
    assert s.strain_min <= s.strain_max and s.processing_fps > 0
    assert "mono: 12 frames: ok 8, tare 4" in s.describe()


def test_stereo_tare_reference_and_statuses(still_stereo):
    import tempfile

    from stereo.rig import Rig
    with tempfile.TemporaryDirectory() as d:
        SMALL.write_cameramodels(d)
        rig = Rig.load(d)
    pipe = Pipeline(rig=rig, tare_frames=4)
    recs = [pipe.process(f) for f, _ in still_stereo[:8]]
    assert [r.status for r in recs] == ["tare"] * 4 + ["ok"] * 4
    truth = still_stereo[0][1]
    assert pipe.reference == pytest.approx(truth.length_mm, abs=0.1)     # mm (sigma ~0.02 mm here)
    for r in recs[4:]:
        assert r.reference_length_mm == pytest.approx(pipe.reference)
        assert abs(r.strain) < 5 * r.strain_sigma and len(r.segment_strains) == 4
        assert np.max(np.abs(np.subtract(r.markers_mm, truth.markers_mm))) < 0.5   # mm
    # a mono frame, a corrupt frame and a black frame: statuses with reasons, no number
    f = still_stereo[8][0]
    mono = pipe.process(Frame(index=8, t_s=f.t_s, t_capture_ns=0, left=f.left))
    assert mono.status == "error" and "right view" in mono.reason and mono.strain is None
    bad = pipe.process(Frame(index=9, t_s=0.3, t_capture_ns=0, left=None, error="frame 9 cannot be decoded"))
    assert bad.status == "error" and bad.reason == "frame 9 cannot be decoded"
    black = np.zeros_like(f.left)
    lost = pipe.process(Frame(index=10, t_s=0.33, t_capture_ns=0, left=black, right=black))
    assert lost.status == "lost" and lost.strain is None and lost.reason
    # back to good frames: re-acquired; ok again (or re-collecting its reference after re-acquisition)
    after = [pipe.process(fr).status for fr, _ in still_stereo[11:]]
    assert after[-1] in ("ok", "tare") and "lost" not in after[1:]
    assert pipe.summary().counts["error"] == 2


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(tare_frames=0), "tare_frames"),
    (dict(tare_frames=2.5), "tare_frames"),
    (dict(reference_length_mm=40.0), r"missing camera .* and working_distance_mm"),
    (dict(reference_length_mm=40.0, working_distance_mm=60.0), r"missing camera \(the camera model"),
    (dict(working_distance_mm=60.0), "working_distance_mm is only used with reference_length_mm"),
    (dict(working_distance_mm=-1.0), "working_distance_mm must be a positive length"),
    (dict(reference_length_mm=40.0, reference_length_px=700.0), "not both"),
    (dict(camera="left.cameramodel"), "camera must be a MonoCamera"),
    (dict(reference_length_px=-1.0), "reference_length_px"),
    (dict(markers=(1, 1)), "markers"),
    (dict(markers=(-1, 2)), "markers"),
])
def test_bad_options(kwargs, match):
    with pytest.raises(InputError, match=match):
        Pipeline(**kwargs)


def test_mono_given_reference_length_px_needs_no_tare():
    sc = preset("still", rig=SMALL, n_frames=3, seed=2)
    frames = list(_frames(sc, 3, stereo=False))
    q = frames[0][1].markers_px_left
    true_len = float(np.linalg.norm(q[-1] - q[0]))
    pipe = Pipeline(tare_frames=5, reference_length_px=true_len * 1.01)   # a reference 1 % too long
    recs = [pipe.process(f) for f, _ in frames]
    assert [r.status for r in recs] == ["ok"] * 3
    for r in recs:  # the strain follows the given reference: -1/1.01 + 1 = -0.99 %
        assert r.strain == pytest.approx(1 / 1.01 - 1, abs=5 * r.strain_sigma + 2e-5)


def test_mono_camera_undistorts_to_the_ideal_pinhole(tmp_path):
    """MonoCamera: the renderer's distorted projections -> f X / Z + c of the pinhole with f = (fx + fy) / 2."""
    from service.pipeline import MonoCamera
    rig = SyntheticRig.endoscope()                                       # k1 = -0.12, fy = 1.0005 fx
    rig.write_cameramodels(tmp_path)
    (tmp_path / "right.cameramodel").unlink()                            # mono reads the left model only
    cam = MonoCamera.load(tmp_path)
    assert cam.imagersize == (1280, 1024)
    left = rig.left
    assert cam.focal_px == pytest.approx(0.5 * (left.fx_px + left.fy_px))
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-25, 25, 50), rng.uniform(-20, 20, 50), rng.uniform(50, 80, 50)])
    q, _ = rig.project(p)
    ideal = cam.focal_px * p[:, :2] / p[:, 2:3] + [left.cx_px, left.cy_px]
    assert np.max(np.abs(q - ideal)) > 5.0                               # the distortion is real (px)
    assert np.max(np.abs(cam.undistort_px(q) - ideal)) < 1e-6            # px
    cam.check_image_size(1280, 1024, source="v")
    with pytest.raises(InputError, match=r"v: view size 640x512 px does not match the camera model \(1280x1024"):
        cam.check_image_size(640, 512, source="v")
    with pytest.raises(InputError, match="missing camera model file.*left.cameramodel"):
        MonoCamera.load(_empty(tmp_path))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_mono_reference_length_mm_is_l_f_over_z(tmp_path):
    """Pipeline(camera=, reference_length_mm=L, working_distance_mm=Z) on a fronto-parallel still suture at Z:
    reference L f / Z px, strain 0 within the noise from the first frame (no tare), records carry L."""
    from service.pipeline import MonoCamera
    sc = preset("paper", rig=SMALL, n_frames=3, seed=2, depth_mm=60.0)
    SMALL.write_cameramodels(tmp_path)
    cam = MonoCamera.load(tmp_path)
    pipe = Pipeline(camera=cam, reference_length_mm=40.0, working_distance_mm=60.0, tare_frames=5)
    assert pipe.reference == pytest.approx(40.0 * cam.focal_px / 60.0)
    recs = [pipe.process(f) for f, _ in _frames(sc, 3, stereo=False)]
    assert [r.status for r in recs] == ["ok"] * 3
    for r in recs:   # noise (5 sigma) + the markers' systematic band-centre offset, 2 x 0.02 px
        assert abs(r.strain) < 5 * r.strain_sigma + 2 * 0.02 / pipe.reference
        assert r.reference_length_mm == 40.0
    assert "px (undistorted)" in pipe.summary().describe()


def test_pipeline_from_options_with_a_loaded_rig(tmp_path):
    """The shared construction of measure/serve: a preloaded rig is used as is (stereo) or for its left model
    (mono); sizes are checked against the source; option errors name the command-line options."""
    from service.pipeline import pipeline_from_options
    from stereo.rig import Rig
    SMALL.write_cameramodels(tmp_path)
    rig = Rig.load(tmp_path)
    kw = dict(frame_size=(640, 512), source_name="src", rig_dir=str(tmp_path))
    stereo = pipeline_from_options(stereo=True, rig=rig, tare_frames=3, **kw)
    assert stereo.mode == "stereo" and stereo.rig is rig and stereo.tare_frames == 3
    mono = pipeline_from_options(stereo=False, rig=rig, reference_length_mm=40.0, working_distance_mm=60.0, **kw)
    assert mono.mode == "mono" and mono.rig is None and mono.camera.model is rig.left
    assert mono.reference == pytest.approx(40.0 * mono.camera.focal_px / 60.0)
    with pytest.raises(InputError, match="src: view size 1280x1024 px does not match the rig"):
        pipeline_from_options(stereo=True, rig=rig, **{**kw, "frame_size": (1280, 1024)})
    with pytest.raises(InputError, match="--one-point is a mono tracking mode"):
        pipeline_from_options(stereo=True, one_point=True, **kw)


def test_stereo_absolute_reference_carries_the_calibration_uncertainty(still_stereo, tmp_path):
    """The report's projection uncertainty enters strain_sigma (in quadrature with the marker noise): against
    --reference-length-mm a calibration error is a strain error; with a tare it largely cancels, but not
    entirely at the estimator's precision, so it is kept there too."""
    import json

    from stereo.rig import Rig
    bare, reported = tmp_path / "bare", tmp_path / "reported"
    for d in (bare, reported):
        SMALL.write_cameramodels(d)
    cams = {v: {"projection_uncertainty_px": {"centre": 0.2}} for v in ("left", "right")}
    (reported / "calibration.json").write_text(json.dumps({"cameras": cams}))
    L = float(still_stereo[0][1].length_mm)
    for kw, n in ((dict(reference_length_mm=L), 3), (dict(tare_frames=2), 4)):
        recs = {d.name: [Pipeline(rig=Rig.load(d), **kw)] for d in (bare, reported)}
        sig = {}
        for name, (pipe,) in recs.items():
            out = [pipe.process(f) for f, _ in still_stereo[:n]]
            assert out[-1].status == "ok", (kw, out[-1].reason)
            sig[name] = out[-1].strain_sigma
        assert sig["reported"] > 1.5 * sig["bare"], (kw, sig)  # 0.2 px dominates the ~0.01-0.03 px marker noise


def test_auto_retare_option_reaches_both_meters(tmp_path):
    from stereo.rig import Rig
    SMALL.write_cameramodels(tmp_path)
    rig = Rig.load(tmp_path)
    assert Pipeline(rig=rig)._estimator.auto_retare is False          # default: no silent re-tare
    assert Pipeline(rig=rig, auto_retare=True)._estimator.auto_retare is True
    assert Pipeline()._mono_strain._meter.auto_retare is False
    assert Pipeline(auto_retare=True)._mono_strain._meter.auto_retare is True


def test_suture_hidden_in_the_right_view_is_one_view_without_strain(tmp_path):
    """An instrument hides the whole suture in the right view for a few frames: 'one_view', no number; the
    measurement resumes (same identities, same reference) when it moves away."""
    from service.synthetic import Occluder, frame_truth
    from stereo.rig import Rig

    base = preset("still", rig=SMALL, n_frames=12, seed=5)
    q = frame_truth(base, 0).markers_px_right
    centre = tuple(q.mean(axis=0))
    radius = float(np.linalg.norm(q[-1] - q[0])) / 2 + 60.0  # covers the thread and its ends
    sc = base.with_(occluders=(Occluder(5, 7, centre, radius, views=("right",)),))
    SMALL.write_cameramodels(tmp_path)
    pipe = Pipeline(rig=Rig.load(tmp_path), tare_frames=3)
    recs = [pipe.process(f) for f, _ in _frames(sc, 12, stereo=True)]
    for r in recs[5:8]:
        # the right tracker either loses the suture ('one_view') or, searching the rest of the view, locks on a
        # vessel, which the epipolar check rejects ('mismatch'): never a number
        assert r.status in ("one_view", "mismatch") and r.strain is None and r.markers_mm is None, r.reason
    assert recs[5].status == "one_view" and "right view" in recs[5].reason
    assert [r.status for r in recs[8:]] == ["ok"] * 4
    assert recs[8].reference_length_mm == pytest.approx(recs[4].reference_length_mm)   # the same reference
