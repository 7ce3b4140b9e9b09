"""Frames in, ``suture_strain/v1`` records out: the per-frame measurement loop shared by ``measure`` and ``serve``.

Mono mode (no stereo rig): one :class:`mono_core.tracker.SutureTracker` on the left view; the record's
``strain`` is the visible (in-image) strain of :mod:`mono_core.strain` (two-point between the tracked markers,
or one-point with one end fixed), ``markers_px`` the markers as measured in source pixels. With the left
camera's model (:class:`MonoCamera`, ``measure --left SRC --rig DIR``) the strain is computed from the marker
positions *undistorted* to an ideal pinhole (the model's principal point, square pixels of focal
``(fx + fy) / 2``), so lens distortion does not read as strain; ``markers_px`` stays as measured (distorted).
Without it, distortion is not corrected (logged once): on the ``paper`` preset (k1 = -0.12; two-point, span
40 mm centred on the axis) it adds ~2.5 % of the strain itself to the error (0.01 % at 0.4 %). A reference length
in mm (``reference_length_mm``) needs the camera model and the
working distance ``Z`` of a fronto-parallel suture: reference px = ``L * f / Z``.

Stereo mode (a :class:`stereo.rig.Rig`): one tracker per view and a
:class:`stereo.estimator.StereoStrainEstimator`; ``strain`` is the total 3D strain, with ``markers_mm``
in the left camera frame, ``markers_px_left``/``markers_px_right`` in each view's own pixels.

Whatever happens in a frame, :meth:`Pipeline.process` returns a record: a corrupt frame is status
``error``; a frame the trackers cannot use is ``lost``/``slack``/``one_view``/``mismatch`` with the reason;
``strain`` is a number only when ``status == "ok"``. Strain is a fraction (``docs/conventions.md``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError
from service.schema import StrainRecord
from service.sources import Frame

__all__ = ["CLI_NAMES", "MonoCamera", "OptionNames", "Pipeline", "PipelineSummary", "check_option_combination",
           "check_pipeline_options", "pipeline_from_args", "pipeline_from_options"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineSummary:
    """What a run measured.

    Attributes
    ----------
    mode : str
        ``"mono"`` or ``"stereo"``.
    frames : int
        Records produced.
    counts : dict of str to int
        Records per status.
    strain_min, strain_max : float or None
        Range of the ``ok`` strains (fraction).
    processing_fps : float
        Frames processed per second of processing time: excludes decoding, and the first frame (which also loads
        the compiled kernels: ~0.5 s, a machine's first run compiles them) unless it is the only one.
    reference : float or None
        The current reference length (mm in stereo, px in mono), once known.
    reference_unit : str
        Its unit: ``"mm"``, ``"px"`` or ``"px (undistorted)"`` (mono with a camera model).
    """

    mode: str
    frames: int
    counts: dict[str, int] = field(default_factory=dict)
    strain_min: float | None = None
    strain_max: float | None = None
    processing_fps: float = 0.0
    reference: float | None = None
    reference_unit: str = ""

    def describe(self) -> str:
        """One line for humans (strain in %)."""
        ok = self.counts.get("ok", 0)
        others = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()) if k != "ok")
        rng = ("no strain measured" if self.strain_min is None else
               f"strain {100 * self.strain_min:+.3f} % .. {100 * self.strain_max:+.3f} %")
        unit = self.reference_unit or ("mm" if self.mode == "stereo" else "px")
        ref = ""
        if self.reference is not None:  # 4 decimals; an absurd given reference (1e308 mm) in exponent form
            ref = f", reference {self.reference:{'.4f' if abs(self.reference) < 1e6 else '.6g'}} {unit}"
        return (f"{self.mode}: {self.frames} frames: ok {ok}" + (f", {others}" if others else "")
                + f"; {rng}{ref}; processing {self.processing_fps:.1f} frames/s")


def _f(value: Any) -> float | None:
    if value is None:
        return None
    v = float(value)
    return v if math.isfinite(v) else None


@dataclass(frozen=True, eq=False)
class MonoCamera:
    """The calibrated model of the one camera of a mono measurement: marker pixels -> undistorted pixels.

    The undistorted image is an ideal pinhole with the model's principal point ``(cx, cy)`` and square pixels
    of focal ``focal_px = (fx + fy) / 2``: a fronto-parallel segment of length ``L`` mm at distance ``Z`` mm
    is ``L * focal_px / Z`` px long in it, whatever its direction. The undistortion is the stereo stage's
    :class:`stereo.lens.Lens` (compiled for mrcal's OpenCV-family models, mrcal's ``unproject`` otherwise).

    Attributes
    ----------
    model : mrcal.cameramodel
        Any mrcal lens model with a pinhole core (``LENSMODEL_OPENCV*``, ``LENSMODEL_PINHOLE``, splined, ...).
    source : str
        Where it was loaded from (for messages).
    """

    model: Any
    source: str = ""
    lens: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        import mrcal

        from stereo.lens import Lens

        lensmodel, intr = self.model.intrinsics()
        if not mrcal.lensmodel_metadata_and_config(lensmodel).get("has_core", False):
            raise InputError(f"camera model {self.source or ''}: lens model {lensmodel} has no pinhole core "
                             "(fx, fy, cx, cy); cannot undistort to a pinhole")
        fx, fy, cx, cy = (float(v) for v in intr[:4])
        if not (fx > 0 and fy > 0 and all(math.isfinite(v) for v in (cx, cy))):
            raise InputError(f"camera model {self.source or ''}: invalid pinhole core fx={fx}, fy={fy}, "
                             f"cx={cx}, cy={cy}")
        object.__setattr__(self, "lens", Lens.of(self.model))

    @classmethod
    def load(cls, dirpath: str | Path) -> MonoCamera:
        """``DIR/left.cameramodel`` of a rig directory (``right.cameramodel``, if any, is not read).

        Raises
        ------
        InputError
            Naming the directory or file when missing or unreadable.
        """
        import mrcal

        d = Path(dirpath)
        if not d.is_dir():
            raise InputError(f"rig directory {str(d)!r} does not exist or is not a directory")
        path = d / "left.cameramodel"
        if not path.is_file():
            raise InputError(f"rig: missing camera model file {str(path)!r} (mono uses the left camera's model)")
        try:
            model = mrcal.cameramodel(str(path))
        except Exception as exc:  # mrcal raises bare Exception on parse errors
            raise InputError(f"rig: cannot read camera model {str(path)!r}: {exc}") from exc
        cam = cls(model=model, source=str(path))
        log.info("mono: camera model %s (%s, %dx%d px, f %.2f px): marker positions are undistorted",
                 path, model.intrinsics()[0], *cam.imagersize, cam.focal_px)
        return cam

    @property
    def imagersize(self) -> tuple[int, int]:
        """``(width_px, height_px)`` of the model."""
        w, h = (int(v) for v in self.model.imagersize())
        return w, h

    @property
    def focal_px(self) -> float:
        """Focal length of the undistorted pinhole, ``(fx + fy) / 2`` (px)."""
        fx, fy = self.model.intrinsics()[1][:2]
        return 0.5 * (float(fx) + float(fy))

    def check_image_size(self, width_px: int, height_px: int, *, source: str) -> None:
        """Raise ``InputError`` unless a view of ``source`` is ``width_px`` x ``height_px`` (the model's size)."""
        if (int(width_px), int(height_px)) != self.imagersize:
            raise InputError(f"{source}: view size {int(width_px)}x{int(height_px)} px does not match the camera "
                             f"model ({self.imagersize[0]}x{self.imagersize[1]} px, {self.source})")

    def _undistort(self, q_px: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Undistorted pixels ``(..., 2)`` of ``q_px (..., 2)`` and their Jacobian ``du/dq (..., 2, 2)``."""
        q = np.asarray(q_px, dtype=np.float64)
        xy, dq_dxy = self.lens.undistort(q.reshape(-1, 2))
        u = xy * self.focal_px + np.asarray(self.model.intrinsics()[1][2:4], dtype=np.float64)
        bad = ~np.all(np.isfinite(u), axis=-1)
        u[bad] = np.nan
        with np.errstate(invalid="ignore", divide="ignore"):
            du_dq = self.focal_px * np.linalg.inv(np.where(bad[:, None, None], np.eye(2), dq_dxy))
        du_dq[bad] = np.nan
        return u.reshape(q.shape), du_dq.reshape(q.shape + (2,))

    def undistort_px(self, q_px: NDArray[np.float64]) -> NDArray[np.float64]:
        """Pixels ``(..., 2)`` of the camera -> the same rays in the undistorted pinhole, px (NaN if no ray)."""
        return self._undistort(q_px)[0]

    def undistort_observation(self, obs: Any) -> Any:
        """A :class:`~mono_core.tracker.MonoObservation` with undistorted ``markers_px`` and ``sigma_px``.

        ``sigma_px`` is scaled by the local magnification of the undistortion along the suture, ``|du/dq d|``
        with ``d`` the unit ``direction_px`` (the first-to-last marker direction when there is no line).
        """
        m = np.asarray(obs.markers_px, dtype=np.float64)
        if m.ndim != 2 or m.shape[0] == 0:
            return obs
        d = np.asarray(obs.direction_px, dtype=np.float64)
        if d.shape != (2,) or not np.all(np.isfinite(d)):
            d = m[-1] - m[0]
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        u, du_dq = self._undistort(m)
        scale = np.linalg.norm(du_dq @ d, axis=1)
        sigma = np.asarray(obs.sigma_px, dtype=np.float64)
        if sigma.shape == scale.shape:
            sigma = sigma * scale
        return dataclasses.replace(obs, markers_px=u, sigma_px=sigma)


class Pipeline:
    """The per-frame measurement: trackers (+ stereo estimator) -> :class:`StrainRecord`.

    Parameters
    ----------
    rig : stereo.rig.Rig, optional
        A calibrated rig: stereo mode (every frame must then carry a right view). ``None``: mono mode.
    tracker_config : mono_core.tracker.TrackerConfig, optional
        Tracker options (default: ``TrackerConfig()`` with ``marker_indices=markers``).
    tare_frames : int
        Number of ``ok`` frames averaged into the reference length (>= 1).
    camera : MonoCamera, optional
        Mono: the camera's model; the strain is then computed from undistorted marker positions (see the
        module docstring). Not used in stereo mode (the rig has the models).
    reference_length_mm : float, optional
        Given reference length between the tracked markers (mm) instead of tare frames. Stereo: the 3D
        length. Mono: needs ``camera`` and ``working_distance_mm`` (a fronto-parallel suture).
    reference_length_px : float, optional
        Mono: given reference visible length (px; with ``camera``, px of the undistorted pinhole) instead of
        tare frames.
    working_distance_mm : float, optional
        Mono with ``reference_length_mm``: distance ``Z`` from the camera centre to the suture, assumed
        perpendicular to the optical axis (fronto-parallel); the reference is ``L * camera.focal_px / Z`` px.
        A relative error in ``Z`` or ``L`` is the same relative error of ``1 + strain`` (1 % of Z: 1 % strain).
    one_point : bool
        Mono: one-point tracking (first chosen marker fixed at its tare position, as in Martell et al.).
    markers : (int, int), optional
        Marker indices I, J (0-based along the suture) to track between; default: automatic.
    auto_retare : bool
        When a tracker re-assigns marker identities after a loss (a new ``epoch``), take a new tare reference
        automatically; default ``False``: frames are ``lost`` ("tare again") until :meth:`tare`, since the
        suture may be loaded by then (``docs/conventions.md``). A given ``reference_length_mm``/``_px`` is kept.
    plausible_strain : (float, float), optional
        Physically possible strain window (fractions; default :data:`mono_core.strain.PLAUSIBLE_STRAIN`,
        -5 % .. +30 %): outside it a frame is ``lost`` with a reason naming the reference and the measured length
        (stereo: always; mono: with a given reference, see :class:`mono_core.strain.VisibleStrainMeter`).
    max_strain_sigma : float, optional
        Stereo: the largest ``strain_sigma`` (fraction) of an ``ok`` frame; a less precise frame is ``lost``
        ("strain too uncertain"). Default :data:`stereo.estimator.MAX_SIGMA_STRAIN` (0.05 %: 4 sigma = 0.2 %
        strain, so an ``ok`` strain off by more than 0.2 % needs a > 4-sigma error).

    Raises
    ------
    InputError
        Inconsistent options (e.g. a mm reference length in mono mode without the camera model): the rules of
        :func:`check_option_combination`, named as these parameters.
    """

    def __init__(self, *, rig: Any = None, camera: MonoCamera | None = None, tracker_config: Any = None,
                 tare_frames: int = 10, reference_length_mm: float | None = None,
                 reference_length_px: float | None = None, working_distance_mm: float | None = None,
                 one_point: bool = False, markers: tuple[int, int] | None = None,
                 auto_retare: bool = False, plausible_strain: tuple[float, float] | None = None,
                 max_strain_sigma: float | None = None) -> None:
        from mono_core.strain import PLAUSIBLE_STRAIN, check_marker_pair, check_strain_window

        plausible_strain = check_strain_window(PLAUSIBLE_STRAIN if plausible_strain is None else plausible_strain)
        if isinstance(tare_frames, bool) or not isinstance(tare_frames, (int, np.integer)) or tare_frames < 1:
            raise InputError(f"tare_frames must be an integer >= 1, got {tare_frames!r}")
        for name, v in (("reference_length_mm", reference_length_mm), ("reference_length_px", reference_length_px),
                        ("working_distance_mm", working_distance_mm)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive length, got {v!r}")
        if markers is not None:
            markers = check_marker_pair(markers)
        self.mode = "mono" if rig is None else "stereo"
        if camera is not None and not isinstance(camera, MonoCamera):
            raise InputError(f"camera must be a MonoCamera, got {type(camera).__name__}")
        if self.mode == "stereo" and camera is not None:
            raise InputError("camera is for mono mode; in stereo the rig carries both camera models")
        check_option_combination(stereo=self.mode == "stereo", camera=camera is not None,
                                 reference_length_mm=reference_length_mm, reference_length_px=reference_length_px,
                                 working_distance_mm=working_distance_mm, one_point=one_point, names=_API_NAMES)
        if self.mode == "mono" and reference_length_mm is not None:
            reference_length_px = reference_length_mm * camera.focal_px / working_distance_mm
            log.info("mono reference %.4g mm at %.4g mm (fronto-parallel), f %.2f px: %.3f px",
                     reference_length_mm, working_distance_mm, camera.focal_px, reference_length_px)
        if self.mode == "mono" and camera is None:
            log.warning("mono without a camera model: lens distortion is not corrected and reads as strain "
                        "(give the calibrated rig, --rig DIR)")
        from mono_core.tracker import SutureTracker, TrackerConfig

        if tracker_config is None:
            tracker_config = TrackerConfig(marker_indices=markers) if markers is not None else TrackerConfig()
        elif markers is not None and getattr(tracker_config, "marker_indices", None) not in (None, markers):
            raise InputError(f"markers {markers} disagree with tracker_config.marker_indices "
                             f"{tracker_config.marker_indices}")
        self.rig = rig
        self.camera = camera
        self.working_distance_mm = working_distance_mm
        self.tracker_config = tracker_config
        self.tare_frames = int(tare_frames)
        self.reference_length_mm = reference_length_mm
        self.reference_length_px = reference_length_px
        self.one_point = bool(one_point)
        self.markers = markers
        self.plausible_strain = plausible_strain
        if max_strain_sigma is not None and not (math.isfinite(max_strain_sigma) and max_strain_sigma > 0):
            raise InputError(f"max_strain_sigma must be a positive fraction, got {max_strain_sigma!r}")
        self._left = SutureTracker(tracker_config)
        self._right = None
        if self.mode == "stereo":
            from stereo.estimator import MAX_SIGMA_STRAIN, StereoStrainEstimator

            self._right = SutureTracker(tracker_config)
            # Calibration uncertainty: the calibration's projection uncertainty enters strain_sigma. Against an
            # absolute reference length a calibration error is a strain error; against a tare reference a
            # fixed calibration error largely cancels in the ratio, but not entirely at the estimator's
            # precision (the demo's rig from 8 rendered boards: 78 % of frames within 2 sigma without it,
            # 93 % with it).
            cal_sigma = rig.projection_sigma_px()
            sq = rig.strain_quality()
            if sq is not None:  # what the rig supports, stated at start (calib.quality)
                log.info("the rig's calibration supports (%g mm span at %g mm, 1-sigma): absolute length %.3f %%, "
                         "false strain after a tare and a rigid motion %.3f %%", sq["span_mm"],
                         sq["working_distance_mm"], 100 * sq["abs_length_error_1sigma"],
                         100 * sq["rigid_false_strain_1sigma"])
            if rig.pixel_shear_right:  # calibration.json pixel_shear_right (stereo.rig; applied by stereo.lens)
                log.info("the rig's right camera shears its pixels: k = %+.5f px/px about row %g (calibration.json "
                         "pixel_shear_right), applied to the right view", rig.pixel_shear_right, rig.pixel_shear_y0_px)
            if cal_sigma is None:
                log.warning("the rig has no calibration report (calibration.json with projection uncertainty): "
                            "strain_sigma leaves the calibration error out")
            self._estimator = StereoStrainEstimator(rig, tare_frames=self.tare_frames,
                                                    reference_length_mm=reference_length_mm,
                                                    calibration_sigma_px=cal_sigma or 0.0, auto_retare=auto_retare,
                                                    markers=markers, plausible_strain=plausible_strain,
                                                    max_sigma_strain=(MAX_SIGMA_STRAIN if max_strain_sigma is None
                                                                      else max_strain_sigma))
        else:
            source = ""
            if reference_length_mm is not None:
                source = (f"from the reference length {reference_length_mm:.6g} mm at the working distance "
                          f"{working_distance_mm:.6g} mm, fronto-parallel")
            self._mono_strain = _MonoStrain(tare_frames=self.tare_frames, reference_length_px=reference_length_px,
                                            one_point=self.one_point, markers=markers, auto_retare=auto_retare,
                                            plausible_strain=plausible_strain, reference_source=source)
        self._counts: Counter[str] = Counter()
        self._strain_min: float | None = None
        self._strain_max: float | None = None
        self._busy_s = 0.0  # processing time of every frame after the first
        self._first_s: float | None = None
        self._reference: float | None = reference_length_mm if self.mode == "stereo" else reference_length_px
        self._mono_reference_mm = reference_length_mm if self.mode == "mono" else None

    # ------------------------------------------------------------------ control
    def tare(self) -> float | None:
        """Re-zero the reference.

        The new reference is collected from the next ``tare_frames`` ``ok`` frames (records have status
        ``tare`` meanwhile), so this returns ``None`` (not known yet) unless ``tare_frames`` is satisfied
        immediately; once collected, :meth:`summary` ``.reference`` and the records'
        ``reference_length_mm`` carry it (mm in stereo, px in mono).
        """
        log.info("tare requested: collecting a new reference from the next %d ok frames", self.tare_frames)
        self._reference = None
        if self.mode == "stereo":
            self._estimator.tare()
        else:
            self._mono_strain.tare()
        return self._reference

    @property
    def reference(self) -> float | None:
        """The current reference length (mm in stereo, px in mono), or ``None`` while collecting."""
        return self._reference

    # ------------------------------------------------------------------ per frame
    def process(self, frame: Frame) -> StrainRecord:
        """Measure one frame; never raises for a bad frame (see the module docstring)."""
        t0 = time.perf_counter()
        try:
            rec = self._process(frame)
        finally:
            dt = time.perf_counter() - t0
            if self._first_s is None:
                self._first_s = dt
            else:
                self._busy_s += dt
        self._counts[rec.status] += 1
        if rec.strain is not None:
            self._strain_min = rec.strain if self._strain_min is None else min(self._strain_min, rec.strain)
            self._strain_max = rec.strain if self._strain_max is None else max(self._strain_max, rec.strain)
        return rec

    def _process(self, frame: Frame) -> StrainRecord:
        base = dict(frame=frame.index, t_s=frame.t_s)
        if frame.error is not None:
            return StrainRecord(status="error", reason=frame.error, **base)
        if self.mode == "stereo" and frame.right is None:
            return StrainRecord(status="error", reason="stereo measurement needs a right view; the source is mono",
                                **base)
        try:
            obs_l = self._left.update(frame.left)
            if self.mode == "mono":
                return self._mono_record(obs_l, base)
            obs_r = self._right.update(frame.right)
            m = self._estimator.update(obs_l, obs_r, frame.t_s)
        except Exception as exc:  # noqa: BLE001 - a frame must never kill the run; say why, no number
            log.exception("frame %d: measurement failed", frame.index)
            return StrainRecord(status="error", reason=f"measurement failed: {type(exc).__name__}: {exc}", **base)
        return self._stereo_record(m, base)

    def _stereo_record(self, m: Any, base: dict) -> StrainRecord:
        ok = m.status == "ok"
        if m.reference_length_mm is not None:
            self._reference = float(m.reference_length_mm)
        seg = None
        if ok and m.segment_strains is not None:
            seg = [None if s is None or not math.isfinite(s) else float(s) for s in m.segment_strains]
        strain = _f(m.strain) if ok else None
        if ok and strain is None:
            return StrainRecord(status="lost", reason="estimator gave a non-finite strain", **base)
        return StrainRecord(
            status=m.status, reason=m.reason or "", strain=strain,
            strain_sigma=_f(m.strain_sigma) if ok else None, segment_strains=seg,
            length_mm=_f(m.length_mm), reference_length_mm=_f(m.reference_length_mm), angle_deg=_f(m.angle_deg),
            markers_mm=m.markers_mm, markers_px_left=m.markers_px_left, markers_px_right=m.markers_px_right,
            visible_strain_left=_f(m.visible_strain_left), visible_strain_right=_f(m.visible_strain_right),
            residual_px=_f(m.residual_px), chord_mm=_f(getattr(m, "chord_mm", None)),
            curvature_max_per_mm=_f(getattr(m, "curvature_max_per_mm", None)),
            centreline_mm=getattr(m, "centreline_mm", None), **base)

    def _mono_record(self, obs: Any, base: dict) -> StrainRecord:
        markers = None
        if obs.markers_px is not None and len(obs.markers_px):
            q = np.asarray(obs.markers_px, dtype=np.float64)
            markers = q if np.all(np.isfinite(q)) else None
        if obs.status != "ok":
            return StrainRecord(status=obs.status, reason=obs.reason or "", markers_px=markers, **base)
        if self.camera is not None:
            obs = self.camera.undistort_observation(obs)
            if not np.all(np.isfinite(obs.markers_px)):
                return StrainRecord(status="lost", reason="a marker has no ray in the camera model (outside its "
                                    "valid field of view)", markers_px=markers, **base)
        status, reason, strain, sigma = self._mono_strain.update(obs)
        ref = self._mono_strain.reference_px
        if ref is not None:
            self._reference = ref
        if status != "ok" or strain is None:
            return StrainRecord(status=status if status != "ok" else "lost",
                                reason=reason if status != "ok" else "no finite strain", markers_px=markers, **base)
        return StrainRecord(status="ok", reason=reason, strain=strain, strain_sigma=sigma, visible_strain=strain,
                            markers_px=markers, reference_length_mm=self._mono_reference_mm, **base)

    # ------------------------------------------------------------------ summary
    def summary(self) -> PipelineSummary:
        """Counts per status, the strain range and the processing rate so far."""
        n = sum(self._counts.values())
        timed, busy_s = (n - 1, self._busy_s) if n > 1 else (n, self._first_s or 0.0)
        return PipelineSummary(mode=self.mode, frames=n, counts=dict(self._counts), strain_min=self._strain_min,
                               strain_max=self._strain_max,
                               processing_fps=timed / busy_s if busy_s > 0 else 0.0,
                               reference=self._reference,
                               reference_unit=("mm" if self.mode == "stereo" else
                                               "px" if self.camera is None else "px (undistorted)"))


class _MonoStrain:
    """Visible strain of a mono observation: :class:`mono_core.strain.VisibleStrainMeter` (two- or one-point)."""

    def __init__(self, *, tare_frames: int, reference_length_px: float | None, one_point: bool,
                 markers: tuple[int, int] | None, auto_retare: bool = False,
                 plausible_strain: tuple[float, float] | None = None, reference_source: str = "") -> None:
        from mono_core.strain import VisibleStrainMeter

        self._meter = VisibleStrainMeter(marker_ids=markers, one_point=one_point, tare_frames=tare_frames,
                                         reference_length_px=reference_length_px, auto_retare=auto_retare,
                                         plausible_strain=plausible_strain, reference_source=reference_source)
        self.reference_px: float | None = reference_length_px

    def tare(self) -> None:
        self._meter.tare()
        self.reference_px = self._meter.reference.reference_length

    def update(self, obs: Any) -> tuple[str, str, float | None, float | None]:
        res = self._meter.update(obs)
        self.reference_px = self._meter.reference.reference_length
        return res.status, res.reason or "", _f(res.strain), _f(res.strain_sigma)


@dataclass(frozen=True)
class OptionNames:
    """How the messages of :func:`check_option_combination` name each option (parameters or command line)."""

    reference_length_mm: str
    reference_length_px: str
    working_distance_mm: str
    one_point: str
    camera: str


_API_NAMES = OptionNames("reference_length_mm", "reference_length_px", "working_distance_mm", "one_point",
                         "camera")
#: The command line's names (``measure``, ``serve``).
CLI_NAMES = OptionNames("--reference-length-mm", "--reference-length-px", "--working-distance-mm",
                        "--one-point", "--rig DIR")


def check_option_combination(*, stereo: bool, camera: bool, reference_length_mm: float | None,
                             reference_length_px: float | None, working_distance_mm: float | None,
                             one_point: bool, names: OptionNames = CLI_NAMES) -> None:
    """The one home of the rules on which measurement options go together; ``InputError`` naming them by ``names``.

    Mono (``stereo`` false) with a reference length in mm needs the image scale of a fronto-parallel suture:
    the camera model (``camera``: given) and the working distance; a working distance serves nothing else;
    ``reference_length_px`` and one-point tracking are mono only; both reference lengths together are refused.
    Pure: no file is read.
    """
    if reference_length_mm is not None and reference_length_px is not None:
        raise InputError(f"give {names.reference_length_mm} or {names.reference_length_px}, not both")
    if stereo:
        if reference_length_px is not None:
            raise InputError(f"{names.reference_length_px} is for mono; in stereo give {names.reference_length_mm}")
        if working_distance_mm is not None:
            raise InputError(f"{names.working_distance_mm} is for mono; stereo measures the depth")
        if one_point:
            raise InputError(f"{names.one_point} is a mono tracking mode; stereo measures between tracked markers")
    elif reference_length_mm is not None:
        missing = [o for o, given in ((f"{names.camera} (the camera model: focal length, distortion)", camera),
                                      (f"{names.working_distance_mm} Z (camera to suture)",
                                       working_distance_mm is not None)) if not given]
        if missing:
            raise InputError(f"mono {names.reference_length_mm} needs the image scale of the suture, assumed "
                             "fronto-parallel at a known distance: missing " + " and ".join(missing))
    elif working_distance_mm is not None:
        raise InputError(f"{names.working_distance_mm} is only used with {names.reference_length_mm} (mono)")


def check_pipeline_options(*, stereo: bool, rig_dir: str | Path | None = None,
                           reference_length_mm: float | None = None, reference_length_px: float | None = None,
                           working_distance_mm: float | None = None, one_point: bool = False) -> None:
    """Raise ``InputError`` (naming the command-line options) when the options do not go together.

    Stereo needs ``--rig DIR``; the rest is :func:`check_option_combination` with :data:`CLI_NAMES` (in mono
    ``--rig DIR`` gives the camera model). Pure: no file is read. :func:`pipeline_from_options` calls it; a
    command may call it before opening its source.
    """
    if stereo and rig_dir is None:
        raise InputError("stereo measurement (--right or --sbs) needs a calibrated rig: --rig DIR")
    check_option_combination(stereo=stereo, camera=rig_dir is not None, reference_length_mm=reference_length_mm,
                             reference_length_px=reference_length_px, working_distance_mm=working_distance_mm,
                             one_point=one_point, names=CLI_NAMES)


def pipeline_from_options(*, stereo: bool, frame_size: tuple[int, int], source_name: str,
                          rig_dir: str | Path | None = None, tare_frames: int | None = None,
                          reference_length_mm: float | None = None, reference_length_px: float | None = None,
                          working_distance_mm: float | None = None, one_point: bool = False,
                          markers: tuple[int, int] | None = None, subpixel: str | None = None,
                          rig: Any = None, auto_retare: bool = False,
                          plausible_strain: tuple[float, float] | None = None,
                          max_strain_sigma: float | None = None) -> Pipeline:
    """The :class:`Pipeline` of the command-line options shared by ``measure`` and ``serve``.

    Loads the rig directory and checks its image size against the source: stereo,
    :meth:`stereo.rig.Rig.load` (both models); mono, :meth:`MonoCamera.load` (``left.cameramodel`` only) or,
    without ``rig_dir``, no distortion correction. Error messages name the command-line options
    (``--rig``, ``--reference-length-mm``, ...).

    Parameters
    ----------
    stereo : bool
        The source delivers a right view too (``Source.stereo``).
    frame_size : (int, int)
        ``(width_px, height_px)`` of one view of the source (``Source.frame_size``).
    source_name : str
        For messages (``Source.describe()``).
    rig_dir : str or Path, optional
        ``--rig DIR``: required in stereo; in mono the left camera's model (undistortion).
    tare_frames, reference_length_mm, reference_length_px, working_distance_mm, one_point, markers, auto_retare
    plausible_strain, max_strain_sigma
        As :class:`Pipeline` (``None``: its default).
    subpixel : str, optional
        ``TrackerConfig.subpixel`` (``None``: the tracker's default).
    rig : stereo.rig.Rig, optional
        The rig of ``rig_dir`` already loaded by the caller (not read again; its size is checked). Mono: its
        left model is the camera model.

    Raises
    ------
    InputError
        A missing or unreadable rig, an image-size mismatch, or options that do not go together.
    """
    check_pipeline_options(stereo=stereo, rig_dir=rig_dir, reference_length_mm=reference_length_mm,
                           reference_length_px=reference_length_px, working_distance_mm=working_distance_mm,
                           one_point=one_point)
    camera = None
    if stereo:
        if rig is None:
            from stereo.rig import Rig

            rig = Rig.load(rig_dir)
        rig.check_image_size(*frame_size, source=source_name)
    elif rig is not None or rig_dir is not None:
        camera = (MonoCamera.load(rig_dir) if rig is None else
                  MonoCamera(model=rig.left, source=f"{rig.source or 'rig'}/left.cameramodel"))
        camera.check_image_size(*frame_size, source=source_name)
        rig = None
    config = None
    if subpixel is not None:
        from mono_core.tracker import TrackerConfig

        config = TrackerConfig(subpixel=subpixel, marker_indices=markers)
    kwargs: dict[str, Any] = {} if tare_frames is None else {"tare_frames": tare_frames}
    return Pipeline(rig=rig, camera=camera, tracker_config=config, reference_length_mm=reference_length_mm,
                    reference_length_px=reference_length_px, working_distance_mm=working_distance_mm,
                    one_point=one_point, markers=markers, auto_retare=auto_retare,
                    plausible_strain=plausible_strain, max_strain_sigma=max_strain_sigma, **kwargs)


def pipeline_from_args(args: Any, source: Any, *, rig: Any = None) -> Pipeline:
    """:func:`pipeline_from_options` from parsed arguments (missing attributes: defaults) and an open source.

    Reads ``args.rig``, ``tare_frames``, ``reference_length_mm``, ``reference_length_px``,
    ``working_distance_mm``, ``one_point``, ``markers``, ``subpixel``, ``auto_retare``, ``plausible_strain``,
    ``max_strain_sigma``;
    and ``source.stereo``, ``source.frame_size``, ``source.describe()``. ``rig``: an already loaded stereo rig
    of ``args.rig`` (see :func:`pipeline_from_options`).
    """
    def opt(name: str, default: Any = None) -> Any:
        return getattr(args, name, default)

    return pipeline_from_options(
        stereo=bool(source.stereo), frame_size=tuple(source.frame_size), source_name=source.describe(),
        rig_dir=opt("rig"), tare_frames=opt("tare_frames"), reference_length_mm=opt("reference_length_mm"),
        reference_length_px=opt("reference_length_px"), working_distance_mm=opt("working_distance_mm"),
        one_point=bool(opt("one_point", False)), markers=opt("markers"), subpixel=opt("subpixel"),
        rig=rig, auto_retare=bool(opt("auto_retare", False)),
        plausible_strain=opt("plausible_strain"), max_strain_sigma=opt("max_strain_sigma"))
