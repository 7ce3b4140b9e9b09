"""Quality in strain units: the predicted figures against the truth, the gates, and what measure states at start.

Ground truth: exact corner projections of known rigs plus Gaussian noise of 0.025 px per coordinate (what the
detector shows on renders); each solve's span lengths through the solved rig are compared with the true ones.
"""

import json
import logging

import mrcal
import numpy as np
import pytest

from calib.cli import EXIT_GATE, main
from calib.crossval import cross_validate, similarity_scale
from calib.io import write_corners_cache
from calib.quality import (TILT_DEG, IN_PLANE_DEG, gradient, rig_centre_ray, rig_uncertainty, rigid_motions,
                           span_endpoints, strain_figures, strain_quality, triangulate)
from calib.solve import SolveOptions, calibrate_stereo
from service.synthetic import SyntheticRig

from .conftest import exact_corners

BOARD = (9, 6)
SQ = 3.0
SIGMA_PX = 0.025
W, H = 640, 480


def _rig():
    return SyntheticRig.endoscope(width_px=W, height_px=H, f_px=550.0, baseline_mm=5.5, toe_in_deg=2.0)


def _corners(rig, seed, n=10, **kw):
    return exact_corners(rig, seed, n=n, sigma_px=SIGMA_PX, board=BOARD, square_mm=SQ, **kw)


def _solve(cl, cr):
    return calibrate_stereo(cl, cr, imagersize=(W, H), square_mm=SQ, options=SolveOptions(focal_estimate_px=450.0))


@pytest.fixture(scope="module")
def solves():
    rig = _rig()
    return rig, [_solve(*_corners(rig, 300 + s)) for s in range(5)]


def test_predicted_errors_cover_the_actual_ones(solves):
    """Per solve, the span through the solved rig vs the truth: the length error over its predicted 1-sigma (8
    orientations at 60 mm) and the false strain of the 12 rigid motions over theirs. Honest sigmas give an RMS z
    near 1 (values of one solve are correlated: 5 solves); an over-confident (5x small) or useless (5x large)
    sigma does not pass. Measured: RMS z 0.98 (length), 0.93 (false strain)."""
    rig, sols = solves
    z_abs, z_rig = [], []
    for sol in sols:
        ru = rig_uncertainty(sol.optimization_inputs)
        c = rig_centre_ray(ru, 60.0)
        for tilt in (0.0, TILT_DEG):
            for a in IN_PLANE_DEG:
                e = span_endpoints(c, 40.0, a, tilt)
                poses = [e] + [(R @ (e - c).T).T + c + t for R, t in rigid_motions()]
                L = []
                for p in poses:
                    ql, qr = rig.project(p)  # the true pixels of the true span
                    L.append(np.linalg.norm(np.diff(triangulate(ru, ql, qr), axis=0)))
                L = np.array(L)
                f = strain_figures(ru, c[None], span_mm=40.0, tilts=(tilt,), in_plane=(a,))
                # this orientation's sigmas: abs from the figure, rigid per motion recomputed the same way
                z_abs.append((L[0] / 40.0 - 1.0) / f["abs_length_error_1sigma"][0])

                def ratios(theta, poses=poses):
                    out = []
                    for p in poses:
                        ql, qr = rig.project(p)
                        out.append(np.linalg.norm(np.diff(triangulate(ru, ql, qr, theta), axis=0)))
                    out = np.array(out)
                    return out[1:] / out[0]

                G = gradient(ru, ratios)
                sig = np.sqrt(np.einsum("ki,ij,kj->k", G, ru.cov, G))
                moved = sig > 1e-12  # a rotation about the span's own axis does not move it: 0 / 0
                z_rig += list((L[1:] / L[0] - 1.0)[moved] / sig[moved])
    z_abs, z_rig = np.array(z_abs), np.array(z_rig)
    assert 0.4 < np.sqrt(np.mean(z_abs ** 2)) < 2.0, z_abs
    assert 0.4 < np.sqrt(np.mean(z_rig ** 2)) < 2.0
    assert np.mean(np.abs(z_rig) < 3) > 0.9


def test_linearisation_matches_monte_carlo(solves):
    _, sols = solves
    ru = rig_uncertainty(sols[0].optimization_inputs)
    c = rig_centre_ray(ru, 60.0)
    from calib.quality import project_rig

    e = span_endpoints(c, 40.0, 45.0, 0.0)
    ql, qr = project_rig(ru, e)
    rng = np.random.default_rng(0)
    Ls = [np.linalg.norm(np.diff(triangulate(ru, ql, qr, th), axis=0)) for th in
          rng.multivariate_normal(ru.theta, ru.cov, 400)]
    G = gradient(ru, lambda th: np.linalg.norm(np.diff(triangulate(ru, ql, qr, th), axis=0)))
    lin = float(np.sqrt(G @ ru.cov @ G.T)[0, 0])
    assert np.std(Ls) == pytest.approx(lin, rel=0.12)  # 400 draws: the std's own spread is ~3.5 %


def test_strain_quality_fields_and_scaling(solves):
    _, sols = solves
    ru = rig_uncertainty(sols[0].optimization_inputs)
    q60 = strain_quality(ru, distance_mm=60.0, span_mm=40.0)
    q90 = strain_quality(ru, distance_mm=90.0, span_mm=40.0)
    assert set(q60) >= {"working_distance_mm", "span_mm", "abs_length_error_1sigma", "rigid_false_strain_1sigma"}
    assert q60["in_view"] and 1e-5 < q60["abs_length_error_1sigma"] < 1e-3  # a good 10-board rig: ~0.01 %
    assert q60["rigid_false_strain_1sigma"] < q60["abs_length_error_1sigma"]  # a tare cancels most of it
    assert q90["abs_length_error_1sigma"] > q60["abs_length_error_1sigma"]  # farther than the boards: worse


def test_cross_validation_predicted_matches_measured():
    """Exact corners + known noise, 3 capture sets of 9 boards, 3 folds each: the measured board-scale error and
    pose-to-pose spread, pooled over the 27 held-out boards, are within a factor 2 of the predicted ones (a single
    set of 9 is too few: one strongly tilted board can carry most of the predicted RMS)."""
    rig = _rig()
    obj = mrcal.ref_calibration_object(BOARD[0], BOARD[1], SQ)
    sums = {k: [0.0, 0.0] for k in ("scale_error_rms", "pose_to_pose_spread")}
    for seed in (77, 78, 79):
        cl, cr = _corners(rig, seed, n=9)
        cv = cross_validate(cl, cr, k=3, imagersize=(W, H), square_mm=SQ, obj_mm=obj,
                            options=SolveOptions(focal_estimate_px=450.0))
        assert len(cv["held_out"]) == 9 and [f["n_train"] for f in cv["folds"]] == [6, 6, 6]
        for k in sums:
            sums[k][0] += cv["measured"][k] ** 2
            sums[k][1] += cv["predicted"][k] ** 2
    for k, (m2, p2) in sums.items():
        assert 0.5 < np.sqrt(m2 / p2) < 2.0, (k, np.sqrt(m2 / 3), np.sqrt(p2 / 3))
    s, res = similarity_scale(obj.reshape(-1, 3) * 1.01, obj.reshape(-1, 3))
    assert s == pytest.approx(1.01) and res == pytest.approx(0.0, abs=1e-9)


def _cache(tmp_path, cl, cr):
    dets = []
    for i, (a, b) in enumerate(zip(cl, cr)):
        dets += [(f"cam/left{i:02d}.png", a), (f"cam/right{i:02d}.png", b)]
    write_corners_cache(tmp_path / "c.vnl", dets)
    return ["--corners-cache", str(tmp_path / "c.vnl"), "--left", "cam/left*", "--right", "cam/right*",
            "--imagersize", f"{W}x{H}", "--board", "9x6", "--square-mm", str(SQ), "--focal-estimate-px", "450"]


def test_false_strain_gate_exits_3_with_guidance(tmp_path, caplog):
    cl, cr = _corners(_rig(), 5, n=8)
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(_cache(tmp_path, cl, cr) + ["--out", str(tmp_path / "rig"), "--max-false-strain", "1e-6"])
    assert rc == EXIT_GATE
    assert "predicted rigid-motion false strain" in caplog.text and "exceeds --max-false-strain 1e-06" in caplog.text
    assert "tilted 30-45 deg" in caplog.text and "filling the corners of both views" in caplog.text
    assert not (tmp_path / "rig").exists()


def test_boards_all_at_one_depth_are_refused(tmp_path, caplog):
    """Fronto-parallel boards all at 60 mm: focal length and distance are confounded; refused, naming the set and
    each capture (index, file, depth)."""
    cl, cr = _corners(_rig(), 6, n=8, max_tilt_deg=0.0, distance_range=(1.0, 1.0))
    with caplog.at_level(logging.ERROR, logger="calib"):
        rc = main(_cache(tmp_path, cl, cr) + ["--out", str(tmp_path / "rig")])
    assert rc == EXIT_GATE
    assert "every board of the capture set 'cam/left*' is at one depth" in caplog.text
    assert "need >= 15 %" in caplog.text and "nearer and farther" in caplog.text
    # each capture by index and file, with its solved depth (not the true 60 mm: the scale is what is confounded)
    assert all(f"#{i} cam/left{i:02d}.png " in caplog.text for i in range(8)), caplog.text
    assert not (tmp_path / "rig").exists()  # nothing written


def test_cli_reports_quality_and_cross_validation_and_measure_states_it(tmp_path, capsys, caplog):
    cl, cr = _corners(_rig(), 8, n=9)
    out = tmp_path / "rig"
    assert main(_cache(tmp_path, cl, cr) + ["--out", str(out), "--cross-validate", "3", "--span-mm", "30"]) == 0
    err = capsys.readouterr().err
    assert "strain precision of this rig (30 mm span at 60 mm, 1-sigma): absolute length error" in err
    assert "cross-validation (3 folds, 9 held-out boards): scale error" in err
    j = json.loads((out / "calibration.json").read_text())
    q = j["strain_quality"]
    assert q["span_mm"] == 30.0 and q["working_distance_mm"] == 60.0
    assert 0 < q["rigid_false_strain_1sigma"] < j["gate"]["max_false_strain"] == 0.002
    assert j["cross_validation"]["k"] == 3 and len(j["cross_validation"]["held_out"]) == 9
    from stereo.rig import Rig

    rig = Rig.load(out)
    assert rig.strain_quality()["abs_length_error_1sigma"] == pytest.approx(q["abs_length_error_1sigma"])
    assert rig.projection_sigma_px() > 0  # strain_sigma keeps the calibration's projection uncertainty
    from service.pipeline import Pipeline

    with caplog.at_level(logging.INFO, logger="service.pipeline"):
        Pipeline(rig=rig, tare_frames=3)
    assert "the rig's calibration supports (30 mm span at 60 mm, 1-sigma): absolute length" in caplog.text
