"""Rendering the synthetic scene: tissue background, the marked suture, optics blur, noise, gain flicker.

The suture is rendered analytically, not rasterised: for every pixel near the projected thread the foot point on
the projected centre line gives the distance ``d`` across and the arc length ``a`` along the thread; the thread's
box profile across (its projected diameter) and each marker's box profile along (the projections of its exact 3D
ends) are convolved in closed form with a Gaussian of variance ``blur_sigma_px**2 + 1/12`` (the optics blur and
the pixel's area). Every kernel is symmetric, so a marker's intensity centroid lands on the projection of its
centre exactly (to the perspective asymmetry of the marker itself, ~1e-3 px for a fronto-parallel one).
"""

from __future__ import annotations

import logging
import math
import weakref
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.special import ndtr

from mono_core.errors import InputError

from .camera import Camera, transform
from .look import REFERENCE_FOCAL_PX, Look, render_tissue
from .scene import Scenario

log = logging.getLogger(__name__)

VIEWS = ("left", "right")


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one frame (left camera frame, mm; pixels per view, px).

    Attributes
    ----------
    frame : int
    t_s : float
    strain : float
        Applied strain, a fraction.
    markers_mm : (N, 3) float
    markers_px_left, markers_px_right : (N, 2) float
        Projections of the marker centres (NaN behind a camera).
    angle_deg : float
        Angle between the suture and the left image plane.
    length_mm : float
        3D distance between the outermost marker centres.
    """

    frame: int
    t_s: float
    strain: float
    markers_mm: NDArray[np.float64]
    markers_px_left: NDArray[np.float64]
    markers_px_right: NDArray[np.float64]
    angle_deg: float
    length_mm: float
    visible_left: NDArray[np.bool_] | None = None
    visible_right: NDArray[np.bool_] | None = None

    @property
    def n_visible_both(self) -> int:
        """Markers whose whole band is in the image and unoccluded in BOTH views."""
        if self.visible_left is None or self.visible_right is None:
            return len(self.markers_mm)
        return int(np.count_nonzero(self.visible_left & self.visible_right))

    def to_dict(self) -> dict:
        """A JSON-ready dict (schema ``suture_strain/truth/v1``)."""
        def rows(a: NDArray[np.float64]) -> list:
            return [[None if not np.isfinite(v) else round(float(v), 6) for v in r] for r in a]
        return {
            "schema": "suture_strain/truth/v1",
            "frame": self.frame,
            "t_s": round(self.t_s, 9),
            "strain": float(self.strain),
            "markers_mm": rows(self.markers_mm),
            "markers_px_left": rows(self.markers_px_left),
            "markers_px_right": rows(self.markers_px_right),
            "angle_deg": float(self.angle_deg),
            "length_mm": float(self.length_mm),
            "visible_left": None if self.visible_left is None else [bool(v) for v in self.visible_left],
            "visible_right": None if self.visible_right is None else [bool(v) for v in self.visible_right],
            "n_visible_both": self.n_visible_both,
        }


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered stereo frame: ``left``/``right`` (H, W, 3) uint8 BGR (``right`` None if not rendered)."""

    left: NDArray[np.uint8]
    right: NDArray[np.uint8] | None
    truth: FrameTruth


#: a marker counts as visible when every point of its band is this far (px at the reference focal length)
#: inside the image and outside every occluder
VISIBILITY_MARGIN_PX = 3.0


def marker_visibility(sc: Scenario, frame: int, view: str) -> NDArray[np.bool_]:
    """(n_markers,) bool: the whole band of each marker (9 points along it) projects inside ``view`` at least
    :data:`VISIBILITY_MARGIN_PX` from the border and from every occluder (discs, a condition's instrument)."""
    cam = getattr(sc.rig, view)
    T = np.eye(4) if view == "left" else sc.rig.T_right_left
    spec = sc.spec
    off = np.linspace(-0.5, 0.5, 9) * spec.marker_length_mm
    u = (spec.u_markers_mm[:, None] + off[None, :]).ravel()
    p = transform(T, sc.material_points_mm(frame, u))
    q = cam.project(p)
    margin = VISIBILITY_MARGIN_PX * _px_scale(cam)
    W, H = cam.width_px, cam.height_px
    inside = (np.isfinite(q).all(axis=1) & (q[:, 0] >= margin) & (q[:, 0] <= W - 1 - margin)
              & (q[:, 1] >= margin) & (q[:, 1] <= H - 1 - margin))
    for oc in sc.occluders:
        if oc.first_frame <= frame <= oc.last_frame and view in oc.views:
            with np.errstate(invalid="ignore"):
                inside &= ~(np.hypot(q[:, 0] - oc.center_px[0], q[:, 1] - oc.center_px[1]) < oc.radius_px + margin)
    cond = getattr(sc, "condition", None)
    if cond is not None:
        inside &= ~cond.hides(sc, frame, view, q, margin)
    return inside.reshape(spec.n_markers, len(off)).all(axis=1)


def frame_truth(sc: Scenario, frame: int) -> FrameTruth:
    """The ground truth of ``frame`` without rendering any image."""
    m = sc.markers_mm(frame)
    ql, qr = sc.rig.project(m)
    return FrameTruth(frame, sc.t_s(frame), float(sc.strain[frame]), m, ql, qr, sc.angle_deg(frame),
                      float(np.linalg.norm(m[-1] - m[0])), marker_visibility(sc, frame, "left"),
                      marker_visibility(sc, frame, "right"))


# ------------------------------------------------------------------------------------------------ background

_bg_cache: dict[tuple[int, str], NDArray[np.float32]] = {}


def _forget(key_id: int) -> None:
    for view in VIEWS:
        _bg_cache.pop((key_id, view), None)


def _texture(sc: Scenario, height: int, width: int) -> NDArray[np.float32]:
    """A tissue texture (H, W, 3) float32 BGR: smooth colour variation, vessels, specular highlights."""
    rng = np.random.default_rng([sc.seed, 7919])
    base = np.array([118.0, 132.0, 200.0], dtype=np.float32)  # pink tissue, BGR
    img = np.empty((height, width, 3), np.float32)
    low = cv2.resize(rng.standard_normal((max(height // 64, 2), max(width // 64, 2), 3)).astype(np.float32),
                     (width, height), interpolation=cv2.INTER_CUBIC)
    mid = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), 3.0)
    img[:] = base + 10.0 * low + (40.0 * mid)[..., None] * np.array([0.5, 0.6, 0.8], np.float32)
    canvas = np.zeros((height, width), np.uint8)
    for _ in range(sc.vessels):  # dark red vessels: smooth curves, some long and straight-ish
        p0 = rng.uniform([0, 0], [width, height])
        ang = rng.uniform(0, math.pi)
        length = rng.uniform(0.3, 1.0) * max(width, height)
        bend = rng.normal(0, 0.15) * length
        t = np.linspace(-0.5, 0.5, 60)[:, None]
        dirv = np.array([math.cos(ang), math.sin(ang)])
        nrm = np.array([-dirv[1], dirv[0]])
        pts = p0 + t * length * dirv + (1 - 4 * t * t) * bend * nrm
        cv2.polylines(canvas, [np.round(pts * 16).astype(np.int32)], False, 255,
                      int(rng.integers(2, 6)), cv2.LINE_AA, shift=4)
    v = canvas.astype(np.float32) / 255.0
    img = img * (1 - v[..., None]) + v[..., None] * np.array([70.0, 60.0, 150.0], np.float32)
    yy, xx = np.mgrid[0:height, 0:width]
    for _ in range(sc.highlights):  # specular highlights
        cx, cy = rng.uniform([0, 0], [width, height])
        s = rng.uniform(1.5, 5.0)
        x0, x1 = int(max(cx - 4 * s, 0)), int(min(cx + 4 * s + 1, width))
        y0, y1 = int(max(cy - 4 * s, 0)), int(min(cy + 4 * s + 1, height))
        g = np.exp(-((xx[y0:y1, x0:x1] - cx) ** 2 + (yy[y0:y1, x0:x1] - cy) ** 2) / (2 * s * s))
        img[y0:y1, x0:x1] += (255.0 - img[y0:y1, x0:x1]) * (0.9 * g)[..., None]
    return img


def _look(sc: Scenario) -> Look | None:
    """The scenario's look, or None for the default look (the original code path)."""
    look = getattr(sc, "look", None)
    return None if look is None or look.is_default else look


def _px_scale(cam: Camera) -> float:
    return cam.fx_px / REFERENCE_FOCAL_PX


def _blur_px(sc: Scenario, cam: Camera) -> float:
    """The optics blur of a view, px (a look's is given at the reference focal length)."""
    look = _look(sc)
    if look is None or look.blur_sigma_px is None:
        return sc.blur_sigma_px
    return look.blur_sigma_px * _px_scale(cam)


def _background(sc: Scenario, view: str) -> NDArray[np.float32]:
    key = (id(sc), view)
    if key not in _bg_cache:
        cam = sc.rig.left
        disparity = int(round(cam.fx_px * sc.rig.baseline_mm / sc.background_depth_mm))
        look = _look(sc)
        if look is None:
            tex = _texture(sc, cam.height_px, cam.width_px + disparity)
        else:
            tex = render_tissue(look, seed=sc.seed, height=cam.height_px, width=cam.width_px + disparity,
                                px_scale=_px_scale(cam), vessels=sc.vessels, spots=sc.highlights)
        for v, off in (("left", 0), ("right", disparity)):
            c = getattr(sc.rig, v)
            crop = np.ascontiguousarray(tex[: c.height_px, off: off + c.width_px])
            if crop.shape[:2] != (c.height_px, c.width_px):
                crop = cv2.resize(crop, (c.width_px, c.height_px))
            _bg_cache[(id(sc), v)] = cv2.GaussianBlur(crop, (0, 0), _blur_px(sc, cam))
        weakref.finalize(sc, _forget, id(sc))
    return _bg_cache[key]


# ------------------------------------------------------------------------------------------------ the suture


def _render_suture(img: NDArray[np.float32], cam: Camera, T_cam_left: NDArray[np.float64], sc: Scenario,
                   frame: int, look: Look | None = None) -> None:
    """Composite the suture into ``img`` (H, W, 3) float32 in place (``look``: a non-default look)."""
    spec = sc.spec
    u0, u1 = spec.u_range_mm
    du = 0.02
    u = np.arange(u0, u1 + du / 2, du)
    p_cam = transform(T_cam_left, sc.material_points_mm(frame, u))
    q = cam.project(p_cam)
    H, W = img.shape[:2]
    ok = np.isfinite(q).all(axis=1) & (q[:, 0] > -60) & (q[:, 0] < W + 60) & (q[:, 1] > -60) & (q[:, 1] < H + 60)
    if ok.sum() < 2:
        return
    # keep the longest run of valid points (the thread may leave the image at either end)
    idx = np.flatnonzero(ok)
    q, u, z = q[idx], u[idx], p_cam[idx, 2]
    seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    r_px = 0.5 * spec.diameter_mm * cam.fx_px / z
    sigma = math.sqrt(_blur_px(sc, cam) ** 2 + 1.0 / 12.0)
    reach = float(r_px.max()) + 5.0 * sigma + 1.5

    mask = np.zeros((H, W), np.uint8)
    cv2.polylines(mask, [np.round(q * 16).astype(np.int32)], False, 255, int(math.ceil(2 * reach)) + 2,
                  cv2.LINE_8, shift=4)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return
    pix = np.stack([xs, ys], axis=1).astype(np.float64)
    _, j = cKDTree(q).query(pix)
    # exact foot point on the two segments around the nearest vertex
    best_d = np.full(len(pix), np.inf)
    best_a = np.zeros(len(pix))
    best_r = np.zeros(len(pix))
    best_side = np.ones(len(pix))
    for j0 in (np.maximum(j - 1, 0), np.minimum(j, len(q) - 2)):
        a, b = q[j0], q[j0 + 1]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-18)
        t = np.clip(((pix - a) * ab).sum(1) / L2, 0.0, 1.0)
        foot = a + t[:, None] * ab
        d = np.linalg.norm(pix - foot, axis=1)
        better = d < best_d
        best_d = np.where(better, d, best_d)
        best_a = np.where(better, arc[j0] + t * np.sqrt(L2), best_a)
        best_r = np.where(better, r_px[j0] + t * (r_px[j0 + 1] - r_px[j0]), best_r)
        if look is not None:  # which side of the centre line (for an off-centre stripe)
            side = np.where(ab[:, 0] * (pix[:, 1] - foot[:, 1]) - ab[:, 1] * (pix[:, 0] - foot[:, 0]) >= 0, 1.0, -1.0)
            best_side = np.where(better, side, best_side)
    near = best_d < reach
    xs, ys, d, a, r = xs[near], ys[near], best_d[near], best_a[near], best_r[near]
    if look is not None:
        _composite_look(img, xs, ys, d * best_side[near], a, r, u, arc, sc, look, sigma)
        return

    def box(x: NDArray[np.float64], lo: float | NDArray[np.float64], hi: float | NDArray[np.float64]):
        return ndtr((x - lo) / sigma) - ndtr((x - hi) / sigma)

    cross = box(d, -r, r)
    a_end0 = np.interp(u0, u, arc, left=-1e9)  # thread ends (far outside if the end left the image)
    a_end1 = np.interp(u1, u, arc, right=1e9)
    cover = cross * box(a, a_end0, a_end1)
    half = spec.marker_length_mm / 2.0
    m = np.zeros_like(a)
    for uk in spec.u_markers_mm:
        if uk + half < u[0] or uk - half > u[-1]:
            continue
        m += box(a, np.interp(uk - half, u, arc, left=-1e9), np.interp(uk + half, u, arc, right=1e9))
    m = np.clip(m, 0.0, 1.0)
    col = (np.asarray(spec.thread_bgr, np.float32)[None, :] * (1 - m)[:, None]
           + np.asarray(spec.marker_bgr, np.float32)[None, :] * m[:, None])
    c = cover[:, None].astype(np.float32)
    img[ys, xs] = img[ys, xs] * (1 - c) + c * col


def _composite_look(img: NDArray[np.float32], xs: NDArray[np.intp], ys: NDArray[np.intp], d: NDArray[np.float64],
                    a: NDArray[np.float64], r: NDArray[np.float64], u: NDArray[np.float64],
                    arc: NDArray[np.float64], sc: Scenario, look: Look, sigma: float) -> None:
    """The suture of a non-default look: pixels ``(xs, ys)`` at signed distance ``d`` across and arc ``a`` along
    (px) of a thread of local radius ``r`` px; ``u``/``arc`` map material coordinates to arc length."""
    spec = sc.spec
    u0, u1 = spec.u_range_mm

    def box(x, lo, hi, s_lo=sigma, s_hi=sigma):
        return ndtr((x - lo) / s_lo) - ndtr((x - hi) / s_hi)

    cross = box(d, -r, r)
    a_end0 = np.interp(u0, u, arc, left=-1e9)
    a_end1 = np.interp(u1, u, arc, right=1e9)
    cover = cross * box(a, a_end0, a_end1)
    dn = np.clip(d / np.maximum(r, 1e-6), -1.0, 1.0)  # -1..1 across the thread
    rng = np.random.default_rng([int(look.seed), int(sc.seed), 4049])
    half = spec.marker_length_mm / 2.0
    dadu = np.gradient(arc) / np.gradient(u)  # px per mm along the thread
    m = np.zeros_like(a)
    # a ragged end varies across the thread: average it over the pixel's width across (4 sub-samples), as the
    # sensor integrates over its pixel; point-sampled, a few pixels across would alias it into marker jitter
    subs = (-0.375, -0.125, 0.125, 0.375) if look.ragged_mm else (0.0,)
    rmax = np.maximum(r, 1e-6)
    for uk in spec.u_markers_mm:
        hk = half + 0.5 * look.length_jitter_mm * float(np.clip(rng.standard_normal(), -2.5, 2.5))
        w = rng.uniform(-1.0, 1.0, (2, 2))
        if uk + hk < u[0] or uk - hk > u[-1]:
            continue
        for sub in subs:
            dns = np.clip((d + sub) / rmax, -1.0, 1.0)
            ends = []
            for k, sgn in enumerate((-1.0, 1.0)):
                # odd in dn: zero-mean under the (symmetric) cross profile, so the band's centre does not move
                rag = look.ragged_mm * (0.6 * w[k, 0] * np.sin(math.pi * 1.5 * dns)
                                        + 0.4 * w[k, 1] * np.sin(math.pi * 3.5 * dns)) if look.ragged_mm else 0.0
                ue = uk + sgn * hk + rag
                ppm = float(np.interp(uk + sgn * hk, u, dadu))
                ends.append((np.interp(ue, u, arc, left=-1e9, right=1e9),
                             math.sqrt(sigma ** 2 + (look.edge_mm * ppm) ** 2)))
            m += box(a, ends[0][0], ends[1][0], ends[0][1], ends[1][1]) / len(subs)
    m = np.clip(m, 0.0, 1.0) * look.ink
    thread = np.asarray(look.thread_bgr or spec.thread_bgr, np.float32)
    marker = np.asarray(look.marker_bgr or spec.marker_bgr, np.float32)
    shade = 1.0 - look.shading * (1.0 - np.sqrt(np.maximum(1.0 - dn * dn, 0.0)))
    u_pix = np.interp(a, arc, u)  # material coordinate of each pixel: the braid and the stripe's patches
    if look.braid:  # stay on the material as the thread moves and stretches
        k = 2 * math.pi / look.braid_pitch_mm
        w = 2 * math.pi * 0.5 * dn * spec.diameter_mm / look.braid_pitch_mm
        shade = shade * (1.0 - look.braid * 0.5 * (1.0 + np.cos(k * u_pix + w) * np.cos(k * u_pix - w)))
    col = thread[None, :] * shade[:, None]
    col = col * (1 - m)[:, None] + marker[None, :] * (m * shade)[:, None]
    if look.stripe:
        g = np.exp(-0.5 * ((dn - look.stripe_offset) / look.stripe_width) ** 2)
        if look.stripe_mottle:
            g = g * (1.0 - look.stripe_mottle * 0.5 * (1.0 + np.sin(2 * math.pi * u_pix / 3.0
                                                                     + 1.3 * np.sin(u_pix / 7.0))))
        col = col + (look.stripe * g * (1.0 - 0.5 * m))[:, None]
    c = cover[:, None].astype(np.float32)
    img[ys, xs] = img[ys, xs] * (1 - c) + c * col.astype(np.float32)


def _render_occluders(img: NDArray[np.float32], sc: Scenario, frame: int, view: str) -> None:
    H, W = img.shape[:2]
    for oc in sc.occluders:
        if not (oc.first_frame <= frame <= oc.last_frame) or view not in oc.views:
            continue
        cx, cy = oc.center_px
        x0, x1 = int(max(cx - oc.radius_px - 2, 0)), int(min(cx + oc.radius_px + 3, W))
        y0, y1 = int(max(cy - oc.radius_px - 2, 0)), int(min(cy + oc.radius_px + 3, H))
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        cov = np.clip(oc.radius_px - np.hypot(xx - cx, yy - cy) + 0.5, 0.0, 1.0)[..., None].astype(np.float32)
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - cov) + cov * np.asarray(oc.bgr, np.float32)


def render_view(sc: Scenario, frame: int, view: str, *, quantize: bool = True) -> NDArray[np.uint8]:
    """Render one view (``"left"`` or ``"right"``) of ``frame``: (H, W, 3) uint8 BGR
    (float32 without rounding when ``quantize`` is False: for checking the geometry itself)."""
    if view not in VIEWS:
        raise InputError(f"view must be 'left' or 'right', got {view!r}")
    if not 0 <= frame < sc.n_frames:
        raise InputError(f"frame {frame} outside the scenario's 0..{sc.n_frames - 1}")
    cam = getattr(sc.rig, view)
    T_cam_left = np.eye(4) if view == "left" else sc.rig.T_right_left
    img = _background(sc, view).copy()
    look = _look(sc)
    _render_suture(img, cam, T_cam_left, sc, frame, look)
    _render_occluders(img, sc, frame, view)
    cond = getattr(sc, "condition", None)
    if cond is not None:  # in-scene objects (an instrument, glare), then the optics (blur, haze, exposure)
        cond.draw_scene(img, sc, frame, view)
        cond.optics(img, sc, frame, view)
    if look is not None:
        look.photometric(img, _px_scale(cam))
    rng = np.random.default_rng([sc.seed, frame, VIEWS.index(view)])
    if sc.flicker:
        img *= np.float32(1.0 + sc.flicker * rng.standard_normal())
    noise = sc.noise_grey if look is None or look.noise_grey is None else look.noise_grey
    if noise:
        img += np.float32(noise) * rng.standard_normal(img.shape, dtype=np.float32)
    if look is not None:
        look.response(img)
    np.clip(img, 0, 255, out=img)
    return np.rint(img).astype(np.uint8) if quantize else img


def render_frame(sc: Scenario, frame: int, *, views: tuple[str, ...] = VIEWS) -> RenderedFrame:
    """Render ``frame`` of a scenario (both views by default; ``views=("left",)`` for mono work)."""
    left = render_view(sc, frame, "left")
    right = render_view(sc, frame, "right") if "right" in views else None
    return RenderedFrame(left, right, frame_truth(sc, frame))
