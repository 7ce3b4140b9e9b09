"""Bad inputs: clear errors, exit 2 (input) or 3 (gate), nothing written in RIGDIR."""

import logging
import shutil

import numpy as np
import pytest

from calib.cli import EXIT_GATE, EXIT_INPUT, main
from calib.detect import detect_corners
from calib.io import read_corners_cache, write_corners_cache
from mono_core.errors import InputError

from .conftest import DATA


def _run(tmp_path, caplog, *extra, expect):
    out = tmp_path / "rig"
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main([*extra, "--out", str(out)])
    assert rc == expect
    assert not out.exists()
    assert not any(p.name.startswith(".rig.") for p in tmp_path.iterdir())  # no temp left behind
    return caplog.text


def test_empty_glob(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(tmp_path / "nope*.png"), "--right", str(DATA / "right*.jpg"),
               "--board", "9x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "matches no files" in msg


def test_unreadable_image(tmp_path, caplog):
    d = tmp_path / "imgs"
    d.mkdir()
    shutil.copy(DATA / "left01.jpg", d / "left01.jpg")
    (d / "right01.jpg").write_bytes(b"not a jpeg")
    msg = _run(tmp_path, caplog, "--left", str(d / "left*.jpg"), "--right", str(d / "right*.jpg"),
               "--board", "9x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "cannot read image" in msg and "right01.jpg" in msg


def test_counts_differ(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(DATA / "left0*.jpg"), "--right", str(DATA / "right*.jpg"),
               "--board", "9x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "9 files but --right matches 13" in msg


def test_board_size_mismatch(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(DATA / "left0[1-3].jpg"), "--right", str(DATA / "right0[1-3].jpg"),
               "--board", "8x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "board size mismatch" in msg and "9x6" in msg


def test_board_not_found(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(DATA / "left0[1-3].jpg"), "--right", str(DATA / "right0[1-3].jpg"),
               "--board", "10x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "none of the 3 pairs" in msg and "--board" in msg
    assert "9x6 inner corners ('" in msg and "left01.jpg" in msg  # what the images show


def test_image_sizes_differ(tmp_path, caplog, synthetic_captures):
    d = tmp_path / "imgs"
    d.mkdir()
    shutil.copy(DATA / "left01.jpg", d / "left01.jpg")
    shutil.copy(DATA / "right01.jpg", d / "right01.jpg")
    shutil.copy(synthetic_captures.dir / "left00.png", d / "left02.png")
    shutil.copy(synthetic_captures.dir / "right00.png", d / "right02.png")
    import cv2

    im = cv2.imread(str(d / "left02.png"))
    cv2.imwrite(str(d / "left02.png"), cv2.resize(im, (320, 240)))
    msg = _run(tmp_path, caplog, "--left", str(d / "left*"), "--right", str(d / "right*"),
               "--board", "9x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "image sizes differ" in msg


def test_too_few_pairs_gate(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(DATA / "left0[1-3].jpg"), "--right", str(DATA / "right0[1-3].jpg"),
               "--board", "9x6", "--square-mm", "1", expect=EXIT_GATE)
    assert "too few valid pairs: 3 < --min-pairs 6" in msg


def test_rms_gate(tmp_path, caplog):
    msg = _run(tmp_path, caplog, "--left", str(DATA / "left*.jpg"), "--right", str(DATA / "right*.jpg"),
               "--board", "9x6", "--square-mm", "1", "--max-rms-px", "0.05", expect=EXIT_GATE)
    assert "exceeds --max-rms-px 0.05" in msg


def test_failure_keeps_existing_rigdir(tmp_path, caplog):
    out = tmp_path / "rig"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(["--left", str(tmp_path / "none*"), "--right", str(tmp_path / "none*"), "--board", "9x6",
                   "--square-mm", "1", "--out", str(out)])
    assert rc == EXIT_INPUT
    assert (out / "keep.txt").read_text() == "old"


@pytest.mark.parametrize(
    "content, match",
    [
        ("left01.jpg 1.0\n", "expected 'filename x y"),
        ("left01.jpg 1.0 abc\n", "not a number"),
        ("left01.jpg 1.0 2.0\n", "has 1 corners, the board 9x6 has 54"),
        ("", "holds no detections"),
        ("left01.jpg 1.0 nan\n", "non-finite"),
    ],
)
def test_corrupt_cache(tmp_path, content, match):
    p = tmp_path / "c.vnl"
    p.write_text(content)
    with pytest.raises(InputError, match=match):
        read_corners_cache(p, board=(9, 6))


def test_corrupt_cache_cli(tmp_path, caplog):
    p = tmp_path / "c.vnl"
    p.write_bytes(b"\xff\xfe garbage\n")
    msg = _run(tmp_path, caplog, "--corners-cache", str(p), "--left", "left*", "--right", "right*",
               "--imagersize", "640x480", "--board", "9x6", "--square-mm", "1", expect=EXIT_INPUT)
    assert "--corners-cache" in msg


def test_cache_round_trip_calibrates_like_images(tmp_path):
    """Detections written to a cache and calibrated from it (no images: --imagersize) give the same rig."""
    import json

    dets = []
    for side in ("left", "right"):
        for f in sorted(DATA.glob(f"{side}*.jpg")):
            import cv2

            d = detect_corners(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), (9, 6))
            dets.append((f"cam/{f.name}", d.corners_px if d.ok else None))
    dets.append(("cam/left99.jpg", None))
    dets.append(("cam/right99.jpg", None))
    cache = tmp_path / "corners.vnl"
    write_corners_cache(cache, dets)
    back = read_corners_cache(cache, board=(9, 6))
    np.testing.assert_allclose(back["cam/left01.jpg"][..., :2], dets[0][1], atol=1e-6)
    assert back["cam/left99.jpg"] is None
    out = tmp_path / "rig"
    rc = main(["--corners-cache", str(cache), "--left", "cam/left*", "--right", "cam/right*", "--imagersize", "640x480",
               "--board", "9x6", "--square-mm", "1", "--out", str(out)])
    assert rc == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["source"] == "corners-cache"
    assert j["pairs"]["n_used"] == 13
    assert j["pairs"]["rejected"][0]["reason"] == "left: no detection in the cache; right: no detection in the cache"
    assert j["rms_per_point_px"] <= 0.22
    assert j["cameras"]["left"]["fx_px"] == pytest.approx(532.8, rel=0.005)


def test_wrong_board_fails_fast_naming_the_board_seen(tmp_path, caplog):
    """A wrong --board on 1280x1024 renders took 7-20 s per view to fail (124 s for 8 pairs): now the first image
    tells the board's size (findChessboardCornersSB, any larger board) and the run stops at once."""
    import time

    import cv2

    from service.synthetic import SyntheticRig, chessboard_poses, render_chessboard_pair

    rig = SyntheticRig.endoscope(width_px=1280, height_px=1024, f_px=1100.0, baseline_mm=5.5, toe_in_deg=2.0)
    rng = np.random.default_rng(5)
    d = tmp_path / "caps"
    d.mkdir()
    for i, T in enumerate(chessboard_poses(rig, 2, board=(9, 6), square_mm=2.0, distance_mm=40.0, rng=rng)):
        a, b, _, _ = render_chessboard_pair(rig, T, board=(9, 6), square_mm=2.0, noise_grey=2.0, rng=rng)
        cv2.imwrite(str(d / f"left{i}.png"), a)
        cv2.imwrite(str(d / f"right{i}.png"), b)
    # CPU time of this process (the CLI runs in it), not wall time: on a loaded machine (load 14 on 2 cores)
    # the wall time was 14 s for ~5 s of work; the claim is about the work done
    t0 = time.process_time()
    msg = _run(tmp_path, caplog, "--left", str(d / "left*.png"), "--right", str(d / "right*.png"),
               "--board", "10x7", "--square-mm", "2", expect=EXIT_INPUT)
    elapsed_s = time.process_time() - t0
    assert "board size mismatch" in msg and "none of the 2 pairs" in msg and "9x6 inner corners" in msg
    assert "left0.png" in msg
    assert elapsed_s < 10.0, elapsed_s  # was > 30 s (wall, quiet machine) for these 2 pairs
