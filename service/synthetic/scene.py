"""The synthetic marked suture, its motion and loading, and the scenario presets.

A suture is a thread of ``diameter_mm`` with dark markers of ``marker_length_mm`` every ``spacing_mm``. Material
coordinate ``u_mm`` runs along the unstretched thread; marker k is centred at ``u = k * spacing_mm``. At strain s
the material point u sits at ``anchor_mm + (1 + s) (u - u_anchor_mm) e + sag(u) g`` (left camera frame, mm), with
``e`` the unit direction and ``g`` the sag direction. One end fixed: the anchor is the thread's first end;
two-point: the anchor is the middle of the marked span and both ends move.
Frames and units: ``docs/conventions.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .camera import SyntheticRig


@dataclass(frozen=True)
class SutureSpec:
    """Geometry and colours of the marked suture (colours are BGR, 0-255)."""

    n_markers: int = 5
    spacing_mm: float = 10.0
    marker_length_mm: float = 1.5
    diameter_mm: float = 0.35
    margin_mm: float = 8.0  # thread beyond the first and last marker centres
    thread_bgr: tuple[float, float, float] = (175.0, 95.0, 45.0)  # blue-violet polypropylene
    marker_bgr: tuple[float, float, float] = (40.0, 30.0, 25.0)

    def __post_init__(self) -> None:
        if self.n_markers < 2:
            raise InputError(f"SutureSpec.n_markers must be >= 2, got {self.n_markers}")
        for name in ("spacing_mm", "marker_length_mm", "diameter_mm"):
            if not getattr(self, name) > 0:
                raise InputError(f"SutureSpec.{name} must be > 0, got {getattr(self, name)}")
        if self.marker_length_mm >= self.spacing_mm:
            raise InputError("SutureSpec.marker_length_mm must be shorter than spacing_mm")

    @property
    def u_markers_mm(self) -> NDArray[np.float64]:
        """(n_markers,) material coordinates of the marker centres, mm."""
        return np.arange(self.n_markers) * self.spacing_mm

    @property
    def u_range_mm(self) -> tuple[float, float]:
        """Material coordinates of the two ends of the thread."""
        return -self.margin_mm, (self.n_markers - 1) * self.spacing_mm + self.margin_mm


@dataclass(frozen=True)
class Occluder:
    """A grey disc (an instrument tip) drawn over a view for a range of frames."""

    first_frame: int
    last_frame: int
    center_px: tuple[float, float]
    radius_px: float
    views: tuple[str, ...] = ("left", "right")
    bgr: tuple[float, float, float] = (150.0, 150.0, 155.0)


@dataclass(frozen=True)
class Scenario:
    """A scene: a rig, a suture and per-frame pose/strain trajectories (arrays of length ``n_frames``).

    Attributes
    ----------
    strain : (n_frames,) float
        Applied (true) strain, a fraction.
    anchor_mm : (n_frames, 3) float
        Position of the anchor material point, left camera frame, mm.
    direction : (n_frames, 3) float
        Unit direction of the thread, left camera frame.
    u_anchor_mm : float
        Material coordinate of the anchor.
    """

    name: str
    rig: SyntheticRig
    spec: SutureSpec
    fps: float
    strain: NDArray[np.float64] = field(repr=False)
    anchor_mm: NDArray[np.float64] = field(repr=False)
    direction: NDArray[np.float64] = field(repr=False)
    u_anchor_mm: float = 0.0
    clamped: bool = False  # the thread is clamped at the anchor: material below it does not stretch
    sag_mm: float = 0.0
    sag_direction: tuple[float, float, float] = (0.0, 1.0, 0.0)
    noise_grey: float = 2.0
    blur_sigma_px: float = 0.8
    flicker: float = 0.01
    vessels: int = 6
    highlights: int = 12
    background_depth_mm: float = 75.0
    occluders: tuple[Occluder, ...] = ()
    seed: int = 0
    look: Any = None  # a service.synthetic.look.Look (None: the default look)
    condition: Any = None  # a service.synthetic.conditions.Condition (instrument, blur, haze, ...), or None

    def __post_init__(self) -> None:
        n = len(self.strain)
        if n < 1:
            raise InputError("Scenario needs at least one frame")
        if self.anchor_mm.shape != (n, 3) or self.direction.shape != (n, 3):
            raise InputError("Scenario.anchor_mm and .direction must be (n_frames, 3)")
        if not self.fps > 0:
            raise InputError(f"Scenario.fps must be > 0, got {self.fps}")
        if self.noise_grey < 0 or self.blur_sigma_px <= 0:
            raise InputError("Scenario.noise_grey must be >= 0 and blur_sigma_px > 0")

    @property
    def n_frames(self) -> int:
        return len(self.strain)

    def t_s(self, frame: int) -> float:
        """Time of a frame, s (frame 0 at t = 0)."""
        return frame / self.fps

    def material_points_mm(self, frame: int, u_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """3D positions (left camera frame, mm) of material points ``u_mm (M,)`` at ``frame``: ``(M, 3)``."""
        u = np.asarray(u_mm, dtype=np.float64)
        e = self.direction[frame]
        du = u - self.u_anchor_mm
        stretch = 1.0 + self.strain[frame]
        if self.clamped:
            stretch = np.where(du > 0, stretch, 1.0)
        p = self.anchor_mm[frame] + np.outer(stretch * du, e)
        if self.sag_mm:
            u0, u1 = self.spec.u_range_mm
            w = (u - u0) / (u1 - u0)
            g = np.asarray(self.sag_direction, dtype=np.float64)
            g = g - e * (g @ e)
            g /= np.linalg.norm(g)
            p = p + np.outer(4.0 * self.sag_mm * w * (1.0 - w), g)
        return p

    def markers_mm(self, frame: int) -> NDArray[np.float64]:
        """(n_markers, 3) marker centres, left camera frame, mm."""
        return self.material_points_mm(frame, self.spec.u_markers_mm)

    def angle_deg(self, frame: int) -> float:
        """Angle between the suture (its outer-marker chord) and the left image plane, degrees."""
        m = self.markers_mm(frame)
        d = m[-1] - m[0]
        return math.degrees(math.asin(min(1.0, abs(d[2]) / np.linalg.norm(d))))

    def with_(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return replace(self, **changes)


# --------------------------------------------------------------------------------------------------- profiles


def trapezoid_profile(
    levels: tuple[float, ...], *, rate_per_s: float, hold_s: float, fps: float, lead_s: float
) -> NDArray[np.float64]:
    """Strain vs frame: ``lead_s`` at zero (the tare), then for each level ramp up at ``rate_per_s``
    (fraction per second), hold ``hold_s``, ramp down, hold ``hold_s`` at zero."""
    knots_t, knots_s = [0.0, lead_s], [0.0, 0.0]
    t = lead_s
    for level in levels:
        ramp = level / rate_per_s
        for dt, s in ((ramp, level), (hold_s, level), (ramp, 0.0), (hold_s, 0.0)):
            t += dt
            knots_t.append(t)
            knots_s.append(s)
    n = int(math.floor(t * fps)) + 1
    return np.interp(np.arange(n) / fps, knots_t, knots_s)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _truncate(n_frames: int | None, *arrays: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    if n_frames is None:
        return list(arrays)
    if n_frames < 1:
        raise InputError(f"n_frames must be >= 1, got {n_frames}")
    n = len(arrays[0])
    idx = np.minimum(np.arange(n_frames), n - 1)  # longer than the profile: hold the last state
    return [a[idx] for a in arrays]


# --------------------------------------------------------------------------------------------------- presets


def _paper(*, rig: SyntheticRig | None, spec: SutureSpec, fps: float, n_frames: int | None,
           hold_s: float = 2.0, levels: tuple[float, ...] = (0.001, 0.002, 0.003, 0.004, 0.0045),
           rate_per_s: float = 0.002, depth_mm: float = 60.0, inplane_deg: float = 3.0, **kw: Any) -> Scenario:
    """The seed paper's loading test: a still suture perpendicular to the camera axis, one end fixed,
    trapezoidal strain cycles of 0.1 .. 0.45 % at 0.2 %/s with holds. The thread is clamped at marker 0
    (it does not move; the thread before it is not loaded), as one-point tracking assumes."""
    rig = rig or SyntheticRig.endoscope()
    strain = trapezoid_profile(levels, rate_per_s=rate_per_s, hold_s=hold_s, fps=fps, lead_s=1.0)
    n = len(strain)
    a = math.radians(inplane_deg)
    e = np.array([math.cos(a), math.sin(a), 0.0])
    u0, u1 = spec.u_range_mm
    span = (spec.n_markers - 1) * spec.spacing_mm
    # the markers' span centred on the optical axis; the thread's first end is the fixed clamp
    anchor = np.array([0.0, 0.0, depth_mm]) - (span / 2.0) * e  # marker 0; the span centred on the axis
    strain, anchor_mm, direction = _truncate(n_frames, strain, np.tile(anchor, (n, 1)), np.tile(e, (n, 1)))
    return Scenario("paper", rig, spec, fps, strain, anchor_mm, direction, u_anchor_mm=0.0, clamped=True, **kw)


def _oblique(*, rig: SyntheticRig | None, spec: SutureSpec, fps: float, n_frames: int | None,
             hold_s: float = 1.0, levels: tuple[float, ...] = (0.005, 0.01, 0.02), rate_per_s: float = 0.01,
             angle_range_deg: tuple[float, float] = (15.0, 55.0), depth_range_mm: tuple[float, float] = (55.0, 70.0),
             translation_mm: float = 5.0, azimuth_deg: float = 35.0, **kw: Any) -> Scenario:
    """A suture translating (+-``translation_mm``) and rotating out of the image plane (15 -> 55 -> 15 deg),
    depth 55-70 mm, strain trapezoids to 0.5 / 1 / 2 %, both ends moving (two-point).

    ``azimuth_deg`` is the suture's direction in the image (0 = along the epipolar lines of the horizontal
    baseline, the worst case for stereo: depth then rests on the along-suture marker positions alone; 35 by
    default, a generic diagonal)."""
    rig = rig or SyntheticRig.endoscope()
    strain = trapezoid_profile(levels, rate_per_s=rate_per_s, hold_s=hold_s, fps=fps, lead_s=1.0)
    n = len(strain)
    ph = np.arange(n) / max(n - 1, 1)  # 0..1 over the sequence
    a0, a1 = map(math.radians, angle_range_deg)
    angle = a0 + (a1 - a0) * 0.5 * (1.0 - np.cos(2.0 * math.pi * ph))
    az = math.radians(azimuth_deg)
    e = np.stack([np.cos(angle) * math.cos(az), np.cos(angle) * math.sin(az), np.sin(angle)], axis=-1)
    z0, z1 = depth_range_mm
    depth = z0 + (z1 - z0) * 0.5 * (1.0 - np.cos(2.0 * math.pi * 1.5 * ph))
    tx = translation_mm * np.sin(2.0 * math.pi * 1.0 * ph)
    ty = translation_mm * 0.6 * np.sin(2.0 * math.pi * 0.7 * ph + 0.5)
    # the left camera sees the middle of the suture near its axis (a little towards the right camera)
    centre = np.stack([tx + rig.baseline_mm / 2.0, ty, depth], axis=-1)
    u_mid = (spec.n_markers - 1) * spec.spacing_mm / 2.0
    strain, anchor_mm, direction = _truncate(n_frames, strain, centre, _unit(e))
    return Scenario("oblique", rig, spec, fps, strain, anchor_mm, direction, u_anchor_mm=u_mid, **kw)


def _rigid(*, rig: SyntheticRig | None, spec: SutureSpec, fps: float, n_frames: int | None,
           duration_s: float = 6.0, translation_mm: float = 10.0, rotation_deg: float = 30.0,
           depth_range_mm: tuple[float, float] = (50.0, 70.0), azimuth_deg: float = -30.0, **kw: Any) -> Scenario:
    """Zero strain under rigid motion: ``translation_mm`` of translation, ``rotation_deg`` of out-of-plane
    rotation (15 -> 45 deg) and a depth change over ``depth_range_mm``."""
    rig = rig or SyntheticRig.endoscope()
    n = int(duration_s * fps) + 1
    ph = np.arange(n) / max(n - 1, 1)
    s = 0.5 * (1.0 - np.cos(math.pi * ph))  # 0 -> 1 smoothly
    angle = np.radians(15.0 + rotation_deg * s)
    az = math.radians(azimuth_deg)
    e = np.stack([np.cos(angle) * math.cos(az), np.cos(angle) * math.sin(az), np.sin(angle)], axis=-1)
    z0, z1 = depth_range_mm
    centre = np.stack([rig.baseline_mm / 2 - translation_mm / 2 + translation_mm * s, 0.3 * translation_mm * s,
                       z0 + (z1 - z0) * s], axis=-1)
    u_mid = (spec.n_markers - 1) * spec.spacing_mm / 2.0
    strain, anchor_mm, direction = _truncate(n_frames, np.zeros(n), centre, _unit(e))
    return Scenario("rigid", rig, spec, fps, strain, anchor_mm, direction, u_anchor_mm=u_mid, **kw)


def _still(*, rig: SyntheticRig | None, spec: SutureSpec, fps: float, n_frames: int | None,
           angle_deg: float = 30.0, depth_mm: float = 60.0, azimuth_deg: float = 30.0, **kw: Any) -> Scenario:
    """A still, unstrained suture (the noise floor), ``angle_deg`` out of the image plane."""
    rig = rig or SyntheticRig.endoscope()
    n = n_frames or int(3 * fps)
    a, az = math.radians(angle_deg), math.radians(azimuth_deg)
    e = np.array([math.cos(a) * math.cos(az), math.cos(a) * math.sin(az), math.sin(a)])
    centre = np.array([rig.baseline_mm / 2.0, 0.0, depth_mm])
    u_mid = (spec.n_markers - 1) * spec.spacing_mm / 2.0
    return Scenario("still", rig, spec, fps, np.zeros(n), np.tile(centre, (n, 1)), np.tile(_unit(e), (n, 1)),
                    u_anchor_mm=u_mid, **kw)


def _curved(**kw: Any) -> Scenario:
    """A curved suture (bow, S, bent around an edge): :func:`service.synthetic.curved.curved_preset`."""
    from .curved import curved_preset  # imports this module: not at the top
    return curved_preset(**kw)


_PRESETS = {"paper": _paper, "oblique": _oblique, "rigid": _rigid, "still": _still, "curved": _curved}
PRESET_NAMES = tuple(_PRESETS)

_SPEC_FIELDS = {f for f in SutureSpec.__dataclass_fields__}


def preset(name: str, *, rig: SyntheticRig | None = None, fps: float = 30.0, n_frames: int | None = None,
           **overrides: Any) -> Scenario:
    """A named scenario: ``paper``, ``oblique``, ``rigid``, ``still`` or ``curved`` (``shape="bow"``, ``"s"``,
    ``"edge"``: :mod:`service.synthetic.curved`).

    Parameters
    ----------
    name : str
    rig : SyntheticRig, optional
        Default: ``SyntheticRig.endoscope()`` (1280x1024 per eye, f 1100 px, 5.5 mm baseline).
    fps : float
    n_frames : int, optional
        Truncate (or extend by holding the last state) the preset's sequence.
    **overrides
        ``SutureSpec`` fields (``n_markers``, ``spacing_mm``, ``diameter_mm``, ...), ``Scenario`` rendering fields
        (``noise_grey``, ``blur_sigma_px``, ``flicker``, ``vessels``, ``highlights``, ``sag_mm``, ``occluders``,
        ``seed``) and preset parameters (e.g. ``hold_s``, ``levels``, ``angle_deg``, ``depth_mm``).
    """
    if name not in _PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of {', '.join(PRESET_NAMES)}")
    spec_kw = {k: overrides.pop(k) for k in list(overrides) if k in _SPEC_FIELDS}
    spec = SutureSpec(**spec_kw)
    try:
        return _PRESETS[name](rig=rig, spec=spec, fps=fps, n_frames=n_frames, **overrides)
    except TypeError as exc:
        raise InputError(f"bad option for preset {name!r}: {exc}") from None
