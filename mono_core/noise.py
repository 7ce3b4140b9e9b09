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
the two estimates is used. When neither difference shows an excess, the jitter may be SMALLER than propagated:
the profile noise and the fit residual that the propagation uses are spatial (a braid, a specular stripe, ragged
band ends, the tissue texture seen through the profile's outer lines), and most of what they hold moves with
the thread - a per-marker constant that the tare removes, not frame-to-frame noise. Then :attr:`ExcessNoise.scale`
(< 1, the same moment equation solved for a factor of the propagated variances; at least ``scale_min``) is the
factor the propagated sigmas may be multiplied by (``TrackerConfig.noise_scale_min``; off by default, see
:data:`SCALE_MIN`); the slow part of the error (what the differences remove) would be left to the consumer's own
checks (``stereo.noise``: the chi-squares over a window).
No per-look constant: the window's data decide. The orders and the lag were chosen on
rendered ``oblique`` and ``rigid`` scenes (1280x1024 at 15 frames/s, seed 1) and small ``oblique`` ones under JPEG
(seeds 33, 45); the tests check other seeds and looks.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from . import _kernels
from .stats import chi2_cdf

_CLIP = 3.5 ** 2
#: The lag of the slow (third) difference (frames): errors correlated over a few frames are seen
SLOW_LAG = 4
#: A floor for the factor the data may apply to the propagated sigmas (:attr:`ExcessNoise.scale`), when it is
#: enabled (``TrackerConfig.noise_scale_min`` < 1; off by default). The jitter is a lower bound of the error that
#: matters: the differences remove its slow part (perspective- and shape-dependent bias, clutter the thread
#: slides over), which the tare does not. On random looks 0-2 and defocus, motion blur, JPEG 20
#: (``bench/bench_mono_precision.py``, 1280x1024) (slow + fast error) / propagated sigma is 0.26-0.8, 0.51 under
#: defocus; a floor of 0.2 left 3 % of defocused frames beyond 4 sigma. The window's one factor is also wrong
#: for blur that comes in bursts (``motion_blur``: the propagated sigma is inflated in the bursts only, the factor
#: shrinks the frames between them too: 79 % within 2 sigma at half size with 0.5), hence off by default.
SCALE_MIN = 0.5
#: A frame whose markers moved more than this along the thread since the last frame (px) is left out of the
#: differences: the systematic residual pattern about the lattice (lens distortion, up to ~1.5 px over a
#: 1000 px thread) belongs to the image position, and the second difference of a pattern ``r(s)`` swept at
#: ``v`` px per frame is ``~ r'' v^2`` (~6e-6 / px x v^2: 0.06 px at 100 px per frame, 6e-4 px at 10), which
#: is not noise. ``leave_view`` (90 frames: slides of up to 120 px per frame) gave an excess of 0.06 px for the
#: 60 frames after a slide with it, when the markers' errors were 0.01-0.02 px; the presets move 1-3 px per frame.
MAX_STEP_PX = 10.0
#: (frame offsets back in time, coefficients) of the two differences
_PATTERNS = (((0, 1, 2), (1.0, -2.0, 1.0)), ((0, SLOW_LAG, 2 * SLOW_LAG, 3 * SLOW_LAG), (1.0, -3.0, 3.0, -1.0)))
#: E[min(X, c)] for X ~ chi-square(1): E[X; X < c] + c P(X > c), with x f_1(x) = f_3(x)
_CLIPPED_MEAN = chi2_cdf(_CLIP, 3) + _CLIP * (1.0 - chi2_cdf(_CLIP, 1))


class ExcessNoise:
    """Sliding-window estimate of the excess per-marker localisation noise (px), :attr:`value`, and of the
    factor (<= 1) of the propagated sigmas when they are larger than the jitter, :attr:`scale` (NaN: not yet).

    Parameters
    ----------
    window : int
        Frames in the window.
    scale_min : float
        The floor of :attr:`scale` (1: never below 1, the propagated sigmas are never shrunk).
    min_samples : int
        Fewest residual differences before an estimate is given.
    every : int
        Re-estimate every this many frames (the window changes slowly).

    Notes
    -----
    Per frame only the lattice residuals are computed (compiled) and written into ring buffers indexed by
    identity; the differences and the estimate are one compiled call every ``every`` frames
    (:func:`mono_core._kernels.excess_from_ring`; numpy reference :meth:`estimate_reference`).
    """

    def __init__(self, window: int = 60, *, min_samples: int = 24, every: int = 5,
                 scale_min: float = SCALE_MIN) -> None:
        self.window = int(window)
        self.scale_min = float(min(max(scale_min, 0.05), 1.0))
        self.min_samples = int(min_samples)
        self.every = max(1, int(every))
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new track)."""
        self._S = self.window + 3 * SLOW_LAG + 1
        self._alloc(0)
        self._t = -1  # the last frame's index
        self._n = 0  # frames in the rings (consecutive ones: a break restarts the count)
        self._count = 0
        self.value = float("nan")
        self.scale = float("nan")

    def _alloc(self, n: int) -> None:
        self._R = np.full((self._S, n), np.nan)
        self._QV = np.full((self._S, n), np.nan)
        self._Q = np.full((self._S, n), np.nan)
        self._key = np.full(self._S, -1, dtype=np.int64)

    def break_sequence(self) -> None:
        """The next frame does not follow the last one (a lost frame): no difference across the gap."""
        self._t += 1
        self._n = 0
        self._key[self._t % self._S] = -1

    def update(self, ids: NDArray[np.int64], s: NDArray[np.float64], sigma: NDArray[np.float64],
               step_px: float = 0.0) -> float:
        """Add one frame's measured markers (identities, abscissae px, propagated sigmas px) and how far they
        moved along the thread since the last frame (px; beyond :data:`MAX_STEP_PX` the frame's residuals are
        not used); return the current estimate (NaN until ``min_samples`` differences are in)."""
        if self.window <= 0:
            return float("nan")
        ids = np.asarray(ids, dtype=np.int64)
        self._t += 1
        row = self._t % self._S
        self._n += 1
        self._key[row] = -1
        if ids.size and int(ids[-1]) >= self._R.shape[1]:
            self._alloc(max(int(ids[-1]) + 1, 8))
            self._n = 1
        self._R[row] = np.nan
        self._QV[row] = np.nan
        self._Q[row] = np.nan
        if 4 <= ids.size and int(ids[-1]) < 63 and not abs(step_px) > MAX_STEP_PX:
            # equal weights: a fit whose weights changed between the frames would move the (systematic, ~0.1 px)
            # residual pattern by more than the noise
            ok, r, q = _kernels.lattice_residuals(np.ascontiguousarray(ids, dtype=np.float64),
                                                  np.ascontiguousarray(s, dtype=np.float64))
            if ok:
                self._R[row, ids] = r
                self._QV[row, ids] = q * np.asarray(sigma, dtype=np.float64) ** 2
                self._Q[row, ids] = q
                self._key[row] = int(np.bitwise_or.reduce(np.left_shift(1, ids)))
        self._count += 1
        if self._count % self.every == 0 or not math.isfinite(self.value):
            e, f = _kernels.excess_from_ring(self._R, self._QV, self._Q, self._key, self._t, self._n, self.window,
                                             SLOW_LAG, _CLIP, _CLIPPED_MEAN, self.min_samples, self.scale_min ** 2)
            self.value, self.scale = float(e), float(f)
        return self.value

    def estimate_reference(self) -> tuple[float, float]:
        """:func:`mono_core._kernels.excess_from_ring` on the current rings with array operations (tests):
        ``(excess, scale)``."""
        from ._reference import excess_solve, scale_solve

        best = float("nan")
        best_f = float("nan")
        S = self._S
        for offs, coef in _PATTERNS:
            terms = []
            t0 = max(self._t - self.window + 1, self._t - self._n + 1 + offs[-1])
            for t in range(t0, self._t + 1):
                rows = [(t - o) % S for o in offs]
                if self._key[rows[0]] < 0 or any(self._key[r] != self._key[rows[0]] for r in rows):
                    continue
                c = np.asarray(coef)[:, None]
                d = (c * self._R[rows]).sum(axis=0)
                A = (c * c * self._QV[rows]).sum(axis=0)
                B = (c * c * self._Q[rows]).sum(axis=0)
                good = np.isfinite(self._R[rows[0]]) & (B > 1e-3)
                terms.append((d[good] ** 2, A[good], B[good]))
            if not terms:
                continue
            d2, A, B = (np.concatenate([x[k] for x in terms]) for k in range(3))
            if d2.size >= self.min_samples:
                e = excess_solve(d2, A, B, _CLIP, _CLIPPED_MEAN)
                best = e if not math.isfinite(best) else max(best, e)
                f = 1.0 if e > 0.0 else scale_solve(d2, A, _CLIP, _CLIPPED_MEAN, self.scale_min ** 2)
                best_f = f if not math.isfinite(best_f) else max(best_f, f)
        if math.isfinite(best) and best > 0.0:
            best_f = 1.0
        return best, best_f
