"""Ground-truth cameras and stereo rigs of the synthetic scene.

Frames and units follow ``docs/conventions.md``: the left camera is the reference frame, lengths in mm,
pixel (0, 0) is the centre of the top-left pixel, ``T_a_b`` maps points from frame b into frame a.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV's 5-coefficient distortion (k1, k2, p1, p2, k3).

    Parameters
    ----------
    width_px, height_px : int
        Image size.
    fx_px, fy_px, cx_px, cy_px : float
        Focal lengths and principal point, px (pixel-centre convention).
    dist : tuple of 5 floats
        (k1, k2, p1, p2, k3), OpenCV's order and meaning (mrcal ``LENSMODEL_OPENCV5`` is the same model).
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise InputError(f"Camera size must be positive, got {self.width_px}x{self.height_px}")
        if not (self.fx_px > 0 and self.fy_px > 0):
            raise InputError(f"Camera focal lengths must be > 0, got fx={self.fx_px}, fy={self.fy_px}")
        if len(self.dist) != 5:
            raise InputError(f"Camera.dist needs 5 coefficients (k1, k2, p1, p2, k3), got {self.dist!r}")

    @property
    def K(self) -> NDArray[np.float64]:
        """(3, 3) camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def distort_normalized(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Apply the distortion to normalised coordinates ``(..., 2)`` (x/z, y/z)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, p_cam_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Project points in this camera's frame to pixels.

        Parameters
        ----------
        p_cam_mm : (..., 3) float
            Points in the camera frame, mm.

        Returns
        -------
        q_px : (..., 2) float
            Pixel coordinates; NaN for points at or behind the camera (z <= 0).
        """
        p = np.asarray(p_cam_mm, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[..., :2] / z[..., None]
        xyd = self.distort_normalized(xy)
        q = np.empty_like(xyd)
        q[..., 0] = self.fx_px * xyd[..., 0] + self.cx_px
        q[..., 1] = self.fy_px * xyd[..., 1] + self.cy_px
        q[z <= 0] = np.nan
        return q

    def undistort_px(self, q_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Normalised undistorted coordinates ``(N, 2)`` of pixels ``q_px (N, 2)`` (OpenCV, iterated to 1e-12)."""
        import cv2

        q = np.ascontiguousarray(np.asarray(q_px, dtype=np.float64).reshape(-1, 1, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(q, self.K, np.asarray(self.dist, dtype=np.float64), criteria=crit)
        return xy.reshape(-1, 2)

    def mrcal_intrinsics(self) -> tuple[str, NDArray[np.float64]]:
        """``(lensmodel, intrinsics)`` for mrcal: LENSMODEL_OPENCV5 = fx, fy, cx, cy, k1, k2, p1, p2, k3."""
        return "LENSMODEL_OPENCV5", np.array([self.fx_px, self.fy_px, self.cx_px, self.cy_px, *self.dist])


def rotation_y(angle_rad: float) -> NDArray[np.float64]:
    """(3, 3) rotation about the camera y axis (down), right-handed."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def invert_pose(T_a_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``T_b_a`` from ``T_a_b`` (4x4 rigid transforms)."""
    R, t = T_a_b[:3, :3], T_a_b[:3, 3]
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return T


def transform(T_a_b: NDArray[np.float64], p_b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Apply a 4x4 pose to points ``(..., 3)``: ``p_a = R_a_b p_b + t_a_b``."""
    return np.asarray(p_b) @ T_a_b[:3, :3].T + T_a_b[:3, 3]


@dataclass(frozen=True)
class SyntheticRig:
    """A calibrated stereo rig with known truth. The left camera is the reference frame.

    Attributes
    ----------
    left, right : Camera
    T_right_left : (4, 4) float
        Maps points from the left camera frame into the right camera frame.
    """

    left: Camera
    right: Camera
    T_right_left: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))

    @property
    def T_left_right(self) -> NDArray[np.float64]:
        """(4, 4): maps points from the right camera frame into the left (reference) frame."""
        return invert_pose(self.T_right_left)

    @property
    def baseline_mm(self) -> float:
        """Distance between the camera centres, mm."""
        return float(np.linalg.norm(self.T_left_right[:3, 3]))

    @property
    def toe_in_deg(self) -> float:
        """Angle between the two optical axes, degrees."""
        c = float(np.clip(self.T_left_right[2, 2], -1.0, 1.0))
        return math.degrees(math.acos(c))

    @classmethod
    def endoscope(
        cls,
        *,
        width_px: int = 1280,
        height_px: int = 1024,
        f_px: float = 1100.0,
        baseline_mm: float = 5.5,
        toe_in_deg: float = 0.0,
        dist: tuple[float, float, float, float, float] = (-0.12, 0.05, 2e-4, -1e-4, 0.0),
        asymmetry: bool = True,
    ) -> SyntheticRig:
        """A surgical-stereo-endoscope-like rig: the right camera ``baseline_mm`` to the right (+x of the left
        camera), rotated by ``toe_in_deg`` about y to converge. With ``asymmetry`` the two cameras differ slightly
        (focal, principal point, distortion) as real ones do."""
        cx, cy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
        left = Camera(width_px, height_px, f_px, f_px * 1.0005, cx + 3.0, cy - 2.0, dist)
        if asymmetry:
            d = (dist[0] * 1.04, dist[1] * 0.95, -dist[2], dist[3] * 1.5, dist[4])
            right = Camera(width_px, height_px, f_px * 1.003, f_px * 1.0028, cx - 4.0, cy + 2.5, d)
        else:
            right = Camera(width_px, height_px, f_px, f_px, cx, cy, dist)
        T_left_right = np.eye(4)
        T_left_right[:3, :3] = rotation_y(-math.radians(toe_in_deg))
        T_left_right[:3, 3] = [baseline_mm, 0.0, 0.0]
        return cls(left=left, right=right, T_right_left=invert_pose(T_left_right))

    def project(self, p_left_mm: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Project points of the left camera frame ``(..., 3)`` mm into both views: ``(q_left_px, q_right_px)``."""
        p = np.asarray(p_left_mm, dtype=np.float64)
        return self.left.project(p), self.right.project(transform(self.T_right_left, p))

    def write_cameramodels(self, dirpath: str | Path) -> tuple[Path, Path]:
        """Write ``left.cameramodel`` (identity extrinsics: the reference) and ``right.cameramodel``
        (mrcal format, LENSMODEL_OPENCV5, extrinsics ``rt_cam_ref`` = ``T_right_left``). Returns both paths."""
        import mrcal

        d = Path(dirpath)
        d.mkdir(parents=True, exist_ok=True)
        paths = []
        for name, cam, T_cam_left in (("left", self.left, np.eye(4)), ("right", self.right, self.T_right_left)):
            rt = mrcal.rt_from_Rt(np.vstack([T_cam_left[:3, :3], T_cam_left[:3, 3]]))
            model = mrcal.cameramodel(
                intrinsics=cam.mrcal_intrinsics(),
                imagersize=(cam.width_px, cam.height_px),
                rt_cam_ref=rt,
            )
            path = d / f"{name}.cameramodel"
            model.write(str(path), note=f"suture-strain synthetic ground-truth {name} camera (reference = left camera)")
            paths.append(path)
        log.debug("wrote %s, %s", *paths)
        return paths[0], paths[1]
