"""A suture that is not straight in the image: its centreline as a smooth curve, and the markers along it.

The straight-line model (Hough line, quadratic offset) of :mod:`mono_core.line` cannot follow a thread that bows,
makes an S or bends around a tissue edge: it is ``slack`` or lost. Here the centreline is a cubic spline of arc
length through knots every ``_STEP_PX`` (an :class:`ImageCurve`), refined by ridge detection across the thread
at every knot along the curve's LOCAL normal (:func:`mono_core.line.ridge_centres`; a robust least-squares
B-spline of the offsets keeps it smooth), found at acquisition by tracing the ridge from a straight seed beyond
both its ends (:func:`trace`) and tracked frame to frame by refining the previous curve. The intensity profile
is sampled along the curve, the paper's ``+-N`` lines becoming offsets along the local normal, and the markers
are found in it as on a straight thread (normalised cross-correlation with a blurred-box template, the dip fit
of :func:`mono_core.markers.subpixel_fit` for the sub-pixel centre and its sigma): a marker centre is an arc
abscissa of the curve, sub-pixel, and its image point the curve's point there.

:class:`CurveTracker` is what :class:`mono_core.tracker.SutureTracker` hands a thread to when its straight model
does not fit (``slack``), or when, at acquisition, the ridge continues beyond the straight fit's ends and leaves
its line (:func:`continues_curved`); a straight thread never gets here, so it stays exactly as accurate and as
fast as before. All geometry in image px (``docs/conventions.md``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import _curve_kernels as _ck
from .channel import ChannelChoice
from .line import ridge_centres
from .markers import dark_runs, dip_template, dip_templates, local_maxima, ncc, ncc_at, profile_noise, subpixel_fit
from .profile import Centreline, sample_bilinear
from .spline import second_derivatives  # the natural spline's (compiled), as NaturalCubicSpline

log = logging.getLogger(__name__)

__all__ = ["ImageCurve", "CurveTracker", "trace", "refine_curve", "continues_curved", "curve_profile"]

_STEP_PX = 6.0          # knot spacing of the centreline, px
_SMOOTH_KNOT_PX = 24.0  # knot spacing of the B-spline that smooths the ridge offsets, px
_REACQUIRE_FRAMES = 10  # frames a lost curved track is searched for around its last curve
_MAX_TURN_PER_STEP = math.radians(12.0)  # tracing: largest tangent change between knots (a radius of ~30 px)
_MIN_BEYOND_KNOTS = 3   # knots of ridge beyond a straight fit's end that must leave its line (continues_curved)
_MIN_CURVE_MARKERS = 3  # a new curved track needs as many markers as a straight acquisition (mono_core.lattice)
_GAP_RATIO = 1.4        # a new curved track: consecutive marker gaps within this ratio (a split or missed gap: 2)
_ACROSS_WINDOW_PX = 15.0  # across_sigma: ridge centres within this arc length of a marker (5 knots)


@dataclass(frozen=True, eq=False)
class ImageCurve:
    """A smooth image curve through ``points_px`` (K, 2), knots in order along the suture, parametrised by arc
    length ``sigma`` (px, 0 at the first knot): a natural cubic spline of the knot polyline's arc length
    (K >= 3; a line through the two ends otherwise). Evaluated by the compiled kernels of
    :mod:`mono_core._curve_kernels` (array-code reference: :class:`mono_core._curve_reference.ImageCurveReference`)."""

    points_px: NDArray[np.float64]

    def __post_init__(self) -> None:
        p, s = _ck.curve_knots(np.ascontiguousarray(self.points_px, dtype=np.float64))
        object.__setattr__(self, "points_px", p)
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_m", second_derivatives(s, p) if len(p) >= 3 else None)

    @property
    def length_px(self) -> float:
        return float(self._s[-1])

    def _eval(self, sigma: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        sigma = np.asarray(sigma, dtype=np.float64)
        P, T = _ck.curve_eval(self._s, self.points_px, self._m, np.ascontiguousarray(sigma.ravel()))
        return P.reshape(sigma.shape + (2,)), T.reshape(sigma.shape + (2,))

    def at(self, sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """Points (..., 2) at arc lengths ``sigma`` (px; extrapolated linearly beyond the ends)."""
        sigma = np.asarray(sigma, dtype=np.float64)
        if self._m is None:
            p0, p1 = self.points_px[0], self.points_px[-1]
            u = (p1 - p0) / max(self.length_px, 1e-9)
            return p0 + sigma[..., None] * u
        return self._eval(sigma)[0]

    def tangent(self, sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """Unit tangents (..., 2) at ``sigma`` (in the knot order)."""
        sigma = np.asarray(sigma, dtype=np.float64)
        if self._m is None:
            u = self.points_px[-1] - self.points_px[0]
            return np.broadcast_to(u / np.linalg.norm(u), sigma.shape + (2,)).copy()
        return self._eval(sigma)[1]

    def normal(self, sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """Left unit normals ``(-t_y, t_x)`` (..., 2) at ``sigma``."""
        t = self.tangent(sigma)
        return np.stack([-t[..., 1], t[..., 0]], axis=-1)

    def resampled(self, step_px: float = _STEP_PX, lo: float = 0.0, hi: float | None = None) -> ImageCurve:
        """The same curve with knots every ``step_px`` from ``lo`` to ``hi`` (arc lengths, px)."""
        hi = self.length_px if hi is None else hi
        n = max(2, int(round((hi - lo) / step_px)) + 1)
        return ImageCurve(self.at(np.linspace(lo, hi, n)))

    def reversed(self) -> ImageCurve:
        return ImageCurve(self.points_px[::-1].copy())

    def project(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Arc lengths (M,) of the points of the curve nearest to ``q`` (M, 2) (a few Newton steps)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        if self._m is not None:
            return _ck.curve_project(self._s, self.points_px, self._m, q)
        mid = 0.5 * (self.points_px[1:] + self.points_px[:-1])
        j = np.argmin(((q[:, None, :] - mid[None]) ** 2).sum(axis=2), axis=1)
        s = 0.5 * (self._s[j] + self._s[j + 1])
        for _ in range(3):
            s = s + ((q - self.at(s)) * self.tangent(s)).sum(axis=1)
        return s

    def max_turn_deg(self) -> float:
        """Total turning of the tangent from the first to the last knot (deg, absolute sum)."""
        t = np.diff(self.points_px, axis=0)
        a = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
        return float(np.degrees(np.abs(np.diff(a)).sum()))


def _kernel_image(image: NDArray[np.uint8], channel: int) -> tuple[NDArray[np.uint8], int]:
    """The image as (H, W, C) for the compiled kernels (a view; a grey image gets C = 1) and the channel."""
    return (image[:, :, None], 0) if image.ndim == 2 else (image, int(channel))


def curve_strip(image: NDArray[np.uint8], channel: int, invert: bool, curve: ImageCurve,
                sigma: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Samples ``(K, M)`` at arc lengths ``sigma`` (M,) and offsets ``t`` (K,) along the local normals;
    ``255 - v`` when ``invert``; NaN outside the image."""
    sigma = np.ascontiguousarray(sigma, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.float64)
    if curve._m is None or image.dtype != np.uint8:
        p = curve.at(sigma)
        n = curve.normal(sigma)
        x = p[None, :, 0] + t[:, None] * n[None, :, 0]
        y = p[None, :, 1] + t[:, None] * n[None, :, 1]
        v = sample_bilinear(image, channel, x, y)
        return 255.0 - v if invert else v
    img, ch = _kernel_image(image, channel)
    return _ck.curve_strip(img, ch, bool(invert), curve._s, curve.points_px, curve._m, sigma, t)


def curve_profile(image: NDArray[np.uint8], channel: int, invert: bool, curve: ImageCurve,
                  sigma: NDArray[np.float64], *, half_width: int) -> NDArray[np.float64]:
    """The multi-line profile along the curve: the mean of ``2 N + 1`` lines at offsets ``-N..N`` px along the
    local normal, at arc lengths ``sigma`` (M,); NaN where a line leaves the image."""
    t = np.arange(-half_width, half_width + 1, dtype=np.float64)
    if curve._m is None or image.dtype != np.uint8:
        return curve_strip(image, channel, invert, curve, sigma, t).mean(axis=0)
    img, ch = _kernel_image(image, channel)
    return _ck.curve_profile(img, ch, bool(invert), curve._s, curve.points_px, curve._m,
                             np.ascontiguousarray(sigma, dtype=np.float64), t)


def _ridges(image, chan: ChannelChoice, curve: ImageCurve, sigma, search_px: float, width_px: float):
    hw = max(1.5, 0.5 * width_px + 1.5)
    R = int(math.ceil(search_px + hw + 5))
    t = np.arange(-R, R + 1, dtype=np.float64)
    strip = curve_strip(image, chan.index, chan.invert, curve, sigma, t)
    centre, height = ridge_centres(strip, t, half_window=hw)
    centre = np.where(np.abs(centre) <= search_px, centre, np.nan)
    return centre, height


def _robust_smooth(s: NDArray[np.float64], d: NDArray[np.float64], ok: NDArray[np.bool_], knot_px: float,
                   ) -> tuple[NDArray[np.float64] | None, NDArray[np.bool_]]:
    """A least-squares cubic B-spline of ``d(s)`` over the ``ok`` samples with MAD rejection; its values at every
    ``s``, or None when too few samples agree (compiled: :func:`mono_core._curve_kernels.robust_smooth`; scipy's
    ``LSQUnivariateSpline``, the reference: :func:`mono_core._curve_reference.robust_smooth`)."""
    val, ok, found = _ck.robust_smooth(np.ascontiguousarray(s, dtype=np.float64),
                                       np.ascontiguousarray(d, dtype=np.float64), np.ascontiguousarray(ok, dtype=bool),
                                       float(knot_px))
    return (val if found else None), ok


def refine_curve(image: NDArray[np.uint8], chan: ChannelChoice, curve: ImageCurve, *, search_px: float,
                 width_px: float, min_inlier_frac: float = 0.4,
                 ) -> tuple[ImageCurve, float, float, NDArray[np.float64]] | str:
    """Move the curve onto the thread's ridge: cross-sections at every knot along the local normal, ridge
    centres within ``search_px``, a robust B-spline of the offsets. Returns ``(curve, inlier fraction, median
    ridge height, residuals)`` or a reason; ``residuals`` (K,) are the ridge centres' offsets from the new curve
    at its K knots (px, across; NaN where no ridge was found), for :func:`across_sigma`."""
    c = curve.resampled()
    s = c._s
    centre, height = _ridges(image, chan, c, s, search_px, width_px)
    good = np.isfinite(centre) & (height > 0)
    if good.sum() < 8:
        return "no suture ridge along the curve"
    hmed = float(np.median(height[good]))
    strong = good & (height > 0.5 * hmed)
    off, inl = _robust_smooth(s, centre, strong, _SMOOTH_KNOT_PX)
    if off is None:
        return "suture centre not consistent along the curve"
    # the thread's extent: from the first to the last knot on its ridge (the ends move as the thread does)
    ii = np.flatnonzero(inl)
    a, b = int(ii[0]), int(ii[-1]) + 1
    frac = float(inl.sum()) / max(b - a, 1)
    if frac < min_inlier_frac:
        return f"suture centre not consistent along the curve (inliers {frac:.0%} < {min_inlier_frac:.0%})"
    new = ImageCurve((c.points_px + off[:, None] * c.normal(s))[a:b])
    resid = (centre - off)[a:b]
    if len(new.points_px) != b - a:  # knots merged (within 1e-6 px): the residuals no longer align
        resid = np.full(len(new.points_px), np.nan)
    return new, frac, hmed, resid


def across_sigma(curve: ImageCurve, resid: NDArray[np.float64], sigma_m: NDArray[np.float64], *,
                 window_px: float = _ACROSS_WINDOW_PX, clip_px: float = 3.0) -> NDArray[np.float64]:
    """1-sigma across-thread uncertainty (M,) of the curve at the markers' arc lengths ``sigma_m`` (M,), px: the
    RMS of the ridge centres' residuals ``resid`` (K,) from the curve at its knots within ``window_px`` of each
    marker (each clipped to ``clip_px``). Where the ridge is clean it is the centres' noise (0.02-0.05 px on the
    rendered ``curved`` preset; the smoothed curve is better than one centre); where a vessel crosses or runs
    along the thread the centres scatter about the curve by 0.2-0.35 px and the curve there is off the thread by
    as much (0.1-0.45 px measured on the ``edge`` shape's far marker). NaN with fewer than 3 ridge centres in
    the window (unknown)."""
    s = curve._s
    r = np.clip(np.asarray(resid, dtype=np.float64), -clip_px, clip_px)
    out = np.full(len(sigma_m), np.nan)
    if r.shape != s.shape:
        return out
    for k, sk in enumerate(np.asarray(sigma_m, dtype=np.float64).tolist()):
        sel = (np.abs(s - sk) <= window_px) & np.isfinite(r)
        if sel.sum() >= 3:
            out[k] = math.sqrt(float(np.mean(np.square(r[sel]))))
    return out


def trace(image: NDArray[np.uint8], chan: ChannelChoice, curve: ImageCurve, *, width_px: float, height: float,
          max_steps: int = 400, misses: int = 3, search_px: float = 3.0, margin_px: float = 6.0) -> ImageCurve:
    """Extend ``curve`` at both ends along the thread's ridge (knots every ``_STEP_PX``): predict along the end
    tangent, find the ridge across it, accept it when at least half ``height`` (the thread's ridge height),
    stop after ``misses`` consecutive misses, a sharp turn, or at the image border. The ends are where the last
    accepted ridge was."""
    hw = max(1.5, 0.5 * width_px + 1.5)
    R = int(math.ceil(search_px + hw + 5))  # the cross-section of _ridges
    img, ch = _kernel_image(image, chan.index)
    args = (_STEP_PX, float(hw), R, float(search_px), float(height), int(max_steps), int(misses), float(margin_px),
            _MAX_TURN_PER_STEP)
    pts = _ck.trace_end(img, ch, bool(chan.invert), curve.resampled().points_px, *args)
    pts = _ck.trace_end(img, ch, bool(chan.invert), np.ascontiguousarray(pts[::-1]), *args)
    return ImageCurve(np.ascontiguousarray(pts[::-1]))


def continues_curved(image: NDArray[np.uint8], chan: ChannelChoice, line: Centreline, s_lo: float, s_hi: float,
                     *, width_px: float, height: float, depart_px: float = 2.5, steps: int = 8,
                     min_knots: int = _MIN_BEYOND_KNOTS) -> bool:
    """Acquisition check of a straight fit: does the thread's ridge continue beyond either end of the fitted
    extent ``[s_lo, s_hi]`` for at least ``min_knots`` knots and leave the line there by more than ``depart_px``,
    departing steadily (a curved thread the line caught only a straight part of)? A few cross-sections beyond each
    end, along the traced ridge; up to 3 misses in a row (a dark marker band on the thread's continuation).

    Necessary, not sufficient: a vessel that leaves the thread's end at an angle passes it too, which is why
    :func:`start_curve` keeps the straight model unless the curve finds more markers than the line did."""
    seed = ImageCurve(line.points(np.linspace(s_lo, s_hi, 9)))
    # the line's ends onto the ridge first: a quadratic caught on a straight part of an S leaves its ends a few
    # px off the thread, beyond the trace's search
    got = refine_curve(image, chan, seed, search_px=max(4.0, 1.5 * width_px + 2.0), width_px=width_px,
                       min_inlier_frac=0.3)
    if isinstance(got, str):
        return False
    seed = got[0]
    ext = trace(image, chan, seed, width_px=width_px, height=height, max_steps=steps, misses=3)
    if ext.length_px <= seed.length_px + 2 * _STEP_PX:
        return False
    p = ext.points_px
    n = line.normal
    u = line.direction
    ds = (p - line.origin_px) @ u
    d = (p - line.origin_px) @ n - line.offset(ds)
    for sel in (ds < s_lo - _STEP_PX, ds > s_hi + _STEP_PX):
        dd = d[sel] if sel[-1] else d[sel][::-1]  # outward from the fitted end
        if dd.size < min_knots or abs(dd[-1]) <= depart_px:
            continue
        # steadily away from the line: a curve's offset grows outward; single knots off it (noise, a crossing
        # vessel's edge at the end) do not count
        grow = np.sign(dd[-1]) * np.diff(dd)
        if (grow > -0.5).all():
            return True
    return False


# ----------------------------------------------------------------------------------------------- markers


@dataclass(frozen=True, eq=False)
class CurveMarkers:
    """Markers found along a curve: abscissae ``sigma_px`` (arc lengths of the curve), ``sigma_sd_px`` (their
    1-sigma), ``ncc``, ``depth`` (dip depth, grey levels), ``lengths_px`` (band lengths along the curve)."""

    sigma_px: NDArray[np.float64]
    sigma_sd_px: NDArray[np.float64]
    ncc: NDArray[np.float64]
    depth: NDArray[np.float64]
    lengths_px: NDArray[np.float64]


def measure_markers(image: NDArray[np.uint8], chan: ChannelChoice, curve: ImageCurve, *, half_width: int,
                    length_px: float | None, blur_px: float, ncc_min: float,
                    predicted: NDArray[np.float64] | None = None, lengths: NDArray[np.float64] | None = None,
                    window_px: float = 10.0) -> CurveMarkers | str:
    """Markers along ``curve``: the profile (1 px steps of arc length), NCC peaks (all of them, or one near each
    ``predicted`` abscissa within ``window_px``), the dip fit. ``length_px`` None: measured from the dark runs."""
    L = curve.length_px
    # beyond the thread's ends too (the curve's end tangents): a marker near an end keeps its template's window
    ext = float(np.ceil(2.5 * (length_px if length_px is not None else 20.0) + window_px + 8.0))
    span_max = 4.0 * math.hypot(*image.shape[:2])  # a curve (or a band) longer than that is not a thread here
    if not (math.isfinite(L) and 0.0 < L <= span_max and math.isfinite(ext) and ext <= span_max):
        return f"degenerate curve: arc length {L:.4g} px, marker band {length_px} px (image diagonal x 4 = " \
               f"{span_max:.0f} px)"
    s = np.arange(-ext, L + ext + 0.5, 1.0)
    prof = curve_profile(image, chan.index, chan.invert, curve, s, half_width=half_width)
    good = np.isfinite(prof)
    if good.sum() < 30:
        return "suture profile leaves the image"
    ii = np.flatnonzero(good)
    s, prof = s[ii[0]: ii[-1] + 1], prof[ii[0]: ii[-1] + 1]
    if not np.isfinite(prof).all():
        prof = np.interp(np.arange(prof.size), np.flatnonzero(np.isfinite(prof)), prof[np.isfinite(prof)])
    lo_in, hi_in = int(np.searchsorted(s, 0.0)), int(np.searchsorted(s, L, side="right"))  # on the thread
    if length_px is None:
        _, lens, _, _ = dark_runs(prof, lo_in, hi_in)
        lens = lens[lens >= 2.0]
        if lens.size == 0:
            return "no dark marker runs along the curve"
        length_px = float(np.median(lens))
    longest = length_px if lengths is None else max(length_px, float(np.nanmax(lengths)))
    template = dip_template(length_px, blur_sigma_px=blur_px)
    if longest > length_px:  # the size of the longest marker's template (odd), for all of them
        size = dip_template(longest, blur_sigma_px=blur_px).size
        pad = (size - template.size) // 2
        template = np.pad(template, pad, mode="edge")
    T2 = template.size // 2
    n_r = prof.size - template.size + 1
    if n_r < 5:
        return "suture too short along the curve"
    if predicted is None:
        r = ncc(prof, template)
        peaks = local_maxima(r, min_value=ncc_min, min_separation=max(3, int(1.5 * length_px)))
        peaks = peaks[(peaks >= 2) & (peaks < n_r - 2) & (peaks + T2 >= lo_in) & (peaks + T2 < hi_in)]
        if peaks.size == 0:
            return "no marker found along the curve"
        rp = r[peaks]
        start = (peaks + T2).astype(np.float64)
        start_len = np.full(peaks.size, length_px)
        iters = 3
    else:
        p_idx = np.asarray(predicted, dtype=np.float64) - s[0]
        k_pred = np.rint(p_idx).astype(np.intp) - T2
        W = int(math.ceil(window_px))
        if k_pred.min() - W < 0 or k_pred.max() + W >= n_r:
            return "a marker is predicted outside the profile"
        ks = k_pred[:, None] + np.arange(-W, W + 1)[None, :]
        # one template per marker, with its own (perspective-foreshortened) band length
        tm = template if lengths is None else dip_templates(np.asarray(lengths, dtype=np.float64), template.size,
                                                            blur_sigma_px=blur_px)
        rw = ncc_at(prof, tm, ks) if lengths is None else ncc_at(prof, tm, ks)
        j = np.argmax(rw, axis=1)
        peaks = k_pred - W + j
        rp = rw[np.arange(j.size), j]
        start = np.where(np.abs(p_idx - (peaks + T2)) <= 1.0, p_idx, peaks + T2).astype(np.float64)
        start_len = np.full(peaks.size, length_px) if lengths is None else np.asarray(lengths, dtype=np.float64)
        iters = 2
    pos, depth, unit, mlen, resid = subpixel_fit(prof, start, length_px=start_len, blur_px=blur_px,
                                                 iterations=iters, return_residual=True)
    hwin = int(math.ceil(length_px / 2 + 4))
    excl = np.zeros(prof.size, dtype=bool)
    for ck in np.rint(np.where(np.isfinite(pos), pos, start)).astype(np.intp).tolist():
        excl[max(0, ck - hwin): ck + hwin + 1] = True
    noise = profile_noise(prof, exclude=excl)
    if not (np.isfinite(noise) and noise > 0):
        return "cannot estimate the profile noise along the curve"
    resid = np.where(np.isnan(resid), noise, resid)
    sd = unit * np.where(resid > 1.5 * noise, resid, noise)
    return CurveMarkers(s[0] + pos, sd, rp, depth, mlen)


# ----------------------------------------------------------------------------------------------- tracker


@dataclass
class CurveTracker:
    """The curve model of one view's thread, tracked frame to frame (created by ``SutureTracker``).

    Attributes
    ----------
    curve : ImageCurve
        The centreline, knots in marker order.
    line_chan, chan : ChannelChoice
        Thread-vs-tissue channel (ridges), marker channel (profile).
    sigma_m : (N,) float
        Marker abscissae along ``curve`` (px).
    q_m : (N, 2) float
        Their image points.
    lengths : (N,) float
        Band lengths along the curve (px).
    """

    curve: ImageCurve
    line_chan: ChannelChoice
    chan: ChannelChoice
    q_m: NDArray[np.float64]
    lengths: NDArray[np.float64]
    length_px: float
    width_px: float
    height: float
    half_width: int
    blur_px: float
    ncc_min: float
    search_px: float
    max_spacing_change: float
    velocity: NDArray[np.float64] | None = None
    across_px: NDArray[np.float64] | None = None  # across_sigma at the markers of the last frame
    lost: int = 0  # consecutive frames since the track was lost (re-acquired from the last curve meanwhile)

    @classmethod
    def acquire(cls, image: NDArray[np.uint8], line_chan: ChannelChoice, chan: ChannelChoice, seed: ImageCurve, *,
                width_px: float, half_width: int, length_px: float | None, blur_px: float, ncc_min: float,
                search_px: float, max_spacing_change: float, direction: NDArray[np.float64] | None = None,
                seed_search_px: float = 4.0) -> tuple[CurveTracker, CurveMarkers] | str:
        """Find the whole curved thread from a ``seed`` (a part of it, within ``seed_search_px``): refine, trace
        both ends, refine again; then the markers along it. ``direction`` (2,) orients the curve (marker order)."""
        got = refine_curve(image, line_chan, seed, search_px=seed_search_px, width_px=width_px, min_inlier_frac=0.3)
        if isinstance(got, str):
            return got
        curve, _, height, resid = got
        for _ in range(2):
            curve = trace(image, line_chan, curve, width_px=width_px, height=height)
            got = refine_curve(image, line_chan, curve, search_px=3.0, width_px=width_px, min_inlier_frac=0.5)
            if isinstance(got, str):
                return got
            curve, _, height, resid = got
        if direction is not None and float((curve.points_px[-1] - curve.points_px[0]) @ direction) < 0:
            curve = curve.reversed()
            resid = -resid[::-1]  # the normal flips with the direction
        mk = measure_markers(image, chan, curve, half_width=half_width, length_px=length_px, blur_px=blur_px,
                             ncc_min=ncc_min)
        if isinstance(mk, str):
            return mk
        ok = np.isfinite(mk.sigma_px) & np.isfinite(mk.depth) & (mk.depth > 0.5 * chan.contrast_grey)
        ok &= mk.lengths_px >= 2.0
        if ok.sum() < 2:
            return f"found {int(ok.sum())} marker(s) along the curve, need 2"
        mk = CurveMarkers(*(a[ok] for a in (mk.sigma_px, mk.sigma_sd_px, mk.ncc, mk.depth, mk.lengths_px)))
        L = float(np.median(mk.lengths_px))
        trk = cls(curve, line_chan, chan, curve.at(mk.sigma_px), mk.lengths_px, L, width_px, height, half_width,
                  blur_px, ncc_min, search_px, max_spacing_change)
        trk.across_px = across_sigma(curve, resid, mk.sigma_px)
        return trk, mk

    def track(self, image: NDArray[np.uint8]) -> CurveMarkers | str:
        """The next frame: the curve refined from the last one (a wide search, then a narrow one; its ends traced
        again), the markers near their predicted abscissae. Returns the markers or a reason (the track is lost)."""
        got = refine_curve(image, self.line_chan, self.curve, search_px=self.search_px, width_px=self.width_px)
        if isinstance(got, str):
            return got
        curve = trace(image, self.line_chan, got[0], width_px=self.width_px, height=self.height, max_steps=12)
        got = refine_curve(image, self.line_chan, curve, search_px=2.5, width_px=self.width_px)
        if isinstance(got, str):
            return got
        curve, _, height, resid = got
        pred_q = self.q_m if self.velocity is None else self.q_m + self.velocity
        pred = curve.project(pred_q)
        mk = measure_markers(image, self.chan, curve, half_width=self.half_width, length_px=self.length_px,
                             blur_px=self.blur_px, ncc_min=self.ncc_min, predicted=pred, lengths=self.lengths,
                             window_px=self.search_px)
        if isinstance(mk, str):
            return mk
        bad = ~(np.isfinite(mk.sigma_px) & (mk.ncc >= self.ncc_min) & (mk.depth > 0.35 * self.chan.contrast_grey))
        if bad.any():
            return f"marker(s) {np.flatnonzero(bad).tolist()} not found along the curve"
        if (np.diff(mk.sigma_px) <= 0).any():
            return "marker order changed along the curve"
        old = np.diff(self.curve.project(self.q_m))
        new = np.diff(mk.sigma_px)
        change = float(np.max(np.abs(new / old - 1.0)))
        if change > self.max_spacing_change:
            return f"marker gaps changed by {change:.1%} in one frame (jump?)"
        q = curve.at(mk.sigma_px)
        self.velocity = q - self.q_m
        self.q_m, self.curve, self.height = q, curve, height
        self.across_px = across_sigma(curve, resid, mk.sigma_px)
        self.lengths = np.where(np.isfinite(mk.lengths_px), mk.lengths_px, self.lengths)
        return mk


# ----------------------------------------------------------------------------------------------- the hook


def _observation(trk: object, ct: CurveTracker, mk: CurveMarkers) -> object:
    """The ``MonoObservation`` of a curved thread: markers on the curve, the centreline's knots."""
    from .tracker import MonoObservation
    q = ct.q_m
    d = q[-1] - q[0]
    d = d / np.linalg.norm(d)
    a, b = -d[1], d[0]
    lp = np.array([a, b, -(a * q[:, 0].mean() + b * q[:, 1].mean())])
    ids = np.arange(len(q), dtype=np.int64)
    return MonoObservation("ok", "", q.copy(), ids, np.asarray(mk.sigma_sd_px, dtype=np.float64).copy(), lp, d,
                           float("nan"), trk._epoch, ct.chan.index, np.asarray(ct.lengths, dtype=np.float64).copy(),
                           float(ct.width_px), centreline_px=ct.curve.points_px.copy(),
                           across_sigma_px=(np.full(len(q), np.nan) if ct.across_px is None else ct.across_px.copy()))


def start_curve(trk: object, img: NDArray[np.uint8], obs: object, *, acquired: bool) -> object:
    """After the straight model's frame: hand the thread to a :class:`CurveTracker` when the straight model does
    not fit (``slack``) or, at an acquisition, when the ridge continues curved beyond the straight fit. Returns
    the observation to report (``obs`` itself for a straight thread)."""
    if not trk.config.curve:
        return obs
    t = getattr(trk, "_track", None)
    if t is None:
        if not (acquired and obs.status == "lost" and "marker" in obs.reason):
            return obs
        # the straight acquisition found the thread but too few markers on its line: perhaps a curved thread
        # whose straight part the line caught
        t = _straight_seed(trk, img)
        if t is None:
            return obs
    elif obs.status != "slack":
        if not (acquired and obs.status == "ok"):
            return obs
        fit = t.fit
        if not continues_curved(img, t.line_chan, fit.line, fit.s_lo, fit.s_hi, width_px=fit.width_px,
                                height=fit.height):
            return obs
    cfg = trk.config
    fit = t.fit
    if obs.status == "lost":  # from _straight_seed: the ridge must continue curved beyond the line's part
        if not continues_curved(img, t.line_chan, fit.line, fit.s_lo, fit.s_hi, width_px=fit.width_px,
                                height=fit.height):
            return obs
    seed = ImageCurve(fit.line.points(np.linspace(fit.s_lo, fit.s_hi, 24)))
    got = CurveTracker.acquire(img, t.line_chan, t.chan, seed, width_px=fit.width_px, half_width=t.half_width,
                               length_px=cfg.marker_length_px, blur_px=cfg.template_blur_px, ncc_min=cfg.ncc_min,
                               search_px=cfg.search_px, max_spacing_change=cfg.max_spacing_change,
                               direction=trk._direction)
    if not isinstance(got, str):
        why = _new_track_reason(got[0], obs)
        if why is not None:
            log.debug("curve hand-over refused: %s", why)
            got = why
    if isinstance(got, str):
        if obs.status == "slack":
            return type(obs)("slack", f"{obs.reason}; as a curve: {got}", epoch=trk._epoch)
        return obs
    ct, mk = got
    n = len(ct.q_m)
    if cfg.marker_indices is not None and cfg.marker_indices[1] >= n:
        return type(obs)("lost", f"curved suture: marker_indices {cfg.marker_indices} but only {n} markers found",
                         epoch=trk._epoch)
    if trk._n_expected != n:
        log.info("curved suture: %d markers along the curve (the straight model saw %s): new identities", n,
                 trk._n_expected)
        trk._n_expected = n
        trk._epoch += 1
    trk._curve = ct
    trk._track = None
    log.debug("curved suture acquired: %d markers, curve %.0f px, turning %.0f deg", n, ct.curve.length_px,
              ct.curve.max_turn_deg())
    return _observation(trk, ct, mk)


def _new_track_reason(ct: CurveTracker, obs: object) -> str | None:
    """Why a curve just acquired must not replace the straight model's frame ``obs`` (None: it may). It needs as
    many markers as a straight acquisition, evenly spaced along the arc (a false dip on a vessel the curve
    followed splits a gap), and, where the line measured the frame (``ok``), MORE markers than the line: a curve
    that finds the same markers adds nothing and would only cost the straight model's precision and speed (a
    vessel leaving a straight thread's end passes :func:`continues_curved`)."""
    n = len(ct.q_m)
    if n < _MIN_CURVE_MARKERS:
        return f"{n} markers along the curve, need {_MIN_CURVE_MARKERS}"
    gaps = np.diff(ct.curve.project(ct.q_m))
    ratio = gaps[1:] / gaps[:-1]  # perspective changes consecutive gaps by 10-20 % on a thread at 55 deg
    if not ((gaps > 0).all() and (np.abs(np.log(ratio)) <= math.log(_GAP_RATIO)).all()):
        k = int(np.argmax(np.abs(np.log(np.maximum(ratio, 1e-9)))))
        return (f"markers along the curve not evenly spaced (gaps {k} and {k + 1}: {gaps[k]:.0f} and "
                f"{gaps[k + 1]:.0f} px)")
    n_line = len(obs.markers_px) if obs.status == "ok" else 0
    if n <= n_line:
        return f"the curve finds {n} markers, the straight line {n_line}: the thread is straight enough"
    return None


@dataclass(frozen=True)
class _Seed:
    """What a curve acquisition needs from the straight model: its line fit and channels."""

    fit: object
    line_chan: ChannelChoice
    chan: ChannelChoice
    half_width: int


def _straight_seed(trk: object, img: NDArray[np.uint8]) -> _Seed | None:
    """The straight model's best line of a frame where its acquisition found too few markers: Hough candidates,
    the thread's channel, the refined line (>= 20 % inliers) and the marker channel; None when there is none."""
    from .channel import choose_channel, choose_marker_channel
    from .line import hough_candidates, image_extent, refine_line
    cfg = trk.config
    h, w = img.shape[:2]
    f = cfg.acquire_downsample
    best = None
    for line in hough_candidates(img, downsample=f)[:6]:
        s_lo, s_hi = image_extent(line, w, h, margin_px=2.0)
        if not np.isfinite(s_lo) or s_hi - s_lo < 40:
            continue
        ch = choose_channel(img, line, np.linspace(s_lo + 4, s_hi - 4, 32), half_width_px=2.0 * f + 2)
        if best is None or ch.contrast > best[0].contrast:
            best = (ch, line, s_lo, s_hi)
    if best is None or best[0].contrast < 3.0:
        return None
    chan, line, s_lo, s_hi = best
    s = np.arange(s_lo + 3, s_hi - 3, 3.0)
    fit = refine_line(img, chan.index, chan.invert, line, s, search_px=3.0 * f + 4, min_inlier_frac=0.2)
    if isinstance(fit, str):
        return None
    width = fit.width_px if np.isfinite(fit.width_px) else 4.0
    fit = refine_line(img, chan.index, chan.invert, fit.line, s, search_px=max(6.0, 1.5 * width + 4),
                      width_px=width, min_inlier_frac=0.2)
    if isinstance(fit, str) or not np.isfinite(fit.width_px):
        return None
    half_width = trk._half_width(fit.width_px, None)
    mchan = choose_marker_channel(img, fit.line, np.arange(np.floor(fit.s_lo), np.ceil(fit.s_hi) + 1.0),
                                  half_width=half_width)
    if mchan is None:
        return None
    return _Seed(fit, chan, mchan, half_width)


def track_curve(trk: object, img: NDArray[np.uint8]) -> object:
    """A frame of a curved track. After a loss the thread is searched again around its last curve (same marker
    count: the same identities) for ``_REACQUIRE_FRAMES`` frames, then the tracker acquires afresh."""
    from .tracker import MonoObservation
    ct: CurveTracker = trk._curve
    if ct.lost:
        cfg = trk.config
        got = CurveTracker.acquire(img, ct.line_chan, ct.chan, ct.curve, width_px=ct.width_px,
                                   half_width=ct.half_width, length_px=ct.length_px, blur_px=ct.blur_px,
                                   ncc_min=ct.ncc_min, search_px=ct.search_px, max_spacing_change=ct.max_spacing_change,
                                   direction=ct.curve.points_px[-1] - ct.curve.points_px[0],
                                   seed_search_px=2.0 * cfg.search_px)
        if not isinstance(got, str) and len(got[0].q_m) == trk._n_expected:
            trk._curve = got[0]
            return _observation(trk, got[0], got[1])
        why = got if isinstance(got, str) else f"found {len(got[0].q_m)} markers, expected {trk._n_expected}"
        ct.lost += 1
        if ct.lost > _REACQUIRE_FRAMES:
            trk._curve = None
        return MonoObservation("lost", f"re-acquiring the curved suture ({ct.lost}/{_REACQUIRE_FRAMES}): {why}",
                               epoch=trk._epoch)
    mk = ct.track(img)
    if isinstance(mk, str):
        ct.lost = 1
        return MonoObservation("lost", f"tracking (curved suture): {mk}", epoch=trk._epoch)
    return _observation(trk, ct, mk)
