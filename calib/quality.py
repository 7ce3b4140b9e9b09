"""A calibration's quality in strain units, from its own uncertainty.

The solved rig is the nominal one; its uncertainty is mrcal's: the state covariance ``sigma^2 (J^T J)^-1`` of
the final problem (corner noise ``sigma`` from the residuals, :func:`calib.solve.corner_noise_px`), marginalised
to what triangulation uses, ``theta`` = (left intrinsics, right intrinsics, ``rt_right_left``), in real units.
A figure ``f(theta)`` computed by triangulating fixed pixels through a rig ``theta`` has the linearised
variance ``g^T C_theta g`` (``g`` by central differences, steps of half a sigma).

Figures (fractions), for a straight span of ``span_mm`` (the suture) at ``distance_mm`` in front of the rig:

- ``abs_length_error_1sigma``: the span's length measured through a rig drawn from the calibration's
  uncertainty, relative; RMS over 8 orientations (in the image plane at 0, 45, 90, 135 deg; and those tilted
  30 deg out of it). What an absolute reference length (``--reference-length-mm``) would be off by.
- ``rigid_false_strain_1sigma``: the span tared at one pose, then moved rigidly by +-5 mm along x, y, z and
  rotated by +-15 deg about x, y, z (through its centre): ``L_moved / L_tare - 1`` through the same drawn rig;
  RMS over the 12 motions (less a rotation about the span's own axis, which does not move it) and the 8
  orientations. The strain a tared measurement reads with no load.

Frames and units: ``docs/conventions.md`` (left camera = reference, mm).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mrcal
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .solve import apply_pixel_shear, augmented_covariance, corner_noise_px

logger = logging.getLogger(__name__)

MOTION_MM = 5.0
MOTION_DEG = 15.0
TILT_DEG = 30.0
IN_PLANE_DEG = (0.0, 45.0, 90.0, 135.0)


@dataclass(frozen=True)
class RigUncertainty:
    """The triangulation parameters of a solved rig and their covariance.

    Attributes
    ----------
    lensmodel : str
    theta : (2 n + 6 [+ 1],) float64
        Left intrinsics (n), right intrinsics (n), ``rt_right_left`` (6: Rodrigues rad, mm) and, with
        ``pixel_shear``, the right pixel shear ``k`` (px per px, :func:`calib.solve.apply_pixel_shear`).
    cov : (len(theta), len(theta)) float64
        Their covariance (real units), from the calibration's corner noise.
    imagersize : (W, H)
    sigma_px : float
        The corner noise used, px per coordinate.
    pixel_shear : bool
        Whether the rig has a right pixel shear (the last entry of ``theta``): the right camera's observed pixels
        go through it before its lens model, as ``stereo.rig`` does for ``measure``.
    """

    lensmodel: str
    theta: NDArray[np.float64]
    cov: NDArray[np.float64]
    imagersize: tuple[int, int]
    sigma_px: float
    pixel_shear: bool = False

    @property
    def n_intrinsics(self) -> int:
        return (len(self.theta) - 6 - int(self.pixel_shear)) // 2

    def unpack(self, theta: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        n = self.n_intrinsics
        return theta[:n], theta[n:2 * n], theta[2 * n:2 * n + 6]

    def shear(self, theta: NDArray) -> float:
        """The right pixel shear of ``theta`` (0 for a rig without one)."""
        return float(theta[-1]) if self.pixel_shear else 0.0


def _optimised_mask(oi: dict, icam: int) -> NDArray[np.bool_]:
    """Which of camera ``icam``'s intrinsics are in the state (all, or the distortions / the core only)."""
    n = mrcal.lensmodel_num_params(oi["lensmodel"])
    m = np.zeros(n, bool)
    if oi.get("do_optimize_intrinsics_core", True):
        m[:4] = True
    if oi.get("do_optimize_intrinsics_distortions", True):
        m[4:] = True
    return m


def rig_uncertainty(optimization_inputs: dict, *, pixel_shear_right: float = 0.0) -> RigUncertainty:
    """The rig's triangulation parameters and their covariance from a solved mrcal problem (2 cameras, the left
    one the reference, stationary cameras).

    ``pixel_shear_right``: the shear the solve kept (:attr:`calib.solve.StereoSolution.pixel_shear_right`, already
    applied to the problem's right observations); non-zero, it is one more parameter (the covariance of the
    problem with its column, :func:`calib.solve.augmented_covariance`), so the figures carry its uncertainty and
    see the right pixels as ``measure`` does. :func:`of_solution` passes it.

    Raises
    ------
    InputError
        When the problem is not such a stereo calibration.
    """
    oi = optimization_inputs
    if oi["intrinsics"].shape[0] != 2 or oi["rt_cam_ref"].shape[0] != 1:
        raise InputError("rig_uncertainty: expected a 2-camera problem with camera 0 the reference")
    has_shear = bool(pixel_shear_right)
    k_unit = 1e-3
    if has_shear:
        cov_packed, _, Ja, sigma = augmented_covariance(oi, int(oi["imagersizes"][1][1]), k_unit=k_unit)
        n_state = Ja.shape[1] - 1
    else:
        _, _, J, _ = mrcal.optimizer_callback(**oi)
        Jd = J.toarray()
        sigma = corner_noise_px(oi)
        cov_packed = np.linalg.pinv(Jd.T @ Jd) * sigma ** 2
        n_state = Jd.shape[1]
    scale = np.ones(n_state)
    mrcal.unpack_state(scale, **oi)  # real = packed * scale
    if has_shear:
        scale = np.append(scale, k_unit)
    n = oi["intrinsics"].shape[1]
    idx: list[int] = []
    for icam in (0, 1):
        i0 = mrcal.state_index_intrinsics(icam, **oi)
        m = _optimised_mask(oi, icam)
        full = np.full(n, -1)
        full[m] = i0 + np.arange(int(m.sum()))
        idx += full.tolist()
    e0 = mrcal.state_index_extrinsics(0, **oi)
    idx += list(range(e0, e0 + 6))
    if has_shear:
        idx.append(n_state)
    idx_arr = np.array(idx)
    have = idx_arr >= 0
    cov = np.zeros((len(idx), len(idx)))
    sub = idx_arr[have]
    cov[np.ix_(have, have)] = cov_packed[np.ix_(sub, sub)] * np.outer(scale[sub], scale[sub])
    theta = np.concatenate([oi["intrinsics"][0], oi["intrinsics"][1], oi["rt_cam_ref"][0],
                            [float(pixel_shear_right)] if has_shear else []]).astype(np.float64)
    w, h = (int(v) for v in oi["imagersizes"][0])
    return RigUncertainty(lensmodel=oi["lensmodel"], theta=theta, cov=cov, imagersize=(w, h), sigma_px=sigma,
                          pixel_shear=has_shear)


def of_solution(sol) -> RigUncertainty:
    """:func:`rig_uncertainty` of a :class:`calib.solve.StereoSolution` (its kept pixel shear included)."""
    return rig_uncertainty(sol.optimization_inputs, pixel_shear_right=float(getattr(sol, "pixel_shear_right", 0.0)))


def project_rig(ru: RigUncertainty, p_left_mm: NDArray, theta: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """Pixels of left-camera points in both views through the rig ``theta`` (default: the nominal one); the right
    ones as observed (the rig's pixel shear undone: ``measure`` applies it to what it sees)."""
    th = ru.theta if theta is None else theta
    il, ir, rt = ru.unpack(th)
    ql = mrcal.project(np.asarray(p_left_mm, dtype=np.float64), ru.lensmodel, il)
    qr = mrcal.project(mrcal.transform_point_rt(rt, np.asarray(p_left_mm, dtype=np.float64)), ru.lensmodel, ir)
    return ql, apply_pixel_shear(qr, -ru.shear(th), ru.imagersize[1])


def triangulate(ru: RigUncertainty, q_left_px: NDArray, q_right_px: NDArray, theta: NDArray | None = None) -> NDArray:
    """Left-camera points (mm) of pixel pairs (as observed) through the rig ``theta`` (mrcal's Lee-Civera mid2; NaN
    where the rays do not meet in front). The right pixels go through the rig's pixel shear first, as in
    ``measure``."""
    th = ru.theta if theta is None else theta
    il, ir, rt = ru.unpack(th)
    qr = apply_pixel_shear(np.asarray(q_right_px, dtype=np.float64), ru.shear(th), ru.imagersize[1])
    vl = mrcal.unproject(np.ascontiguousarray(q_left_px, dtype=np.float64), ru.lensmodel, il)
    vr = mrcal.unproject(np.ascontiguousarray(qr), ru.lensmodel, ir)
    Rt_left_right = mrcal.invert_Rt(mrcal.Rt_from_rt(rt))
    p = mrcal.triangulate_leecivera_mid2(vl, vr, Rt01=Rt_left_right, v_are_local=True)
    return np.where(np.all(p == 0, axis=-1, keepdims=True), np.nan, p)


def gradient(ru: RigUncertainty, f, *, step_sigmas: float = 0.5) -> NDArray[np.float64]:
    """``(len(f(theta)), len(theta))`` Jacobian of a vector figure ``f(theta)`` by central differences, steps of
    ``step_sigmas`` of each parameter's 1-sigma (parameters not in the state: 0)."""
    sig = np.sqrt(np.clip(np.diag(ru.cov), 0, None))
    f0 = np.atleast_1d(f(ru.theta))
    G = np.zeros((f0.size, ru.theta.size))
    for k in np.flatnonzero(sig > 0):
        h = step_sigmas * sig[k]
        tp, tm = ru.theta.copy(), ru.theta.copy()
        tp[k] += h
        tm[k] -= h
        G[:, k] = (np.atleast_1d(f(tp)) - np.atleast_1d(f(tm))) / (2 * h)
    return G


def _rot(axis: int, angle_deg: float) -> NDArray[np.float64]:
    r = np.zeros(3)
    r[axis] = np.radians(angle_deg)
    return mrcal.R_from_r(r)


def span_endpoints(centre_mm: NDArray, span_mm: float, in_plane_deg: float, tilt_deg: float) -> NDArray[np.float64]:
    """(2, 3) endpoints of a span centred at ``centre_mm`` (left frame), turned by ``in_plane_deg`` in the image
    plane and tilted ``tilt_deg`` out of it."""
    a, t = np.radians(in_plane_deg), np.radians(tilt_deg)
    d = np.array([np.cos(a) * np.cos(t), np.sin(a) * np.cos(t), np.sin(t)])
    return np.stack([centre_mm - 0.5 * span_mm * d, centre_mm + 0.5 * span_mm * d])


def rigid_motions() -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """The 12 motions (R, t) of the false-strain figure: +-5 mm along x, y, z; +-15 deg about x, y, z."""
    out = []
    for axis in range(3):
        for s in (-1.0, 1.0):
            t = np.zeros(3)
            t[axis] = s * MOTION_MM
            out.append((np.eye(3), t))
    for axis in range(3):
        for s in (-1.0, 1.0):
            out.append((_rot(axis, s * MOTION_DEG), np.zeros(3)))
    return out


def _spans_at(centre_mm: NDArray, span_mm: float, *, tilts=(0.0, TILT_DEG), in_plane=IN_PLANE_DEG) -> list[NDArray]:
    """The tare spans at ``centre_mm`` and, per tare span, the 12 moved copies: a list of (13, 2, 3)."""
    out = []
    for tilt in tilts:
        for a in in_plane:
            e = span_endpoints(centre_mm, span_mm, a, tilt)
            poses = [e] + [(R @ (e - centre_mm).T).T + centre_mm + t for R, t in rigid_motions()]
            out.append(np.array(poses))
    return out


def strain_figures(ru: RigUncertainty, centres_mm: NDArray, *, span_mm: float,
                   tilts=(0.0, TILT_DEG), in_plane=IN_PLANE_DEG) -> dict[str, NDArray[np.float64]]:
    """The two figures (module docstring) for spans centred at each of ``centres_mm`` ((M, 3), left frame, mm),
    over the orientations ``in_plane`` x ``tilts`` (deg; default: the 8 of the module docstring).

    Returns
    -------
    dict
        ``abs_length_error_1sigma`` (M,), ``rigid_false_strain_1sigma`` (M,) fractions; ``in_view`` (M,) bool:
        every endpoint of every pose inside both images (outside, the lens model is extrapolated).
    """
    centres = np.atleast_2d(np.asarray(centres_mm, dtype=np.float64))
    spans = [np.array(_spans_at(c, span_mm, tilts=tilts, in_plane=in_plane)) for c in centres]  # (O, 13, 2, 3)
    P = np.array(spans)  # (M, O, 13, 2, 3)
    pts = P.reshape(-1, 3)
    ql, qr = project_rig(ru, pts)
    w, h = ru.imagersize
    inside = np.all([(q[:, 0] >= -0.5) & (q[:, 0] <= w - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= h - 0.5)
                     for q in (ql, qr)], axis=0)
    in_view = inside.reshape(P.shape[:-1]).reshape(P.shape[0], -1).all(axis=1)

    def lengths(theta):
        p = triangulate(ru, ql, qr, theta).reshape(P.shape)
        return np.linalg.norm(p[..., 1, :] - p[..., 0, :], axis=-1).ravel()  # (M * O * 13,)

    L0 = lengths(ru.theta).reshape(P.shape[:3])
    G = gradient(ru, lengths).reshape(*P.shape[:3], -1)  # (M, O, 13, n)
    g_rel = G / L0[..., None]
    var_abs = np.einsum("moi,ij,moj->mo", g_rel[:, :, 0], ru.cov, g_rel[:, :, 0])
    gd = g_rel[:, :, 1:] - g_rel[:, :, :1]  # d(L_moved / L_tare - 1) = dL_m / L_m - dL_t / L_t (to 1st order)
    var_rigid = np.einsum("mokj,jl,mokl->mok", gd, ru.cov, gd)
    # a rotation about the span's own axis leaves it where it was: no motion, left out of the RMS
    moved = np.max(np.linalg.norm(P[:, :, 1:] - P[:, :, :1], axis=-1), axis=-1) > 0.5  # (M, O, 12), mm
    return {
        "abs_length_error_1sigma": np.sqrt(np.mean(var_abs, axis=1)),
        "rigid_false_strain_1sigma": np.sqrt(np.sum(var_rigid * moved, axis=(1, 2)) / np.sum(moved, axis=(1, 2))),
        "in_view": in_view,
    }


def rig_centre_ray(ru: RigUncertainty, distance_mm: float) -> NDArray[np.float64]:
    """The point at depth ``distance_mm`` midway between the cameras' optical axes (left frame, mm)."""
    il, ir, rt = ru.unpack(ru.theta)
    w, h = ru.imagersize
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    vl = mrcal.unproject(c, ru.lensmodel, il, normalize=False)
    pl = vl / vl[2] * distance_mm
    # the right camera's centre in the left frame: -R^T t; take the midpoint of the two centres' x
    R = mrcal.R_from_r(rt[:3])
    c_right = -R.T @ rt[3:]
    return pl + np.array([c_right[0] / 2.0, c_right[1] / 2.0, 0.0])


def strain_quality(ru: RigUncertainty, *, distance_mm: float, span_mm: float) -> dict:
    """``calibration.json`` ``strain_quality``: the two figures for a span at ``distance_mm`` centred between
    the cameras' axes (module docstring).

    Raises
    ------
    InputError
        A non-positive distance or span.
    """
    if not (distance_mm > 0 and span_mm > 0):
        raise InputError(f"strain quality: distance and span must be > 0, got {distance_mm}, {span_mm}")
    c = rig_centre_ray(ru, distance_mm)
    f = strain_figures(ru, c[None], span_mm=span_mm)
    if not f["in_view"][0]:
        logger.warning("strain quality: a %g mm span at %g mm (moved by +-%g mm, +-%g deg) leaves the field of "
                       "view; the figures extrapolate the lens model there", span_mm, distance_mm, MOTION_MM,
                       MOTION_DEG)
    return {
        "working_distance_mm": float(distance_mm),
        "span_mm": float(span_mm),
        "abs_length_error_1sigma": float(f["abs_length_error_1sigma"][0]),
        "rigid_false_strain_1sigma": float(f["rigid_false_strain_1sigma"][0]),
        "in_view": bool(f["in_view"][0]),
        "corner_noise_px": ru.sigma_px,
        "meaning": (
            "fractions, 1-sigma, from the calibration's own uncertainty (mrcal covariance, linearised): "
            "abs_length_error = relative error of the span's length measured through the calibrated rig (an "
            "absolute reference length is off by this); rigid_false_strain = strain read after a tare when the "
            f"span is moved by +-{MOTION_MM:g} mm along x, y, z and turned by +-{MOTION_DEG:g} deg about x, y, z "
            f"(RMS over the motions and over 8 orientations: in the image plane at 0/45/90/135 deg and tilted "
            f"{TILT_DEG:g} deg out of it); in_view = every pose inside both images"
        ),
    }


def quality_maps(ru: RigUncertainty, *, distance_mm: float, span_mm: float, grid: tuple[int, int] = (7, 5),
                 depths_mm: NDArray | None = None) -> dict:
    """The figures over the field of view (span centres on a ``grid`` of image points at ``distance_mm``, along x
    and y in the image plane only) and over depth (centred between the axes, the 8 orientations). For the
    report."""
    il, _, _ = ru.unpack(ru.theta)
    w, h = ru.imagersize
    xs = np.linspace(0.1, 0.9, grid[0]) * (w - 1)
    ys = np.linspace(0.1, 0.9, grid[1]) * (h - 1)
    q = np.array([[x, y] for y in ys for x in xs])
    v = mrcal.unproject(q, ru.lensmodel, il, normalize=False)
    centres = v / v[:, 2:3] * distance_mm
    # a span that fits in the view anywhere on the grid: at most a quarter of the smaller field of view
    corners = mrcal.unproject(np.array([[0.0, 0.0], [w - 1.0, h - 1.0]]), ru.lensmodel, il, normalize=False)
    fov_mm = np.abs(np.diff(corners[:, :2] / corners[:, 2:3], axis=0)).ravel() * distance_mm
    map_span = float(min(span_mm, 0.25 * float(np.min(fov_mm))))
    fov = strain_figures(ru, centres, span_mm=map_span, tilts=(0.0,), in_plane=(0.0, 90.0))
    if depths_mm is None:
        depths_mm = np.linspace(0.5, 2.0, 10) * distance_mm
    dep = strain_figures(ru, np.array([rig_centre_ray(ru, z) for z in depths_mm]), span_mm=span_mm)
    return {"fov_x_px": xs, "fov_y_px": ys, "fov_span_mm": map_span,
            "fov": {k: v.reshape(grid[1], grid[0]) for k, v in fov.items()},
            "depths_mm": np.asarray(depths_mm, dtype=np.float64), "depth": dep}
