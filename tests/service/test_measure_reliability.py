"""``measure`` under faults (issue 13): a failed start destroys nothing, a full disk is named and keeps every
complete line, documented exit codes, no traceback."""

import errno
import json
import os

import cv2
import numpy as np
import pytest

from service.cli import main

OLD = '{"old": "record 1"}\n{"old": "record 2"}\n'


def _run(capsys, *argv):
    code = main(["measure", *argv])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def pngs(tmp_path_factory):
    """A few plain frames: the tracker finds no suture (status lost), enough to exercise the outputs."""
    d = tmp_path_factory.mktemp("frames")
    for i in range(4):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.full((48, 64, 3), 100, np.uint8))
    return str(d / "*.png")


def _lines(path):
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "the file ends in half a line"
    return [json.loads(ln) for ln in text.splitlines()]


@pytest.mark.parametrize("option", ["--csv", "--plot", "--overlay", "--mcap"])
def test_failed_start_keeps_the_existing_jsonl(capsys, tmp_path, pngs, option):
    out = tmp_path / "existing.jsonl"
    out.write_text(OLD)
    bad = "/proc/x" + {"--csv": ".csv", "--plot": ".png", "--overlay": ".avi", "--mcap": ".mcap"}[option]
    code, err = _run(capsys, "--left", pngs, "--out", str(out), option, bad)
    assert code == 2, err
    assert f"{option} '{bad}'" in err and "Traceback" not in err
    assert out.read_text() == OLD


def test_disk_full_is_exit_1_naming_the_file(capsys, tmp_path, pngs):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    code, err = _run(capsys, "--left", pngs, "--out", "/dev/full")
    assert code == 1, err
    assert "--out '/dev/full': cannot be written (No space left on device)" in err
    assert "Traceback" not in err
    # a full CSV device: its header fails before the JSONL is opened, so an existing JSONL is kept as it was
    out = tmp_path / "existing.jsonl"
    out.write_text(OLD)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--csv", "/dev/full")
    assert code == 1 and "--csv '/dev/full'" in err and "Traceback" not in err
    assert out.read_text() == OLD


def test_disk_full_mid_run_keeps_every_complete_line(capsys, tmp_path, pngs, monkeypatch):
    """The disk fills while writing frame 2's line: half of it reaches the file; it is cut off again."""
    out = tmp_path / "m.jsonl"
    real_write = os.write
    state = {"lines": 0}

    def filling(fd, data):
        if os.path.realpath(f"/proc/self/fd/{fd}") == str(out):
            if state["lines"] == 2:
                real_write(fd, bytes(data)[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            state["lines"] += 1
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", filling)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--csv", str(tmp_path / "m.csv"))
    monkeypatch.setattr(os, "write", real_write)
    assert code == 1, err
    assert f"--out '{out}': cannot be written (No space left on device); 2 complete lines kept" in err
    assert "Traceback" not in err
    assert [r["frame"] for r in _lines(out)] == [0, 1]
    assert len((tmp_path / "m.csv").read_text().splitlines()) == 1 + 2  # header + the same two records


def test_plot_that_cannot_be_written_at_the_end(capsys, tmp_path, pngs, monkeypatch):
    from matplotlib.figure import Figure

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", full)
    out, plot = tmp_path / "m.jsonl", tmp_path / "m.png"
    plot.write_bytes(b"an older plot")
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--plot", str(plot))
    assert code == 1, err
    assert f"--plot '{plot}': cannot be written (No space left on device)" in err and "Traceback" not in err
    assert [r["frame"] for r in _lines(out)] == [0, 1, 2, 3]  # every record
    assert "4 frames" in err                                    # the summary is still printed
    assert plot.read_bytes() == b"an older plot"                # not replaced by a broken one


def test_outputs_are_replaced_only_after_the_checks(capsys, tmp_path, pngs):
    """A good run replaces the old JSONL; the plot and overlay appear whole, with no temporary file left."""
    out = tmp_path / "m.jsonl"
    out.write_text(OLD)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--plot", str(tmp_path / "m.png"),
                     "--overlay", str(tmp_path / "m.avi"))
    assert code == 0, err
    assert [r["frame"] for r in _lines(out)] == [0, 1, 2, 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.avi", "m.jsonl", "m.png"]
    assert cv2.imread(str(tmp_path / "m.png")) is not None


# ------------------------------------------------------------------ stereo: wrong numbers presented as right
N_FRAMES = 24   # oblique at 10 frames/s: strain 0 until frame 10, +0.1 % per frame to 0.5 % at frame 15, hold


@pytest.fixture(scope="module")
def oblique(tmp_path_factory):
    d = tmp_path_factory.mktemp("oblique")
    assert main(["-q", "render", "--preset", "oblique", "--out", str(d), "--frames", str(N_FRAMES),
                 "--fps", "10"]) == 0
    return d


def _measure(capsys, oblique, out, *extra):
    code = main(["measure", "--sbs", str(oblique / "sbs.avi"), "--rig", str(oblique / "rig"), "--out", str(out),
                 *extra])
    err = capsys.readouterr().err
    return code, err, _lines(out)


def _truth(oblique):
    return _lines(oblique / "truth.jsonl")


def test_stereo_honours_markers(capsys, oblique, tmp_path):
    """--markers 0,1 --reference-length-mm 10 measured markers 0..4 (40 mm) and reported +300 % as ok; now the
    0..1 span (10 mm) against the truth."""
    code, err, recs = _measure(capsys, oblique, tmp_path / "m.jsonl", "--markers", "0,1",
                               "--reference-length-mm", "10")
    assert code == 0, err
    truth = _truth(oblique)
    assert all(r["status"] == "ok" for r in recs), {r["reason"] for r in recs}
    e = np.array([r["strain"] - t["strain"] for r, t in zip(recs, truth)])
    assert np.sqrt(np.mean(e ** 2)) <= 0.0010                 # as for the whole suture (issue 4's bar)
    for r, t in zip(recs, truth):
        span = np.linalg.norm(np.subtract(t["markers_mm"][1], t["markers_mm"][0]))
        assert abs(r["length_mm"] - span) < 0.05               # mm: the 0..1 span, not 40 mm
        assert r["reference_length_mm"] == pytest.approx(10.0)
        assert len(r["segment_strains"]) == 1 and len(r["markers_mm"]) == 2
        np.testing.assert_allclose(r["markers_px_left"], t["markers_px_left"][:2], atol=0.5)
    # a span inside the suture, against a tare
    code, err, recs = _measure(capsys, oblique, tmp_path / "m13.jsonl", "--markers", "1,3", "--tare-frames", "5")
    assert code == 0, err
    ok = [(r, t) for r, t in zip(recs, truth) if r["status"] == "ok"]
    assert len(ok) == N_FRAMES - 5
    e = np.array([r["strain"] - t["strain"] for r, t in ok])
    assert np.sqrt(np.mean(e ** 2)) <= 0.0010
    assert all(len(r["markers_mm"]) == 3 for r, _ in ok)


@pytest.mark.parametrize("reference", ["4", "400", "1e308", "1e-300"])
def test_an_impossible_reference_is_never_ok(capsys, oblique, tmp_path, reference):
    """+900 % / -90 % were 'ok'; 1e308 / 1e-300 gave a LinAlgError traceback per frame: now every frame is
    lost with a reason naming the reference and the measured length; a warning says so once."""
    code, err, recs = _measure(capsys, oblique, tmp_path / "m.jsonl", "--reference-length-mm", reference,
                               "--max-frames", "4")
    assert code == 0, err
    assert "Traceback" not in err and "LinAlgError" not in err
    assert [r["status"] for r in recs] == ["lost"] * 4
    for r in recs:
        assert f"given reference length {float(reference):.6g} mm" in r["reason"]
        assert "measured length 40" in r["reason"] or "measured length 39.9" in r["reason"]
    assert err.count("disagrees with the measured length") == 1   # the warning, once


def test_the_plausible_window_option(capsys, oblique, tmp_path):
    code, err, recs = _measure(capsys, oblique, tmp_path / "m.jsonl", "--reference-length-mm", "20",
                               "--plausible-strain", "-0.5", "1.5", "--max-frames", "3")
    assert code == 0, err
    assert [r["status"] for r in recs] == ["ok"] * 3 and abs(recs[0]["strain"] - 1.0) < 0.01
    for bad in (["0.1", "0.3"], ["-0.05", "x"], ["-0.05"]):
        code = main(["measure", "--sbs", "x.avi", "--out", str(tmp_path / "o.jsonl"), "--plausible-strain", *bad])
        assert code == 2 and "--plausible-strain" in capsys.readouterr().err


def test_a_load_during_the_tare_does_not_offset_the_strain(capsys, oblique, tmp_path):
    """--tare-frames 16: the load ramps during frames 11..15. Before: averaged into the reference, every later
    strain off by -0.094 %. Now the first 11 frames are the reference, and the tare's reason says so."""
    code, err, recs = _measure(capsys, oblique, tmp_path / "m.jsonl", "--tare-frames", "16")
    assert code == 0, err
    truth = _truth(oblique)
    assert [r["status"] for r in recs[:16]] == ["tare"] * 16
    assert "drift" in recs[15]["reason"] and "reference from the first" in recs[15]["reason"]
    ok = [(r, t) for r, t in zip(recs, truth) if r["status"] == "ok"]
    assert len(ok) == N_FRAMES - 16
    e = np.array([r["strain"] - t["strain"] for r, t in ok])
    sigma = np.array([r["strain_sigma"] for r, _ in ok])
    assert abs(e.mean()) < 3 * sigma.mean()                   # the offset of the old average: 0.094 % ~ 10 sigma
    assert recs[16]["reference_length_mm"] == pytest.approx(40.0, abs=0.01)


def test_swapped_views_say_so(capsys, oblique, tmp_path):
    cap = cv2.VideoCapture(str(oblique / "sbs.avi"))
    vw = None
    for _ in range(3):
        ok, img = cap.read()
        assert ok
        w = img.shape[1] // 2
        img = np.hstack([img[:, w:], img[:, :w]])
        if vw is None:
            vw = cv2.VideoWriter(str(tmp_path / "swapped.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10.0,
                                 (img.shape[1], img.shape[0]))
        vw.write(img)
    cap.release()
    vw.release()
    code = main(["measure", "--sbs", str(tmp_path / "swapped.avi"), "--rig", str(oblique / "rig"),
                 "--out", str(tmp_path / "m.jsonl")])
    assert code == 0, capsys.readouterr().err
    recs = _lines(tmp_path / "m.jsonl")
    assert [r["status"] for r in recs] == ["mismatch"] * 3
    assert all("the views look swapped" in r["reason"] for r in recs)


def test_odd_width_side_by_side_is_refused(capsys, tmp_path, oblique):
    img = tmp_path / "odd.png"
    cv2.imwrite(str(img), np.full((1024, 2561, 3), 100, np.uint8))
    code = main(["measure", "--sbs", str(img), "--rig", str(oblique / "rig"), "--out", str(tmp_path / "o.jsonl")])
    err = capsys.readouterr().err
    assert code == 2 and str(img) in err and "width 2561 px is odd" in err
    assert not (tmp_path / "o.jsonl").exists()
