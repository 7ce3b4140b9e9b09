"""Plain-numpy references of the compiled curve kernels (:mod:`mono_core._curve_kernels`): the array code that
:mod:`mono_core.curve` ran before they were compiled (issue 11), for the test that compares the two on rendered
curved frames (``tests/mono_core/test_curve_kernels.py``). Not used on the per-frame path.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .line import ridge_centres
from .profile import sample_bilinear
from .spline import NaturalCubicSpline


def robust_smooth(s: NDArray[np.float64], d: NDArray[np.float64], ok: NDArray[np.bool_], knot_px: float,
                  ) -> tuple[NDArray[np.float64] | None, NDArray[np.bool_]]:
    """:func:`mono_core.curve._robust_smooth` with scipy's ``LSQUnivariateSpline``: a least-squares cubic B-spline of
    ``d(s)`` over the ``ok`` samples with MAD rejection; its values at every ``s``, or None."""
    from scipy.interpolate import LSQUnivariateSpline  # here: a straight thread's start does not import scipy (0.6 s)

    ok = ok & np.isfinite(d)
    for _ in range(4):
        if ok.sum() < 8:
            return None, ok
        ss, dd = s[ok], d[ok]
        n_int = max(1, int((ss[-1] - ss[0]) / knot_px))
        knots = np.linspace(ss[0], ss[-1], n_int + 1)[1:-1]
        try:
            spl = LSQUnivariateSpline(ss, dd, knots, k=3)
        except ValueError:  # knots without data between them (a long gap): fewer knots
            try:
                spl = LSQUnivariateSpline(ss, dd, knots[::2], k=3)
            except ValueError:
                return None, ok
        res = d - spl(s)
        r = res[ok]
        tol = max(0.4, 3.5 * 1.4826 * float(np.median(np.abs(r - np.median(r)))))
        new = ok & (np.abs(res) <= tol)
        if new.sum() == ok.sum():
            break
        ok = new
    return spl(s), ok


class ImageCurveReference:
    """:class:`mono_core.curve.ImageCurve` in array code (a smooth image curve through ``points_px`` (K, 2),
    parametrised by arc length)."""

    def __init__(self, points_px: NDArray[np.float64]) -> None:
        p = np.asarray(points_px, dtype=np.float64)
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        keep = np.concatenate([[True], d > 1e-6])
        p = p[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        self.points_px, self._s = p, s
        self._cs = NaturalCubicSpline(s, p) if len(p) >= 3 else None

    @property
    def length_px(self) -> float:
        return float(self._s[-1])

    def at(self, sigma):
        sigma = np.asarray(sigma, dtype=np.float64)
        if self._cs is None:
            p0, p1 = self.points_px[0], self.points_px[-1]
            u = (p1 - p0) / max(self.length_px, 1e-9)
            return p0 + sigma[..., None] * u
        L = self.length_px
        inside = np.clip(sigma, 0.0, L)
        out = self._cs(inside)
        beyond = sigma - inside
        if np.any(beyond):
            out = out + beyond[..., None] * self.tangent(inside)
        return out

    def tangent(self, sigma):
        sigma = np.clip(np.asarray(sigma, dtype=np.float64), 0.0, self.length_px)
        if self._cs is None:
            u = self.points_px[-1] - self.points_px[0]
            return np.broadcast_to(u / np.linalg.norm(u), sigma.shape + (2,)).copy()
        d = self._cs(sigma, 1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def normal(self, sigma):
        t = self.tangent(sigma)
        return np.stack([-t[..., 1], t[..., 0]], axis=-1)

    def resampled(self, step_px: float = 6.0, lo: float = 0.0, hi: float | None = None) -> ImageCurveReference:
        hi = self.length_px if hi is None else hi
        n = max(2, int(round((hi - lo) / step_px)) + 1)
        return ImageCurveReference(self.at(np.linspace(lo, hi, n)))

    def project(self, q):
        q = np.asarray(q, dtype=np.float64)
        mid = 0.5 * (self.points_px[1:] + self.points_px[:-1])
        j = np.argmin(((q[:, None, :] - mid[None]) ** 2).sum(axis=2), axis=1)
        s = 0.5 * (self._s[j] + self._s[j + 1])
        for _ in range(3):
            s = s + ((q - self.at(s)) * self.tangent(s)).sum(axis=1)
        return s


def curve_strip(image, channel: int, invert: bool, curve, sigma, t):
    """:func:`mono_core.curve.curve_strip`: samples (K, M) at arc lengths ``sigma`` (M,), offsets ``t`` (K,)."""
    p = curve.at(sigma)
    n = curve.normal(sigma)
    x = p[None, :, 0] + t[:, None] * n[None, :, 0]
    y = p[None, :, 1] + t[:, None] * n[None, :, 1]
    v = sample_bilinear(image, channel, x, y)
    return 255.0 - v if invert else v


def curve_profile(image, channel: int, invert: bool, curve, sigma, *, half_width: int):
    """:func:`mono_core.curve.curve_profile`: the mean of the lines at offsets ``-N..N`` along the normals."""
    t = np.arange(-half_width, half_width + 1, dtype=np.float64)
    return curve_strip(image, channel, invert, curve, sigma, t).mean(axis=0)


def _ridges(image, channel: int, invert: bool, curve, sigma, search_px: float, width_px: float):
    hw = max(1.5, 0.5 * width_px + 1.5)
    R = int(math.ceil(search_px + hw + 5))
    t = np.arange(-R, R + 1, dtype=np.float64)
    strip = curve_strip(image, channel, invert, curve, sigma, t)
    centre, height = ridge_centres(strip, t, half_window=hw)
    centre = np.where(np.abs(centre) <= search_px, centre, np.nan)
    return centre, height


def trace(image, channel: int, invert: bool, curve: ImageCurveReference, *, width_px: float, height: float,
          max_steps: int = 400, misses: int = 3, search_px: float = 3.0, margin_px: float = 6.0,
          step_px: float = 6.0, max_turn: float = math.radians(12.0)) -> ImageCurveReference:
    """:func:`mono_core.curve.trace` (both ends) in array code."""
    h, w = image.shape[:2]
    pts = list(curve.resampled(step_px).points_px)
    for end in (1, 0):
        if end == 0:
            pts = pts[::-1]
        tang = pts[-1] - pts[-4] if len(pts) >= 4 else pts[-1] - pts[0]
        tang = tang / np.linalg.norm(tang)
        miss = 0
        last_ok = len(pts)
        for _ in range(max_steps):
            pred = pts[-1] + step_px * tang
            if not (margin_px <= pred[0] <= w - 1 - margin_px and margin_px <= pred[1] <= h - 1 - margin_px):
                break
            seg = ImageCurveReference(np.array([pred - tang, pred + tang]))
            centre, hgt = _ridges(image, channel, invert, seg, np.array([1.0]), search_px, width_px)
            if np.isfinite(centre[0]) and hgt[0] > 0.5 * height:
                nrm = np.array([-tang[1], tang[0]])
                p = pred + centre[0] * nrm
                new_t = p - pts[-3] if len(pts) >= 3 else p - pts[-1]
                new_t = new_t / np.linalg.norm(new_t)
                if math.acos(max(-1.0, min(1.0, float(new_t @ tang)))) > 2 * max_turn:
                    break
                pts.append(p)
                tang = new_t
                miss = 0
                last_ok = len(pts)
            else:
                miss += 1
                if miss > misses:
                    break
                pts.append(pred)
        pts = pts[:last_ok]
        if end == 0:
            pts = pts[::-1]
    return ImageCurveReference(np.array(pts))
