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
from .stats import chi2_cdf, chi2_isf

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


#: Inflated frames pooled by :class:`BurstScale` (a burst's blur rises and falls over 15-45 frames)
FRAMES = 10
#: A frame's median sigma above this times the track's sharp level is inflated (:class:`BurstScale`)
INFLATED = 1.5
#: The sharp level is the running minimum of the frames' median sigma, drifting up by this per frame (so that
#: a track that moves deeper, its markers smaller, follows)
FLOOR_DRIFT = 0.02
#: The last sharp frames whose residuals give each marker's pattern (a line in time through them), and the
#: fewest of them
SHARP_FRAMES = 20
SHARP_MIN = 8
#: :class:`BurstScale`'s factor is the upper bound of the sigma scale at this one-sided confidence (the
#: ``1 - BOUND_LEVEL`` lower quantile of the chi-square divides the pooled statistic)
BOUND_LEVEL = 0.8
#: Fewest pooled degrees of freedom before :class:`BurstScale` narrows (3 frames of 5 markers): with 2 the
#: bound fell below half the true scale in 5 % of the bursts' first frames (synthetic lattices)
MIN_DOF = 6
#: The smallest factor :class:`BurstScale` applies
BURST_SCALE_MIN = 0.2


class BurstScale:
    """A frame's factor (<= 1) on its propagated sigmas when they are inflated above the track's sharp level
    (a burst of motion blur) more than the markers' scatter about their lattice says.

    Under linear motion blur the dip fit's residual (a dip model that does not match a smeared band) inflates
    ``sigma_px`` 3-10x in most bursts while the markers' errors grow much less (``motion_blur`` seed 0, 1280x1024:
    bursts 2-5, sigma 0.10-0.17 px, errors 0.02-0.04 px), but not in every burst (burst 1: sigma 0.09, errors
    0.09 px); the residual's part odd about the centre (what could bias a symmetric fit) is no guide either
    (it gave 2-8x too small a sigma in the bursts). What does tell is the markers' consistency in the frame:
    the residuals ``r_k`` of the (equal-weight) lattice fit minus each marker's residual pattern in the sharp
    frames (learned while the frame's median sigma is within :data:`INFLATED` of the track's sharp level:
    lens distortion, band centre bias; the tare is taken then too). Over the last :data:`FRAMES` inflated
    frames ``T = sum d^2 / sigma^2`` has ``dof = sum (1 - h)`` degrees of freedom for honest sigmas; the factor
    is the one-sided 80 % upper bound of the sigma scale, ``sqrt(T / chi2_isf(0.8, dof))``
    (:data:`BOUND_LEVEL`; 1 until :data:`MIN_DOF` are pooled), within
    [:data:`BURST_SCALE_MIN`, 1], and never below the sharp level over the frame's median sigma. It is 1 in a
    frame that is not inflated (defocus or a look whose sigma is always high is the track's level: unchanged).

    Errors common to the markers (a shift, a scale along the thread) are absorbed by the lattice and not seen
    here; they are what the stereo stage's window chi-squares and its tare handle.
    """

    def __init__(self, frames: int = FRAMES, *, scale_min: float = BURST_SCALE_MIN) -> None:
        self.frames = int(frames)
        self.scale_min = float(scale_min)
        self.reset()

    def reset(self) -> None:
        """Forget the residual pattern and the sharp level (a new track)."""
        self._ref = np.full((SHARP_FRAMES, 0), np.nan)  # (SHARP_FRAMES, ids): the sharp frames' residuals
        self._ref_t = np.full(SHARP_FRAMES, np.nan)  # their frame numbers
        self._t = 0
        self._floor = float("nan")
        self._hist: list[tuple[float, float]] = []

    def break_sequence(self) -> None:
        """A lost frame: the pooled inflated frames must be consecutive."""
        self._hist.clear()

    def _pattern(self, ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """Each marker's sharp residual pattern extrapolated to this frame: a straight line in time through
        its sharp frames' residuals (the pattern drifts with the thread's pose: ~0.01 px per frame), NaN with
        fewer than :data:`SHARP_MIN` of them."""
        out = np.full(ids.size, np.nan)
        for j, k in enumerate(ids.tolist()):
            r = self._ref[:, k]
            m = np.isfinite(r) & np.isfinite(self._ref_t)
            if m.sum() < SHARP_MIN:
                continue
            t = self._ref_t[m] - self._t
            A = np.stack([np.ones_like(t), t], axis=1)
            coef, *_ = np.linalg.lstsq(A, r[m], rcond=None)
            out[j] = coef[0]
        return out

    def factor(self, ids: NDArray[np.int64], s: NDArray[np.float64], sigma: NDArray[np.float64]) -> float:
        """The factor for one frame's measured markers (identities, abscissae px, propagated sigmas px)."""
        ids = np.asarray(ids, dtype=np.int64)
        sigma = np.asarray(sigma, dtype=np.float64)
        if ids.size < 4 or not np.all(np.isfinite(sigma) & (sigma > 0)):
            self._hist.clear()
            return 1.0
        self._t += 1
        if int(ids[-1]) >= self._ref.shape[1]:
            grown = np.full((SHARP_FRAMES, int(ids[-1]) + 1), np.nan)
            grown[:, : self._ref.shape[1]] = self._ref
            self._ref = grown
        ok, r, q = _kernels.lattice_residuals(np.ascontiguousarray(ids, dtype=np.float64),
                                              np.ascontiguousarray(s, dtype=np.float64))
        if not ok:
            self._hist.clear()
            return 1.0
        med = float(np.median(sigma))
        self._floor = med if not math.isfinite(self._floor) else min(med, self._floor * (1.0 + FLOOR_DRIFT))
        if med <= INFLATED * self._floor:  # a sharp frame: learn each marker's residual pattern
            row = self._t % SHARP_FRAMES
            self._ref[row] = np.nan
            self._ref[row, ids] = r
            self._ref_t[row] = self._t
            self._hist.clear()
            return 1.0
        ref = self._pattern(ids)
        have = np.isfinite(ref)
        dof = float(np.sum(q[have]))
        if have.sum() < 4 or dof <= 0.5:
            return 1.0
        T = float(np.sum(((r - ref)[have] / sigma[have]) ** 2))
        self._hist.append((T, dof))
        del self._hist[:-self.frames]
        T_all = sum(t for t, _ in self._hist)
        dof_all = sum(d for _, d in self._hist)
        if dof_all < MIN_DOF:  # too few pooled residuals for a bound: not narrowed yet
            return 1.0
        f = math.sqrt(T_all / chi2_isf(BOUND_LEVEL, dof_all))
        return float(min(1.0, max(f, self.scale_min, self._floor / med)))

