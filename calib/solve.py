"""The stereo calibration solve with mrcal, in stages, and its quality figures.

The staging follows mrcal's own ``mrcal-calibrate-cameras``:

1. ``mrcal.seed_stereographic``: a rough seed of the intrinsics (stereographic model, the given
   focal estimate), camera and board poses from the observations alone;
2. geometry only (poses; intrinsics locked), ``LENSMODEL_STEREOGRAPHIC``;
3. geometry + intrinsics core (fx, fy, cx, cy), still stereographic;
4. the full lens model (``lensmodel``; rational terms of OPENCV8+ seeded near 0), with mrcal's
   outlier rejection and regularisation, board flat. With ``lensmodel="auto"`` this is OPENCV5,
   then OPENCV8 is tried on the same corners and kept only if a likelihood-ratio test says its
   rational terms are needed;
5. the board warp (``calobject_warp``) tried, kept only when significant (likelihood-ratio test),
   outlier rejection again;
6. for models well posed without regularisation (OPENCV4/5), a final polish without it (the
   maximum-likelihood solution, which OpenCV's ``stereoCalibrate`` also computes).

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

from .args import DEFAULT_LENSMODEL  # one home, light: the command line reads it

logger = logging.getLogger(__name__)

AUTO_LENSMODELS = ("LENSMODEL_OPENCV5", "LENSMODEL_OPENCV8")
PIXEL_SHEAR_MODES = ("auto", "on", "off")
# models that are well posed without mrcal's regularisation (no rational / splined terms)
_UNREGULARISED_OK = frozenset({"LENSMODEL_PINHOLE", "LENSMODEL_OPENCV4", "LENSMODEL_OPENCV5"})


@dataclass(frozen=True)
class SolveOptions:
    """Options of :func:`calibrate_stereo` (all keyword-only there).

    Attributes
    ----------
    lensmodel : str
        mrcal lens model of both cameras, or ``"auto"`` (default): ``LENSMODEL_OPENCV5``, upgraded to
        ``LENSMODEL_OPENCV8`` when its rational terms lower the fit significantly (see docs/calibration.md).
    focal_estimate_px : float
        Rough focal length for the seed, px.
    outlier_rejection : bool
        mrcal's outlier rejection in stages 4-5.
    board_warp : bool
        Solve for the board warp (stage 5); it is kept only when significant (``model_test_alpha``).
    model_test_alpha : float
        False-alarm probability of the likelihood-ratio tests that decide whether the board warp and
        (with ``lensmodel="auto"``) the rational lens terms are kept.
    view_weights : bool
        Weight each view's corners by its own noise (:func:`_reweight_views`).
    pixel_shear : str
        A shear of the right camera's pixels relative to the left's, ``x' = x + k (y - (H - 1) / 2)``
        (:func:`_fit_pixel_shear`): ``"auto"`` (default) fits it and keeps it when ``|k|`` exceeds
        :data:`SHEAR_Z` times its capture-robust 1-sigma; ``"on"`` keeps the fitted one always; ``"off"`` does
        not fit it (k = 0). No mrcal lens model has a skew term: a kept shear is applied to the observed right
        pixels before ``right.cameramodel`` (:attr:`StereoSolution.pixel_shear_right`, :func:`apply_pixel_shear`);
        ``calibration.json`` ``pixel_shear_right`` holds it and ``stereo.rig`` applies it.
    """

    lensmodel: str = DEFAULT_LENSMODEL
    focal_estimate_px: float = 1000.0
    outlier_rejection: bool = True
    board_warp: bool = True
    model_test_alpha: float = 1e-3
    view_weights: bool = False
    pixel_shear: str = "auto"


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
    model_tests : dict
        The likelihood-ratio tests of the optional model terms: ``{"board_warp": {...}, "lensmodel":
        {...}, "pixel_shear": {...}}`` (when run), each with ``chi2_drop``, ``threshold``, ``n_extra_params``,
        ``kept`` (the pixel shear's also ``shear``, ``sigma``, ``sigma_robust``, ``sigma_used``, ``z``: its rule).
    pixel_shear_right : float
        The kept shear ``k`` of the right camera's pixels (0: none): the observed right pixels go through
        :func:`apply_pixel_shear` (``height_px`` = the image height) before ``right``'s lens model.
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
    model_tests: dict = field(default_factory=dict)
    pixel_shear_right: float = 0.0


def apply_pixel_shear(q_px: NDArray, k: float, height_px: int) -> NDArray[np.float64]:
    """``x' = x + k (y - (H - 1) / 2)`` on ``(..., 2+)`` pixels (extra columns, e.g. weights, kept)."""
    q = np.array(q_px, dtype=np.float64, copy=True)
    if k:
        q[..., 0] += k * (q[..., 1] - (height_px - 1) / 2.0)
    return q


#: the shear of the right pixels is kept when its estimate exceeds this many of its 1-sigma (the larger of the
#: independent-noise and the capture-robust one)
#: (:func:`pixel_shear_sigmas`); docs/calibration.md "Right-camera pixel shear"
SHEAR_Z = 3.0
#: the fitted shear is clipped to this (px per px; a real laparoscope: 0.0022)
MAX_FIT_SHEAR = 0.02


def pixel_shear_column(oi: dict, height_px: int) -> NDArray[np.float64]:
    """``d measurement / d k`` of the board measurements (mrcal's order, ``(Nobs, rows, cols, 2)`` raveled) for a
    shear ``k`` applied to the right camera's observed pixels (:func:`apply_pixel_shear`).

    mrcal's measurement is ``weight (q_projected - q_observed)``; the shear moves ``q_observed.x`` by
    ``k (y - (H - 1) / 2)`` on the right views (camera 1), nothing on the left or on outliers (weight <= 0).
    """
    obs = oi["observations_board"]
    right = np.asarray(oi["indices_frame_camintrinsics_camextrinsics"])[:, 1] == 1
    w = obs[..., 2]
    col = np.zeros(obs.shape[:-1] + (2,))
    col[..., 0] = np.where(w > 0, -w * (obs[..., 1] - (height_px - 1) / 2.0), 0.0)
    col[~right] = 0.0
    return col.ravel()


def augmented_covariance(oi: dict, height_px: int, *, k_unit: float = 1e-3):
    """The state covariance ``sigma^2 (J^T J)^-1`` of ``oi`` with the right pixel shear ``k`` as one more
    parameter (its column :func:`pixel_shear_column`; the shear already applied to ``oi``'s observations).

    Returns ``(cov_packed, x, J_aug, sigma)``: ``(P + 1, P + 1)`` covariance of mrcal's packed state and ``k``
    (in units of ``k_unit``: the last row/column), the measurements, the augmented Jacobian (dense) and the
    corner noise (:func:`corner_noise_px`, one more parameter).
    """
    _, x, J, _ = mrcal.optimizer_callback(**oi)
    Jd = J.toarray()
    nb = oi["observations_board"][..., :2].size
    col = np.zeros(Jd.shape[0])
    col[:nb] = pixel_shear_column(oi, height_px) * k_unit
    Ja = np.column_stack([Jd, col])
    sigma = _noise_px(oi, n_extra=1)
    return np.linalg.pinv(Ja.T @ Ja) * sigma ** 2, np.asarray(x), Ja, sigma


def pixel_shear_sigmas(oi: dict, height_px: int) -> tuple[float, float]:
    """The 1-sigma of the right pixel shear fitted in ``oi`` (at its optimum): ``(sigma, sigma_robust)``.

    ``sigma`` from ``sigma^2 (J^T J)^-1`` (independent corner noise, as the rest of the uncertainty);
    ``sigma_robust`` the capture-clustered sandwich ``A^-1 (sum_c g_c g_c^T) A^-1 n / (n - 1)`` with ``A = J^T J``
    and ``g_c = J_c^T r_c`` over capture ``c``'s measurements (both views): it holds when the residuals are
    correlated within a capture (a lens or board misfit gives structured residuals that make a 1-parameter
    term look significant on the independent-noise sigma; OpenCV's real sample pairs: 8.2 sigmas plain, 2.9 robust).
    """
    k_unit = 1e-3
    _, x, Ja, _ = augmented_covariance(oi, height_px, k_unit=k_unit)
    nb = oi["observations_board"][..., :2].size
    A_inv = np.linalg.pinv(Ja.T @ Ja)
    r = x[:nb]  # outliers: 0 (mrcal)
    sigma2 = _noise_px(oi, n_extra=1) ** 2
    per_obs = oi["observations_board"][0, ..., :2].size
    frames = np.repeat(np.asarray(oi["indices_frame_camintrinsics_camextrinsics"])[:, 0], per_obs)
    B = np.zeros_like(A_inv)
    caps = np.unique(frames)
    for f in caps:
        rows = np.flatnonzero(frames == f)
        g = Ja[rows].T @ r[rows]
        B += np.outer(g, g)
    n = len(caps)
    C = A_inv @ B @ A_inv * (n / max(n - 1, 1))
    return (float(np.sqrt(A_inv[-1, -1] * sigma2)) * k_unit, float(np.sqrt(max(C[-1, -1], 0.0))) * k_unit)


def _fit_pixel_shear(oi: dict, s: dict, *, right_views: NDArray, height_px: int, alpha: float,
                     z_keep: float = SHEAR_Z, force: bool = False):
    """The shear ``k`` of the right views' pixels that minimises the fit (Gauss-Newton on ``k``, ``oi`` re-optimised
    at each step), and the test whether to keep it.

    Why: the real laparoscope pairs triangulate their boards sheared in depth along the image's vertical (a
    horizontal disparity error of ~0.002 px per px of height, which no rigid rig or radial lens term gives);
    a relative pixel shear of the views (video line timing) fits them.
    Kept when ``|k| > z_keep * max(sigma, sigma_robust)`` (:func:`pixel_shear_sigmas`: the robust one holds when
    the residuals are correlated within a capture; the larger of the two, as the sandwich is noisy with few
    captures), or always with ``force``; the likelihood-ratio figure (``chi2_drop``, ``threshold`` at ``alpha``,
    1 parameter) is reported beside it but does not decide (structured residuals inflate it).
    Returns ``(oi, s, k, test)``: the problem with the shear applied (or ``oi``, ``s`` unchanged, k = 0).
    """
    obs0 = oi["observations_board"]
    k_unit = 1e-3

    def solve(k):
        o = _copy_problem(oi)
        o["do_apply_outlier_rejection"] = False
        sel = right_views
        o["observations_board"][sel, ..., :2] = apply_pixel_shear(obs0[sel, ..., :2], k, height_px)
        # corners not seen keep their (-1, -1, -1)
        o["observations_board"][obs0[..., 2] <= 0] = obs0[obs0[..., 2] <= 0]
        st = mrcal.optimize(**o)
        return o, st

    # Gauss-Newton on k with every other parameter free: the step of the problem with the shear's column, from
    # the solution at k = 0, then once more from there (the measurements are linear in k; the second step only
    # follows the rest of the model). Exact where the solver's own stopping would bias a parabola through SSRs.
    o0, s0 = solve(0.0)
    o1, s1, k = o0, s0, 0.0
    for _ in range(2):
        _, x, Ja, _ = augmented_covariance(o1, height_px, k_unit=k_unit)
        step = -np.linalg.lstsq(Ja, x, rcond=None)[0]  # every measurement (regularisation too, when on)
        k = float(np.clip(k + step[-1] * k_unit, -MAX_FIT_SHEAR, MAX_FIT_SHEAR))
        o1, s1 = solve(k)
    test = _lr_test(o0, s0, o1, s1, n_extra=1, alpha=alpha)
    sig, sig_rob = pixel_shear_sigmas(o1, height_px)
    # the sandwich is itself noisy with few captures and can fall far below the independent-noise sigma (a
    # rendered set of 6 stereo captures: 0.3x, z 9 for a true 0): it may only widen the sigma, never narrow it
    sig_used = max(sig, sig_rob)
    z = k / sig_used if sig_used > 0 else 0.0
    kept = bool(force or abs(z) > z_keep)
    test.update({"shear": k, "sigma": sig, "sigma_robust": sig_rob, "sigma_used": sig_used, "z": z,
                 "z_keep": float(z_keep), "forced": bool(force), "kept": kept,
                 "rule": f"kept when |shear| > {z_keep:g} x max(sigma, sigma_robust (capture-clustered))"})
    if not kept:
        return oi, s, 0.0, test
    return o1, s1, k, test


#: fewest corners for a view to be an observation of the solve (a pose needs a plane; mrcal's seed solvePnP)
MIN_VIEW_CORNERS = 6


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


def view_present(corners: NDArray) -> NDArray[np.bool_]:
    """``(N,)`` whether each ``(N, rows, cols, 3)`` view has at least :data:`MIN_VIEW_CORNERS` corners seen."""
    return np.sum(np.asarray(corners)[..., 2] > 0, axis=(-2, -1)) >= MIN_VIEW_CORNERS


def _extend_intrinsics(intrinsics: NDArray, lensmodel: str, rng: np.random.Generator) -> NDArray[np.float64]:
    """Append the parameters ``lensmodel`` has beyond ``intrinsics`` (both cameras), seeded near 0.

    A tiny random perturbation (as ``mrcal-calibrate-cameras``); the rational denominator terms
    k4..k6 of OPENCV8+ are seeded 1000x smaller so the denominator starts at ~1.
    """
    n_have = intrinsics.shape[-1]
    n_new = mrcal.lensmodel_num_params(lensmodel) - n_have
    if n_new < 0:
        raise InputError(f"lensmodel: {lensmodel!r} has fewer parameters than the stereographic seed")
    new = (rng.random((intrinsics.shape[0], n_new)) - 0.5) * 2e-6
    m = re.search("OPENCV([0-9]+)", lensmodel)
    if m and int(m.group(1)) >= 8:
        d = n_have - 4 + np.arange(n_new)  # index into the distortion vector
        new[:, (d >= 5) & (d < 8)] *= 1e-3
    return np.ascontiguousarray(np.concatenate([intrinsics, new], axis=-1))


def _reweight_views(oi: dict) -> NDArray[np.float64]:
    """Weight each view's corners by 1 / its own noise (RMS residual over the median view's), in place.

    The maximum-likelihood weighting when the corner noise differs from view to view (a far board's small,
    blurred squares against a near board's). Clipped to 0.25..4. Returns the weights (per observation).
    """
    obs = oi["observations_board"]
    w_now = obs[..., 2]
    x = mrcal.optimizer_callback(**oi)[1]
    n_obs = obs.shape[0]
    r = np.asarray(x[: obs[..., :2].size]).reshape(obs.shape[:-1] + (2,))
    seen = w_now > 0
    rms = np.array([np.sqrt(np.mean((r[v][seen[v]] / w_now[v][seen[v]][:, None]) ** 2)) if seen[v].any() else np.nan
                    for v in range(n_obs)])
    med = float(np.nanmedian(rms))
    wv = np.clip(med / rms, 0.25, 4.0)
    obs[..., 2] = np.where(seen, wv[:, None, None], obs[..., 2])
    return wv


def _copy_problem(oi: dict) -> dict:
    """A copy of an mrcal problem whose arrays mrcal may change in place (state, outlier weights)."""
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in oi.items()}


def _lr_test(oi0: dict, s0: dict, oi1: dict, s1: dict, *, n_extra: int, alpha: float) -> dict:
    """Likelihood-ratio test of a nested model with ``n_extra`` more parameters, same corners.

    ``chi2_drop = (SSR_0 - SSR_1) / sigma^2`` with the corner noise ``sigma^2 = SSR_1 / (N - P_1)``
    (board measurements only, outliers excluded, degrees of freedom corrected); under the smaller
    model it follows chi^2(``n_extra``), so the extra terms are kept when it exceeds the
    ``1 - alpha`` quantile.
    """
    from scipy.stats import chi2

    r0 = np.asarray(mrcal.measurements_board(oi0, x=s0["x"])).ravel()
    r1 = np.asarray(mrcal.measurements_board(oi1, x=s1["x"])).ravel()
    n_state = int(mrcal.num_states(**oi1))
    sigma2 = float(np.sum(r1**2)) / max(r1.size - n_state, 1)
    drop = (float(np.sum(r0**2)) - float(np.sum(r1**2))) / sigma2
    thr = float(chi2.ppf(1.0 - alpha, n_extra))
    return {"chi2_drop": drop, "threshold": thr, "n_extra_params": int(n_extra), "kept": bool(drop > thr)}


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
        Per capture, the board corners ``(x, y, weight)`` in each view, px; weight 1 normally,
        negative for a corner not seen (partial views) or a known outlier. Corner ``(i, j)`` is object point
        ``(j, i, 0) * square_mm``. A view with fewer than :data:`MIN_VIEW_CORNERS` corners is left out (the
        capture is then seen by one camera only: it informs that camera's lens); at least one capture must show
        the board in both views.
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
    auto = options.lensmodel == "auto"
    if not 0.0 < options.model_test_alpha < 1.0:
        raise InputError(f"model_test_alpha: must be in (0, 1), got {options.model_test_alpha!r}")
    try:
        if not auto:
            mrcal.lensmodel_num_params(options.lensmodel)
    except Exception as e:  # mrcal raises a bare Exception for unknown models
        raise InputError(f"lensmodel: unknown mrcal lens model {options.lensmodel!r} ({e})") from e
    w, h = int(imagersize[0]), int(imagersize[1])
    if w <= 0 or h <= 0:
        raise InputError(f"imagersize: must be positive, got {imagersize!r}")
    if options.pixel_shear not in PIXEL_SHEAR_MODES:
        raise InputError(f"pixel_shear: must be one of {PIXEL_SHEAR_MODES}, got {options.pixel_shear!r}")

    n_pairs, rows, cols, _ = cl.shape
    present = np.stack([view_present(cl), view_present(cr)], axis=1)
    if not np.all(present.any(axis=1)):
        raise InputError(f"corners: capture(s) {np.flatnonzero(~present.any(axis=1)).tolist()} have fewer than "
                         f"{MIN_VIEW_CORNERS} corners in both views")
    if not np.any(present.all(axis=1)):
        raise CalibrationError("no capture shows the board in both views: the cameras' relative pose is unknown")
    # a view below MIN_VIEW_CORNERS is no observation; the rest of the weights < 0 are corners not seen
    observations = np.ascontiguousarray(
        np.stack([cl, cr], axis=1)[present].reshape(-1, rows, cols, 3))
    observations[observations[..., 2] <= 0] = -1.0
    indices_frame_camera = np.array([[i, c] for i in range(n_pairs) for c in (0, 1) if present[i, c]], dtype=np.int32)
    weights_in = observations[..., 2].copy()
    indices_fcice = np.column_stack([indices_frame_camera, indices_frame_camera[:, 1] - 1]).astype(np.int32)
    imagersizes = np.array([[w, h], [w, h]], dtype=np.int32)

    stage_rms: dict[str, float] = {}
    tests: dict[str, dict] = {}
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
        first = "LENSMODEL_OPENCV5" if auto else options.lensmodel
        intrinsics = _extend_intrinsics(intrinsics, first, rng)
        oi = dict(
            intrinsics=intrinsics,
            rt_cam_ref=rt_cam_ref,
            rt_ref_frame=rt_ref_frame,
            points=None,
            observations_point=None,
            indices_point_camintrinsics_camextrinsics=None,
            lensmodel=first,
            calobject_warp=None,
            do_optimize_intrinsics_core=not first.startswith("LENSMODEL_SPLINED"),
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
        logger.info("stage full_lensmodel (%s): RMS %.3f px (per coordinate)", first, stage_rms["full_lensmodel"])
        if auto:
            # OPENCV8 = OPENCV5 + the rational terms k4..k6: kept only when they lower the fit
            # significantly (likelihood-ratio test, 3 extra parameters)
            oi8 = _copy_problem(oi)
            oi8["lensmodel"] = "LENSMODEL_OPENCV8"
            oi8["intrinsics"] = _extend_intrinsics(oi["intrinsics"], "LENSMODEL_OPENCV8", rng)
            oi8["do_apply_outlier_rejection"] = False
            s8 = mrcal.optimize(**oi8)
            tests["lensmodel"] = _lr_test(oi, s, oi8, s8, n_extra=3, alpha=options.model_test_alpha)
            logger.info("lens model test OPENCV8 vs OPENCV5: %s", tests["lensmodel"])
            if tests["lensmodel"]["kept"]:
                oi, s = oi8, s8
                oi["do_apply_outlier_rejection"] = options.outlier_rejection
                s = mrcal.optimize(**oi)
                stage_rms["rational_lensmodel"] = float(s["rms_reproj_error__pixels"])
        if options.board_warp:
            # the board warp (2 parameters) is kept only when it lowers the fit significantly: on a
            # flat board its 2 free parameters, correlated with the focal lengths, only add variance
            # (measured: +18 % RMS focal error on flat synthetic boards, docs/calibration.md)
            oiw = _copy_problem(oi)
            oiw["calobject_warp"] = np.zeros((2,), dtype=np.float64)
            oiw["do_optimize_calobject_warp"] = True
            oiw["do_apply_outlier_rejection"] = False
            sw = mrcal.optimize(**oiw)
            stage_rms["board_warp"] = float(sw["rms_reproj_error__pixels"])
            tests["board_warp"] = _lr_test(oi, s, oiw, sw, n_extra=2, alpha=options.model_test_alpha)
            tests["board_warp"]["warp_mm"] = [float(v) for v in oiw["calobject_warp"]]
            logger.info("stage board_warp: RMS %.3f px (per coordinate); test %s", stage_rms["board_warp"], tests["board_warp"])
            if tests["board_warp"]["kept"]:
                oi, s = oiw, sw
                if options.outlier_rejection:
                    oi["do_apply_outlier_rejection"] = True
                    s = mrcal.optimize(**oi)
        if oi["lensmodel"] in _UNREGULARISED_OK:
            # polish without mrcal's regularisation (a pull of the distortion to 0 and of the principal
            # point to the imager centre, scaled for ~1 px noise: a bias at the ~0.03 px noise of a good
            # board); OPENCV4/5 are well posed without it (this is OpenCV's own solution)
            oi["do_apply_regularization"] = False
            oi["do_apply_outlier_rejection"] = False
            s = mrcal.optimize(**oi)
        if options.view_weights:
            for _ in range(2):
                _reweight_views(oi)
                s = mrcal.optimize(**oi)
        shear = 0.0
        if options.pixel_shear != "off":
            right_views = indices_frame_camera[:, 1] == 1
            oi, s, shear, tests["pixel_shear"] = _fit_pixel_shear(oi, s, right_views=right_views, height_px=h,
                                                                  alpha=options.model_test_alpha,
                                                                  force=options.pixel_shear == "on")
            logger.info("pixel shear of the right views: %s", tests["pixel_shear"])
        stage_rms["final"] = float(s["rms_reproj_error__pixels"])
    except InputError:
        raise
    except Exception as e:
        raise CalibrationError(f"mrcal solve failed: {e}") from e

    if not np.all(np.isfinite(oi["intrinsics"])) or not np.all(np.isfinite(oi["rt_cam_ref"])):
        raise CalibrationError("mrcal solve diverged (non-finite parameters)")
    observations = oi["observations_board"]

    x = s["x"]
    stats = []
    for icam in (0, 1):
        res = np.asarray(mrcal.measurements_board(oi, icam_intrinsics=icam, x=x)).reshape(-1, 2)
        sel = indices_frame_camera[:, 1] == icam
        obs_cam = observations[sel]
        inlier = obs_cam[..., 2].ravel() > 0
        n_out = int(np.sum(~inlier & (weights_in[sel].ravel() > 0)))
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
        model_tests=tests,
        pixel_shear_right=shear,
    )


def _noise_px(oi: dict, *, n_extra: int = 0) -> float:
    r = np.asarray(mrcal.measurements_board(oi)).ravel()
    dof = max(r.size - int(mrcal.num_states(**oi)) - int(n_extra), 1)
    return float(np.sqrt(np.sum(r**2) / dof))


def corner_noise_px(optimization_inputs: dict) -> float:
    """The corner noise (1-sigma per coordinate, px) inferred from the fit residuals.

    ``sqrt(SSR / (N - P))``: the board residuals at the optimum (outliers excluded), corrected for
    the ``P`` fitted parameters (mrcal's own default divides by ``N``; the correction is ~2 % for 14
    boards). Used as ``observed_pixel_uncertainty`` of every uncertainty figure here.
    """
    return _noise_px(optimization_inputs)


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
    sigma = corner_noise_px(model.optimization_inputs())
    s = mrcal.projection_uncertainty(p, model, what="worstdirection-stdev", observed_pixel_uncertainty=sigma)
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
    (:func:`corner_noise_px`, degrees of freedom corrected); the state covariance is ``sigma^2 (J^T J)^-1`` of the final problem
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
    board_warp_mm : (2,) float64 or None
        1-sigma of the board warp (x, y), in the unit of ``square_mm``; None when it was not kept.
    """

    sigma_px: float
    intrinsics: NDArray[np.float64]
    baseline_mm: float
    rotation_deg: float
    translation_mm: float
    board_warp_mm: NDArray[np.float64] | None = None


def parameter_sigmas(sol: StereoSolution) -> ParameterSigmas:
    """Propagate the fitted corner noise to the intrinsics core and the extrinsics (see :class:`ParameterSigmas`)."""
    oi = sol.optimization_inputs
    b_packed, x, J, _ = mrcal.optimizer_callback(**oi)
    Jd = J.toarray()
    sigma = corner_noise_px(oi)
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
    warp = None
    if oi.get("do_optimize_calobject_warp") and oi.get("calobject_warp") is not None:
        w0 = mrcal.state_index_calobject_warp(**oi)
        warp = np.sqrt(np.diag(cov)[w0 : w0 + 2])
    return ParameterSigmas(
        sigma_px=sigma,
        intrinsics=intr,
        baseline_mm=sb,
        rotation_deg=float(np.degrees(np.sqrt(np.trace(ce[:3, :3])))),
        translation_mm=float(np.sqrt(np.trace(ce[3:, 3:]))),
        board_warp_mm=warp,
    )
