"""A camera's lens model for the per-frame stereo stage: undistortion with its Jacobian, and projection.

``Lens.of(model)`` wraps an ``mrcal.cameramodel``. For mrcal's OpenCV-family models (``LENSMODEL_PINHOLE``,
``LENSMODEL_OPENCV4/5/8/12``: the formulas of OpenCV's ``projectPoints``) the work is done by compiled kernels
(one call per view and frame instead of mrcal's Python wrappers, ~10x less overhead on the ~10 markers of a
frame); any other lens model goes through ``mrcal.project`` / ``mrcal.unproject`` (the same answers, slower).
Both paths are checked against mrcal in ``tests/stereo/test_lens.py`` (undistortion to 1e-10, Jacobians to
1e-9 relative, projections to 1e-9 px).

Frames, units and names: ``docs/conventions.md``. ``xy`` are normalised (undistorted, pinhole, unit focal
length) coordinates ``(x/z, y/z)`` in the camera's frame; ``q_px`` pixels.

A pixel shear (``Lens.of(model, shear_px_per_px=k, shear_y0_px=y0)``, the right camera of a rig with
``calibration.json`` ``pixel_shear_right``: :class:`stereo.rig.Rig`): the camera's observed pixel ``(x, y)`` is
``(x + k (y - y0), y)`` in the lens model's pixels. ``undistort`` takes observed pixels and ``project`` returns
them, the Jacobian ``dq/dxy`` is the observed pixels'. The compiled kernels hold it in the coefficients (16, 17);
mrcal's path (``Lens.reference``, also the tests' reference of the kernels) applies it around mrcal's functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mrcal
import numpy as np
from numba import njit
from numpy.typing import NDArray

from stereo import geometry as geo

__all__ = ["Lens", "OPENCV_MODELS"]

#: mrcal lens models computed by the compiled kernels (number of distortion coefficients).
OPENCV_MODELS = {"LENSMODEL_PINHOLE": 0, "LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5,
                 "LENSMODEL_OPENCV8": 8, "LENSMODEL_OPENCV12": 12}


@njit(cache=True, nogil=True)
def _distort(c, x, y):  # pragma: no cover - compiled
    """OpenCV distortion of normalised ``(x, y)``; ``c`` = fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6,
    s1, s2, s3, s4 (missing coefficients 0), then the pixel shear k, y0 (observed x = x - k (y - y0)).
    Returns ``(q_x, q_y, dqx/dx, dqx/dy, dqy/dx, dqy/dy)`` of the observed pixel."""
    k1, k2, p1, p2, k3, k4, k5, k6 = c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11]
    s1, s2, s3, s4 = c[12], c[13], c[14], c[15]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    num = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
    den = 1.0 + k4 * r2 + k5 * r4 + k6 * r6
    a = num / den
    da = ((k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4) * den - num * (k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4)) / (den * den)
    xd = x * a + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r4
    yd = y * a + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + s3 * r2 + s4 * r4
    # d/dx, d/dy with dr2 = (2x, 2y)
    ds_x = (s1 + 2.0 * s2 * r2)
    ds_y = (s3 + 2.0 * s4 * r2)
    dxd_dx = a + x * da * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x + ds_x * 2.0 * x
    dxd_dy = x * da * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y + ds_x * 2.0 * y
    dyd_dx = y * da * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y + ds_y * 2.0 * x
    dyd_dy = a + y * da * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x + ds_y * 2.0 * y
    fx, fy = c[0], c[1]
    qx, qy = fx * xd + c[2], fy * yd + c[3]
    a, b, cc, d = fx * dxd_dx, fx * dxd_dy, fy * dyd_dx, fy * dyd_dy
    k = c[16]
    # the lens model's pixel -> the observed one: x_obs = x - k (y - y0) (k = 0: no shear)
    return (qx - k * (qy - c[17]), qy, a - k * cc, b - k * d, cc, d)


@njit(cache=True, nogil=True)
def undistort(c, q):  # pragma: no cover - compiled
    """Normalised ``xy`` (N, 2) of pixels ``q`` (N, 2) and the Jacobian ``dq/dxy`` (N, 2, 2) there: Newton's
    method from the pinhole inverse, to a step below 1e-15 (NaN when it does not converge in 50 steps)."""
    n = q.shape[0]
    xy = np.empty((n, 2))
    J = np.empty((n, 2, 2))
    for k in range(n):
        x = (q[k, 0] - c[2]) / c[0]
        y = (q[k, 1] - c[3]) / c[1]
        done = False
        for _ in range(50):
            qx, qy, a, b, cc, d = _distort(c, x, y)
            ex, ey = qx - q[k, 0], qy - q[k, 1]
            det = a * d - b * cc
            dx = (d * ex - b * ey) / det
            dy = (a * ey - cc * ex) / det
            x -= dx
            y -= dy
            if abs(dx) < 1e-15 * (1.0 + abs(x)) and abs(dy) < 1e-15 * (1.0 + abs(y)):
                done = True
                break
        if not done or not (math.isfinite(x) and math.isfinite(y)):
            x = y = np.nan
        _, _, a, b, cc, d = _distort(c, x, y)
        xy[k, 0], xy[k, 1] = x, y
        J[k, 0, 0], J[k, 0, 1], J[k, 1, 0], J[k, 1, 1] = a, b, cc, d
    return xy, J


@njit(cache=True, nogil=True)
def project(c, P):  # pragma: no cover - compiled
    """Pixels (N, 2) of points ``P`` (N, 3) in the camera's frame."""
    n = P.shape[0]
    q = np.empty((n, 2))
    for k in range(n):
        qx, qy, _, _, _, _ = _distort(c, P[k, 0] / P[k, 2], P[k, 1] / P[k, 2])
        q[k, 0], q[k, 1] = qx, qy
    return q


@dataclass(frozen=True, eq=False)
class Lens:
    """One camera's lens: ``undistort(q_px) -> (xy, dq_dxy)`` and ``project(p) -> q_px``.

    Attributes
    ----------
    model : mrcal.cameramodel
    coeffs : (18,) float64 or None
        fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, shear k, shear y0 for the compiled
        OpenCV-family path; None: mrcal's functions.
    shear_px_per_px, shear_y0_px : float
        The pixel shear (module docstring; 0: none).
    """

    model: Any
    coeffs: NDArray[np.float64] | None
    shear_px_per_px: float = 0.0
    shear_y0_px: float = 0.0

    @classmethod
    def of(cls, model: Any, *, shear_px_per_px: float = 0.0, shear_y0_px: float | None = None) -> "Lens":
        """The compiled path for OpenCV-family models, mrcal's otherwise; ``shear_y0_px`` defaults to the image's
        centre row ``(H - 1) / 2``."""
        k = float(shear_px_per_px)
        y0 = (float(model.imagersize()[1]) - 1.0) / 2.0 if shear_y0_px is None else float(shear_y0_px)
        name, intr = model.intrinsics()
        n = OPENCV_MODELS.get(name)
        if n is None:
            return cls(model, None, k, y0)
        intr = np.asarray(intr, dtype=np.float64)
        c = np.zeros(18)
        c[: 4 + n] = intr[: 4 + n]
        c[16], c[17] = k, y0
        return cls(model, c, k, y0)

    @classmethod
    def right_of(cls, rig: Any) -> "Lens":
        """The right camera's lens of a :class:`stereo.rig.Rig`, its pixel shear included."""
        return cls.of(rig.right, shear_px_per_px=rig.pixel_shear_right, shear_y0_px=rig.pixel_shear_y0_px)

    def reference(self) -> "Lens":
        """The same lens on mrcal's path (the plain reference of the compiled kernels)."""
        return Lens(self.model, None, self.shear_px_per_px, self.shear_y0_px)

    def undistort(self, q_px: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Normalised coordinates (N, 2) of pixels ``q_px`` (N, 2) and the lens Jacobian ``dq/dxy`` (N, 2, 2)."""
        q = np.ascontiguousarray(q_px, dtype=np.float64)
        if self.coeffs is not None:
            return undistort(self.coeffs, q)
        k = self.shear_px_per_px
        if k:  # observed -> the lens model's pixels
            q = q.copy()
            q[..., 0] += k * (q[..., 1] - self.shear_y0_px)
        xy = geo.unproject_xy(self.model, q)
        _, dq_dp = geo.project(self.model, np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1))
        J = dq_dp[..., :2]
        if k:  # d q_obs = [[1, -k], [0, 1]] d q_model
            J = J.copy()
            J[..., 0, :] -= k * J[..., 1, :]
        return xy, J

    def project(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Pixels (N, 2) of points ``p`` (N, 3) in this camera's frame (z > 0)."""
        p = np.ascontiguousarray(p, dtype=np.float64)
        if self.coeffs is not None:
            return project(self.coeffs, p)
        q = mrcal.project(p, *self.model.intrinsics())
        if self.shear_px_per_px:
            q[..., 0] -= self.shear_px_per_px * (q[..., 1] - self.shear_y0_px)
        return q
