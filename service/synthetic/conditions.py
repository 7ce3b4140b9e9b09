"""Named adverse conditions of real surgical imaging, each a scenario with ground truth on the ``oblique`` motion.

=============  =========================================================================================
``occlusion``  an instrument shaft (5 mm, at ~0.65 of the suture's depth: closer to the cameras) enters, sweeps
               along the suture hiding 1-2 markers at a time (different ones in the two views) for ~2 s, and
               withdraws
``leave_view`` the suture slides sideways so that its first marker leaves the right view, then the left, and comes
               back; later its last marker leaves the left view (and nearly the right)
``glare``      a saturated specular highlight sliding back and forth along the thread (from the first frame, so
               through the tare too; 1.2 mm apart in the two views) and a glint on the wet tissue, with bloom
``motion_blur`` bursts of linear motion blur, 5-15 px, direction per burst (the same kernel in both views)
``defocus``    a pillbox blur of radius 2-6 px varying slowly (focus hunting)
``smoke``      drifting haze (cautery smoke): contrast down by up to ~70 %, light scattering
``exposure``   auto-exposure steps: gain 0.6-1.4 and gamma 0.8-1.25, each changing every 1-2 s over 4 frames
``compress``   low-quality MJPEG (``jpeg_quality`` 20): the video goes through a real MJPG encode (the writer, and
               :func:`service.synthetic.evaluate.run_condition`)
=============  =========================================================================================

The ground truth of every frame (:func:`service.synthetic.render.frame_truth`) carries which markers are visible
in each view, computed geometrically (band inside the image, not behind the instrument): ``n_visible_both``.
Events are placed in seconds on the full-length ``oblique`` run (14 s, 421 frames at 30 frames/s) after the tare;
on a shorter run (``n_frames``) they are compressed into its frames after the first 0.5 s.
Pixel sizes are given at the reference focal length (1100 px) and scale with the rig's.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .camera import SyntheticRig, transform
from .look import REFERENCE_FOCAL_PX, Look, apply_gamma
from .scene import Scenario, preset

__all__ = ["CONDITION_NAMES", "DEGRADED", "PARTIAL_VISIBILITY", "Condition", "condition_scenario"]

log = logging.getLogger(__name__)

CONDITION_NAMES = ("occlusion", "leave_view", "glare", "motion_blur", "defocus", "smoke", "exposure", "compress")
#: conditions that hide markers (goal: every frame with >= 3 markers visible in both views is ok)
PARTIAL_VISIBILITY = ("occlusion", "leave_view")
#: conditions that degrade the image of a fully visible thread (goal: coverage >= 90 %)
DEGRADED = ("glare", "motion_blur", "defocus", "smoke", "exposure", "compress")

_FULL_S = 14.0  # the oblique preset's duration


def _window(n: int, fps: float, start_s: float, end_s: float,
            short: tuple[float, float] | None = None) -> tuple[int, int]:
    """Frames [first, last) of an event placed at ``start_s .. end_s`` of the full run; on a shorter run, at the
    fractions ``short`` of its frames after 0.5 s (default: the same fractions of the full run)."""
    if n >= _FULL_S * fps:
        return int(round(start_s * fps)), int(round(end_s * fps))
    t0 = min(0.5 * fps, 0.25 * n)
    span = n - t0
    a, b = short if short is not None else (start_s / _FULL_S, end_s / _FULL_S)
    return int(round(t0 + span * a)), int(round(t0 + span * b))


def _px(sc: Scenario, view: str = "left") -> float:
    return getattr(sc.rig, view).fx_px / REFERENCE_FOCAL_PX


def _smooth(x: NDArray[np.float64] | float) -> Any:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class Condition:
    """A condition's hooks into the renderer (all no-ops here).

    Attributes
    ----------
    name : str
    jpeg_quality : int or None
        The video must go through an MJPG encode of this quality (``compress``).
    """

    name = "none"
    jpeg_quality: int | None = None

    def draw_scene(self, img: NDArray[np.float32], sc: Scenario, frame: int, view: str) -> None:
        """Draw in-scene objects (in front of the suture) into ``img`` (H, W, 3) float32, in place."""

    def optics(self, img: NDArray[np.float32], sc: Scenario, frame: int, view: str) -> None:
        """Optical and photometric effects on the whole image, in place (before the sensor noise)."""

    def hides(self, sc: Scenario, frame: int, view: str, q_px: NDArray[np.float64], margin_px: float
              ) -> NDArray[np.bool_]:
        """(M,) bool: which of the view's pixels ``q_px (M, 2)`` are hidden (within ``margin_px``)."""
        return np.zeros(len(q_px), dtype=bool)

    def active(self, frame: int) -> bool:
        """Whether the condition acts on ``frame`` (for reports)."""
        return True

    def describe(self) -> str:
        return self.name


# ------------------------------------------------------------------------------------------------ occlusion


class Instrument(Condition):
    """A cylindrical instrument shaft in front of the suture, sweeping along it (see the module docstring)."""

    name = "occlusion"

    def __init__(self, sc: Scenario, *, start_s: float = 3.0, end_s: float = 5.0, diameter_mm: float = 5.0,
                 depth_ratio: float = 0.65, tilt_deg: float = 25.0, beyond_mm: float = 9.0,
                 move_frames: int = 10) -> None:
        self.f0, self.f1 = _window(sc.n_frames, sc.fps, start_s, end_s, short=(0.3, 0.7))
        self.radius_mm = diameter_mm / 2.0
        self.depth_ratio = depth_ratio
        self.tilt = math.radians(tilt_deg)
        self.beyond_mm = beyond_mm
        self.move = max(int(move_frames * min(1.0, (self.f1 - self.f0) / 60.0)), 2)
        u0 = sc.spec.u_markers_mm[0] - 0.6 * sc.spec.spacing_mm
        u1 = sc.spec.u_markers_mm[-1] + 0.6 * sc.spec.spacing_mm
        self.u_sweep = (u0, u1)

    def active(self, frame: int) -> bool:
        return self.f0 - self.move <= frame < self.f1 + self.move

    def describe(self) -> str:
        return (f"occlusion: a {2 * self.radius_mm:g} mm shaft at {self.depth_ratio:g}x the suture depth, "
                f"frames {self.f0}-{self.f1}")

    def shaft_mm(self, sc: Scenario, frame: int) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(tip, axis) in the left camera frame (mm; ``axis`` from the handle to the tip), or None if absent."""
        if not self.active(frame):
            return None
        g = float(np.clip((frame - self.f0) / max(self.f1 - self.f0, 1), 0.0, 1.0))
        u_c = self.u_sweep[0] + (self.u_sweep[1] - self.u_sweep[0]) * g
        S = sc.material_points_mm(frame, np.array([u_c]))[0]
        C = 0.5 * sc.rig.T_left_right[:3, 3]
        view_dir = (S - C) / np.linalg.norm(S - C)
        n = np.cross(sc.direction[frame], view_dir)
        n /= np.linalg.norm(n)
        axis = n * math.cos(self.tilt) + view_dir * math.sin(self.tilt)
        X = C + (S - C) * self.depth_ratio
        # entering / withdrawing along its own axis
        out = max(self.f0 - frame, frame - self.f1 + 1, 0) / self.move
        tip = X + axis * (self.beyond_mm - 45.0 * _smooth(out))
        return tip, axis

    def _silhouette(self, sc: Scenario, frame: int, view: str):
        got = self.shaft_mm(sc, frame)
        if got is None:
            return None
        tip, axis = got
        cam = getattr(sc.rig, view)
        T = np.eye(4) if view == "left" else sc.rig.T_right_left
        s = np.linspace(0.0, 150.0, 121)
        p = transform(T, tip[None, :] - s[:, None] * axis[None, :])
        p = p[p[:, 2] > 6.0]
        if len(p) < 2:
            return None
        q = cam.project(p)
        r = cam.fx_px * self.radius_mm / p[:, 2]
        # the part near the image only (the rest of the shaft is far outside)
        W, H = cam.width_px, cam.height_px
        near = ((q[:, 0] > -r - 50) & (q[:, 0] < W + r + 50) & (q[:, 1] > -r - 50) & (q[:, 1] < H + r + 50))
        if not near.any():
            return None
        last = int(np.flatnonzero(near).max())
        q, r = q[: min(last + 2, len(q))], r[: min(last + 2, len(q))]
        if len(q) < 2:
            return None
        return q, r

    @staticmethod
    def _local(pix: NDArray[np.float64], c: NDArray[np.float64], r: NDArray[np.float64]):
        """For points ``pix (..., 2)``: (distance to the shaft's axis, local radius, signed across coordinate,
        arc along the axis from the tip), the projected axis taken as the straight line from the tip's image
        to the far end's (the renderer and the ground truth use the same silhouette)."""
        d = c[-1] - c[0]
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        t_s = (c - c[0]) @ d
        rel = pix - c[0]
        t = rel[..., 0] * d[0] + rel[..., 1] * d[1]
        across = rel[..., 1] * d[0] - rel[..., 0] * d[1]
        rad = np.interp(t, t_s, r)
        dist = np.where(t < 0, np.hypot(t, across), np.abs(across))
        return dist, rad, across, t

    def hides(self, sc, frame, view, q_px, margin_px):
        sil = self._silhouette(sc, frame, view)
        if sil is None:
            return np.zeros(len(q_px), dtype=bool)
        dist, rad, _, _ = self._local(np.asarray(q_px, np.float64), *sil)
        with np.errstate(invalid="ignore"):
            return dist < rad + margin_px

    def draw_scene(self, img, sc, frame, view):
        sil = self._silhouette(sc, frame, view)
        if sil is None:
            return
        c, r = sil
        H, W = img.shape[:2]
        lo = np.floor(np.nanmin(c - r[:, None], axis=0)).astype(int) - 2
        hi = np.ceil(np.nanmax(c + r[:, None], axis=0)).astype(int) + 3
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], W), min(hi[1], H)
        if x0 >= x1 or y0 >= y1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        pix = np.stack([xx, yy], axis=-1).astype(np.float64)
        dist, rad, across, t = self._local(pix, c, r)
        cov = np.clip(rad - dist + 0.5, 0.0, 1.0)
        sel = cov > 0
        if not sel.any():
            return
        ys, xs = np.nonzero(sel)
        cov, rad, across, t = cov[sel], rad[sel], across[sel], t[sel]
        x = np.clip(across / np.maximum(rad, 1e-6), -1, 1)
        shade = 0.35 + 0.75 * np.sqrt(np.maximum(1 - x * x, 0)) * (0.6 + 0.4 * (x + 1) / 2)
        base = np.array([78.0, 80.0, 84.0])  # stainless steel, BGR
        col = base[None, :] * shade[:, None]
        col += (230.0 * np.exp(-0.5 * ((x - 0.35) / 0.10) ** 2))[:, None]  # the shaft's own highlight
        sleeve = t > 6.0 * rad  # black insulation behind the metal tip
        col[sleeve] = (np.array([28.0, 28.0, 30.0])[None, :] * shade[sleeve, None]
                       + (120.0 * np.exp(-0.5 * ((x[sleeve] - 0.35) / 0.12) ** 2))[:, None])
        cv = cov[:, None].astype(np.float32)
        img[ys + y0, xs + x0] = img[ys + y0, xs + x0] * (1 - cv) + cv * col.astype(np.float32)


# ------------------------------------------------------------------------------------------------ leave_view


class LeaveView(Condition):
    """The suture slides out of the view(s) and back (the motion is in the scenario's anchor)."""

    name = "leave_view"

    def __init__(self, windows: tuple[tuple[int, int], ...], peaks_mm: tuple[float, ...]) -> None:
        self.windows = windows
        self.peaks_mm = peaks_mm

    def active(self, frame: int) -> bool:
        return any(a <= frame < b for a, b in self.windows)

    def describe(self) -> str:
        return "leave_view: " + ", ".join(f"frames {a}-{b} by {p:+.1f} mm"
                                          for (a, b), p in zip(self.windows, self.peaks_mm))


def _leave_view(sc: Scenario) -> Scenario:
    spec = sc.spec
    n, fps = sc.n_frames, sc.fps
    e_xy = sc.direction.copy()
    e_xy[:, 2] = 0.0
    e_xy /= np.linalg.norm(e_xy, axis=1, keepdims=True)
    cam = sc.rig.left
    W, H = cam.width_px, cam.height_px
    offsets = np.zeros(n)
    windows, peaks = [], []
    # episode 1: the first (near) marker leaves the right view, then the left, the second one nearly; episode 2:
    # the last marker leaves the left view (the right too, or nearly); both while the suture is not too oblique
    for (t0, t1), short, k, sign, view, frac in (((2.0, 4.5), (0.2, 0.55), 0, -1.0, "left", 0.5),
                                                  ((10.5, 13.0), (0.6, 0.95), spec.n_markers - 1, 1.0, "left", 0.5)):
        a, b = _window(n, fps, t0, t1, short)
        b = min(b, n)
        if b - a < 6:
            continue
        mid = (a + b) // 2
        c = getattr(sc.rig, view)
        T = np.eye(4) if view == "left" else sc.rig.T_right_left

        def edge(kk: int, mid=mid, sign=sign, c=c, T=T) -> float:  # this iteration's values, bound
            """The slide (mm) at which marker kk reaches the border of ``view``."""
            def inside(D: float) -> bool:
                p = sc.material_points_mm(mid, spec.u_markers_mm[kk: kk + 1])[0] + sign * D * e_xy[mid]
                q = c.project(transform(T, p[None, :]))[0]
                return bool(np.isfinite(q).all() and 0 <= q[0] <= W - 1 and 0 <= q[1] <= H - 1)

            lo, hi = 0.0, 120.0
            for _ in range(40):
                m = 0.5 * (lo + hi)
                lo, hi = (m, hi) if inside(m) else (lo, m)
            return hi

        d_k, d_next = edge(k), edge(k - int(sign))
        peak = d_k + frac * (d_next - d_k)
        f = np.arange(n)
        ramp = max((b - a) // 3, 2)
        prof = np.minimum(_smooth((f - a) / ramp), _smooth((b - f) / ramp)) * ((f >= a) & (f < b))
        offsets += sign * peak * prof
        windows.append((a, b))
        peaks.append(sign * peak)
    anchor = sc.anchor_mm + offsets[:, None] * e_xy
    return sc.with_(anchor_mm=anchor, condition=LeaveView(tuple(windows), tuple(peaks)))


# ------------------------------------------------------------------------------------------------ glare


class Glare(Condition):
    """A saturated highlight sliding along the thread, a glint on the tissue, bloom around both."""

    name = "glare"

    def __init__(self, sc: Scenario, *, period_s: float = 4.0, length_mm: float = 2.5,
                 view_shift_mm: float = 1.2, bloom_px: float = 9.0, glint: float = 0.8, seed: int = 0) -> None:
        self.period_s = period_s
        self.glint = glint
        self.length_mm = length_mm
        self.view_shift_mm = view_shift_mm
        self.bloom_px = bloom_px
        rng = np.random.default_rng([seed, 6011])
        self.phase = float(rng.uniform(0, 2 * math.pi))
        self.glint_phase = float(rng.uniform(0, 2 * math.pi))

    def describe(self) -> str:
        return (f"glare: a {self.length_mm:g} mm saturated highlight sliding along the thread, "
                f"bloom {self.bloom_px:g} px")

    def _u(self, sc: Scenario, frame: int, view: str) -> float:
        span = sc.spec.u_markers_mm[-1] - sc.spec.u_markers_mm[0]
        t = sc.t_s(frame)
        u = sc.spec.u_markers_mm[0] + span * (0.5 + 0.55 * math.sin(2 * math.pi * t / self.period_s + self.phase))
        return u + (self.view_shift_mm if view == "right" else 0.0)

    def draw_scene(self, img, sc, frame, view):
        cam = getattr(sc.rig, view)
        T = np.eye(4) if view == "left" else sc.rig.T_right_left
        H, W = img.shape[:2]
        px = _px(sc, view)
        u_h = self._u(sc, frame, view)
        u = u_h + np.linspace(-0.5, 0.5, 21) * self.length_mm
        p = transform(T, sc.material_points_mm(frame, u))
        q = cam.project(p)
        r = 0.5 * sc.spec.diameter_mm * cam.fx_px / p[:, 2]
        # a glint on the wet tissue drifting across the suture region
        t = sc.t_s(frame)
        mid = cam.project(transform(T, sc.material_points_mm(frame, np.array([20.0]))))[0]
        g_c = mid + 160 * px * np.array([math.cos(0.7 * t + self.glint_phase), math.sin(0.45 * t)])
        pad = int(4 * self.bloom_px * px) + 8
        pts = np.vstack([q, g_c[None, :]])
        ok = np.isfinite(pts).all(axis=1)
        if not ok.any():
            return
        x0, y0 = (np.floor(pts[ok].min(0)).astype(int) - pad).clip(0)
        x1, y1 = np.ceil(pts[ok].max(0)).astype(int) + pad
        x1, y1 = min(x1, W), min(y1, H)
        if x0 >= x1 or y0 >= y1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        m = np.zeros_like(xx)
        for k in range(len(q)):
            if not np.isfinite(q[k]).all():
                continue
            taper = 1.0 - (2.0 * k / (len(q) - 1) - 1.0) ** 2
            s = max(0.55 * r[k], 0.6)
            m += np.float32(taper) * np.exp(-((xx - q[k, 0]) ** 2 + (yy - q[k, 1]) ** 2) / np.float32(2 * s * s))
        s_g = 6.0 * px
        m += self.glint * np.exp(-((xx - g_c[0]) ** 2 + (yy - g_c[1]) ** 2) / np.float32(2 * s_g * s_g))
        m = np.minimum(m, 1.5)
        bloom = cv2.GaussianBlur(m, (0, 0), self.bloom_px * px)
        add = 450.0 * m + 260.0 * bloom
        img[y0:y1, x0:x1] += add[..., None]


# ------------------------------------------------------------------------------------------------ optics


def _line_kernel(length_px: float, angle_rad: float) -> NDArray[np.float32]:
    """A normalised linear motion-blur kernel of ``length_px`` (anti-aliased, supersampled 8x)."""
    size = 2 * int(math.ceil(length_px / 2.0)) + 3
    ss = 8
    canvas = np.zeros((size * ss, size * ss), np.float32)
    c = (size * ss - 1) / 2.0
    dx, dy = 0.5 * length_px * ss * math.cos(angle_rad), 0.5 * length_px * ss * math.sin(angle_rad)
    cv2.line(canvas, (int(round((c - dx) * 16)), int(round((c - dy) * 16))),
             (int(round((c + dx) * 16)), int(round((c + dy) * 16))), 1.0, ss, cv2.LINE_AA, shift=4)
    k = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)
    return k / k.sum()


def _disc_kernel(radius_px: float) -> NDArray[np.float32]:
    """A normalised pillbox (defocus) kernel of ``radius_px``, anti-aliased."""
    size = 2 * int(math.ceil(radius_px)) + 3
    c = (size - 1) / 2.0
    ss = 8
    g = (np.arange(size * ss) + 0.5) / ss - 0.5
    yy, xx = np.meshgrid(g, g, indexing="ij")
    inside = ((xx - c) ** 2 + (yy - c) ** 2 <= radius_px ** 2).astype(np.float32)
    k = inside.reshape(size, ss, size, ss).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


class MotionBlur(Condition):
    """Bursts of linear motion blur (camera shake), 5-15 px, one direction per burst, both views alike."""

    name = "motion_blur"

    def __init__(self, sc: Scenario, *, lengths_px: tuple[float, float] = (5.0, 15.0), seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 5003])
        n = sc.n_frames
        self.length = np.zeros(n)
        self.angle = np.zeros(n)
        f = _window(n, sc.fps, 0.0, 0.0)[0] + max(int(0.1 * sc.fps), 2)
        short = n < _FULL_S * sc.fps
        while f < n:
            dur = int(rng.integers(8, 20) if short else rng.integers(15, 45))
            gap = int(rng.integers(3, 8) if short else rng.integers(6, 20))
            k = np.arange(f, min(f + dur, n))
            x = (k - f + 0.5) / dur
            peak = rng.uniform(*lengths_px)
            lo = lengths_px[0]
            self.length[k] = lo + (peak - lo) * np.sin(math.pi * x)  # the camera accelerates and stops
            self.angle[k] = rng.uniform(0, math.pi) + 0.2 * (x - 0.5)
            f += dur + gap
        self.lengths_px = lengths_px

    def active(self, frame: int) -> bool:
        return self.length[frame] > 0

    def describe(self) -> str:
        on = np.count_nonzero(self.length)
        return (f"motion_blur: bursts of {self.lengths_px[0]:g}-{self.lengths_px[1]:g} px linear blur, "
                f"{on}/{len(self.length)} frames")

    def optics(self, img, sc, frame, view):
        L = self.length[frame] * _px(sc, view)
        if L <= 0:
            return
        k = _line_kernel(L, self.angle[frame])
        cv2.filter2D(img, -1, k, dst=img, borderType=cv2.BORDER_REFLECT)


class Defocus(Condition):
    """A pillbox defocus blur of radius 2-6 px varying slowly (the right view 8 % different)."""

    name = "defocus"

    def __init__(self, sc: Scenario, *, radius_px: tuple[float, float] = (2.0, 6.0), period_s: float = 5.0) -> None:
        t = np.arange(sc.n_frames) / sc.fps
        if sc.n_frames < _FULL_S * sc.fps:
            period_s = max(sc.n_frames / sc.fps / 1.5, 0.5)
        lo, hi = radius_px
        self.radius = lo + (hi - lo) * 0.5 * (1 - np.cos(2 * math.pi * t / period_s))
        self.radius_px = radius_px

    def describe(self) -> str:
        return f"defocus: pillbox radius {self.radius_px[0]:g}-{self.radius_px[1]:g} px"

    def optics(self, img, sc, frame, view):
        r = self.radius[frame] * _px(sc, view) * (1.08 if view == "right" else 1.0)
        if r < 0.5:
            return
        cv2.filter2D(img, -1, _disc_kernel(r), dst=img, borderType=cv2.BORDER_REFLECT)


class Smoke(Condition):
    """Drifting haze: ``I (1 - a) + a haze`` with ``a`` a low-frequency field that drifts and varies in density,
    plus the scattering blur of the smoke."""

    name = "smoke"

    def __init__(self, sc: Scenario, *, max_alpha: float = 0.7, seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 4441])
        self.field = rng.random((24, 30)).astype(np.float32)
        h, w = self.field.shape  # a periodic blur (the field wraps around as it drifts)
        self.field = cv2.GaussianBlur(np.tile(self.field, (3, 3)), (0, 0), 1.2)[h:2 * h, w:2 * w].copy()
        self.field = (self.field - self.field.min()) / (self.field.max() - self.field.min())
        n = sc.n_frames
        t = np.arange(n) / sc.fps
        a, _ = _window(n, sc.fps, 0.0, 0.0)
        ramp = np.clip((np.arange(n) - a) / max(0.6 * sc.fps if n >= _FULL_S * sc.fps else 0.15 * n, 1), 0, 1)
        self.density = max_alpha * ramp * (0.65 + 0.35 * np.sin(2 * math.pi * t / 3.7 + rng.uniform(0, 6.3)))
        self.velocity = rng.uniform(-0.5, 0.5, 2) + np.array([0.6, 0.2])  # field cells per second
        self.max_alpha = max_alpha
        self.haze = np.array([205.0, 208.0, 218.0], np.float32)

    def describe(self) -> str:
        return f"smoke: drifting haze, density up to {self.max_alpha:g}"

    def optics(self, img, sc, frame, view):
        d = float(self.density[frame])
        if d <= 0:
            return
        H, W = img.shape[:2]
        t = sc.t_s(frame)
        shift = self.velocity * t + (np.array([0.35, 0.0]) if view == "right" else 0.0)  # smoke parallax
        M = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32)
        f = cv2.warpAffine(self.field, M, (self.field.shape[1], self.field.shape[0]), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_WRAP)
        f = cv2.resize(f, (W, H), interpolation=cv2.INTER_CUBIC)
        alpha = np.clip(d * (0.45 + 0.9 * f), 0.0, 0.9)[..., None]
        s = (0.5 + 2.0 * d) * _px(sc, view)
        blurred = cv2.GaussianBlur(img, (0, 0), s)
        img[:] = blurred * (1 - alpha) + alpha * self.haze


class Exposure(Condition):
    """Auto-exposure steps: a gain in 0.6-1.4 and a gamma in 0.8-1.25, each piecewise constant, changing
    every 1-2 s over 4 frames (both views alike to 1 %)."""

    name = "exposure"

    def __init__(self, sc: Scenario, *, gains: tuple[float, float] = (0.6, 1.4),
                 gammas: tuple[float, float] = (0.8, 1.25), seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 3331])
        n = sc.n_frames
        short = n < _FULL_S * sc.fps
        start = _window(n, sc.fps, 0.0, 0.0)[0]

        def steps(lo: float, hi: float, first: int) -> NDArray[np.float64]:
            out = np.ones(n)
            f, level = first, 1.0
            while f < n:
                new = float(rng.uniform(lo, hi))
                k = np.arange(f, n)
                out[k] = level + (new - level) * np.clip((k - f + 1) / 4.0, 0, 1)
                level = new
                f += int(rng.integers(6, 14) if short else rng.integers(30, 60))
            return out

        self.gain = steps(*gains, start)
        self.gamma = steps(*gammas, start + (3 if short else 15))
        self.gains, self.gammas = gains, gammas

    def describe(self) -> str:
        return (f"exposure: gain steps {self.gains[0]:g}-{self.gains[1]:g}, gamma {self.gammas[0]:g}-"
                f"{self.gammas[1]:g}")

    def optics(self, img, sc, frame, view):
        g = self.gain[frame] * (1.01 if view == "right" else 1.0)
        img *= np.float32(g)
        gm = self.gamma[frame]
        if gm != 1.0:
            np.clip(img, 0, 255, out=img)
            apply_gamma(img, gm)


class Compress(Condition):
    """Low-quality MJPEG: no change to the rendered image; the video goes through an MJPG encode."""

    name = "compress"

    def __init__(self, quality: int = 20) -> None:
        self.jpeg_quality = int(quality)

    def describe(self) -> str:
        return f"compress: MJPEG quality {self.jpeg_quality}"


# ------------------------------------------------------------------------------------------------ builder


def condition_scenario(name: str, *, seed: int = 0, n_frames: int | None = None, rig: SyntheticRig | None = None,
                       look: Look | None = None, fps: float = 30.0, **overrides: Any) -> Scenario:
    """The ``oblique`` scenario under condition ``name`` (one of :data:`CONDITION_NAMES`).

    Parameters
    ----------
    seed : int
        The scene's seed (noise, texture) and the condition's (bursts, steps, phases).
    n_frames : int, optional
        Shorter (or longer) than the preset's 421 frames; events are compressed into a shorter run.
    rig : SyntheticRig, optional
        Default ``SyntheticRig.endoscope()``.
    look : Look, optional
        Default: the default look.
    **overrides
        As :func:`service.synthetic.scene.preset`.
    """
    if name not in CONDITION_NAMES:
        raise InputError(f"unknown condition {name!r}; choose one of {', '.join(CONDITION_NAMES)}")
    sc = preset("oblique", rig=rig, fps=fps, n_frames=n_frames, seed=seed, look=look, **overrides)
    if name == "leave_view":
        return _leave_view(sc)
    cond: Condition
    if name == "occlusion":
        cond = Instrument(sc)
    elif name == "glare":
        cond = Glare(sc, seed=seed)
    elif name == "motion_blur":
        cond = MotionBlur(sc, seed=seed)
    elif name == "defocus":
        cond = Defocus(sc)
    elif name == "smoke":
        cond = Smoke(sc, seed=seed)
    elif name == "exposure":
        cond = Exposure(sc, seed=seed)
    else:
        cond = Compress()
    return sc.with_(condition=cond)
