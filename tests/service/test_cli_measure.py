"""``suture-strain render`` + ``measure`` end to end against the renderer's ground truth."""

import json

import numpy as np
import pytest

from service.cli import main
from service.schema import StrainRecord


STEREO_FRAMES = 30
TARE = 5


def _jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def oblique(tmp_path_factory):
    """30 frames of the `oblique` preset at 10 frames/s: strain 0 -> 0.5 % -> 0.1 %, angle 15 -> 30 deg,
    1280x1024 per eye, lossless side-by-side video, rendered through the CLI."""
    d = tmp_path_factory.mktemp("oblique")
    assert main(["-q", "render", "--preset", "oblique", "--out", str(d), "--frames", str(STEREO_FRAMES),
                 "--fps", "10"]) == 0
    return d


def test_render_writes_video_truth_and_rig(oblique):
    truth = _jsonl(oblique / "truth.jsonl")
    assert len(truth) == STEREO_FRAMES
    assert (oblique / "sbs.avi").stat().st_size > 0
    assert (oblique / "rig" / "left.cameramodel").is_file() and (oblique / "rig" / "right.cameramodel").is_file()
    assert max(t["strain"] for t in truth) == pytest.approx(0.005)


def test_measure_stereo_sbs_against_truth(oblique, capsys):
    out = oblique / "m.jsonl"
    code = main(["measure", "--sbs", str(oblique / "sbs.avi"), "--rig", str(oblique / "rig"), "--out", str(out),
                 "--tare-frames", str(TARE), "--csv", str(oblique / "m.csv"), "--plot", str(oblique / "m.png")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "stereo: 30 frames: ok" in err and "strain" in err          # the summary
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]             # every line validates
    truth = _jsonl(oblique / "truth.jsonl")
    assert [r.frame for r in recs] == list(range(STEREO_FRAMES))
    assert [r.status for r in recs[:TARE]] == ["tare"] * TARE
    ok = [(r, t) for r, t in zip(recs, truth) if r.status == "ok"]
    assert len(ok) == STEREO_FRAMES - TARE                               # nothing lost on a clean clip
    err_strain = np.array([r.strain - t["strain"] for r, t in ok])
    sigma = np.array([r.strain_sigma for r, _ in ok])
    # issue 4's bar: total strain RMSE <= 0.10 % (measured sigma here 0.02-0.06 %)
    assert np.sqrt(np.mean(err_strain ** 2)) <= 0.0010
    assert np.max(np.abs(err_strain)) <= 6 * np.max(sigma)
    # geometry the record carries
    ang = np.array([r.angle_deg - t["angle_deg"] for r, t in ok])
    assert np.max(np.abs(ang)) < 0.5                                     # degrees
    for r, t in ok:
        assert len(r.markers_mm) == len(t["markers_mm"])
        assert np.max(np.abs(np.subtract(r.markers_px_left, t["markers_px_left"]))) < 0.5   # px
        assert np.max(np.abs(np.subtract(r.markers_mm, t["markers_mm"]))) < 0.5           # mm
    # the seed paper's visible strain is badly wrong on an oblique suture: the reason for stereo
    assert min(r.visible_strain_left for r, _ in ok) < -0.05
    assert (oblique / "m.png").stat().st_size > 0
    assert len((oblique / "m.csv").read_text().splitlines()) == STEREO_FRAMES + 1


def test_measure_rig_size_mismatch(oblique, capsys, tmp_path):
    from service.synthetic import SyntheticRig
    SyntheticRig.endoscope(width_px=640, height_px=512, f_px=550.0).write_cameramodels(tmp_path / "rig")
    code = main(["measure", "--sbs", str(oblique / "sbs.avi"), "--rig", str(tmp_path / "rig"),
                 "--out", str(tmp_path / "m.jsonl")])
    err = capsys.readouterr().err
    assert code == 2 and "1280x1024" in err and "640x512" in err


def test_truncated_video_keeps_everything_before(oblique, capsys, tmp_path):
    data = (oblique / "sbs.avi").read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "m.jsonl"
    code = main(["measure", "--sbs", str(cut), "--rig", str(oblique / "rig"), "--out", str(out),
                 "--tare-frames", str(TARE)])
    err = capsys.readouterr().err
    assert code == 0, err
    recs = _jsonl(out)
    assert TARE < len(recs) < STEREO_FRAMES
    assert f"ended early after {len(recs)} of {STEREO_FRAMES} frames" in err
    full = {r["frame"]: r for r in _jsonl(oblique / "m.jsonl")} if (oblique / "m.jsonl").exists() else {}
    for r in recs[:-1]:  # the last one may be partly decoded
        assert r["status"] in ("tare", "ok")
        if full and r["status"] == "ok" and full[r["frame"]]["status"] == "ok":
            assert r["strain"] == pytest.approx(full[r["frame"]]["strain"], abs=1e-9)


def test_interrupt_keeps_records_and_exits_130(oblique, capsys, tmp_path, monkeypatch):
    from service import pipeline

    real = pipeline.Pipeline.process

    def process(self, frame):
        if frame.index == 7:
            raise KeyboardInterrupt
        return real(self, frame)

    monkeypatch.setattr(pipeline.Pipeline, "process", process)
    out = tmp_path / "m.jsonl"
    code = main(["measure", "--sbs", str(oblique / "sbs.avi"), "--rig", str(oblique / "rig"), "--out", str(out),
                 "--tare-frames", str(TARE)])
    err = capsys.readouterr().err
    assert code == 130 and "interrupted" in err
    assert [r["frame"] for r in _jsonl(out)] == list(range(7))


MONO_FRAMES = 40


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """40 frames of the `paper` preset at 10 frames/s (still suture, one end fixed; strain 0 -> 0.1 % hold ->
    towards 0.2 %), left view only, lossless video."""
    d = tmp_path_factory.mktemp("paper")
    assert main(["-q", "render", "--preset", "paper", "--out", str(d), "--frames", str(MONO_FRAMES),
                 "--fps", "10", "--layout", "pair", "--mono"]) == 0
    return d


@pytest.mark.parametrize(("one_point", "rmse_max"), [(False, 0.0001), (True, 0.0003)])
def test_measure_mono_paper_against_truth(paper, capsys, one_point, rmse_max):
    out = paper / f"m{int(one_point)}.jsonl"
    argv = ["measure", "--left", str(paper / "left.avi"), "--out", str(out), "--tare-frames", str(TARE)]
    code = main(argv + (["--one-point"] if one_point else []))
    err = capsys.readouterr().err
    assert code == 0, err
    assert "mono: 40 frames: ok" in err
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]
    truth = _jsonl(paper / "truth.jsonl")
    assert [r.status for r in recs[:TARE - 1]] == ["tare"] * (TARE - 1)
    ok = [(r, t) for r, t in zip(recs, truth) if r.status == "ok"]
    assert len(ok) >= MONO_FRAMES - TARE
    e = np.array([r.strain - t["strain"] for r, t in ok])
    # two-point: issue 2's goal RMSE <= 0.01 % (reported sigma ~0.002 %); one-point adds the anchor's tare noise
    assert np.sqrt(np.mean(e ** 2)) <= rmse_max
    assert max(t["strain"] for _, t in ok) >= 0.001                    # the clip really strains
    for r, t in ok:
        assert r.visible_strain == r.strain and r.markers_mm is None and r.angle_deg is None
        assert np.max(np.abs(np.subtract(r.markers_px, t["markers_px_left"]))) < 0.3    # px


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
    assert 3 <= len(lines) < MONO_FRAMES                               # realtime: 4 s of video, stopped early
    assert [StrainRecord.from_json(x).frame for x in lines] == list(range(len(lines)))
    assert plot.stat().st_size > 0 and "interrupted" in err


def test_measure_between_chosen_markers_with_progress(paper, capsys, monkeypatch):
    from service import cli
    monkeypatch.setattr(cli._Progress, "__init__", _progress_every_frame)
    out = paper / "m13.jsonl"
    code = main(["measure", "--left", str(paper / "left.avi"), "--out", str(out), "--tare-frames", str(TARE),
                 "--markers", "1,3", "--max-frames", "20"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "20/20 frames" in err and "frames/s" in err                  # progress lines
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]
    truth = _jsonl(paper / "truth.jsonl")
    assert len(recs) == 20
    ok = [(r, t) for r, t in zip(recs, truth) if r.status == "ok"]
    assert len(ok) >= 20 - TARE
    # strain between the inner markers 1 and 3 is the same uniform strain (half the length: ~2x the noise)
    e = np.array([r.strain - t["strain"] for r, t in ok])
    assert np.sqrt(np.mean(e ** 2)) <= 0.0002
    ref_truth = np.linalg.norm(np.subtract(truth[0]["markers_px_left"][3], truth[0]["markers_px_left"][1]))
    summary = [ln for ln in err.splitlines() if "reference" in ln][-1]
    assert f"reference {ref_truth:.1f}" in summary or abs(float(summary.split("reference ")[1].split()[0])
                                                           - ref_truth) < 0.2


def _progress_every_frame(self, total, *, enabled, every_s=2.0):
    import time
    self.total, self.enabled, self.every_s = total, enabled, 0.0
    self.t0 = self.last = time.monotonic() - 1.0


def test_measure_two_streams_of_different_lengths(oblique, capsys, tmp_path):
    """--left/--right as two videos (re-encoded losslessly from the side-by-side one); the right one is
    shorter: measuring stops at the shorter one, says so, and keeps everything before."""
    import cv2
    n_right = 12
    cap = cv2.VideoCapture(str(oblique / "sbs.avi"))
    fourcc = cv2.VideoWriter_fourcc(*"FFV1")
    wl = cv2.VideoWriter(str(tmp_path / "l.avi"), fourcc, 10.0, (1280, 1024))
    wr = cv2.VideoWriter(str(tmp_path / "r.avi"), fourcc, 10.0, (1280, 1024))
    for i in range(n_right + 3):
        ok, img = cap.read()
        assert ok
        wl.write(img[:, :1280])
        if i < n_right:
            wr.write(img[:, 1280:])
    for v in (cap, wl, wr):
        v.release()
    out = tmp_path / "m.jsonl"
    code = main(["measure", "--left", str(tmp_path / "l.avi"), "--right", str(tmp_path / "r.avi"),
                 "--rig", str(oblique / "rig"), "--out", str(out), "--tare-frames", str(TARE)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"right source ended after {n_right} frames" in err
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]
    truth = _jsonl(oblique / "truth.jsonl")
    assert len(recs) == n_right
    ok = [(r, t) for r, t in zip(recs, truth) if r.status == "ok"]
    assert len(ok) == n_right - TARE
    e = np.array([r.strain - t["strain"] for r, t in ok])
    assert np.sqrt(np.mean(e ** 2)) <= 0.0010                           # as with the side-by-side video


def test_measure_stereo_given_reference_length(oblique, capsys, tmp_path):
    """--reference-length-mm (4 intervals x 10 mm spacing): strain from the first frame on, no tare frames."""
    out = tmp_path / "m.jsonl"
    code = main(["-q", "measure", "--sbs", str(oblique / "sbs.avi"), "--rig", str(oblique / "rig"),
                 "--out", str(out), "--reference-length-mm", "40", "--max-frames", "12"])
    assert code == 0, capsys.readouterr().err
    recs = [StrainRecord.from_dict(r) for r in _jsonl(out)]
    truth = _jsonl(oblique / "truth.jsonl")
    assert len(recs) == 12 and all(r.status == "ok" for r in recs)
    assert all(r.reference_length_mm == pytest.approx(40.0) for r in recs)
    e = np.array([r.strain - t["strain"] for r, t in zip(recs, truth)])
    assert np.sqrt(np.mean(e ** 2)) <= 0.0010                           # no tare: absolute length accuracy
