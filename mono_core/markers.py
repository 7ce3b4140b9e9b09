"""Markers in a suture intensity profile: template, normalised cross-correlation (paper eq. 2), sub-pixel
centres: the paper's eq. 3 ``quadratic5``; ``fit`` (the default), a least-squares fit of the template's shift,
gain and offset to the profile (a matched filter: only the marker edges carry weight); ``centroid``, a
background-subtracted centroid.

The profile is the multi-line mean along the suture with the suture made *light*; a marker is a dark dip.
Positions are sample indices of the profile (floats; multiply by the sample spacing to get px).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray

from . import _kernels
from .errors import InputError
from .stats import erf
from .types import SUBPIXEL_METHODS  # noqa: F401 - re-exported: the names live in the light mono_core.types

log = logging.getLogger(__name__)


def dip_template(length_px: float, *, blur_sigma_px: float = 1.0, margin_px: float | None = None,
                 ) -> NDArray[np.float64]:
    """A marker template: a dark box of ``length_px`` blurred by a Gaussian, on a light plateau.

    Returns
    -------
    template : (T,) float64, T odd, values in [0, 1] (1 = thread, 0 = marker), centred on index T // 2.
    """
    if not length_px > 0:
        raise InputError(f"length_px must be > 0, got {length_px!r}")
    m = max(3.0, 0.5 * length_px) if margin_px is None else margin_px
    half = int(np.ceil(length_px / 2.0 + m))
    x = np.arange(-half, half + 1, dtype=np.float64)
    sg = max(blur_sigma_px, 0.3) * np.sqrt(2.0)
    box = 0.5 * (erf((x + length_px / 2.0) / sg) - erf((x - length_px / 2.0) / sg))
    return 1.0 - box


def ncc(profile: NDArray[np.float64], template: NDArray[np.float64]) -> NDArray[np.float64]:
    """Normalised cross-correlation (paper eq. 2) of a template slid along a profile.

    Parameters
    ----------
    profile : (M,) float
    template : (T,) float, T <= M

    Returns
    -------
    r : (M - T + 1,) float64
        ``r[k]`` correlates ``profile[k:k+T]`` with the template, in [-1, 1]; 0 where the window is flat,
        NaN where it contains NaN. The template centre is at profile index ``k + T // 2``.
    """
    p = np.asarray(profile, dtype=np.float64)
    t = np.asarray(template, dtype=np.float64)
    T = t.size
    if p.size < T:
        return np.empty(0)
    tz = t - t.mean()
    tn = np.sqrt(tz @ tz)
    win = np.lib.stride_tricks.sliding_window_view(p, T)
    num = win @ tz  # sum (p - pbar)(t - tbar) = sum p (t - tbar)
    mean = win.mean(axis=1)
    dev = win - mean[:, None]
    var = np.einsum("ij,ij->i", dev, dev)  # direct (no cumulative-sum cancellation)
    den = np.sqrt(var) * tn
    flat = var <= 1e-10 * T * (mean * mean + 1.0)  # numerically flat window (relative to its level)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(flat, 0.0, num / np.where(flat, 1.0, den))
    return r


def dip_templates(lengths_px: NDArray[np.float64], size: int, *, blur_sigma_px: float = 1.0,
                  ) -> NDArray[np.float64]:
    """Templates like :func:`dip_template` for several marker lengths, all of odd ``size``: ``(n, size)``."""
    sg = max(blur_sigma_px, 0.3) * math.sqrt(2.0)
    return _kernels.dip_templates(np.ascontiguousarray(lengths_px, dtype=np.float64), int(size), float(sg))


def ncc_at(profile: NDArray[np.float64], template: NDArray[np.float64], k: NDArray[np.intp]) -> NDArray[np.float64]:
    """:func:`ncc` evaluated only at window starts ``k``: same values.

    ``template`` (T,) with ``k`` of any shape, or one template per row: ``template`` (n, T) with ``k`` (n, K).
    """
    p = np.asarray(profile, dtype=np.float64)
    t = np.asarray(template, dtype=np.float64)
    T = t.shape[-1]
    kk = np.asarray(k)
    if t.ndim == 2 and kk.ndim == 2 and kk.size and t.shape[0] == kk.shape[0]:
        if kk.min() < 0 or kk.max() > p.size - T:
            raise IndexError(f"window starts outside [0, {p.size - T}]")
        return _kernels.ncc_rows(np.ascontiguousarray(p), np.ascontiguousarray(t),
                                 np.ascontiguousarray(kk, dtype=np.intp))
    tz = t - t.sum(axis=-1, keepdims=True) / T
    tn = np.sqrt((tz * tz).sum(axis=-1))
    st = p.strides[0]  # = sliding_window_view(p, T), without its overhead
    win = np.lib.stride_tricks.as_strided(p, shape=(max(p.size - T + 1, 0), T), strides=(st, st),
                                          writeable=False)[np.asarray(k)]
    mean = win.sum(axis=-1) / T
    dev = win - mean[..., None]
    var = (dev * dev).sum(axis=-1)
    if t.ndim == 1:
        num = dev @ tz
    else:
        num = (dev @ tz[:, :, None])[..., 0]  # (n, K, T) @ (n, T, 1)
        tn = tn[:, None]
    flat = var <= 1e-10 * T * (mean * mean + 1.0)
    # not flat: var > 0, so the denominator is > 0 (or NaN with a NaN window: quiet, no warning)
    return np.where(flat, 0.0, num / np.where(flat, 1.0, np.sqrt(var) * tn))


def local_maxima(r: NDArray[np.float64], *, min_value: float, min_separation: int) -> NDArray[np.intp]:
    """Indices of local maxima of ``r`` >= ``min_value``, greedy non-maximum suppression, sorted ascending."""
    r = np.where(np.isfinite(r), r, -np.inf)
    if r.size < 3:
        return np.empty(0, dtype=np.intp)
    cand = np.flatnonzero((r[1:-1] >= r[:-2]) & (r[1:-1] > r[2:]) & (r[1:-1] >= min_value)) + 1
    cand = cand[np.argsort(-r[cand], kind="stable")]
    keep: list[int] = []
    for c in cand:
        if all(abs(int(c) - k) >= min_separation for k in keep):
            keep.append(int(c))
    return np.sort(np.asarray(keep, dtype=np.intp))


def subpixel_quadratic5(r: NDArray[np.float64], peaks: NDArray[np.intp]) -> NDArray[np.float64]:
    """The paper's eq. 3: vertex of the least-squares parabola through the 5 correlation values around each
    integer peak. Returns the refined positions (indices of ``r``, float); NaN when not a maximum or when the
    vertex falls more than 1 sample from the peak."""
    peaks = np.asarray(peaks, dtype=np.intp)
    out = np.full(peaks.shape, np.nan)
    ok = (peaks >= 2) & (peaks <= r.size - 3)
    if not ok.any():
        return out
    k = peaks[ok]
    y = np.stack([r[k + i] for i in range(-2, 3)], axis=-1)  # (n, 5)
    x = np.arange(-2, 3, dtype=np.float64)
    b = (y @ x) / 10.0
    a = (y @ (x * x) - 2.0 * y.sum(axis=-1)) / 14.0
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(a < 0, -b / (2.0 * a), np.nan)
    d = np.where(np.abs(d) <= 1.0, d, np.nan)
    out[ok] = k + d
    return out


def subpixel_centroid(profile: NDArray[np.float64], centres: NDArray[np.float64], *, length_px: float,
                      edge_px: float = 2.5, plateau_px: int = 4, iterations: int = 3,
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Background-subtracted centroid of each marker dip (the default sub-pixel estimator).

    For each marker the light plateau on both sides (``plateau_px`` samples just outside the window) gives a
    linear baseline; the centroid of ``baseline - profile`` over a window of half-width
    ``length_px / 2 + edge_px`` (with fractional end weights, so the estimate is continuous) is iterated
    ``iterations`` times from the integer start. Gain and offset changes cancel.

    Parameters
    ----------
    profile : (M,) float
        Suture made light; samples 1 px apart.
    centres : (n,) float
        Start positions (profile indices).
    length_px : float
        Marker length along the profile.

    Returns
    -------
    centre : (n,) float64
        Refined positions (profile indices); NaN when the window leaves the profile or the dip is not dark.
    depth : (n,) float64
        Dip depth (baseline minus the window's minimum), grey levels.
    weight_sum : (n,) float64
        ``sum(a_i w_i)``, needed for the uncertainty (:func:`centroid_sigma`).
    """
    p = np.asarray(profile, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64).copy()
    n = c.size
    h = length_px / 2.0 + edge_px
    hw = int(np.ceil(h + 1.0))
    offs = np.arange(-hw, hw + 1)
    depth = np.full(n, np.nan)
    wsum = np.full(n, np.nan)
    bad = np.zeros(n, dtype=bool)
    for _ in range(max(1, iterations)):
        bad |= ~np.isfinite(c)
        ci = np.rint(np.where(bad, 0.0, c)).astype(np.intp)
        lo = ci - hw - plateau_px
        hi = ci + hw + plateau_px
        bad |= (lo < 0) | (hi >= p.size) | ~np.isfinite(c)
        ci = np.where(bad, hw + plateau_px, ci)
        idx = ci[:, None] + offs[None, :]  # (n, W)
        idx = np.clip(idx, 0, p.size - 1)
        left = ci[:, None] - hw - 1 - np.arange(plateau_px)[None, :]
        right = ci[:, None] + hw + 1 + np.arange(plateau_px)[None, :]
        left = np.clip(left, 0, p.size - 1)
        right = np.clip(right, 0, p.size - 1)
        bl, br = p[left].mean(axis=1), p[right].mean(axis=1)
        xl = ci - hw - 1 - (plateau_px - 1) / 2.0
        xr = ci + hw + 1 + (plateau_px - 1) / 2.0
        slope = (br - bl) / (xr - xl)
        base = bl[:, None] + slope[:, None] * (idx - xl[:, None])
        w = base - p[idx]
        a = np.clip(h + 0.5 - np.abs(idx - c[:, None]), 0.0, 1.0)
        aw = a * w
        sw = aw.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            c_new = (aw * idx).sum(axis=1) / sw
        depth = (base - p[idx]).max(axis=1)
        wsum = sw
        bad |= ~(sw > 0) | ~np.isfinite(c_new) | (np.abs(c_new - c) > h)
        c = np.where(bad, np.nan, c_new)
    return c, np.where(bad, np.nan, depth), np.where(bad, np.nan, wsum)


def centroid_sigma(centre: NDArray[np.float64], weight_sum: NDArray[np.float64], *, length_px: float,
                   noise: float, edge_px: float = 2.5) -> NDArray[np.float64]:
    """1-sigma of :func:`subpixel_centroid` from the profile noise (grey levels per sample).

    First-order propagation of independent sample noise through ``c = sum(a_i w_i x_i) / sum(a_i w_i)``:
    ``sigma^2 = noise^2 sum(a_i^2 (x_i - c)^2) / (sum a_i w_i)^2`` (the window sum is symmetric about ``c``).
    """
    h = length_px / 2.0 + edge_px
    hw = int(np.ceil(h + 1.0))
    x = np.arange(-hw, hw + 1, dtype=np.float64)
    frac = np.asarray(centre) - np.floor(np.asarray(centre))
    # window relative to the (rounded) centre; average over the fractional position is accurate enough
    d = x[None, :] - (frac[:, None] - np.rint(frac)[:, None])
    a = np.clip(h + 0.5 - np.abs(d), 0.0, 1.0)
    s2 = (a * a * d * d).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return noise * np.sqrt(s2) / np.abs(weight_sum)


def profile_noise(profile: NDArray[np.float64], *, exclude: NDArray[np.bool_] | None = None,
                  block: int = 4) -> float:
    """Robust noise of a profile for estimators that sum smooth weights over many samples (grey levels).

    Interpolated samples are correlated (bilinear sampling of a tilted line mixes neighbouring pixels), so the
    per-sample scatter understates what a smooth weighted sum sees. This returns the *long-run* standard
    deviation per sample, ``sqrt(sum_k autocov(k))``: from the MAD of differences of adjacent sums of
    ``block`` samples (``var(B_{j+1} - B_j) = 2 block sigma^2``), which also removes slow trends.
    ``exclude`` (M,) marks samples (markers, ends) to ignore.
    """
    p = np.ascontiguousarray(profile, dtype=np.float64)
    ex = (np.zeros(p.size, dtype=bool) if exclude is None
          else np.ascontiguousarray(np.broadcast_to(np.asarray(exclude, dtype=bool), p.shape)))
    return float(_kernels.profile_noise(p, ex, int(block)))


def dark_runs(profile: NDArray[np.float64], lo: int, hi: int) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
    """Dark runs of a light profile between indices ``lo`` and ``hi`` (exclusive), by the mid-level threshold.

    Returns
    -------
    centres, lengths : (k,) float64
        Run centres (profile indices) and lengths (samples, with linear sub-sample edges); runs touching
        ``lo`` or ``hi`` are dropped.
    light, dark : float
        The thread (80th percentile) and marker (3rd percentile) levels used.
    """
    seg = np.asarray(profile[lo:hi], dtype=np.float64)
    if seg.size < 8 or not np.isfinite(seg).all():
        return np.empty(0), np.empty(0), float("nan"), float("nan")
    light = float(np.percentile(seg, 80))
    dark = float(np.percentile(seg, 3))
    thr = 0.5 * (light + dark)
    below = seg < thr
    edges = np.flatnonzero(np.diff(below.astype(np.int8)))
    starts = edges[~below[edges]] + 1 if edges.size else np.empty(0, np.intp)  # light->dark at edges[i]+1
    ends = edges[below[edges]] + 1 if edges.size else np.empty(0, np.intp)  # dark->light: first light index
    cs, ls = [], []
    for a in starts:
        later = ends[ends > a]
        if later.size == 0:
            break
        b = later[0]
        # fractional crossings
        fa = (seg[a - 1] - thr) / (seg[a - 1] - seg[a])
        fb = (thr - seg[b - 1]) / (seg[b] - seg[b - 1])
        xa, xb = a - 1 + fa, b - 1 + fb
        cs.append(lo + 0.5 * (xa + xb))
        ls.append(xb - xa)
    return np.asarray(cs), np.asarray(ls), light, dark


def subpixel_fit(profile: NDArray[np.float64], centres: NDArray[np.float64], *, length_px,
                 blur_px: float = 1.0, iterations: int = 3, fit_length: bool = True,
                 return_residual: bool = False) -> tuple[NDArray[np.float64], ...]:
    """Least-squares fit of a blurred-box dip model ``p(x) ~ B - A m(x - c; L)`` (the default estimator).

    Gauss-Newton on the centre ``c`` (and, with ``fit_length``, the marker length ``L``, which differs from
    marker to marker under perspective), with ``B`` (light level) and ``A`` (dip depth) free, over a window of
    ``L / 2 + 3 blur_px + 2`` around the current centre, iterated from the start. Only the edges of the dip carry
    weight for ``c`` (``dm/dc`` vanishes on the plateaus), so the estimate approaches the Cramer-Rao bound; the
    symmetric window keeps it unbiased when the true blur differs from the model.

    Parameters
    ----------
    profile : (M,) float
        Light thread with dark markers, samples 1 px apart.
    centres : (n,) float
        Start positions (profile indices).
    length_px : float or (n,) float
        Start marker lengths, px.
    blur_px : float
        Edge blur (Gaussian sigma) of the model, px.

    Returns
    -------
    centre : (n,) float64
        Refined positions (profile indices); NaN when the window leaves the profile, the fit is singular,
        the dip is not dark, or the fit diverges.
    depth : (n,) float64
        Fitted dip depth ``A``, grey levels.
    crlb_unit : (n,) float64
        ``sqrt([(J^T J)^-1]_cc) / A``: the 1-sigma of ``c`` per grey level of profile noise.
    length : (n,) float64
        Fitted (or given) marker lengths, px.
    residual_rms : (n,) float64
        Only with ``return_residual``: RMS of the fit residuals (grey levels, per degree of freedom, at the
        last linearisation); larger than the noise when the model does not fit (clutter, a partial occlusion).
    """
    p = np.asarray(profile, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64).copy()
    n = c.size
    La = np.asarray(length_px, dtype=np.float64)
    L = np.full(n, float(La)) if La.ndim == 0 else np.broadcast_to(La, (n,)).copy()
    L0 = L.copy()
    Lmax = float(np.maximum(L0.max(), 1.0)) if n else 1.0  # = np.max(L0, initial=1.0), NaN propagating
    hw = int(math.ceil(Lmax / 2.0 + 3.0 * blur_px + 2.0))
    if p.size < 2 * hw + 1:  # no window fits in the profile
        nan = np.full(n, np.nan)
        return (nan, nan.copy(), nan.copy(), L, nan.copy()) if return_residual else (nan, nan.copy(), nan.copy(), L)
    c_in = np.where(~np.isfinite(c) | ~(L > 1.0), np.nan, c)
    c, depth, unit, L, resid_rms = _kernels.dip_fit(np.ascontiguousarray(p), c_in, np.ascontiguousarray(L),
                                                    float(blur_px), hw, max(1, int(iterations)),
                                                    bool(fit_length))
    if return_residual:
        return c, depth, unit, L, resid_rms
    return c, depth, unit, L
