"""Boards: square chessboards in any corner order, ChArUco boards with partial views, and their bad inputs.

Corner noise of the exact-projection tests: 0.03 px per coordinate (what the detector shows on renders);
tolerances from the propagated uncertainty (``calib.solve.parameter_sigmas``) or in px.
"""

import json
import logging

import cv2
import mrcal
import numpy as np
import pytest

from calib.boards import MIN_CHARUCO_CORNERS, CharucoDetector, parse_board
from calib.cli import EXIT_INPUT, main
from calib.detect import OrientationError, align_pair, canonical_orientation
from calib.io import write_corners_cache
from mono_core.errors import InputError
from service.synthetic import SyntheticRig, chessboard_poses
from service.synthetic.charuco import render_charuco_pair
from service.synthetic.chessboard import Glare

from .conftest import exact_corners

W, H = 640, 480
SIGMA_PX = 0.03


def _rig(roll_deg: float = 0.0):
    rig = SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)
    if roll_deg:
        R = mrcal.R_from_r(np.array([0.0, 0.0, np.radians(roll_deg)]))
        T = rig.T_right_left.copy()
        T[:3, :3] = R @ T[:3, :3]
        T[:3, 3] = R @ T[:3, 3]
        rig = SyntheticRig(left=rig.left, right=rig.right, T_right_left=T)
    return rig


def _exact(rig, board, n, seed, **kw):
    """(n, 2, rows, cols, 2): exact projections + noise per capture and view, in the board frame's order."""
    cl, cr = exact_corners(rig, seed, n=n, sigma_px=SIGMA_PX, board=board, square_mm=3.0, **kw)
    return np.stack([cl[..., :2], cr[..., :2]], axis=1), None


def test_parse_board():
    b = parse_board("7x7", square_mm=3)
    assert (b.kind, b.cols, b.rows, b.square) == ("chessboard", 7, 7, True)
    c = parse_board("charuco:10x7", square_mm=3, marker_mm=2.2, dictionary="5x5_100")
    assert (c.kind, c.cols, c.rows, c.squares, c.dictionary) == ("charuco", 9, 6, (10, 7), "DICT_5X5_100")
    assert c.object_points_mm()[1, 2].tolist() == [6.0, 3.0, 0.0]  # (i, j) at (j, i) * square
    for text, kw, match in (("charuco:10x7", {}, "needs --marker-mm"),
                            ("charuco:10x7", {"marker_mm": 3.0}, "smaller than --square-mm"),
                            ("charuco:10x7", {"marker_mm": 2.0, "dictionary": "DICT_9X9"}, "unknown ArUco dictionary"),
                            ("charuco:30x30", {"marker_mm": 2.0}, "needs 450 markers, DICT_4X4_50 has 50"),
                            ("9x6", {"marker_mm": 2.0}, "are for ChArUco boards"),
                            ("9by6", {}, "expected COLSxROWS")):
        with pytest.raises(InputError, match=match):
            parse_board(text, square_mm=3, **kw)


@pytest.mark.parametrize("board", [(7, 7), (8, 8), (9, 6)])
def test_align_pair_recovers_any_relabelling(board):
    """Whatever corner the detector starts from in the right view (and whichever way round it runs), the right
    grid comes back in the left grid's order: its corners then match the left's physical corners."""
    rig = _rig()
    q, _ = _exact(rig, board, 4, seed=11)
    rng = np.random.default_rng(0)
    square = board[0] == board[1]
    for ql, qr in q:
        for k in range(4 if square else 2):
            for mirror in (False, True):
                g = np.rot90(qr, k * (1 if square else 2), axes=(0, 1))
                g = g[::-1] if mirror else g
                back, _ = align_pair(ql, g)
                np.testing.assert_array_equal(back, qr)
        # the canonical order of a view is one of the board's symmetries of the truth, with positive handedness
        c, _ = canonical_orientation(np.rot90(ql, int(rng.integers(4)) if square else 2, axes=(0, 1)))
        assert any(np.array_equal(c, np.rot90(ql, k, axes=(0, 1))) for k in range(4))


def test_align_pair_refuses_a_square_board_turned_45_deg_between_the_views():
    rig = _rig(roll_deg=45.0)
    q, _ = _exact(rig, (8, 8), 1, seed=3, margin_px=5.0)
    with pytest.raises(OrientationError, match="cannot be matched between the views.*square board turned"):
        align_pair(q[0, 0], q[0, 1])


def test_square_board_with_rotated_right_views_calibrates(tmp_path):
    """The defect: a square board whose right views the detector labelled from another corner (da Vinci captures,
    7x7) was rejected with 18-20 px RMS; now the order is made consistent and the rig is recovered."""
    rig = _rig()
    q, _ = _exact(rig, (7, 7), 10, seed=5)
    dets = []
    for i, (ql, qr) in enumerate(q):
        dets.append((f"cam/left{i:02d}.png", np.rot90(ql, i % 3, axes=(0, 1))))
        dets.append((f"cam/right{i:02d}.png", np.rot90(qr, (i + 1) % 4, axes=(0, 1))))
    cache = tmp_path / "c.vnl"
    write_corners_cache(cache, dets)
    out = tmp_path / "rig"
    assert main(["--corners-cache", str(cache), "--left", "cam/left*", "--right", "cam/right*", "--imagersize",
                 f"{W}x{H}", "--board", "7x7", "--square-mm", "3", "--out", str(out),
                 "--focal-estimate-px", "450"]) == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["rms_per_point_px"] < 3 * SIGMA_PX * np.sqrt(2)
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.02)  # 1-sigma ~0.002 mm here
    assert j["rotation_deg"] == pytest.approx(rig.toe_in_deg, abs=0.05)


def test_square_symmetric_board_turned_between_views_is_refused_naming_the_captures(tmp_path, caplog):
    """An 8x8 board (the same turned by 90 deg) seen by a rig whose right camera is rolled 45 deg: no capture's
    corner order can be matched; a clear refusal naming each capture, exit 2."""
    rig = _rig(roll_deg=45.0)
    q, _ = _exact(rig, (8, 8), 6, seed=4, margin_px=5.0)
    dets = []
    for i, (ql, qr) in enumerate(q):
        dets += [(f"cam/left{i}.png", ql), (f"cam/right{i}.png", qr)]
    cache = tmp_path / "c.vnl"
    write_corners_cache(cache, dets)
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(["--corners-cache", str(cache), "--left", "cam/left*", "--right", "cam/right*", "--imagersize",
                   f"{W}x{H}", "--board", "8x8", "--square-mm", "3", "--out", str(tmp_path / "rig")])
    assert rc == EXIT_INPUT
    assert "no usable capture" in caplog.text and "#5 cam/left5.png" in caplog.text
    assert caplog.text.count("corner order of the views cannot be matched") == 6
    assert not (tmp_path / "rig").exists()


@pytest.fixture(scope="module")
def charuco_captures(tmp_path_factory):
    """8 ChArUco pairs (10x7 squares of 3 mm, markers 2.2 mm), partial views, blur up to 1.2 px, glare in 2 views."""
    rig = _rig()
    rng = np.random.default_rng(21)
    poses = chessboard_poses(rig, 8, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng, min_visible_fraction=0.35)
    d = tmp_path_factory.mktemp("charuco")
    truth = []
    for i, T in enumerate(poses):
        glare = ([Glare(320.0, 240.0, 20.0)], []) if i in (2, 5) else ((), ())
        a, b, ql, qr = render_charuco_pair(rig, T, squares=(10, 7), square_mm=3.0, marker_mm=2.2, noise_grey=2.0,
                                           blur_sigma_px=0.7 + 0.1 * i, rng=rng, glare=glare)
        cv2.imwrite(str(d / f"left{i}.png"), a)
        cv2.imwrite(str(d / f"right{i}.png"), b)
        truth.append((ql.reshape(6, 9, 2), qr.reshape(6, 9, 2)))
    return rig, d, truth


def test_charuco_detection_identifies_partial_views(charuco_captures):
    _, d, truth = charuco_captures
    det = CharucoDetector(parse_board("charuco:10x7", square_mm=3.0, marker_mm=2.2))
    errs, counts, refused = [], [], []
    for i, (ql, qr) in enumerate(truth):
        for side, q in (("left", ql), ("right", qr)):
            v = det.detect(cv2.imread(str(d / f"{side}{i}.png"), cv2.IMREAD_GRAYSCALE))
            if not v.ok:  # too little of the board in view, under the glare or too blurred: a reason, no corners
                assert ("ChArUco corners" in v.reason or "no ArUco marker" in v.reason) and v.grid is None
                refused.append(v.reason)
                continue
            m = v.grid[..., 2] > 0
            errs.append(v.grid[..., :2][m] - q[m])
            counts.append(int(m.sum()))
    e = np.concatenate(errs)
    assert np.abs(e).max() < 3.0  # every corner identified (a wrong id is a square, 15-27 px, off)
    assert np.sqrt(np.mean(e ** 2)) < 0.15  # px; measured 0.10 here (noise 2 grey, blur 0.7-1.4 px, glare)
    assert min(counts) >= MIN_CHARUCO_CORNERS and min(counts) < 54  # partial views
    assert len(counts) >= 12, refused


def test_cli_charuco_partial_views_recover_the_rig(charuco_captures, tmp_path):
    rig, d, _ = charuco_captures
    out = tmp_path / "rig"
    assert main(["--left", str(d / "left*.png"), "--right", str(d / "right*.png"), "--board", "charuco:10x7",
                 "--square-mm", "3", "--marker-mm", "2.2", "--out", str(out), "--focal-estimate-px", "450",
                 "--min-pairs", "4"]) == 0
    j = json.loads((out / "calibration.json").read_text())
    assert j["board"]["kind"] == "charuco" and j["board"]["dictionary"] == "DICT_4X4_50"
    assert j["pairs"]["n_used"] == 7 and j["pairs"]["rejected"][0]["index"] == 6  # markers too small to read
    assert sum(p["views"] == "both" for p in j["pairs"]["used"]) == 6  # pair 3: the right view has 3 corners
    assert j["rms_per_point_px"] < 0.15
    left = mrcal.cameramodel(str(out / "left.cameramodel"))
    assert left.intrinsics()[1][0] == pytest.approx(rig.left.fx_px, abs=2.0)  # 1-sigma ~0.3-0.5 px here
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.03)
    assert j["strain_quality"]["rigid_false_strain_1sigma"] < 0.002


def test_charuco_wrong_dictionary_is_named(charuco_captures, tmp_path, caplog):
    _, d, _ = charuco_captures
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(["--left", str(d / "left[0-2].png"), "--right", str(d / "right[0-2].png"), "--board",
                   "charuco:10x7", "--square-mm", "3", "--marker-mm", "2.2", "--dictionary", "DICT_6X6_250",
                   "--out", str(tmp_path / "rig")])
    assert rc == EXIT_INPUT
    assert "no marker of --dictionary DICT_6X6_250" in caplog.text and "DICT_4X4" in caplog.text
    assert "left0.png" in caplog.text
    assert not (tmp_path / "rig").exists()  # nothing written


def test_partial_chessboards_are_one_view_captures(tmp_path):
    """Boards cut by the image border: their corners cannot be identified (no markers), so each such view is a
    capture of its camera alone; a part that is not a clean lattice (the detector's grid grown wrongly, or
    stopped inside the image) is refused with the reason. With 5 whole pairs and 4 partial ones (some views
    still whole) the rig is recovered."""
    from service.synthetic import render_chessboard_pair

    rig = _rig()
    rng = np.random.default_rng(31)
    whole = chessboard_poses(rig, 5, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng)
    part = chessboard_poses(rig, 4, board=(9, 6), square_mm=3.0, distance_mm=60.0, rng=rng, min_visible_fraction=0.5)
    d = tmp_path / "caps"
    d.mkdir()
    for i, T in enumerate(whole + part):
        a, b, _, _ = render_chessboard_pair(rig, T, board=(9, 6), square_mm=3.0, noise_grey=2.0, rng=rng)
        cv2.imwrite(str(d / f"left{i:02d}.png"), a)
        cv2.imwrite(str(d / f"right{i:02d}.png"), b)
    out = tmp_path / "rig"
    assert main(["--left", str(d / "left*.png"), "--right", str(d / "right*.png"), "--board", "9x6",
                 "--square-mm", "3", "--out", str(out), "--focal-estimate-px", "450", "--min-pairs", "4"]) == 0
    j = json.loads((out / "calibration.json").read_text())
    used = j["pairs"]["used"]
    assert sum(u["views"] == "both" for u in used) >= 5
    partial = [u for u in used if "partial chessboard" in u.get("note", "")]
    assert len(partial) >= 2 and all(u["index"] >= 5 for u in partial)
    assert j["rms_per_point_px"] < 0.1  # a wrongly ordered part would show as px-sized residuals
    assert j["baseline_mm"] == pytest.approx(5.5, abs=0.02)
