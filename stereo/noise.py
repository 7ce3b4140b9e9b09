"""The excess localisation noise, estimated from the data: a scale of the modelled abscissa covariance.

The estimator's covariance of the marker abscissae comes from the trackers' ``sigma_px`` and a small prior model
error. What that model does not hold (a look the tracker was not tuned on: a braided thread, a specular stripe,
vessels under the markers; blur) shows in the residuals of the uniform-strain fit: for a uniformly stretched
thread the abscissae are an affine function of their reference, and the fit's chi-square, ``M - 2`` dof, has
the expected value ``M - 2`` only if the covariance is right. :class:`ExcessNoise` keeps the chi-squares of a
sliding window of recent frames and estimates the scale ``k^2`` by which the modelled covariance must be
multiplied (robustly: the median of ``chi2 / median(chi2_dof)``, so a minority of inconsistent frames does not
move it), blended with the prior ``k^2 = 1`` worth ``prior_dof`` degrees of freedom. ``strain_sigma`` is
multiplied by ``k``, and the uniformity gate tests ``chi2 / k^2``.

The scale narrows as well as widens, ``k`` within :data:`SCALE_BOUNDS` (0.5-10): where the trackers over-state
their noise (defocus) a scale held at >= 1 gave a sigma too wide (100 % of the errors within 2 sigma) and lost
precise frames to the ok-sigma bound. Measured on replayed full-size tracker observations (docs/conditions.md,
2026-12-22; defocus, seed 0, 90 frames): k >= 1: 46 % covered, 100 % within 2 sigma; k >= 0.5: 59 %, 96 %;
k >= 0.3: 61 %, 94 %. The bound is not lower because errors common to the markers and slow (a blur that grows,
one marker lost) are invisible to the chi-squares: with an earlier tracker whose ``sigma_px`` was scaled down
without limit, k >= 0.3 put 12 % of the defocus frames beyond 4 sigma. Chosen on defocus seed 0 at full size;
checked on the other conditions and seed 7 at half size (``tests/stereo/test_conditions.py``) and on a
synthetic over-stated noise (``tests/stereo/test_uncertainty.py``).

A frame's own chi-square also says something about that frame (blur, a glint): :meth:`ExcessNoise.frame_scale2`
combines the window's scale with it, ``max(k^2, (nu k^2 + chi2) / (nu + dof))``, so a frame whose residuals are
large (but which passes the gate) gets a wider sigma, never a narrower one.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

from mono_core.stats import chi2_isf

__all__ = ["ExcessNoise", "SCALE_BOUNDS"]

#: the limits of ``k`` (not ``k^2``): the data narrow the modelled sigma by up to 2x, widen it by up to 10x (module
#: docstring)
SCALE_BOUNDS = (0.5, 10.0)

_MEDIAN: dict[int, float] = {}


def chi2_median(dof: int) -> float:
    """Median of the chi-square distribution with ``dof`` degrees of freedom."""
    d = int(dof)
    if d not in _MEDIAN:
        _MEDIAN[d] = chi2_isf(0.5, d)
    return _MEDIAN[d]


class ExcessNoise:
    """Sliding-window estimate of the covariance scale ``k^2`` (module docstring).

    Parameters
    ----------
    window : int
        Frames in the window (the most recent ones).
    prior_dof : float
        Weight of the prior ``k^2 = 1``, in degrees of freedom (a frame of 5 markers has 3).
    frame_dof : float
        ``nu`` of :meth:`frame_scale2`: the weight of the window's scale against one frame's own chi-square.
    bounds : (float, float)
        Limits of ``k`` (not ``k^2``); default :data:`SCALE_BOUNDS`.
    fixed : bool
        ``k = 1`` always (the prior model alone; no estimate from the data).
    """

    def __init__(self, *, window: int = 60, prior_dof: float = 12.0, frame_dof: float = 10.0,
                 bounds: tuple[float, float] = SCALE_BOUNDS, fixed: bool = False) -> None:
        self.window = int(window)
        self.prior_dof = float(prior_dof)
        self.frame_dof = float(frame_dof)
        self.bounds = (float(bounds[0]), float(bounds[1]))
        self.fixed = bool(fixed)
        self.reset()

    def reset(self) -> None:
        """Forget the window (the prior only)."""
        self._v: deque[float] = deque()
        self._dof: deque[int] = deque()
        self._sorted: list[float] = []   # the window's values in order: the median in O(1)
        self._dof_sum = 0
        self._scale2: float | None = 1.0

    def add(self, chi2: float, dof: int) -> None:
        """One frame's uniform-strain chi-square (with the prior covariance) and its dof (>= 1)."""
        if self.fixed or dof < 1 or not math.isfinite(chi2):
            return
        v = float(chi2) / chi2_median(dof)
        self._v.append(v)
        self._dof.append(int(dof))
        self._dof_sum += int(dof)
        bisect.insort(self._sorted, v)
        if len(self._v) > self.window:
            old = self._v.popleft()
            self._dof_sum -= self._dof.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]
        self._scale2 = None

    @property
    def n_frames(self) -> int:
        """Frames in the window."""
        return len(self._v)

    @property
    def scale2(self) -> float:
        """``k^2``: the window's robust estimate blended with the prior 1, within :attr:`bounds`."""
        if self._scale2 is None:
            n = float(self._dof_sum)
            v, m = self._sorted, len(self._sorted)
            est = 1.0 if m == 0 else v[m // 2] if m % 2 else 0.5 * (v[m // 2 - 1] + v[m // 2])
            k2 = (self.prior_dof + n * est) / (self.prior_dof + n)
            lo, hi = self.bounds
            self._scale2 = min(max(k2, lo * lo), hi * hi)
        return self._scale2

    @property
    def scale(self) -> float:
        """``k``, the factor on sigmas."""
        return math.sqrt(self.scale2)

    @property
    def gate_scale2(self) -> float:
        """``k^2`` for the consistency gates: :attr:`scale2`, never below 1. The data may narrow the sigma (a
        tracker that over-states its noise), but a gate never rejects what the modelled noise accepts: residuals
        have heavier tails than a chi-square (band-centre and clutter biases), and a gate narrowed below the model
        dropped good markers on the default look (``test_measure_stereo_sbs_against_truth``, 2026-12-22)."""
        return max(self.scale2, 1.0)

    def frame_scale2(self, chi2: float, dof: int) -> float:
        """``k^2`` for one frame: the window's, widened by the frame's own chi-square (never narrowed)."""
        k2 = self.scale2
        if self.fixed or dof < 1 or not math.isfinite(chi2):
            return k2
        return max(k2, (self.frame_dof * k2 + float(chi2)) / (self.frame_dof + dof))
