"""``--out DIR``: only the rig's own files are written; a user's files are never deleted (issue 13, item 1)."""

import json
import logging
import os

import numpy as np
import pytest

from calib.cli import EXIT_INPUT, main
from calib.io import RIG_FILES, write_opencv_stereo


def _opencv_file(tmp_path):
    f = tmp_path / "stereo.yml"
    write_opencv_stereo(f, K1=np.array([[1100.0, 0, 640], [0, 1100, 512], [0, 0, 1]]), D1=np.zeros(5),
                        K2=np.array([[1100.0, 0, 640], [0, 1100, 512], [0, 0, 1]]), D2=np.zeros(5),
                        R=np.eye(3), T=np.array([-5.5, 0.0, 0.0]), imagersize=(1280, 1024))
    return f


def test_out_into_a_directory_of_captures_is_refused_and_deletes_nothing(tmp_path, caplog):
    caps = tmp_path / "caps"
    (caps / "sub").mkdir(parents=True)
    (caps / "left01.png").write_bytes(b"capture")
    (caps / "sub" / "notes.txt").write_text("mine")
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(["--import-opencv", str(_opencv_file(tmp_path)), "--out", str(caps)])
    assert rc == EXIT_INPUT
    assert "not a rig directory" in caplog.text and "left01.png" in caplog.text and "--force" in caplog.text
    assert (caps / "left01.png").read_bytes() == b"capture"
    assert (caps / "sub" / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in caps.iterdir()) == ["left01.png", "sub"]


def test_force_writes_beside_the_users_files(tmp_path):
    caps = tmp_path / "caps"
    (caps / "sub").mkdir(parents=True)
    (caps / "left01.png").write_bytes(b"capture")
    (caps / "sub" / "notes.txt").write_text("mine")
    assert main(["--import-opencv", str(_opencv_file(tmp_path)), "--out", str(caps), "--force"]) == 0
    assert (caps / "left01.png").read_bytes() == b"capture"
    assert (caps / "sub" / "notes.txt").read_text() == "mine"
    assert (caps / "left.cameramodel").is_file() and (caps / "calibration.json").is_file()
    assert not [p for p in caps.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_out_dot_writes_into_the_current_directory(tmp_path, monkeypatch):
    """``--out .`` used to fail with '[Errno 16] Device or resource busy' and leave a '..old-*' directory."""
    work = tmp_path / "work"
    work.mkdir()
    f = _opencv_file(tmp_path)
    monkeypatch.chdir(work)
    assert main(["--import-opencv", str(f), "--out", "."]) == 0
    assert (work / "right.cameramodel").is_file()
    assert main(["--import-opencv", str(f), "--out", "."]) == 0  # a rig directory: replaced in place
    assert sorted(os.listdir(work)) == ["calibration.json", "left.cameramodel", "right.cameramodel"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_rerun_into_a_rig_keeps_other_files_and_drops_stale_rig_files(tmp_path):
    rig = tmp_path / "rig"
    rig.mkdir()
    for name in ("left.cameramodel", "right.cameramodel", "calibration.json", "report.png", "corners.vnl"):
        (rig / name).write_text("old")
    (rig / "README.txt").write_text("the user's")
    assert main(["--import-opencv", str(_opencv_file(tmp_path)), "--out", str(rig)]) == 0
    assert (rig / "README.txt").read_text() == "the user's"
    # an import writes no report or corners: the old ones described another calibration
    assert not (rig / "report.png").exists() and not (rig / "corners.vnl").exists()
    assert json.loads((rig / "calibration.json").read_text())["source"] == "opencv-import"
    assert set(RIG_FILES) >= {"left.cameramodel", "right.cameramodel", "calibration.json", "report.png"}


def test_out_is_a_file(tmp_path, caplog):
    f = tmp_path / "x"
    f.write_text("x")
    with caplog.at_level(logging.ERROR, logger="calib"):
        assert main(["--import-opencv", str(_opencv_file(tmp_path)), "--out", str(f)]) == EXIT_INPUT
    assert "is not a directory" in caplog.text
    assert f.read_text() == "x"


@pytest.mark.parametrize("content", [b"K1: [1, 2\nfoo: {\n", b"garbage\x00\xff", b"%YAML:1.0\n---\nK1: [unclosed\n",
                                     b"%YAML:1.0\nK1: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1,2]\n"])
def test_import_malformed_file_is_exit_2_naming_it(tmp_path, caplog, content):
    """Used to be a SystemError (or cv2.error) traceback, exit 1."""
    f = tmp_path / "malformed.yml"
    f.write_bytes(content)
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(["--import-opencv", str(f), "--imagersize", "640x480", "--out", str(tmp_path / "rig")])
    assert rc == EXIT_INPUT
    assert "malformed.yml" in caplog.text
    assert not (tmp_path / "rig").exists()
