"""Suture line: acquisition by Sobel -> binary edges -> Hough on a downsampled image (paper Sec. 2.1.2),
then sub-pixel refinement at full resolution by fitting the thread centre in many cross-sections.

Geometry: see :mod:`mono_core.profile` and ``docs/conventions.md``.
"""

from __future__ import annotations

import math

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from . import _kernels
from .profile import Centreline, sample_strip, s_range_in_image

log = logging.getLogger(__name__)


def downsample_image(image: NDArray[np.uint8], factor: int) -> NDArray[np.uint8]:
    """Block-mean reduction by ``factor`` (small pixel ``i`` covers full pixels ``f i .. f i + f - 1``).

    Powers of two use repeated exact 2x2 means (``INTER_LINEAR`` at scale 1/2 averages 2x2 blocks), which is
    several times faster than ``INTER_AREA`` in OpenCV 5; other factors use ``INTER_AREA``.
    """
    h, w = image.shape[:2]
    f = int(factor)
    if f <= 1:
        return image
    if f & (f - 1) == 0:
        out = image[: (h // f) * f, : (w // f) * f]
        while f > 1:
            out = cv2.resize(out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_LINEAR)
            f //= 2
        return out
    return cv2.resize(image[: (h // f) * f, : (w // f) * f], (w // f, h // f), interpolation=cv2.INTER_AREA)


def hough_candidates(image: NDArray[np.uint8], *, downsample: int = 4, max_per_channel: int = 3,
                     min_votes_frac: float = 0.2) -> list[Centreline]:
    """Candidate suture lines from Sobel edges and the standard Hough transform, per colour channel.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8
    downsample : int
        The edge/Hough stage runs on the image reduced by this factor (area averaging).
    max_per_channel : int
        Strongest lines kept per channel (near-duplicates merged).
    min_votes_frac : float
        Hough threshold as a fraction of the smaller side of the reduced image.

    Returns
    -------
    lines : list of Centreline, full-resolution px, strongest first (straight: ``quad = 0``).
    """
    h, w = image.shape[:2]
    f = max(1, int(downsample))
    small = downsample_image(image, f)
    chans = [small] if small.ndim == 2 else cv2.split(small)
    thr_votes = max(20, int(min_votes_frac * min(small.shape[:2])))
    found: list[tuple[int, float, float]] = []  # (rank, rho, theta) small px
    for ch in chans:
        gx = cv2.Sobel(ch, cv2.CV_16S, 1, 0, ksize=3)
        gy = cv2.Sobel(ch, cv2.CV_16S, 0, 1, ksize=3)
        mag = cv2.add(cv2.convertScaleAbs(gx), cv2.convertScaleAbs(gy))
        mean, std = cv2.meanStdDev(mag)
        thr = max(float(mean[0, 0] + 2.0 * std[0, 0]), 24.0)
        _, edges = cv2.threshold(mag, thr, 255, cv2.THRESH_BINARY)
        lines = cv2.HoughLines(edges, 1.0, np.pi / 180.0, thr_votes)
        if lines is None:
            continue
        kept = 0
        for rank, (rho, theta) in enumerate(lines[:, 0, :]):
            if any(abs(rho - r2) < 4.0 and abs(theta - t2) < np.radians(3.0) for _, r2, t2 in found):
                continue
            found.append((rank, float(rho), float(theta)))
            kept += 1
            if kept >= max_per_channel:
                break
    found.sort(key=lambda x: x[0])
    out = []
    for _, rho, theta in found:
        nrm = np.array([np.cos(theta), np.sin(theta)])
        p_small = rho * nrm
        p = f * p_small + (f - 1) / 2.0  # small pixel centre i <-> full f i + (f - 1) / 2
        u = np.array([-nrm[1], nrm[0]])
        if u[0] < 0 or (u[0] == 0 and u[1] < 0):
            u = -u
        # origin: the point of the line closest to the image centre
        c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        o = p + u * float(u @ (c - p))
        out.append(Centreline(o, u, np.zeros(3)))
    return out


def ridge_centres(strip: NDArray[np.float64], t: NDArray[np.float64], *, half_window: float,
                  start: NDArray[np.float64] | None = None, plateau: int = 3, iterations: int = 3,
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sub-pixel centre of a light ridge in each column of a cross-section strip.

    Parameters
    ----------
    strip : (K, M) float
        Rows are cross offsets ``t`` (K,), uniformly spaced by 1 px; columns are positions along the line.
    half_window : float
        Half-width of the centroid window around the start, px.
    start : (M,) float, optional
        Start offsets; default: the column maximum.

    Returns
    -------
    centre : (M,) float64
        Offset ``t`` of the ridge centre (NaN if not found), from a background-subtracted centroid.
    height : (M,) float64
        Ridge maximum above the linear background, grey levels.
    """
    strip = np.ascontiguousarray(strip, dtype=np.float64)
    use_start = start is not None
    st = np.asarray(start, dtype=np.float64) if use_start else np.empty(strip.shape[1])
    return _kernels.ridge_centres(strip, float(t[0]), float(half_window), st, use_start, int(plateau),
                                  int(iterations))


@dataclass(frozen=True)
class LineFit:
    """A refined suture centreline and its quality figures (px).

    Attributes
    ----------
    line : Centreline
    s_lo, s_hi : float
        Extent of the visible thread along the line (arc parameter), px.
    width_px : float
        Thread width (FWHM of the cross-section), px.
    height : float
        Median ridge height (suture minus surroundings), grey levels.
    straightness_px : float
        RMS deviation of the fitted thread centres from the straight line, px.
    sag_px : float
        Largest deviation of the quadratic centreline from its chord over the extent, px.
    inlier_frac : float
        Fraction of cross-sections whose centre agrees with the fit.
    """

    line: Centreline
    s_lo: float
    s_hi: float
    width_px: float
    height: float
    straightness_px: float
    sag_px: float
    inlier_frac: float


def _robust_polyfit(s: NDArray[np.float64], d: NDArray[np.float64], deg: int, *, min_tol: float = 0.4,
                    iterations: int = 4) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Polynomial fit ``d(s)`` (coefficients low -> high) with iterative MAD rejection."""
    ok = np.isfinite(d)
    coef = np.zeros(deg + 1)
    for _ in range(iterations):
        if ok.sum() < deg + 3:
            return coef, ok
        sc = max(1.0, float(np.abs(s[ok]).max()))
        V = np.vander(s[ok] / sc, deg + 1, increasing=True)
        cf, *_ = np.linalg.lstsq(V, d[ok], rcond=None)
        coef = cf / sc ** np.arange(deg + 1)
        res = d - np.polyval(coef[::-1], s)
        r = res[ok]
        tol = max(min_tol, 3.5 * 1.4826 * float(np.median(np.abs(r - np.median(r)))))
        new = np.isfinite(res) & (np.abs(res) <= tol)
        if np.array_equal(new, ok):
            break
        ok = new
    return coef, ok


def refine_line(image: NDArray[np.uint8], channel: int, invert: bool, line: Centreline, s: NDArray[np.float64],
                *, search_px: float, width_px: float | None = None, min_inlier_frac: float = 0.35,
                ) -> LineFit | str:
    """Refine a centreline from cross-sections at positions ``s`` (M,) within ``+-search_px`` of ``line``.

    Returns a :class:`LineFit`, or a reason string when no consistent thread is found.
    """
    R = int(np.ceil(search_px))
    t = np.arange(-R, R + 1, dtype=np.float64)
    strip = sample_strip(image, channel, line, s, t, invert=invert)
    hw = 0.5 * (width_px if width_px else 0.5 * R) + 1.5
    hw = min(hw, R - 5.0)
    if hw < 1.0:
        return "search strip too narrow"
    centre, height = ridge_centres(strip, t, half_window=hw)
    good = np.isfinite(centre) & (height > 0)
    if good.sum() < 6:
        return "no suture ridge in the search strip"
    hmed = float(np.median(height[good]))
    strong = good & (height > 0.5 * hmed)
    coef2, inl = _robust_polyfit(s, np.where(strong, centre, np.nan), 2)
    frac = float(inl.sum()) / s.size
    if frac < min_inlier_frac:
        return f"suture centre not consistent along the line (inliers {frac:.0%} < {min_inlier_frac:.0%})"
    # thread extent: largest run of inliers allowing gaps (markers, vessels) of a few samples
    step = float(np.median(np.diff(s))) if s.size > 1 else 1.0
    gap = max(3, int(np.ceil(60.0 / step)))
    ii = np.flatnonzero(inl)
    splits = np.flatnonzero(np.diff(ii) > gap)
    groups = np.split(ii, splits + 1)
    g = max(groups, key=len)
    s_lo, s_hi = float(s[g[0]]), float(s[g[-1]])
    sel = inl.copy()
    sel[: g[0]] = False
    sel[g[-1] + 1:] = False
    total = line.offset(s) + centre  # thread centre offsets from the reference line
    coef1, _ = _robust_polyfit(s, np.where(sel, total, np.nan), 1, iterations=1)
    res1 = total[sel] - np.polyval(coef1[::-1], s[sel])
    straight = float(np.sqrt(np.mean(res1 ** 2))) if res1.size else float("nan")
    coef2, _ = _robust_polyfit(s, np.where(sel, centre, np.nan), 2, iterations=2)
    new_line = Centreline(line.origin_px, line.direction, line.quad + coef2)
    half = 0.5 * (s_hi - s_lo)
    sag = abs(float(new_line.quad[2])) * half * half
    cols = np.flatnonzero(sel)
    if cols.size > 40:
        cols = cols[np.linspace(0, cols.size - 1, 40).astype(int)]
    width = _ridge_fwhm(strip, t, centre, height, cols)
    return LineFit(new_line, s_lo, s_hi, width, float(np.median(height[sel])), straight, sag,
                   float(sel.sum()) / max(1, s[(s >= s_lo) & (s <= s_hi)].size))


def _median(v: NDArray[np.float64]) -> float:
    """``np.median`` of a finite 1-D array, without its overhead (same value)."""
    v = np.sort(v)
    m = v.size // 2
    return float(v[m]) if v.size % 2 else float(0.5 * (v[m - 1] + v[m]))


def _ridge_fwhm(strip: NDArray[np.float64], t: NDArray[np.float64], centre: NDArray[np.float64],
                height: NDArray[np.float64], cols: NDArray[np.intp]) -> float:
    """Median full width at half maximum of the ridge over columns ``cols`` (linear edges), px; NaN if none."""
    w = _kernels.ridge_fwhm(np.ascontiguousarray(strip, dtype=np.float64), float(t[0]), centre, height,
                            np.ascontiguousarray(cols, dtype=np.intp))
    w = w[np.isfinite(w)]
    return _median(w) if w.size else float("nan")


def image_extent(line: Centreline, width: int, height: int, *, margin_px: float = 2.0) -> tuple[float, float]:
    """Arc-parameter range of a (straight) line inside the image; see :func:`s_range_in_image`."""
    return s_range_in_image(line.origin_px, line.direction, width, height, margin_px=margin_px)
