"""Automatic colour channel choice (paper Sec. 2.1.1): the channel, and its sign, in which the suture stands
out most from the tissue around it, inverted if needed so that the suture is *light*."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .markers import profile_noise
from .profile import Centreline, line_profile, sample_strip


@dataclass(frozen=True)
class ChannelChoice:
    """The channel the suture is measured in.

    Attributes
    ----------
    index : int
        0, 1, 2 = B, G, R of a BGR image (0 for a grey image).
    invert : bool
        True when the suture is darker than its surroundings in that channel (values are ``255 - v``).
    contrast : float
        Suture minus surroundings in the (inverted) channel divided by the robust spread of the surroundings;
        a signal-to-clutter ratio (dimensionless).
    contrast_grey : float
        For a marker channel: thread minus marker level in grey levels.
    """

    index: int
    invert: bool
    contrast: float
    contrast_grey: float = float("nan")


def strip_contrast(strips: NDArray[np.float64], *, core: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Contrast of a ridge in cross-section strips ``(C, K, M)`` (C channels, K cross offsets x M positions).

    The central ``2 core + 1`` rows are the suture region, the outer quarter rows on both sides the
    surroundings. Returns ``(bright, dark)`` (C,) each: the upper quartile over positions of
    ``max(core) - median(outer)`` and of ``median(outer) - min(core)``, both divided by the MAD spread of the
    outer samples (never below 1 grey level). Positions where a sample is NaN (outside the image, in any
    channel) are ignored; with fewer than 4 left both are 0.
    """
    C, K = strips.shape[:2]
    mid = K // 2
    ok = np.isfinite(strips).all(axis=(0, 1))
    if ok.sum() < 4:
        return np.zeros(C), np.zeros(C)
    st = strips[:, :, ok]
    c = st[:, mid - core: mid + core + 1]
    q = max(2, K // 4)
    outer = np.concatenate([st[:, :q], st[:, -q:]], axis=1)  # (C, 2q, M)
    med = np.median(outer, axis=1)  # (C, M)
    spread = np.maximum(1.0, 1.4826 * np.median(np.abs(outer - med[:, None, :]).reshape(C, -1), axis=1))
    # upper quartile over positions: a thread covering only a quarter of the candidate line (an oblique suture
    # seen short, the rest of the line over tissue) still scores its own contrast
    bm = np.percentile(np.stack([c.max(axis=1) - med, med - c.min(axis=1)]), 75.0, axis=2)  # (2, C)
    return bm[0] / spread, bm[1] / spread


def choose_channel(image: NDArray[np.uint8], line: Centreline, s: NDArray[np.float64], *, half_width_px: float,
                   ) -> ChannelChoice:
    """Pick the channel and sign with the best suture/surroundings contrast along a candidate line.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 BGR
    line : Centreline
        Candidate suture line (may be off by a few px).
    s : (M,) float
        Positions along the line to test, px.
    half_width_px : float
        Half-width of the strip searched around the line (suture + uncertainty), px.
    """
    r = max(3, int(np.ceil(half_width_px)))
    t = np.arange(-2 * r, 2 * r + 1, dtype=np.float64)
    nch = 1 if image.ndim == 2 else 3
    bright, dark = strip_contrast(np.stack([sample_strip(image, ch, line, s, t) for ch in range(nch)]), core=r)
    best = ChannelChoice(0, False, -np.inf)
    for ch in range(nch):
        for val, inv in ((float(bright[ch]), False), (float(dark[ch]), True)):
            if val > best.contrast:
                best = ChannelChoice(ch, inv, val)
    return best


def choose_marker_channel(image: NDArray[np.uint8], line: Centreline, s: NDArray[np.float64], *,
                          half_width: int) -> ChannelChoice | None:
    """Pick the channel and sign in which the markers are the deepest dips of the thread's profile.

    The thread/tissue channel of :func:`choose_channel` is not always the best for the markers (a blue thread
    with black markers is dark in red, and so are its markers). For each channel and sign, the profile along
    ``line`` at ``s`` (M,) px is scored by ``(median - 2nd percentile) / noise``; ``invert`` is chosen so the
    markers are *dark*. Samples clipped in every channel (a white highlight, glare) are left out. Returns None
    when the profile leaves the image.
    """
    nch = 1 if image.ndim == 2 else 3
    profs = []
    for ch in range(nch):
        p = line_profile(image, ch, line, s, half_width=half_width)
        if not np.isfinite(p).all():
            return None
        profs.append(p)
    # glare: samples clipped (>= 245) in every channel, and 3 samples around them, are not the thread (a white
    # highlight would otherwise be the deepest "dip" of an inverted channel, and its depth the contrast)
    clipped = np.logical_and.reduce([p >= 245.0 for p in profs])
    if clipped.any():
        clipped = np.convolve(clipped.astype(np.float64), np.ones(7), mode="same") > 0
    use = ~clipped if (~clipped).sum() > 16 else np.ones(clipped.size, dtype=bool)
    best: ChannelChoice | None = None
    for ch in range(nch):
        p = profs[ch][use]
        noise = max(0.5, profile_noise(p)) if p.size > 16 else 1.0
        med = float(np.median(p))
        for inv, q in ((False, p), (True, 255.0 - p)):
            m = med if not inv else 255.0 - med
            depth = m - float(np.percentile(q, 2))
            score = depth / noise
            if best is None or score > best.contrast:
                best = ChannelChoice(ch, inv, score, depth)
    return best
