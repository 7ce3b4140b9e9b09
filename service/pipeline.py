"""Frames in, ``suture_strain/v1`` records out: the per-frame measurement loop shared by ``measure`` and ``serve``.

Mono mode (no rig): one :class:`mono_core.tracker.SutureTracker` on the left view; the record's ``strain``
is the visible (in-image) strain of :mod:`mono_core.strain` (two-point between the tracked markers, or
one-point with one end fixed), ``markers_px`` the markers in source pixels.

Stereo mode (a :class:`stereo.rig.Rig`): one tracker per view and a
:class:`stereo.estimator.StereoStrainEstimator`; ``strain`` is the total 3D strain, with ``markers_mm``
in the left camera frame, ``markers_px_left``/``markers_px_right`` in each view's own pixels.

Whatever happens in a frame, :meth:`Pipeline.process` returns a record: a corrupt frame is status
``error``; a frame the trackers cannot use is ``lost``/``slack``/``one_view``/``mismatch`` with the reason;
``strain`` is a number only when ``status == "ok"``. Strain is a fraction (``docs/conventions.md``).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mono_core.errors import InputError
from service.schema import StrainRecord
from service.sources import Frame

__all__ = ["Pipeline", "PipelineSummary"]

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
        Frames processed per second of processing time (excludes decoding).
    reference : float or None
        The current reference length (mm in stereo, px in mono), once known.
    """

    mode: str
    frames: int
    counts: dict[str, int] = field(default_factory=dict)
    strain_min: float | None = None
    strain_max: float | None = None
    processing_fps: float = 0.0
    reference: float | None = None

    def describe(self) -> str:
        """One line for humans (strain in %)."""
        ok = self.counts.get("ok", 0)
        others = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()) if k != "ok")
        rng = ("no strain measured" if self.strain_min is None else
               f"strain {100 * self.strain_min:+.3f} % .. {100 * self.strain_max:+.3f} %")
        unit = "mm" if self.mode == "stereo" else "px"
        ref = f", reference {self.reference:.4f} {unit}" if self.reference is not None else ""
        return (f"{self.mode}: {self.frames} frames: ok {ok}" + (f", {others}" if others else "")
                + f"; {rng}{ref}; processing {self.processing_fps:.1f} frames/s")


def _f(value: Any) -> float | None:
    if value is None:
        return None
    v = float(value)
    return v if math.isfinite(v) else None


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
    reference_length_mm : float, optional
        Stereo: given reference length between the outermost tracked markers (mm) instead of tare frames.
    reference_length_px : float, optional
        Mono: given reference visible length (px) instead of tare frames.
    one_point : bool
        Mono: one-point tracking (first chosen marker fixed at its tare position, as in Martell et al.).
    markers : (int, int), optional
        Marker indices I, J (0-based along the suture) to track between; default: automatic.
    fps : float, optional
        Nominal frame rate (frames/s), only for the summary of a file source.

    Raises
    ------
    InputError
        Inconsistent options (e.g. a mm reference length in mono mode).
    """

    def __init__(self, *, rig: Any = None, tracker_config: Any = None, tare_frames: int = 10,
                 reference_length_mm: float | None = None, reference_length_px: float | None = None,
                 one_point: bool = False, markers: tuple[int, int] | None = None, fps: float | None = None) -> None:
        if isinstance(tare_frames, bool) or not isinstance(tare_frames, (int, np.integer)) or tare_frames < 1:
            raise InputError(f"tare_frames must be an integer >= 1, got {tare_frames!r}")
        for name, v in (("reference_length_mm", reference_length_mm), ("reference_length_px", reference_length_px)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive length, got {v!r}")
        if markers is not None:
            if (len(markers) != 2 or any(isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0
                                         for m in markers) or markers[0] == markers[1]):
                raise InputError(f"markers must be two different indices >= 0, got {markers!r}")
            markers = (int(markers[0]), int(markers[1]))
        self.mode = "mono" if rig is None else "stereo"
        if self.mode == "mono" and reference_length_mm is not None:
            raise InputError("reference_length_mm needs a calibrated rig (stereo); in mono mode the visible "
                             "length is in px: give reference_length_px")
        if self.mode == "stereo" and reference_length_px is not None:
            raise InputError("reference_length_px is for mono mode; in stereo give reference_length_mm")
        if self.mode == "stereo" and one_point:
            raise InputError("one_point is a mono tracking mode; stereo measures between tracked markers")
        from mono_core.tracker import SutureTracker, TrackerConfig

        if tracker_config is None:
            tracker_config = TrackerConfig(marker_indices=markers) if markers is not None else TrackerConfig()
        elif markers is not None and getattr(tracker_config, "marker_indices", None) not in (None, markers):
            raise InputError(f"markers {markers} disagree with tracker_config.marker_indices "
                             f"{tracker_config.marker_indices}")
        self.rig = rig
        self.tracker_config = tracker_config
        self.tare_frames = int(tare_frames)
        self.reference_length_mm = reference_length_mm
        self.reference_length_px = reference_length_px
        self.one_point = bool(one_point)
        self.markers = markers
        self.fps = fps
        self._left = SutureTracker(tracker_config)
        self._right = None
        if self.mode == "stereo":
            from stereo.estimator import StereoStrainEstimator

            self._right = SutureTracker(tracker_config)
            self._estimator = StereoStrainEstimator(rig, tare_frames=self.tare_frames,
                                                    reference_length_mm=reference_length_mm)
        else:
            self._mono_strain = _MonoStrain(tare_frames=self.tare_frames, reference_length_px=reference_length_px,
                                            one_point=self.one_point, markers=markers)
        self._counts: Counter[str] = Counter()
        self._strain_min: float | None = None
        self._strain_max: float | None = None
        self._busy_s = 0.0
        self._reference: float | None = reference_length_mm if self.mode == "stereo" else reference_length_px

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
            self._busy_s += time.perf_counter() - t0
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
            residual_px=_f(m.residual_px), **base)

    def _mono_record(self, obs: Any, base: dict) -> StrainRecord:
        markers = None
        if obs.markers_px is not None and len(obs.markers_px):
            q = np.asarray(obs.markers_px, dtype=np.float64)
            markers = q if np.all(np.isfinite(q)) else None
        if obs.status != "ok":
            return StrainRecord(status=obs.status, reason=obs.reason or "", markers_px=markers, **base)
        status, reason, strain, sigma = self._mono_strain.update(obs)
        ref = self._mono_strain.reference_px
        if ref is not None:
            self._reference = ref
        if status != "ok" or strain is None:
            return StrainRecord(status=status if status != "ok" else "lost",
                                reason=reason if status != "ok" else "no finite strain", markers_px=markers, **base)
        return StrainRecord(status="ok", reason=reason, strain=strain, strain_sigma=sigma, visible_strain=strain,
                            markers_px=markers, **base)

    # ------------------------------------------------------------------ summary
    def summary(self) -> PipelineSummary:
        """Counts per status, the strain range and the processing rate so far."""
        n = sum(self._counts.values())
        return PipelineSummary(mode=self.mode, frames=n, counts=dict(self._counts), strain_min=self._strain_min,
                               strain_max=self._strain_max,
                               processing_fps=n / self._busy_s if self._busy_s > 0 else 0.0,
                               reference=self._reference)


class _MonoStrain:
    """Visible strain of a mono observation: :class:`mono_core.strain.VisibleStrainMeter` (two- or one-point)."""

    def __init__(self, *, tare_frames: int, reference_length_px: float | None, one_point: bool,
                 markers: tuple[int, int] | None) -> None:
        from mono_core.strain import VisibleStrainMeter

        self._meter = VisibleStrainMeter(marker_ids=markers, one_point=one_point, tare_frames=tare_frames,
                                         reference_length_px=reference_length_px)
        self.reference_px: float | None = reference_length_px

    def tare(self) -> None:
        self._meter.retare()
        self.reference_px = self._meter.tare.reference_length

    def update(self, obs: Any) -> tuple[str, str, float | None, float | None]:
        res = self._meter.update(obs)
        self.reference_px = self._meter.tare.reference_length
        return res.status, res.reason or "", _f(res.strain), _f(res.strain_sigma)
