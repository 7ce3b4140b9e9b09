"""The stereo calibration solve with mrcal, in stages, and its quality figures.

The staging follows mrcal's own ``mrcal-calibrate-cameras``:

1. ``mrcal.seed_stereographic``: a rough seed of the intrinsics (stereographic model, the given
   focal estimate), camera and board poses from the observations alone;
2. geometry only (poses; intrinsics locked), ``LENSMODEL_STEREOGRAPHIC``;
3. geometry + intrinsics core (fx, fy, cx, cy), still stereographic;
4. the full lens model (``lensmodel``; rational terms of OPENCV8+ seeded near 0), with mrcal's
   outlier rejection and regularisation, board flat;
5. the board warp (``calobject_warp``) added, outlier rejection again.

Frames and poses follow ``docs/conventions.md``: camera 0 (left) is the reference, the right
camera's extrinsics are ``rt_cam_ref = rt_right_left`` (``p_right = R p_left + t``). Lengths are in
the unit of ``square_mm`` (millimetres).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import mrcal
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import CalibrationError, InputError

logger = logging.getLogger(__name__)

DEFAULT_LENSMODEL = "LENSMODEL_OPENCV8"


@dataclass(frozen=True)
class SolveOptions:
    """Options of :func:`calibrate_stereo` (all keyword-only there).

    Attributes
    ----------
    lensmodel : str
        mrcal lens model of both cameras (default ``LENSMODEL_OPENCV8``; see docs/calibration.md).
    focal_estimate_px : float
        Rough focal length for the seed, px.
    outlier_rejection : bool
        mrcal's outlier rejection in stages 4-5.
    board_warp : bool
        Solve for the board warp (stage 5).
    """

    lensmodel: str = DEFAULT_LENSMODEL
    focal_estimate_px: float = 1000.0
    outlier_rejection: bool = True
    board_warp: bool = True


@dataclass(frozen=True)
class CameraStats:
    """Fit quality of one camera. RMS over non-outlier corners, in pixels.

    ``rms_per_point_px`` = sqrt(mean(dx^2 + dy^2)) (OpenCV's convention);
    ``rms_per_coord_px`` = sqrt(mean over x and y separately) = per-point / sqrt(2) (mrcal's).
    """

    rms_per_point_px: float
    rms_per_coord_px: float
    worst_px: float
    n_points: int
    n_outliers: int
    residuals_px: NDArray[np.float64]  # (N, 2) non-outlier residuals, px
    observed_px: NDArray[np.float64]  # (N, 2) non-outlier observed corner pixels


@dataclass(frozen=True)
class StereoSolution:
    """The result of :func:`calibrate_stereo`.

    Attributes
    ----------
    left, right : mrcal.cameramodel
        Left has identity extrinsics; right holds ``rt_cam_ref = rt_right_left``. Both carry the
        optimisation inputs (for auditing and uncertainty).
    optimization_inputs : dict
        The final mrcal problem.
    stats : tuple of CameraStats
        Per camera (left, right).
    T_right_left : (4, 4) float64
        ``p_right = T_right_left @ p_left`` (homogeneous, mm).
    baseline_mm : float
        Norm of the translation between the camera centres.
    rotation_deg : float
        Angle of the relative rotation between the cameras.
    board_warp : (2,) float64 or None
        mrcal's ``calobject_warp`` (x, y sag of the board, in the unit of ``square_mm``).
    stage_rms_px : dict
        mrcal's per-coordinate RMS after each stage.
    """

    left: object
    right: object
    optimization_inputs: dict
    stats: tuple[CameraStats, CameraStats]
    T_right_left: NDArray[np.float64]
    baseline_mm: float
    rotation_deg: float
    board_warp: NDArray[np.float64] | None
    stage_rms_px: dict = field(default_factory=dict)


def _check_corners(corners_left: NDArray, corners_right: NDArray) -> tuple[NDArray, NDArray]:
    cl = np.asarray(corners_left, dtype=np.float64)
    cr = np.asarray(corners_right, dtype=np.float64)
    if cl.ndim != 4 or cl.shape[-1] != 3 or cl.shape != cr.shape:
        raise InputError(
            "corners: expected left and right arrays of the same shape (Npairs, rows, cols, 3) "
            f"(x, y, weight); got {cl.shape} and {cr.shape}"
        )
    if cl.shape[0] < 1:
        raise InputError("corners: no pairs")
    return cl, cr


def calibrate_stereo(
    corners_left: NDArray,
    corners_right: NDArray,
    *,
    imagersize: tuple[int, int],
    square_mm: float,
    options: SolveOptions = SolveOptions(),
    seed: int = 0,
) -> StereoSolution:
    """Calibrate a stereo pair from board observations seen in both views.

    Parameters
    ----------
    corners_left, corners_right : (Npairs, rows, cols, 3) float
        Per pair, the board corners ``(x, y, weight)`` in each view, px; weight 1 normally,
        negative for a known outlier. Corner ``(i, j)`` is object point ``(j, i, 0) * square_mm``.
    imagersize : (W, H)
        Image size of both cameras, px.
    square_mm : float
        Side of one board square, mm (or any unit; lengths come out in it).
    options : SolveOptions
        Lens model, focal estimate, outlier rejection, board warp.
    seed : int
        Seed of the tiny random perturbation of the new distortion terms (mrcal does the same).

    Returns
    -------
    StereoSolution

    Raises
    ------
    InputError
        On bad shapes, a non-positive square size or focal estimate, an unknown lens model.
    CalibrationError
        When mrcal fails to converge to a usable solution.
    """
    cl, cr = _check_corners(corners_left, corners_right)
    if not square_mm > 0:
        raise InputError(f"square_mm: must be > 0, got {square_mm!r}")
    if not options.focal_estimate_px > 0:
        raise InputError(f"focal_estimate_px: must be > 0, got {options.focal_estimate_px!r}")
    try:
        n_intrinsics = mrcal.lensmodel_num_params(options.lensmodel)
    except Exception as e:  # mrcal raises a bare Exception for unknown models
        raise InputError(f"lensmodel: unknown mrcal lens model {options.lensmodel!r} ({e})") from e
    w, h = int(imagersize[0]), int(imagersize[1])
    if w <= 0 or h <= 0:
        raise InputError(f"imagersize: must be positive, got {imagersize!r}")

    n_pairs, rows, cols, _ = cl.shape
    observations = np.ascontiguousarray(np.stack([cl, cr], axis=1).reshape(2 * n_pairs, rows, cols, 3))
    indices_frame_camera = np.array([[i, c] for i in range(n_pairs) for c in (0, 1)], dtype=np.int32)
    indices_fcice = np.column_stack([indices_frame_camera, indices_frame_camera[:, 1] - 1]).astype(np.int32)
    imagersizes = np.array([[w, h], [w, h]], dtype=np.int32)

    stage_rms: dict[str, float] = {}
    common = dict(
        observations_board=observations,
        indices_frame_camintrinsics_camextrinsics=indices_fcice,
        imagersizes=imagersizes,
        calibration_object_spacing=float(square_mm),
        verbose=False,
    )
    try:
        intrinsics, cam_ref, rt_ref_frame = mrcal.seed_stereographic(
            imagersizes=imagersizes,
            focal_estimate=float(options.focal_estimate_px),
            indices_frame_camera=indices_frame_camera,
            observations=observations,
            object_spacing=float(square_mm),
        )
        cam_ref = np.asarray(cam_ref, dtype=np.float64)
        # mrcal 2.5 returns rt (N, 6); older versions returned Rt (N, 4, 3)
        rt_cam_ref = np.ascontiguousarray(cam_ref if cam_ref.shape[-1] == 6 else mrcal.rt_from_Rt(cam_ref))
        for name, core in (("geometry", False), ("intrinsics_core", True)):
            s = mrcal.optimize(
                intrinsics=intrinsics,
                rt_cam_ref=rt_cam_ref,
                rt_ref_frame=rt_ref_frame,
                lensmodel="LENSMODEL_STEREOGRAPHIC",
                do_optimize_intrinsics_core=core,
                do_optimize_intrinsics_distortions=False,
                do_optimize_calobject_warp=False,
                do_apply_outlier_rejection=False,
                do_apply_regularization=False,
                **common,
            )
            stage_rms[name] = float(s["rms_reproj_error__pixels"])
            logger.info("stage %s: RMS %.3f px (per coordinate)", name, stage_rms[name])

        rng = np.random.default_rng(seed)
        n_new = n_intrinsics - intrinsics.shape[-1]
        new = (rng.random((2, n_new)) - 0.5) * 2e-6
        m = re.search("OPENCV([0-9]+)", options.lensmodel)
        if m and int(m.group(1)) >= 8:
            new[..., 5:8] *= 1e-3  # keep the rational denominator ~1 (as mrcal-calibrate-cameras)
        if n_new < 0:
            raise InputError(f"lensmodel: {options.lensmodel!r} has fewer parameters than the stereographic seed")
        intrinsics = np.ascontiguousarray(np.concatenate([intrinsics, new], axis=-1))
        oi = dict(
            intrinsics=intrinsics,
            rt_cam_ref=rt_cam_ref,
            rt_ref_frame=rt_ref_frame,
            points=None,
            observations_point=None,
            indices_point_camintrinsics_camextrinsics=None,
            lensmodel=options.lensmodel,
            calobject_warp=None,
            do_optimize_intrinsics_core=not options.lensmodel.startswith("LENSMODEL_SPLINED"),
            do_optimize_intrinsics_distortions=True,
            do_optimize_extrinsics=True,
            do_optimize_frames=True,
            do_optimize_calobject_warp=False,
            do_apply_outlier_rejection=options.outlier_rejection,
            do_apply_regularization=True,
            **common,
        )
        s = mrcal.optimize(**oi)
        stage_rms["full_lensmodel"] = float(s["rms_reproj_error__pixels"])
        logger.info("stage full_lensmodel: RMS %.3f px (per coordinate)", stage_rms["full_lensmodel"])
        if options.board_warp:
            oi["calobject_warp"] = np.zeros((2,), dtype=np.float64)
            oi["do_optimize_calobject_warp"] = True
            s = mrcal.optimize(**oi)
            stage_rms["board_warp"] = float(s["rms_reproj_error__pixels"])
            logger.info("stage board_warp: RMS %.3f px (per coordinate)", stage_rms["board_warp"])
    except InputError:
        raise
    except Exception as e:
        raise CalibrationError(f"mrcal solve failed: {e}") from e

    if not np.all(np.isfinite(oi["intrinsics"])) or not np.all(np.isfinite(oi["rt_cam_ref"])):
        raise CalibrationError("mrcal solve diverged (non-finite parameters)")

    x = s["x"]
    stats = []
    for icam in (0, 1):
        res = np.asarray(mrcal.measurements_board(oi, icam_intrinsics=icam, x=x)).reshape(-1, 2)
        obs_cam = observations[indices_frame_camera[:, 1] == icam]
        inlier = obs_cam[..., 2].ravel() > 0
        n_out = int(np.sum(~inlier & (np.asarray(cl if icam == 0 else cr)[..., 2].ravel() > 0)))
        q = obs_cam[..., :2].reshape(-1, 2)[inlier]
        r2 = np.sum(res**2, axis=-1)
        stats.append(
            CameraStats(
                rms_per_point_px=float(np.sqrt(np.mean(r2))),
                rms_per_coord_px=float(np.sqrt(np.mean(r2) / 2.0)),
                worst_px=float(np.sqrt(np.max(r2))),
                n_points=int(res.shape[0]),
                n_outliers=n_out,
                residuals_px=res,
                observed_px=q,
            )
        )
    left = mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=0)
    right = mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=1)
    rt = np.asarray(oi["rt_cam_ref"][0], dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = mrcal.R_from_r(rt[:3])
    T[:3, 3] = rt[3:]
    warp = None if oi["calobject_warp"] is None else np.asarray(oi["calobject_warp"], dtype=np.float64).copy()
    return StereoSolution(
        left=left,
        right=right,
        optimization_inputs=oi,
        stats=(stats[0], stats[1]),
        T_right_left=T,
        baseline_mm=float(np.linalg.norm(rt[3:])),
        rotation_deg=float(np.degrees(np.linalg.norm(rt[:3]))),
        board_warp=warp,
        stage_rms_px=stage_rms,
    )


def projection_uncertainty_px(
    model, *, distance_mm: float, where: str = "centre_and_corners"
) -> dict[str, float]:
    """mrcal's projection uncertainty (worst-direction 1-sigma, px) at a working distance.

    Parameters
    ----------
    model : mrcal.cameramodel
        A model carrying its optimisation inputs.
    distance_mm : float
        Depth (z in the camera frame) of the points, mm.
    where : str
        Only ``"centre_and_corners"``: the image centre and the four corners (inset by 5 %).

    Returns
    -------
    dict
        ``{"centre": s, "top_left": s, "top_right": s, "bottom_left": s, "bottom_right": s}``, px.
    """
    if where != "centre_and_corners":
        raise InputError(f"where: only 'centre_and_corners' is supported, got {where!r}")
    if not distance_mm > 0:
        raise InputError(f"distance_mm: must be > 0, got {distance_mm!r}")
    w, h = model.imagersize()
    mx, my = 0.05 * (w - 1), 0.05 * (h - 1)
    q = np.array(
        [
            [(w - 1) / 2.0, (h - 1) / 2.0],
            [mx, my],
            [w - 1 - mx, my],
            [mx, h - 1 - my],
            [w - 1 - mx, h - 1 - my],
        ]
    )
    v = mrcal.unproject(q, *model.intrinsics(), normalize=False)
    p = v / v[:, 2:3] * distance_mm
    s = mrcal.projection_uncertainty(p, model, what="worstdirection-stdev")
    names = ("centre", "top_left", "top_right", "bottom_left", "bottom_right")
    return {n: float(x) for n, x in zip(names, np.atleast_1d(s))}


def depth_sigma_mm(*, distance_mm: float, focal_px: float, baseline_mm: float, disparity_sigma_px: float = 0.1) -> float:
    """Triangulation depth 1-sigma for a disparity error: ``Z^2 / (f B) * sigma_d`` (mm)."""
    if not (distance_mm > 0 and focal_px > 0 and baseline_mm > 0):
        raise InputError(
            f"depth_sigma_mm: distance, focal and baseline must be > 0, got {distance_mm}, {focal_px}, {baseline_mm}"
        )
    return float(distance_mm**2 / (focal_px * baseline_mm) * disparity_sigma_px)


@dataclass(frozen=True)
class ParameterSigmas:
    """1-sigma uncertainties of the solved parameters from the noise seen in the fit.

    The corner noise ``sigma_px`` (per coordinate) is inferred from the residuals at the optimum
    (as mrcal does); the state covariance is ``sigma^2 (J^T J)^-1`` of the final problem
    (regularisation included), unpacked to real units.

    Attributes
    ----------
    sigma_px : float
        Inferred corner noise per coordinate, px.
    intrinsics : (2, 4) float64
        1-sigma of (fx, fy, cx, cy) per camera, px.
    baseline_mm : float
        1-sigma of the baseline, mm.
    rotation_deg : float
        RMS angle of the relative-rotation error (sqrt of the trace of its covariance), deg.
    translation_mm : float
        RMS of the translation error vector, mm.
    """

    sigma_px: float
    intrinsics: NDArray[np.float64]
    baseline_mm: float
    rotation_deg: float
    translation_mm: float


def parameter_sigmas(sol: StereoSolution) -> ParameterSigmas:
    """Propagate the fitted corner noise to the intrinsics core and the extrinsics (see :class:`ParameterSigmas`)."""
    oi = sol.optimization_inputs
    b_packed, x, J, _ = mrcal.optimizer_callback(**oi)
    Jd = J.toarray()
    meas = np.asarray(mrcal.measurements_board(oi, x=x)).ravel()
    sigma = float(np.sqrt(np.mean(meas**2)))
    # packed -> real units: real = packed * s
    s = np.ones(Jd.shape[1])
    mrcal.unpack_state(s, **oi)
    cov_packed = np.linalg.pinv(Jd.T @ Jd) * sigma**2
    cov = cov_packed * np.outer(s, s)
    intr = np.zeros((2, 4))
    for icam in (0, 1):
        i0 = mrcal.state_index_intrinsics(icam, **oi)
        intr[icam] = np.sqrt(np.diag(cov)[i0 : i0 + 4])
    e0 = mrcal.state_index_extrinsics(0, **oi)
    ce = cov[e0 : e0 + 6, e0 : e0 + 6]
    rt = np.asarray(oi["rt_cam_ref"][0])
    # baseline = |C| with C = -R^T t the right camera centre in the left frame; d|t| = t/|t| . dt
    # (|C| = |t|, and the rotation leaves the norm unchanged)
    u = rt[3:] / np.linalg.norm(rt[3:])
    sb = float(np.sqrt(u @ ce[3:, 3:] @ u))
    return ParameterSigmas(
        sigma_px=sigma,
        intrinsics=intr,
        baseline_mm=sb,
        rotation_deg=float(np.degrees(np.sqrt(np.trace(ce[:3, :3])))),
        translation_mm=float(np.sqrt(np.trace(ce[3:, 3:]))),
    )
