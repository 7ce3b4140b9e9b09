"""Pure two-view geometry on arrays: undistortion, epipolar distances, triangulation of points and of a line.

Frames, units and names: ``docs/conventions.md``. All 3D points are in the LEFT camera frame, mm.
Image points are ``(x, y)`` px in each view's own coordinates. Functions broadcast over leading
dimensions ``...`` (used to evaluate many perturbed observation sets at once for the uncertainty).

Two ways to get 3D markers:

``triangulate_points``
    Each marker on its own: Lindstrom's optimal 2-view triangulation (``mrcal.triangulate_lindstrom``)
    on the undistorted observations, then Gauss-Newton on the (weighted) pixel reprojection error
    through the full lens model of both cameras.
``triangulate_on_line``
    The suture's image line in each view spans a plane through that camera's centre; the two planes
    meet in the 3D suture line (well conditioned unless the suture runs along the epipolar lines, where
    the planes coincide). Each marker is the point of that 3D line minimising its weighted pixel
    reprojection error in both views (1-D Gauss-Newton). Depth then comes from the (precise) line
    positions across the suture, not from the (noisier) along-line marker positions.
"""

from __future__ import annotations

from typing import Any

import mrcal
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from stereo import _kernels as _k

__all__ = [
    "unproject_xy",
    "unproject_right_xy",
    "project",
    "project_right",
    "information_matrices",
    "epipolar_distance_px",
    "triangulate_points",
    "fit_plane_normal",
    "suture_line_3d",
    "triangulate_on_line",
]


def unproject_xy(model: Any, q_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """Undistort pixels to normalised image coordinates ``(x/z, y/z)``.

    Parameters
    ----------
    model : mrcal.cameramodel
    q_px : (..., 2) float64
        Pixels of that camera.

    Returns
    -------
    (..., 2) float64
        Normalised (undistorted, pinhole, unit focal length) coordinates in that camera's frame.
    """
    v = mrcal.unproject(np.ascontiguousarray(q_px, dtype=np.float64), *model.intrinsics())
    return v[..., :2] / v[..., 2:3]


def project(model: Any, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project points given in that camera's frame; returns ``q_px (..., 2)`` and ``dq/dp (..., 2, 3)``."""
    q, dq_dp, _ = mrcal.project(np.ascontiguousarray(p, dtype=np.float64), *model.intrinsics(),
                                get_gradients=True)
    return q, dq_dp


def project_right(rig: Any, p_right: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`project` through the rig's right camera, as that camera observes: the rig's pixel shear undone
    (``Rig.pixel_shear_right``; ``q_px (..., 2)`` and ``dq/dp (..., 2, 3)`` of the observed pixels)."""
    q, J = project(rig.right, p_right)
    k = float(getattr(rig, "pixel_shear_right", 0.0))
    if k:
        q = q.copy()
        J = J.copy()
        q[..., 0] -= k * (q[..., 1] - rig.pixel_shear_y0_px)
        J[..., 0, :] -= k * J[..., 1, :]
    return q, J


def unproject_right_xy(rig: Any, q_right_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`unproject_xy` of the rig's right camera's observed pixels (its pixel shear applied first)."""
    return unproject_xy(rig.right, rig.right_model_px(q_right_px) if hasattr(rig, "right_model_px") else q_right_px)


def information_matrices(direction_px: NDArray[np.float64], sigma_along_px: NDArray[np.float64],
                         sigma_perp_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse covariance of each marker observation: anisotropic along / across the suture.

    Parameters
    ----------
    direction_px : (..., 2) float64
        Unit vector along the suture in that view.
    sigma_along_px, sigma_perp_px : (...,) float64
        1-sigma localisation along and across the suture (px), > 0.

    Returns
    -------
    (..., 2, 2) float64
        ``d d^T / sigma_along^2 + n n^T / sigma_perp^2``.
    """
    d = np.asarray(direction_px, dtype=np.float64)
    n = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    sa = np.asarray(sigma_along_px, dtype=np.float64)[..., None, None]
    sp = np.asarray(sigma_perp_px, dtype=np.float64)[..., None, None]
    return d[..., :, None] * d[..., None, :] / sa**2 + n[..., :, None] * n[..., None, :] / sp**2


def _essential(T_right_left: NDArray[np.float64]) -> NDArray[np.float64]:
    R = T_right_left[:3, :3]
    t = T_right_left[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


_RIG_CONSTANTS: dict[int, tuple] = {}


def rig_constants(rig: Any) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """Per-rig constants, computed once per rig object: the essential matrix ``E`` (right <- left), the right
    camera's mean focal length (px) and ``Rt01`` (``T_left_right`` as mrcal's (4, 3) ``Rt``)."""
    got = _RIG_CONSTANTS.get(id(rig))
    if got is not None and got[0] is rig:
        return got[1]
    consts = (_essential(rig.T_right_left), float(np.mean(rig.right.intrinsics()[1][:2])),
              np.concatenate([rig.T_left_right[:3, :3], rig.T_left_right[None, :3, 3]], axis=0))
    if len(_RIG_CONSTANTS) > 16:
        _RIG_CONSTANTS.clear()
    _RIG_CONSTANTS[id(rig)] = (rig, consts)  # the reference keeps id(rig) from being reused while cached
    return consts


def epipolar_distance_px(rig: Any, xy_left: NDArray[np.float64], xy_right: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance (px, right view) of each right observation from the epipolar line of its left one.

    Computed on undistorted normalised coordinates and scaled by the right camera's mean focal
    length (exact for a pinhole camera, first order for a distorting lens).

    Parameters
    ----------
    rig : stereo.rig.Rig
    xy_left, xy_right : (..., 2) float64
        Normalised coordinates (``unproject_xy``) of corresponding observations.

    Returns
    -------
    (...,) float64
    """
    E, f_px = rig_constants(rig)[:2]
    # line = E (x_l, y_l, 1): the epipolar line in the right view; distance of (x_r, y_r, 1) from it (compiled)
    a, b = np.asarray(xy_left, dtype=np.float64), np.asarray(xy_right, dtype=np.float64)
    if a.shape != b.shape:
        a, b = np.broadcast_arrays(a, b)
    shape = a.shape[:-1]
    d = _k.epipolar_px(E, f_px, np.ascontiguousarray(a.reshape(-1, 2)), np.ascontiguousarray(b.reshape(-1, 2)))
    return d.reshape(shape)


def _gn_points(rig: Any, X: NDArray[np.float64], q_left: NDArray[np.float64], q_right: NDArray[np.float64],
               info_left: NDArray[np.float64], info_right: NDArray[np.float64],
               n_iter: int) -> NDArray[np.float64]:
    R_rl = rig.T_right_left[:3, :3]
    t_rl = rig.T_right_left[:3, 3]
    for _ in range(n_iter):
        ql, Jl = project(rig.left, X)
        qr, Jr = project_right(rig, X @ R_rl.T + t_rl)
        Jr = Jr @ R_rl
        rl = ql - q_left
        rr = qr - q_right
        H = np.swapaxes(Jl, -1, -2) @ info_left @ Jl + np.swapaxes(Jr, -1, -2) @ info_right @ Jr
        g = (np.swapaxes(Jl, -1, -2) @ (info_left @ rl[..., None]) +
             np.swapaxes(Jr, -1, -2) @ (info_right @ rr[..., None]))
        X = X - np.linalg.solve(H, g)[..., 0]
    return X


def triangulate_points(rig: Any, q_left: NDArray[np.float64], q_right: NDArray[np.float64], *,
                       xy_left: NDArray[np.float64], xy_right: NDArray[np.float64],
                       info_left: NDArray[np.float64], info_right: NDArray[np.float64],
                       n_iter: int = 2) -> NDArray[np.float64]:
    """Triangulate each marker on its own, minimising its weighted pixel reprojection error.

    Parameters
    ----------
    rig : stereo.rig.Rig
    q_left, q_right : (..., N, 2) float64
        Corresponding observations (px).
    xy_left, xy_right : (..., N, 2) float64
        The same, undistorted to normalised coordinates (``unproject_xy``, ``unproject_right_xy``; a first-order update
        is fine: they only seed the optimisation).
    info_left, info_right : (..., N, 2, 2) float64
        Inverse covariances of the observations (``information_matrices``).
    n_iter : int
        Gauss-Newton iterations after the Lindstrom seed.

    Returns
    -------
    (..., N, 3) float64
        Points in the left camera frame (mm). NaN where the rays do not meet in front of both cameras.
    """
    Rt01 = np.concatenate([rig.T_left_right[:3, :3], rig.T_left_right[None, :3, 3]], axis=0)
    v0 = np.concatenate([xy_left, np.ones(xy_left.shape[:-1] + (1,))], axis=-1)
    v1 = np.concatenate([xy_right, np.ones(xy_right.shape[:-1] + (1,))], axis=-1)
    X = mrcal.triangulate_lindstrom(np.ascontiguousarray(v0), np.ascontiguousarray(v1), Rt01=Rt01)
    bad = ~(X[..., 2] > 0.0)
    if np.any(bad):
        X = np.where(bad[..., None], np.array([0.0, 0.0, 1.0]) * 1e3, X)
    X = _gn_points(rig, X, q_left, q_right, info_left, info_right, n_iter)
    z_r = X @ rig.T_right_left[2, :3] + rig.T_right_left[2, 3]
    bad |= ~((X[..., 2] > 0.0) & (z_r > 0.0))
    return np.where(bad[..., None], np.nan, X)


def fit_plane_normal(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit normal of the plane through the camera centre that best contains the rays of ``xy``.

    Parameters
    ----------
    xy : (..., N, 2) float64, N >= 2
        Normalised coordinates of points on the suture's image line.

    Returns
    -------
    (..., 3) float64
        Unit normal (camera frame of that view), least squares over unit rays.
    """
    v = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    if v.shape[-2] == 2:
        n = np.cross(v[..., 0, :], v[..., 1, :])
    elif v.ndim == 2:
        # smallest eigenvector of the 3x3 scatter (cheaper than an SVD of the N x 3 rays)
        n = np.linalg.eigh(v.T @ v)[1][:, 0]
    else:
        _, _, vt = np.linalg.svd(v)
        n = vt[..., -1, :]
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def suture_line_3d(rig: Any, n_left: NDArray[np.float64],
                   n_right: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Intersect the two image-line planes into the 3D suture line (left camera frame).

    Parameters
    ----------
    rig : stereo.rig.Rig
    n_left : (..., 3) float64
        Normal of the left plane (left frame; the plane contains the left camera centre).
    n_right : (..., 3) float64
        Normal of the right plane in the RIGHT camera frame (contains the right camera centre).

    Returns
    -------
    P0 : (..., 3) float64
        The point of the line closest to the left camera centre (mm).
    D : (..., 3) float64
        Unit direction of the line.
    sin_angle : (...,) float64
        Sine of the angle between the two planes: the conditioning (0 = suture along the epipolar
        lines, the line is undetermined).
    """
    R_lr = rig.T_left_right[:3, :3]
    c_r = rig.T_left_right[:3, 3]
    nr = n_right @ R_lr.T
    if n_left.ndim == 1:
        a, b = n_left, nr
        D = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    else:
        D = np.cross(n_left, nr)
    sin_angle = np.linalg.norm(D, axis=-1)
    D = D / np.maximum(sin_angle, 1e-300)[..., None]
    A = np.stack([n_left, nr, D], axis=-2)
    b = np.stack([np.zeros(sin_angle.shape), nr @ c_r, np.zeros(sin_angle.shape)], axis=-1)
    P0 = np.linalg.solve(A, b[..., None])[..., 0]
    return P0, D, sin_angle


def triangulate_on_line(rig: Any, q_left: NDArray[np.float64], q_right: NDArray[np.float64], *,
                        P0: NDArray[np.float64], D: NDArray[np.float64], s0: NDArray[np.float64],
                        info_left: NDArray[np.float64], info_right: NDArray[np.float64],
                        n_iter: int = 2) -> NDArray[np.float64]:
    """Place each marker on the 3D suture line, minimising its weighted pixel reprojection error.

    Parameters
    ----------
    rig : stereo.rig.Rig
    q_left, q_right : (..., N, 2) float64
        Corresponding observations (px).
    P0, D : (..., 3) float64
        The 3D line (``suture_line_3d``).
    s0 : (..., N) float64
        Starting abscissae along D (mm), e.g. from projecting the point triangulations.
    info_left, info_right : (..., N, 2, 2) float64
        Inverse covariances of the observations.
    n_iter : int
        1-D Gauss-Newton iterations.

    Returns
    -------
    (..., N) float64
        Abscissae s (mm): the markers are ``P0 + s D``.
    """
    R_rl = rig.T_right_left[:3, :3]
    t_rl = rig.T_right_left[:3, 3]
    s = np.array(s0, dtype=np.float64)
    Pe = P0[..., None, :]
    De = D[..., None, :]
    Dr = De @ R_rl.T
    for _ in range(n_iter):
        X = Pe + s[..., None] * De
        ql, Jl = project(rig.left, X)
        qr, Jr = project_right(rig, X @ R_rl.T + t_rl)
        jl = (Jl @ De[..., :, None])  # (..., N, 2, 1)
        jr = (Jr @ Dr[..., :, None])
        rl = (ql - q_left)[..., None]
        rr = (qr - q_right)[..., None]
        h = (np.swapaxes(jl, -1, -2) @ info_left @ jl + np.swapaxes(jr, -1, -2) @ info_right @ jr)[..., 0, 0]
        g = (np.swapaxes(jl, -1, -2) @ info_left @ rl + np.swapaxes(jr, -1, -2) @ info_right @ rr)[..., 0, 0]
        s = s - g / h
    return s


def check_points(name: str, q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Validate an ``(N, 2)`` finite pixel array (raises ``InputError`` naming ``name``)."""
    a = np.asarray(q, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"{name} must have shape (N, 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} holds non-finite values")
    return a
