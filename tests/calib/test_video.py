"""--sbs: frame selection from a side-by-side video of the board."""

import json

import cv2
import numpy as np
import pytest

from calib.cli import main
from calib.boards import BoardSpec
from calib.video import select_pairs_from_video

from .conftest import BOARD, SQUARE_MM


@pytest.fixture(scope="module")
def sbs_video(synthetic_captures, tmp_path_factory):
    p = tmp_path_factory.mktemp("vid") / "board_sbs.avi"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1280, 480))
    assert vw.isOpened()
    frames = [np.hstack([a, b]) for a, b in zip(synthetic_captures.left, synthetic_captures.right)]
    frames.insert(3, frames[2].copy())  # a near-duplicate pose
    frames.insert(6, np.full_like(frames[0], 110))  # no board
    frames.insert(8, cv2.GaussianBlur(frames[7], (0, 0), 6.0))  # blurred
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    vw.release()
    return p, len(frames)


def test_select_pairs_from_sbs(sbs_video):
    p, n = sbs_video
    pairs, size = select_pairs_from_video(str(p), None, spec=BoardSpec("chessboard", *BOARD, SQUARE_MM))
    assert size == (640, 480) and len(pairs) == n
    reasons = {q.frame: q.reason for q in pairs}
    assert reasons[6].startswith("left: board 9x6 not found")
    assert reasons[3].startswith("near-duplicate") or reasons[2].startswith("near-duplicate")
    kept = [q for q in pairs if not q.reason]
    assert len(kept) >= 12


def test_cli_sbs(sbs_video, tmp_path):
    p, _ = sbs_video
    out = tmp_path / "rig"
    rc = main(["--sbs", str(p), "--board", "9x6", "--square-mm", str(SQUARE_MM), "--out", str(out), "--focal-estimate-px", "450"])
    assert rc == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["source"] == "video"
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.02)  # MJPG compression adds corner noise


def test_cli_sbs_charuco_partial_views(tmp_path):
    """A side-by-side video of a ChArUco board, partly out of view in most frames: every frame is usable."""
    from service.synthetic import SyntheticRig, chessboard_poses
    from service.synthetic.charuco import render_charuco_pair

    rig = SyntheticRig.endoscope(width_px=640, height_px=480, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)
    rng = np.random.default_rng(4)
    poses = chessboard_poses(rig, 7, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng, min_visible_fraction=0.5)
    p = tmp_path / "charuco_sbs.avi"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (1280, 480))
    for T in poses:
        a, b, _, _ = render_charuco_pair(rig, T, squares=(10, 7), noise_grey=2.0, rng=rng)
        vw.write(cv2.cvtColor(np.hstack([a, b]), cv2.COLOR_GRAY2BGR))
    vw.release()
    out = tmp_path / "rig"
    rc = main(["--sbs", str(p), "--board", "charuco:10x7", "--square-mm", "3", "--marker-mm", "2.2", "--out", str(out),
               "--focal-estimate-px", "450", "--min-pairs", "4"])
    assert rc == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["source"] == "video" and j["board"]["kind"] == "charuco" and j["pairs"]["n_used"] >= 6
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.03)
