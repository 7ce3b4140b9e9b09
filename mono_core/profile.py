"""Sub-pixel sampling of an image along a (slightly curved) suture centreline.

Geometry (see ``docs/conventions.md``): pixel (0, 0) is the centre of the top-left pixel; points are (x, y).
A centreline is described by an origin ``origin_px`` (2,), a unit direction ``u`` (2,), its left normal
``n = (-u_y, u_x)`` and a quadratic offset ``d(s) = q0 + q1 s + q2 s^2`` along ``n``: the point at arc
parameter ``s`` (px) and cross offset ``t`` (px) is ``origin + s u + (d(s) + t) n``.

Only the requested samples are read (a vectorised bilinear gather on a flat *view* of the image): the whole
image is never copied or converted, which keeps tracking cost proportional to the strip, not the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._kernels import profile_lines as _profile_lines
from ._kernels import profile_mean, profile_weighted, strip_samples
from .errors import InputError

EDGE_MARGIN_PX = 1.6
"""Distance inside the thread edges (its FWHM) at which a profile line starts to count (2 x the 0.8 px optics
blur of the default look); it counts fully 1 px further in (:func:`profile_lines`)."""


@dataclass(frozen=True)
class Centreline:
    """A suture centreline in one image (px, image frame of ``docs/conventions.md``).

    Attributes
    ----------
    origin_px : (2,) float64
        A point of the reference line.
    direction : (2,) float64
        Unit vector along the suture (the marker order).
    quad : (3,) float64
        ``(q0, q1, q2)`` of the offset ``d(s) = q0 + q1 s + q2 s^2`` along the normal, px.
    """

    origin_px: NDArray[np.float64]
    direction: NDArray[np.float64]
    quad: NDArray[np.float64]

    @property
    def normal(self) -> NDArray[np.float64]:
        """(2,) left normal ``(-u_y, u_x)``."""
        return np.array([-self.direction[1], self.direction[0]])

    def offset(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Offset ``d(s)`` (px) of the centreline from the reference line at arc parameter(s) ``s``."""
        q0, q1, q2 = self.quad
        return q0 + s * (q1 + s * q2)

    def points(self, s: NDArray[np.float64], t: NDArray[np.float64] | float = 0.0) -> NDArray[np.float64]:
        """Image points (..., 2) px at arc parameter ``s`` and cross offset ``t`` (broadcast)."""
        s = np.asarray(s, dtype=np.float64)
        d = self.offset(s) + t
        (ox, oy), (ux, uy) = self.origin_px.tolist(), self.direction.tolist()
        if d.shape != s.shape:
            d, s = np.broadcast_arrays(d, s)
        out = np.empty(s.shape + (2,))
        out[..., 0] = ox + s * ux + d * -uy  # origin + s u + d n, n = (-u_y, u_x)
        out[..., 1] = oy + s * uy + d * ux
        return out

    def line_px(self) -> NDArray[np.float64]:
        """(3,) ``(a, b, c)`` of the best straight line ``a x + b y + c = 0`` with ``a^2 + b^2 = 1``.

        The straight part ``q0 + q1 s`` of the offset is folded in; the curvature ``q2`` is ignored.
        """
        q0, q1, _ = self.quad.tolist()
        (ox, oy), (dx, dy) = self.origin_px.tolist(), self.direction.tolist()
        ux, uy = dx + q1 * -dy, dy + q1 * dx  # u = d + q1 n
        h = math.hypot(ux, uy)
        ux, uy = ux / h, uy / h
        px, py = ox + q0 * -dy, oy + q0 * dx  # origin + q0 n
        return np.array([-uy, ux, -(-uy * px + ux * py)])


def s_range_in_image(origin_px: NDArray[np.float64], direction: NDArray[np.float64], width: int, height: int,
                     *, margin_px: float = 1.0) -> tuple[float, float]:
    """Range of ``s`` for which ``origin + s direction`` lies inside the image shrunk by ``margin_px``.

    Returns ``(nan, nan)`` when the line misses the image.
    """
    lo, hi = -np.inf, np.inf
    for k, size in ((0, width), (1, height)):
        a, b = margin_px, size - 1 - margin_px
        o, d = origin_px[k], direction[k]
        if abs(d) < 1e-12:
            if not (a <= o <= b):
                return float("nan"), float("nan")
            continue
        s0, s1 = (a - o) / d, (b - o) / d
        lo, hi = max(lo, min(s0, s1)), min(hi, max(s0, s1))
    if not lo < hi:
        return float("nan"), float("nan")
    return float(lo), float(hi)


def sample_bilinear(image: NDArray[np.uint8], channel: int, x_px: NDArray[np.float64], y_px: NDArray[np.float64],
                    ) -> NDArray[np.float64]:
    """Bilinear samples of one channel at points ``(x_px, y_px)`` (any matching shape), float64 grey levels.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 (C-contiguous or a strided view)
    channel : int
        Channel index (0..2, BGR) for a 3-channel image; ignored for a grey image.
    x_px, y_px : array of float
        Sample points, pixel centres at integers. Points outside ``[0, W-1] x [0, H-1]``, and NaN points, give
        NaN.

    Returns
    -------
    values : float64 array, shape of ``x_px``
    """
    h, w = image.shape[:2]
    nc = 1 if image.ndim == 2 else image.shape[2]
    x = np.asarray(x_px, dtype=np.float64)
    y = np.asarray(y_px, dtype=np.float64)
    if (x.size and image.itemsize == 1 and image.strides[-1] == 1 and (nc == 1 or image.strides[1] == nc)
            and x.min() >= 0.0 and y.min() >= 0.0 and x.max() < w - 1 and y.max() < h - 1):
        # fast path (tracking strips): all samples strictly inside; a flat view of the pixels (also of a
        # row-strided view such as one half of a side-by-side frame), no clipping, no masks
        rs = image.strides[0]  # bytes = elements per row (uint8)
        if image.flags.c_contiguous:
            flat = image.reshape(-1)
        else:
            flat = np.lib.stride_tricks.as_strided(image, shape=((h - 1) * rs + w * nc,), strides=(1,),
                                                   writeable=False)
        x0 = x.astype(np.intp)
        y0 = y.astype(np.intp)
        fx = x - x0
        fy = y - y0
        base = y0 * rs + x0 * nc + (channel if nc > 1 else 0)
        v00 = flat[base].astype(np.float64)
        v10 = flat[base + rs].astype(np.float64)
        top = v00 + fx * (flat[base + nc] - v00)
        bot = v10 + fx * (flat[base + (rs + nc)] - v10)
        return top + fy * (bot - top)
    inside = (x >= 0.0) & (x <= w - 1) & (y >= 0.0) & (y <= h - 1)
    xc = np.clip(np.where(inside, x, 0.0), 0.0, w - 1.000001)  # NaN points: outside, never a wild index
    yc = np.clip(np.where(inside, y, 0.0), 0.0, h - 1.000001)
    x0 = xc.astype(np.intp)
    y0 = yc.astype(np.intp)
    fx = xc - x0
    fy = yc - y0
    if image.flags.c_contiguous:
        flat = image.reshape(-1)  # a view
        base = (y0 * w + x0) * nc + (channel if nc > 1 else 0)
        v00 = flat[base]
        v01 = flat[base + nc]
        v10 = flat[base + w * nc]
        v11 = flat[base + (w + 1) * nc]
    else:  # a strided view (e.g. one half of a side-by-side frame): index it, never copy it
        plane = image if nc == 1 else image[..., channel]
        v00 = plane[y0, x0]
        v01 = plane[y0, x0 + 1]
        v10 = plane[y0 + 1, x0]
        v11 = plane[y0 + 1, x0 + 1]
    top = v00 + fx * (v01.astype(np.float64) - v00)
    bot = v10 + fx * (v11.astype(np.float64) - v10)
    out = top + fy * (bot - top)
    if not inside.all():
        out = np.where(inside, out, np.nan)
    return out


def kernel_line_args(image: NDArray[np.uint8], channel: int, line: Centreline) -> tuple:
    """The leading arguments of the compiled strip kernels (:mod:`mono_core._kernels`): the image as
    (H, W, C) (a view; a grey image gets C = 1), the channel, then the centreline's origin, direction and
    quadratic offset as floats."""
    grey = image.ndim == 2
    (ox, oy), (ux, uy), (q0, q1, q2) = line.origin_px.tolist(), line.direction.tolist(), line.quad.tolist()
    return (image[:, :, None] if grey else image, 0 if grey else int(channel), ox, oy, ux, uy, q0, q1, q2)


def sample_strip(image: NDArray[np.uint8], channel: int, line: Centreline, s: NDArray[np.float64],
                 t: NDArray[np.float64], *, invert: bool = False) -> NDArray[np.float64]:
    """Samples on the grid ``t`` (K,) x ``s`` (M,) around a centreline: ``(K, M)`` float64 grey levels.

    ``invert`` returns ``255 - value`` (the suture made light). Outside the image: NaN.
    """
    s = np.asarray(s, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if image.dtype == np.uint8 and s.ndim == 1 and t.ndim == 1:
        # compiled: the same samples as sample_bilinear, one loop instead of ~20 array operations
        return strip_samples(*kernel_line_args(image, channel, line), s, t, bool(invert))
    d = line.offset(s)[None, :] + t[:, None]  # (K, M)
    u, n = line.direction, line.normal
    x = line.origin_px[0] + s[None, :] * u[0] + d * n[0]
    y = line.origin_px[1] + s[None, :] * u[1] + d * n[1]
    v = sample_bilinear(image, channel, x, y)
    return 255.0 - v if invert else v


def line_profile(image: NDArray[np.uint8], channel: int, line: Centreline, s: NDArray[np.float64], *,
                 half_width: int, spacing_px: float = 1.0, invert: bool = False) -> NDArray[np.float64]:
    """Multi-line intensity profile along a centreline (the paper's Sec. 2.1.3).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8
    channel : int
    line : Centreline
    s : (M,) float
        Arc parameters of the samples along the line, px.
    half_width : int
        ``N``: the mean over the ``2 N + 1`` parallel lines at cross offsets ``k * spacing_px``,
        ``k = -N..N``.
    spacing_px : float
    invert : bool

    Returns
    -------
    profile : (M,) float64
        Mean grey level; NaN where any of the lines leaves the image.
    """
    t = np.arange(-half_width, half_width + 1, dtype=np.float64) * spacing_px
    s = np.asarray(s, dtype=np.float64)
    if image.dtype == np.uint8 and s.ndim == 1:
        return profile_mean(*kernel_line_args(image, channel, line), np.ascontiguousarray(s), t, bool(invert))
    return sample_strip(image, channel, line, s, t, invert=invert).sum(axis=0) / t.size  # = mean(axis=0)


def profile_lines(width_px: float, *, half_width: int | None = None,
                  margin_px: float = EDGE_MARGIN_PX) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cross offsets (px) and weights of the multi-line profile of a thread ``width_px`` wide (its FWHM).

    ``half_width`` given: the ``2 N + 1`` lines ``-N..N`` at weight 1 (the paper's profile). Else each line
    ``k`` (1 px apart) weighs ``clip(width / 2 - |k| - margin_px, 0, 1)``: it starts to count ``margin_px``
    inside the edges and counts fully from 1 px further in. Lines near the edges carry tissue blurred in (a
    few % at 1.5 px from the edge under a 1.4 px optics blur); the tissue is static while the thread slides
    over it, so it moves the marker centres slowly (a drift the tare does not remove). The fade also makes the
    profile a continuous function of the width (a hard line count jumps as the width crosses a threshold).
    The centre line alone when no other line weighs anything (a thin or unknown thread).

    Returns
    -------
    t, w : (K,) float64
        Offsets (symmetric, ``-kmax..kmax``) and weights (all > 0, at most 1).
    """
    if half_width is not None and int(half_width) < 0:
        raise InputError(f"half_width must be >= 0, got {half_width!r}")
    return _profile_lines(float(width_px), -1 if half_width is None else int(half_width), float(margin_px))


def weighted_profile(image: NDArray[np.uint8], channel: int, line: Centreline, s: NDArray[np.float64],
                     t: NDArray[np.float64], w: NDArray[np.float64], *, invert: bool = False) -> NDArray[np.float64]:
    """Multi-line profile with weighted lines (:func:`profile_lines`): ``sum_k w_k line_k / sum_k w_k``, (M,)
    float64; NaN where any line leaves the image. With unit weights the same values as :func:`line_profile`."""
    s = np.ascontiguousarray(s, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.float64)
    w = np.ascontiguousarray(w, dtype=np.float64)
    if t.shape != w.shape or t.ndim != 1 or not t.size or not w.sum() > 0:
        raise InputError("t and w must be 1-D of the same size with a positive sum of weights")
    if image.dtype == np.uint8 and s.ndim == 1:
        return profile_weighted(*kernel_line_args(image, channel, line), s, t, w, bool(invert))
    return (w[:, None] * sample_strip(image, channel, line, s, t, invert=invert)).sum(axis=0) / w.sum()
