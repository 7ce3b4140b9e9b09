"""The excess localisation noise of the markers, estimated from the data.

The dip fit's noise propagation (``sigma_px`` before this) holds the profile's pixel noise and the marker's own
fit residual; what it misses - clutter moving behind the thread, blur, compression, a look the model does not
match - shows up as frame-to-frame jitter of the markers about the lattice they lie on
(:mod:`mono_core.lattice`). Per frame, the residuals ``r_k`` of the (equal-weight) lattice fit of the measured
markers are differenced over time (same markers). The systematic part of the residuals (lens distortion, the
perspective bias of the band centres, a non-uniform thread: up to ~1.5 px at 1280x1024) drifts as the thread
moves, by ~0.01-0.02 px per frame - as much as the noise - so the differences are of second and third order, which
remove a linear and a quadratic drift: ``d_k = r_k(t) - 2 r_k(t-1) + r_k(t-2)`` for white noise (the sensor,
compression of a moving image) and ``r(t) - 3 r(t-L) + 3 r(t-2L) - r(t-3L)`` with ``L =`` :data:`SLOW_LAG` for
errors that decorrelate over a few frames (clutter and compression blocks fixed in the image while the thread
slides over them, which a 1-frame difference cancels). The random part of ``d_k`` has variance
``sum_j c_j^2 (1 - h_k(t_j)) (sigma_k(t_j)^2 + e^2)`` (``c``: the difference's coefficients, ``h``: the leverage of
the equal-weight fit). The excess ``e`` is the value that makes the clipped mean of ``d^2 / var`` over a sliding
window equal its expectation for honest sigmas (a robust moment estimator; the clip at 3.5 sigma keeps a jump or
a passing highlight from inflating it), 0 when the propagated sigmas already explain the jitter; the larger of
the two estimates is used. No per-look constant: the window's data decide. The orders and the lag were chosen on
rendered ``oblique`` and ``rigid`` scenes (1280x1024 at 15 frames/s, seed 1) and small ``oblique`` ones under JPEG
(seeds 33, 45); the tests check other seeds and looks.
"""

from __future__ import annotations

import collections
import math

import numpy as np
from numpy.typing import NDArray
from scipy import special

from .lattice import fit_lattice, lattice_leverage

_CLIP = 3.5 ** 2
#: The lag of the slow (third) difference (frames): errors correlated over a few frames are seen
SLOW_LAG = 4
#: (frame offsets back in time, coefficients) of the two differences
_PATTERNS = (((0, 1, 2), (1.0, -2.0, 1.0)), ((0, SLOW_LAG, 2 * SLOW_LAG, 3 * SLOW_LAG), (1.0, -3.0, 3.0, -1.0)))
#: E[min(X, c)] for X ~ chi-square(1): E[X; X < c] + c P(X > c), with x f_1(x) = f_3(x)
_CLIPPED_MEAN = float(special.chdtr(3, _CLIP) + _CLIP * (1.0 - special.chdtr(1, _CLIP)))


class ExcessNoise:
    """Sliding-window estimate of the excess per-marker localisation noise (px).

    Parameters
    ----------
    window : int
        Frames in the window.
    min_samples : int
        Fewest residual differences before an estimate is given.
    every : int
        Re-estimate every this many frames (the window changes slowly).
    """

    def __init__(self, window: int = 60, *, min_samples: int = 24, every: int = 3) -> None:
        self.window = int(window)
        self.min_samples = int(min_samples)
        self.every = max(1, int(every))
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new track)."""
        self._frames = [collections.deque(maxlen=max(1, self.window)) for _ in _PATTERNS]
        self._hist: collections.deque = collections.deque(maxlen=3 * SLOW_LAG)
        self._count = 0
        self.value = float("nan")

    def break_sequence(self) -> None:
        """The next frame does not follow the last one (a lost frame): no difference across the gap."""
        self._hist.append(None)

    def update(self, ids: NDArray[np.int64], s: NDArray[np.float64], sigma: NDArray[np.float64]) -> float:
        """Add one frame's measured markers (identities, abscissae px, propagated sigmas px); return the
        current estimate (NaN until ``min_samples`` differences are in)."""
        if self.window <= 0:
            return float("nan")
        ids = np.asarray(ids, dtype=np.int64)
        cur = None
        if ids.size >= 4:
            # equal weights: a fit whose weights changed between the frames would move the (systematic, ~0.1 px)
            # residual pattern by more than the noise
            lat = fit_lattice(ids, s)
            if lat is not None:
                r = np.asarray(s, dtype=np.float64) - lat(ids)
                q = np.clip(1.0 - lattice_leverage(lat, ids, np.ones(ids.size)), 0.0, 1.0)
                cur = (ids, r, q, np.asarray(sigma, dtype=np.float64))
        if cur is not None:
            for (offsets, coef), buf in zip(_PATTERNS, self._frames):
                past = [cur] + [self._hist[-o] if len(self._hist) >= o else None for o in offsets[1:]]
                # the markers measured in all these frames (the fits differ otherwise)
                if any(f is None or not np.array_equal(f[0], cur[0]) for f in past):
                    continue
                d = sum(c * f[1] for c, f in zip(coef, past))
                A = sum(c * c * f[2] * f[3] ** 2 for c, f in zip(coef, past))
                B = sum(c * c * f[2] for c, f in zip(coef, past))
                good = B > 1e-3
                buf.append((d[good] ** 2, A[good], B[good]))
        self._hist.append(cur)
        self._count += 1
        if self._count % self.every == 0 or not math.isfinite(self.value):
            ests = [self._estimate(buf) for buf in self._frames]
            ests = [e for e in ests if math.isfinite(e)]
            self.value = max(ests) if ests else float("nan")
        return self.value

    def _estimate(self, frames: collections.deque) -> float:
        if not frames:
            return float("nan")
        d2 = np.concatenate([f[0] for f in frames])
        if d2.size < self.min_samples:
            return float("nan")
        A = np.concatenate([f[1] for f in frames])
        B = np.concatenate([f[2] for f in frames])

        def excess_stat(e2: float) -> float:
            return float(np.mean(np.minimum(d2 / (A + B * e2), _CLIP))) - _CLIPPED_MEAN

        if excess_stat(0.0) <= 0.0:
            return 0.0
        lo, hi = 0.0, float(np.median(d2 / B)) + 1e-12
        while excess_stat(hi) > 0.0:
            hi *= 4.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if excess_stat(mid) > 0.0:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-4 * hi:
                break
        return math.sqrt(0.5 * (lo + hi))
