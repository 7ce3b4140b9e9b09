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
