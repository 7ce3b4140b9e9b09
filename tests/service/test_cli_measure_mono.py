"""``suture-strain measure --left SRC [--rig DIR]`` (mono) end to end against the renderer's ground truth.

The clip: the ``paper`` preset (still fronto-parallel suture at 60 mm, clamped at marker 0; 5 markers 10 mm
apart), strain trapezoids to 0.2 % and 0.4 %, 5 frames/s, 1280x1024, lens distortion k1 = -0.12, left view only,
lossless video, with its true rig directory.
"""

import json

import numpy as np
import pytest

from service.cli import main
from service.schema import StrainRecord

TARE = 5           # the preset holds zero strain for its first 1 s = 5 frames
DEPTH_MM = 60.0    # the preset's working distance (default depth_mm)
SPAN_MM = 40.0     # 4 intervals x 10 mm between the outermost markers
N_FRAMES = 32       # 1 s lead + 2.2 s + 3.2 s of trapezoids, at 5 frames/s


def _jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    from service.synthetic import preset, write_scenario
    d = tmp_path_factory.mktemp("paper")
    sc = preset("paper", fps=5, hold_s=0.6, levels=(0.002, 0.004), rate_per_s=0.004, seed=11)
    write_scenario(sc, d, layout="pair", views=("left",))
    assert sc.n_frames == N_FRAMES
    return d


_RUNS: dict = {}


def _measure(paper, capsys, *opts):
    """Records and stderr of one ``measure`` run on the clip (each option set is run once per module)."""
    key = (str(paper), opts)
    if key not in _RUNS:
        out = paper / f"m{len(_RUNS)}.jsonl"
        code = main(["measure", "--left", str(paper / "left.avi"), "--out", str(out), *opts])
        err = capsys.readouterr().err
        assert code == 0, err
        _RUNS[key] = ([StrainRecord.from_dict(r) for r in _jsonl(out)], err)
    return _RUNS[key]


def _ok_errors(recs, truth):
    ok = [(r, t) for r, t in zip(recs, truth) if r.status == "ok"]
    e = np.array([r.strain - t["strain"] for r, t in ok])
    sigma = np.array([r.strain_sigma for r, _ in ok])
    return ok, e, sigma


@pytest.mark.parametrize("one_point", [False, True])
def test_mono_with_rig_against_the_applied_strain(paper, capsys, one_point):
    recs, err = _measure(paper, capsys, "--tare-frames", str(TARE), "--rig", str(paper / "rig"),
                         *(["--one-point"] if one_point else []))
    truth = _jsonl(paper / "truth.jsonl")
    assert f"mono: {N_FRAMES} frames: ok" in err and "px (undistorted)" in err
    assert "distortion is not corrected" not in err
    assert [r.status for r in recs[:TARE - 1]] == ["tare"] * (TARE - 1)
    ok, e, sigma = _ok_errors(recs, truth)
    assert len(ok) == N_FRAMES - TARE + 1
    assert max(t["strain"] for _, t in ok) == pytest.approx(0.004)      # the clip really strains
    # per-frame noise (reported sigma, ~0.002-0.003 %) plus the tare's mean over TARE frames; 3 sigma
    tol = 3.0 * np.sqrt(np.mean(sigma ** 2)) * np.sqrt(1.0 + 1.0 / TARE)
    assert np.sqrt(np.mean(e ** 2)) <= tol
    for r, t in ok:
        assert r.visible_strain == r.strain and r.markers_mm is None and r.angle_deg is None
        # markers_px as measured in the source (distorted): the undistorted ones are ~5 px away here
        assert np.max(np.abs(np.subtract(r.markers_px, t["markers_px_left"]))) < 0.3


def test_undistortion_removes_exactly_the_distortion_strain(paper, capsys):
    """Without --rig the distortion reads as strain (logged once); the difference between the two runs (same
    tracker, same noise) is the distortion strain predicted from the true projections."""
    from service.pipeline import MonoCamera

    with_rig, _ = _measure(paper, capsys, "--tare-frames", str(TARE), "--rig", str(paper / "rig"))
    without, err = _measure(paper, capsys, "--tare-frames", str(TARE))
    assert err.count("distortion is not corrected") == 1
    truth = _jsonl(paper / "truth.jsonl")
    _, e_rig, _ = _ok_errors(with_rig, truth)
    _, e_raw, _ = _ok_errors(without, truth)
    rmse_rig, rmse_raw = np.sqrt(np.mean(e_rig ** 2)), np.sqrt(np.mean(e_raw ** 2))
    assert rmse_rig < 0.6 * rmse_raw                                     # measured 0.0035 % vs 0.0080 %

    cam = MonoCamera.load(paper / "rig")
    q = np.array([t["markers_px_left"] for t in truth])                 # (n, 5, 2) true, distorted
    qu = cam.undistort_px(q)

    def visible(px):  # two-point visible strain, tare = the (still) first frame
        L = np.linalg.norm(px[:, -1] - px[:, 0], axis=1)
        return L / L[0] - 1.0

    predicted = visible(q) - visible(qu)
    ok = [i for i, (a, b) in enumerate(zip(with_rig, without)) if a.status == b.status == "ok"]
    measured = np.array([without[i].strain - with_rig[i].strain for i in ok])
    assert np.max(np.abs(predicted[ok])) > 5e-5                          # ~0.01 % at 0.4 % strain
    # the noise is common to both runs; it enters only through the gradient of the distortion's local
    # magnification (2 k1 r / f^2 ~ 7e-5 per px at r ~ 370 px) x the marker noise (~0.02-0.05 px): ~1e-6-4e-6
    # (measured max 2.3e-6); bound 10 % of the effect's peak
    assert np.max(np.abs(measured - predicted[ok])) < 0.1 * np.max(np.abs(predicted[ok]))


def test_mono_reference_length_mm_at_a_working_distance(paper, capsys):
    """--reference-length-mm with --rig and --working-distance-mm: strain from the first frame, no tare."""
    import mrcal

    opts = ("--rig", str(paper / "rig"), "--reference-length-mm", str(SPAN_MM),
            "--working-distance-mm", str(DEPTH_MM))
    recs, err = _measure(paper, capsys, *opts)
    truth = _jsonl(paper / "truth.jsonl")
    assert all(r.status == "ok" for r in recs) and len(recs) == N_FRAMES
    assert all(r.reference_length_mm == pytest.approx(SPAN_MM) for r in recs)
    fx, fy = mrcal.cameramodel(str(paper / "rig" / "left.cameramodel")).intrinsics()[1][:2]
    ref_px = SPAN_MM * 0.5 * (fx + fy) / DEPTH_MM
    summary = [ln for ln in err.splitlines() if "reference" in ln][-1]
    assert float(summary.split("reference ")[1].split()[0]) == pytest.approx(ref_px, abs=1e-4)
    ok, e, sigma = _ok_errors(recs, truth)
    # per-frame noise (3 sigma) + the image centre of a marker band vs its projected centre, a systematic
    # 0.01-0.02 px per marker (mono_core.tracker.MonoObservation) that no tare cancels now: 2 x 0.02 px
    tol = 3.0 * np.sqrt(np.mean(sigma ** 2)) + 2 * 0.02 / ref_px
    assert np.sqrt(np.mean(e ** 2)) <= tol                               # measured 0.0068 % (tol ~0.013 %)
    # the scale is L f / Z: a working distance 1/60 too long reads (1 + strain) 1/60 too long
    code = main(["-q", "measure", "--left", str(paper / "left.avi"), "--out", str(paper / "z61.jsonl"),
                 *opts[:-1], str(DEPTH_MM + 1), "--max-frames", "4"])
    assert code == 0
    far = [StrainRecord.from_dict(r) for r in _jsonl(paper / "z61.jsonl")]
    for a, b in zip(far, recs):
        assert 1 + a.strain == pytest.approx((1 + b.strain) * (DEPTH_MM + 1) / DEPTH_MM, rel=1e-12)


def test_mono_rig_of_another_size_is_refused(paper, capsys, tmp_path):
    from service.synthetic import SyntheticRig
    SyntheticRig.endoscope(width_px=640, height_px=512, f_px=550.0).write_cameramodels(tmp_path / "rig")
    (tmp_path / "rig" / "right.cameramodel").unlink()                    # mono reads the left model only
    code = main(["measure", "--left", str(paper / "left.avi"), "--rig", str(tmp_path / "rig"),
                 "--out", str(tmp_path / "m.jsonl")])
    err = capsys.readouterr().err
    assert code == 2 and "1280x1024" in err and "640x512" in err and "left.cameramodel" in err
    assert not (tmp_path / "m.jsonl").exists()


def test_sigterm_keeps_every_record_and_draws_the_plot(paper, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out, plot = tmp_path / "m.jsonl", tmp_path / "p.png"
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "-q", "measure", "--realtime",
                             "--left", str(paper / "left.avi"), "--out", str(out), "--plot", str(plot),
                             "--tare-frames", str(TARE)], cwd=root, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not out.exists() or len(out.read_text().splitlines()) < 3):
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert rc == 130, err
    lines = out.read_text().splitlines()
    assert 3 <= len(lines) < N_FRAMES                             # realtime: 6.4 s of video, stopped early
    assert [StrainRecord.from_json(x).frame for x in lines] == list(range(len(lines)))
    assert plot.stat().st_size > 0 and "interrupted" in err


def test_measure_between_chosen_markers_with_progress(paper, capsys, monkeypatch):
    from service import cli
    monkeypatch.setattr(cli._Progress, "__init__", _progress_every_frame)
    out = paper / "m13.jsonl"
    code = main(["measure", "--left", str(paper / "left.avi"), "--out", str(out), "--tare-frames", str(TARE),
                 "--markers", "1,3", "--max-frames", "20", "--rig", str(paper / "rig")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "20/20 frames" in err and "frames/s" in err                  # progress lines
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]
    truth = _jsonl(paper / "truth.jsonl")
    assert len(recs) == 20
    ok, e, sigma = _ok_errors(recs, truth)
    assert len(ok) >= 20 - TARE
    # strain between the inner markers 1 and 3 is the same uniform strain (half the length: ~2x the noise)
    assert np.sqrt(np.mean(e ** 2)) <= 3.0 * np.sqrt(np.mean(sigma ** 2)) * np.sqrt(1.0 + 1.0 / TARE)
    from service.pipeline import MonoCamera
    q = MonoCamera.load(paper / "rig").undistort_px(np.asarray(truth[0]["markers_px_left"]))
    ref_truth = np.linalg.norm(q[3] - q[1])                             # undistorted px
    summary = [ln for ln in err.splitlines() if "reference" in ln][-1]
    assert abs(float(summary.split("reference ")[1].split()[0]) - ref_truth) < 0.2


def _progress_every_frame(self, total, *, enabled, every_s=2.0):
    import time
    self.total, self.enabled, self.every_s = total, enabled, 0.0
    self.t0 = self.last = time.monotonic() - 1.0
