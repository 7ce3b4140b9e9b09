"""A calibrated stereo rig: two mrcal camera models, the left camera being the reference frame.

Frames, units and names: ``docs/conventions.md``. ``T_left_right`` maps a point from the right
camera frame into the left camera frame (``p_left = T_left_right @ p_right``); lengths in mm.

There are no default intrinsics, ever: a rig comes from files written by ``calib`` (or by the
synthetic renderer, ``SyntheticRig.write_cameramodels``) or from two explicit models.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mrcal
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

log = logging.getLogger(__name__)

LEFT_FILE = "left.cameramodel"
RIGHT_FILE = "right.cameramodel"
CALIBRATION_FILE = "calibration.json"

#: largest |k| of a right pixel shear a rig may hold (px per px; 0.0022 measured on a real laparoscope)
MAX_PIXEL_SHEAR = 0.05

#: tolerance on the left model's extrinsics: rotation (rad) and translation (mm) from identity
_IDENTITY_TOL = 1e-9


def _pixel_shear_of(calibration: dict | None, where: str, *, height_px: int) -> tuple[float, float]:
    """``(k, y0_px)`` of ``calibration.json`` ``pixel_shear_right`` (written by ``calib``); ``(0, (H - 1) / 2)``
    when the field is absent or null (rigs written before it, imported or synthetic rigs)."""
    y0_default = (int(height_px) - 1) / 2.0
    ps = None if calibration is None else calibration.get("pixel_shear_right")
    if ps is None:
        return 0.0, y0_default
    try:
        k = float(ps["k"])
        y0 = float(ps.get("y0_px", y0_default))
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise InputError(f"{where}: pixel_shear_right must be an object with a number 'k' (and 'y0_px'), "
                         f"got {ps!r}") from exc
    if not (np.isfinite(k) and abs(k) <= MAX_PIXEL_SHEAR and np.isfinite(y0)):
        raise InputError(f"{where}: pixel_shear_right k = {k!r} px/px (y0_px {y0!r}) is not a shear a rig can hold "
                         f"(finite, |k| <= {MAX_PIXEL_SHEAR:g})")
    return k, y0


def _Rt_to_T(Rt: NDArray[np.float64]) -> NDArray[np.float64]:
    """(4, 3) mrcal Rt -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = Rt[:3, :]
    T[:3, 3] = Rt[3, :]
    return T


@dataclass(frozen=True, eq=False)
class Rig:
    """A calibrated stereo pair; the left camera is the reference frame.

    Attributes
    ----------
    left, right : mrcal.cameramodel
        The two models. ``left`` has identity extrinsics; ``right`` stores ``rt_cam_ref`` =
        ``T_right_left``.
    imagersize : tuple of int
        ``(width_px, height_px)`` of each view (both views have the same size).
    T_left_right : (4, 4) float64
        Pose of the right camera in the left camera frame: ``p_left = T_left_right @ p_right``
        (homogeneous, mm).
    baseline_mm : float
        Distance between the two camera centres (mm).
    calibration : dict or None
        The contents of ``calibration.json`` when present (free-form report from ``calib``).
    source : str or None
        Directory the rig was loaded from (for messages), or None.
    pixel_shear_right : float
        ``k`` of the right camera's pixel shear (``calibration.json`` ``pixel_shear_right``; 0: none): the observed
        right pixels ``(x, y)`` are ``(x + k (y - y0), y)`` in ``right``'s lens model, ``y0`` =
        :attr:`pixel_shear_y0_px` (:meth:`right_model_px`, :meth:`right_observed_px`; ``stereo.lens.Lens.of``
        and ``stereo.geometry`` apply it). mrcal's ``.cameramodel`` cannot hold a shear, hence the JSON field.
    pixel_shear_y0_px : float
        The row about which the shear turns (the image centre row ``(H - 1) / 2`` as ``calib`` writes it).
    """

    left: Any
    right: Any
    imagersize: tuple[int, int]
    T_left_right: NDArray[np.float64]
    baseline_mm: float
    calibration: dict | None = None
    source: str | None = None
    pixel_shear_right: float = 0.0
    pixel_shear_y0_px: float = 0.0
    T_right_left: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_left_right, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_left_right must be a finite (4, 4) array, got shape {T.shape}")
        R = T[:3, :3]
        if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6:
            raise InputError("T_left_right: the rotation part is not orthonormal")
        Ti = np.eye(4)
        Ti[:3, :3] = R.T
        Ti[:3, 3] = -R.T @ T[:3, 3]
        k, y0 = float(self.pixel_shear_right), float(self.pixel_shear_y0_px)
        if not (np.isfinite(k) and abs(k) <= MAX_PIXEL_SHEAR and np.isfinite(y0)):
            raise InputError(f"pixel_shear_right: k must be finite with |k| <= {MAX_PIXEL_SHEAR:g} px/px and y0 "
                             f"finite, got k={k!r}, y0_px={y0!r}")
        object.__setattr__(self, "pixel_shear_right", k)
        object.__setattr__(self, "pixel_shear_y0_px", y0)
        T.setflags(write=False)
        Ti.setflags(write=False)
        object.__setattr__(self, "T_left_right", T)
        object.__setattr__(self, "T_right_left", Ti)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_models(cls, left: Any, right: Any, *, calibration: dict | None = None,
                    source: str | None = None) -> "Rig":
        """Build a rig from two ``mrcal.cameramodel`` objects (validated).

        Raises
        ------
        InputError
            When the left model's extrinsics are not identity, the image sizes differ, or the
            baseline is zero.
        """
        where = f" in {source}" if source else ""
        rt_left = np.asarray(left.extrinsics_rt_fromref(), dtype=np.float64)
        if np.max(np.abs(rt_left)) > _IDENTITY_TOL:
            raise InputError(f"{LEFT_FILE}{where}: the left camera must be the reference frame "
                             f"(identity extrinsics), got rt_cam_ref={rt_left.tolist()}")
        size_l = tuple(int(v) for v in left.imagersize())
        size_r = tuple(int(v) for v in right.imagersize())
        if size_l != size_r:
            raise InputError(f"rig{where}: image sizes differ: left {size_l}, right {size_r}")
        T_left_right = _Rt_to_T(np.asarray(right.extrinsics_Rt_toref(), dtype=np.float64))
        baseline_mm = float(np.linalg.norm(T_left_right[:3, 3]))
        if not baseline_mm > 0.0:
            raise InputError(f"{RIGHT_FILE}{where}: zero baseline (right camera at the left camera centre)")
        k, y0 = _pixel_shear_of(calibration, f"{CALIBRATION_FILE}{where}", height_px=size_l[1])
        return cls(left=left, right=right, imagersize=(size_l[0], size_l[1]), T_left_right=T_left_right,
                   baseline_mm=baseline_mm, calibration=calibration, source=source, pixel_shear_right=k,
                   pixel_shear_y0_px=y0)

    @classmethod
    def load(cls, dirpath: str | Path) -> "Rig":
        """Read ``left.cameramodel``, ``right.cameramodel`` and, if present, ``calibration.json``.

        Parameters
        ----------
        dirpath : str or Path
            The rig directory (as written by ``calib`` or ``SyntheticRig.write_cameramodels``).

        Raises
        ------
        InputError
            Naming the file when it is missing or invalid, or when the models are inconsistent.
        """
        d = Path(dirpath)
        if not d.is_dir():
            raise InputError(f"rig directory {str(d)!r} does not exist or is not a directory")
        models = []
        for name in (LEFT_FILE, RIGHT_FILE):
            path = d / name
            if not path.is_file():
                raise InputError(f"rig: missing camera model file {str(path)!r}")
            try:
                models.append(mrcal.cameramodel(str(path)))
            except Exception as exc:  # mrcal raises bare Exception on parse errors
                raise InputError(f"rig: cannot read camera model {str(path)!r}: {exc}") from exc
        calibration = None
        cpath = d / CALIBRATION_FILE
        if cpath.exists():
            try:
                calibration = json.loads(cpath.read_text())
            except (OSError, ValueError) as exc:
                raise InputError(f"rig: cannot read {str(cpath)!r}: {exc}") from exc
            if not isinstance(calibration, dict):
                raise InputError(f"rig: {str(cpath)!r} must hold a JSON object, got {type(calibration).__name__}")
        rig = cls.from_models(models[0], models[1], calibration=calibration, source=str(d))
        log.info("loaded rig %s: %dx%d px, baseline %.3f mm, lens %s%s", d, *rig.imagersize, rig.baseline_mm,
                 rig.left.intrinsics()[0], f", right pixel shear k = {rig.pixel_shear_right:+.5f} px/px about row "
                 f"{rig.pixel_shear_y0_px:g}" if rig.pixel_shear_right else "")
        return rig

    # ------------------------------------------------------------------ the right pixel shear
    def right_model_px(self, q_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Observed right pixels ``(..., 2)`` -> the pixels of ``right``'s lens model (the shear applied)."""
        q = np.array(q_px, dtype=np.float64, copy=True)
        if self.pixel_shear_right:
            q[..., 0] += self.pixel_shear_right * (q[..., 1] - self.pixel_shear_y0_px)
        return q

    def right_observed_px(self, q_model_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """The inverse of :meth:`right_model_px` (a projection through ``right`` -> the pixel the camera sees)."""
        q = np.array(q_model_px, dtype=np.float64, copy=True)
        if self.pixel_shear_right:
            q[..., 0] -= self.pixel_shear_right * (q[..., 1] - self.pixel_shear_y0_px)
        return q

    # ------------------------------------------------------------------ checks
    def check_image_size(self, width_px: int, height_px: int, *, source: str) -> None:
        """Raise ``InputError`` unless a view of ``source`` is ``width_px`` x ``height_px``.

        Parameters
        ----------
        width_px, height_px : int
            Size of ONE view (for a side-by-side frame: half its width).
        source : str
            Name of the video/camera, used in the message.
        """
        if (int(width_px), int(height_px)) != tuple(self.imagersize):
            raise InputError(f"{source}: view size {int(width_px)}x{int(height_px)} px does not match the rig "
                             f"({self.imagersize[0]}x{self.imagersize[1]} px"
                             f"{', ' + self.source if self.source else ''})")

    def projection_sigma_px(self) -> float | None:
        """The calibration's 1-sigma projection uncertainty at the working distance, px: the larger of the two
        cameras' values at the image centre in ``calibration.json`` (``cameras.<view>.projection_uncertainty_px
        .centre``, from mrcal.projection_uncertainty), or None when the rig has no such report."""
        try:
            vals = [float(self.calibration["cameras"][v]["projection_uncertainty_px"]["centre"])
                    for v in ("left", "right")]
        except (TypeError, KeyError, ValueError):
            return None
        vals = [v for v in vals if v == v and v >= 0]  # drop NaN
        return max(vals) if len(vals) == 2 else None

    def strain_quality(self) -> dict | None:
        """The strain precision the calibration supports (``calibration.json`` ``strain_quality``, written by
        ``calib``): ``working_distance_mm``, ``span_mm``, ``abs_length_error_1sigma`` and
        ``rigid_false_strain_1sigma`` (fractions, predicted from the calibration's uncertainty), or None when the
        rig has no such report (an imported or synthetic rig)."""
        try:
            q = self.calibration["strain_quality"]
            out = {k: float(q[k]) for k in ("working_distance_mm", "span_mm", "abs_length_error_1sigma",
                                            "rigid_false_strain_1sigma")}
        except (TypeError, KeyError, ValueError):
            return None
        return out if all(v == v and v >= 0 for v in out.values()) else None

    @property
    def has_optimization_inputs(self) -> bool:
        """True when both models carry mrcal optimisation inputs (projection uncertainty available)."""
        return self.left.optimization_inputs() is not None and self.right.optimization_inputs() is not None
