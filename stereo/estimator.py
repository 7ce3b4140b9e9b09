"""Per-frame 3D suture geometry and total strain from the two mono observations.

``StereoStrainEstimator.update(obs_left, obs_right, t_s) -> StereoMeasurement``:

1. statuses of the two views (``lost`` / ``one_view`` / ``slack``);
2. marker correspondence (``stereo.correspondence``; ``mismatch`` when the views disagree);
3. observations undistorted to normalised coordinates once (``stereo.lens.Lens.undistort``: compiled for
   the OpenCV-family lens models, mrcal otherwise; every
   solver then works on undistorted observations, with the pixel covariances carried through the lens
   Jacobian); 3D markers (left camera frame, mm) by
   - ``points``: each marker on its own (Lindstrom seed, one weighted Gauss-Newton step), or
   - ``line``: all markers jointly on ONE 3D line (4 line dof + one abscissa per marker, Gauss-Newton seeded by
     the intersection of the two image-line planes): across the suture the observations fix the line, along
     it both views fix each abscissa;
   ``method="auto"`` uses the line whenever there are >= 3 markers and it solves (points otherwise): the joint
   adjustment is the constrained maximum-likelihood estimate, never worse than points; it stays well posed
   where the two image-line planes nearly coincide (suture along the epipolar lines) because the markers'
   along-line disparities then fix the depth (``line_sin_angle`` reports that conditioning). On the rendered
   ``oblique`` preset most of the depth information comes from the along-line positions (0.011 px) rather than
   across (0.015-0.02 px), through the 35 deg azimuth;
4. band-centre correction (perspective): the tracker measures the centre of each marker band IN THE IMAGE, which
   for a suture out of the image plane is not the projection of the band's 3D centre (the near half looks
   longer: 0.04-0.11 px on the ``oblique`` preset). From the first solution and the tracker's band lengths
   (``MonoObservation.marker_lengths_px`` -> the 3D band length, median over markers and views) the exact bias
   ``(q(X - h D) + q(X + h D)) / 2 - q(X)`` is computed through each full lens model and removed, and the
   solution updated to first order (its gain ``dtheta/dobs``). Skipped when the observations carry no lengths.
5. lengths, strain, the angle to the left image plane, the visible (2-D) strain of each view, the reprojection
   residual, ``strain_sigma`` and a uniform-spacing consistency gate.

What ``strain`` is. Markers are at abscissae ``s_k`` (mm) along the suture's 3D direction (``line``: exactly
on the fitted line; ``points``: projected on the outermost chord). The reference gives each marker id a
reference abscissa ``r_k`` (mm, the smallest id at 0): from the tare frames (below) or, with
``reference_length_mm``, ``(id_k - id_0) * reference_length_mm / intervals``. With ``strain_estimator="fit"``
(default) the strain is the generalised least-squares scale of the markers' positions against their reference
positions, ``s_k ~ a + (1 + strain) r_k`` over the matched markers that have a reference, weighted by the full
covariance of the abscissae (the joint adjustment's, strongly correlated through the line's own uncertainty):
exact for a uniformly stretched thread (the same tension all along, which the gates below check); on the rendered
presets 2-2.7x less noisy than an equal-weight fit or the outermost pair alone. With ``"chord"`` it is
``length_mm / reference_length_mm - 1`` (the outermost pair only). ``length_mm`` is the 3D chord between the two
outermost measured markers and ``reference_length_mm`` its reference; ``segment_strains`` are per consecutive
pair of the REFERENCE's markers (``segment_ids``), null where a segment's markers are not both measured. With
``markers=(I, J)`` all of this is of the span I..J (left tracker ids) only; the 3D line is still fitted to every
matched marker.

Partial visibility. Any >= 2 markers matched in both views with a reference abscissa measure (an instrument
hiding some, a marker out of one view): the same identities (the trackers' ids; the previous frame's pairing is
kept through gaps) and the same reference, with the wider sigma of fewer markers; markers without a reference
are named and not used. Fewer than 2 is ``lost`` with the reason.

Tare. The reference is taken only from steady, consistent frames: (1) per-marker reference abscissae, robust to
single bad (frame, marker) entries (each frame = an offset + a scale + the reference, alternating weighted least
squares, entries beyond ``tare_n_sigma`` of their sigma, widened by the residuals' robust scale, rejected);
(2) :func:`mono_core.strain.check_tare` on each frame's fitted scale (one outlier frame dropped, a drift cut off,
otherwise collection goes on); (3) markers inconsistent in most of their frames, or off the regular spacing by more
than ``tare_spacing_tolerance`` (a false marker), are left out and named when >= 3 regular ones remain, else the
tare is inconsistent, says so and collects again (status ``tare``). A tare frame whose one marker is inconsistent
between the views (the adjustment gate below) is collected without it.

Trust. A strain outside ``plausible_strain`` (-5 % .. +30 %) is not a suture's: the frame is ``lost`` with a
reason naming the reference and the measured length (a given reference length that disagrees with the suture,
misidentified markers). A correspondence failure whose markers fit the rig with the views exchanged says the
views look swapped.

Gates (``segment_gate_n_sigma``, a two-sided normal level; chi-squares scaled by the data-driven noise below):
- the adjustment's: the whitened reprojection chi-square of the 3D solution (``3 M - 4`` dof for the line). A
  marker at odds with the others in ONE view (a highlight, a vessel under it) fails it even when the line absorbs
  most of its error (a disparity error tilts the line in depth and so scales the other abscissae: the uniformity
  test alone barely sees it);
- uniformity: the residuals of the strain fit (chi-square, ``M - 2`` dof): tension is the same along a free
  thread, so a marker mislocalised along the epipolar direction fails it.
When one fails, the single marker whose removal makes the rest consistent is dropped (the line solved again
without it) and named in ``reason`` (``rejected_ids``); otherwise the frame is a ``mismatch``.

Uncertainty. ``strain_sigma`` is the linear propagation of the observation covariances through the solver
(the Gauss-Newton covariance ``H^-1`` of the abscissae; analytic Jacobians, checked against finite differences
and Monte-Carlo in ``tests/stereo/test_adjust.py``): along the suture ``sigma_px`` of the tracker, not below
``sigma_floor_px``; across it ``perp_sigma_px``, or by default ``max(sigma_px, perp_floor_px = 0.03 px)``; plus,
in quadrature, ``model_sigma_px`` (a prior per-marker model error, 0.008 px) and ``calibration_sigma_px`` (the
service sets the calibration report's projection uncertainty, ``Rig.projection_sigma_px``). That model is then
scaled from the data (:mod:`stereo.noise`): the chi-squares of the uniform-strain fit and of the adjustment over a
sliding window of recent frames (``noise_window``, median-based, the prior ``k = 1`` worth 12 dof, seeded by the
tare frames) give scales ``k`` (0.5-10, ``stereo.noise.SCALE_BOUNDS``) of the modelled covariance;
``strain_sigma`` takes the larger of the two, the uniformity one widened by the frame's own chi-square (a blurred
frame), and the gates test ``chi2 / k^2``: a look the tracker was not tuned on widens the sigma instead of failing
the gates, a tracker that over-states its noise (defocus) narrows it (the sigma only: the gates test against at
least the prior model, so a narrowed scale drops no marker a k = 1 would keep). ``noise_scale`` reports the
factor. The tare reference's own noise (a mean of N frames) is included.

Frames, units and names: ``docs/conventions.md``. Strain is a fraction.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import mrcal
import numpy as np
from numpy.typing import NDArray
from mono_core.errors import InputError
from mono_core.strain import (PLAUSIBLE_STRAIN, TARE_N_SIGMA, check_marker_pair, check_strain_window, check_tare,
                              chi2_limit, identities_changed_reason, plausibility_reason, retake_on_new_identities)

from stereo import _kernels as _k
from stereo import adjust as adj
from stereo import geometry as geo
from stereo.correspondence import match_markers
from stereo.curve import CurveReference, curved_view, measure_curved
from stereo.lens import Lens
from stereo.noise import ExcessNoise
from stereo.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["StereoMeasurement", "StereoStrainEstimator", "METHODS", "STRAIN_ESTIMATORS"]

METHODS = ("auto", "points", "line")
STRAIN_ESTIMATORS = ("fit", "chord")
#: the largest strain sigma (fraction) of an ``ok`` frame: 4 sigma = 0.2 % strain, the error issue 10 calls a
#: wrong number presented as right; a frame less precise than that is ``lost`` with "strain too uncertain"
MAX_SIGMA_STRAIN = 0.0005


@dataclass(frozen=True, eq=False)
class StereoMeasurement:
    """One stereo frame's result. Fields match the record ``suture_strain/v1`` (docs/architecture.md).

    ``strain``, ``strain_sigma`` and ``segment_strains`` are None unless ``status == "ok"``. Arrays are
    in LEFT marker order; ``markers_mm`` in the left camera frame (mm); pixels in each view's own
    coordinates. Extra fields (not in the record): ``t_s``, ``method`` (``"points"`` or ``"line"``),
    ``marker_ids`` (left tracker ids), ``polyline_length_mm``, ``segment_lengths_mm``,
    ``line_sin_angle`` (conditioning of the line method; NaN for points), ``length_sigma_mm`` (1-sigma of
    ``length_mm``), ``band_length_mm`` (3D marker band length behind the band-centre correction; None when not
    applied), ``rejected_ids`` (markers dropped as inconsistent, named in ``reason``), ``noise_scale`` (the
    data-driven factor on the modelled sigma), ``segment_ids`` (the marker id pairs of ``segment_strains``).
    ``strain`` is defined in the module docstring (least-squares scale over all markers by default). A curved
    suture (``method="curve"``, :mod:`stereo.curve`): ``length_mm`` is the ARC length between the outermost
    markers, ``chord_mm`` their 3D distance (the line model: the same), ``curvature_max_per_mm`` the largest
    curvature over the span (None on the line model), ``centreline_mm`` (K, 3) samples of the 3D curve.
    """

    status: str
    reason: str
    t_s: float
    strain: float | None = None
    strain_sigma: float | None = None
    segment_strains: tuple[float | None, ...] | None = None
    length_mm: float | None = None
    reference_length_mm: float | None = None
    angle_deg: float | None = None
    markers_mm: NDArray[np.float64] | None = None
    markers_px_left: NDArray[np.float64] | None = None
    markers_px_right: NDArray[np.float64] | None = None
    visible_strain_left: float | None = None
    visible_strain_right: float | None = None
    residual_px: float | None = None
    method: str | None = None
    marker_ids: NDArray[np.int64] | None = None
    polyline_length_mm: float | None = None
    segment_lengths_mm: NDArray[np.float64] | None = None
    line_sin_angle: float | None = None
    length_sigma_mm: float | None = None
    band_length_mm: float | None = None
    rejected_ids: tuple[int, ...] = ()
    noise_scale: float | None = None
    segment_ids: tuple[tuple[int, int], ...] | None = None
    chord_mm: float | None = None
    curvature_max_per_mm: float | None = None
    centreline_mm: NDArray[np.float64] | None = None


_BEHIND = "markers do not triangulate in front of both cameras"


def _direction(obs: Any, q: NDArray[np.float64]) -> NDArray[np.float64]:
    d = np.asarray(getattr(obs, "direction_px", np.full(2, np.nan)), dtype=np.float64)
    nd = math.hypot(d[0], d[1]) if d.shape == (2,) and math.isfinite(d[0]) and math.isfinite(d[1]) else 0.0
    if not nd >= 1e-9:  # missing, not finite or zero: the chord of the markers
        d = q[-1] - q[0]
        nd = math.hypot(d[0], d[1])
    return d / nd


@dataclass(frozen=True, eq=False)
class _Solution:
    method: str
    X: NDArray[np.float64]          # (M, 3)
    length_mm: float                # outermost chord
    length_sigma_mm: float
    direction: NDArray[np.float64]  # (3,) unit, first -> last marker
    sin_angle: float
    s: NDArray[np.float64]          # (M,) abscissae along direction, mm
    cov_s: NDArray[np.float64]      # (M, M)
    seg_var: NDArray[np.float64]    # (M-1,) variance of each segment length, mm^2
    P0: NDArray[np.float64] | None = None  # line method: the line's point nearest the left camera centre
    gain: Any = None                # points: (M, 3, 4) dX/dobs; line: the adjust.LineSolution
    cov_X: NDArray[np.float64] | None = None  # points: (M, 3, 3)


@dataclass(frozen=True, eq=False)
class _TareFrame:
    """One frame collected for the tare reference (the span's markers)."""

    ids: NDArray[np.int64]
    X: NDArray[np.float64]          # (M, 3) mm
    ql: NDArray[np.float64]         # (M, 2) px
    qr: NDArray[np.float64]
    length_mm: float                # outermost chord, and its 1-sigma
    length_sigma_mm: float
    s: NDArray[np.float64]          # (M,) abscissae (mm) and their covariance: the per-marker reference
    cov_s: NDArray[np.float64]
    fr: Any = None                  # the frame's inputs, to solve it again without a rejected marker


class _Reversed:
    """A mono observation with its markers in the opposite order (the tracker re-acquired them the other way)."""

    def __init__(self, obs: Any) -> None:
        self._obs = obs

    def __getattr__(self, name: str) -> Any:
        v = getattr(self._obs, name)
        if name in ("markers_px", "marker_ids", "sigma_px", "marker_lengths_px", "across_sigma_px"):
            return np.asarray(v)[::-1].copy()
        if name == "direction_px":
            return -np.asarray(v, dtype=np.float64)
        return v


@dataclass(frozen=True, eq=False)
class _FrameInput:
    """One frame's observations, undistorted, and their correspondence (what :meth:`_geometry` solves from)."""

    obs_left: Any
    obs_right: Any
    ql_all: NDArray[np.float64]
    qr_all: NDArray[np.float64]
    xyl_all: NDArray[np.float64]
    xyr_all: NDArray[np.float64]
    Jql_all: NDArray[np.float64]
    Jqr_all: NDArray[np.float64]
    sig_l: NDArray[np.float64]
    sig_r: NDArray[np.float64]
    ids_l: NDArray[np.int64]
    corr: Any


@dataclass(frozen=True, eq=False)
class _Geometry:
    """The 3D solution of a frame's matched markers (all of them) and of the span (``markers``) in it."""

    sol: _Solution
    ids: NDArray[np.int64]
    ql: NDArray[np.float64]
    qr: NDArray[np.float64]
    residual: float
    band_mm: float | None
    span: NDArray[np.int64]
    span_sol: _Solution | None
    span_ids: NDArray[np.int64]
    span_ql: NDArray[np.float64]
    span_qr: NDArray[np.float64]
    adj_chi2: float                 # whitened reprojection chi-square of the adjustment, and its dof
    adj_dof: int


class StereoStrainEstimator:
    """Total strain of a marked suture from a calibrated stereo rig, frame by frame.

    Parameters
    ----------
    rig : Rig
    tare_frames : int
        Number of ``ok`` frames averaged into the reference (and the visible-strain references).
    reference_length_mm : float, optional
        Known reference length between the outermost markers seen in the first usable frame (mm);
        other marker pairs scale by their id difference (equally spaced markers). With it, strain is
        reported from the first frame on; the visible-strain references still use ``tare_frames``.
    method : {"auto", "points", "line"}
        3D marker solver; ``auto``: the line with >= 3 markers, else points (module docstring).
    perp_sigma_px : float, optional
        1-sigma marker localisation across the suture (px); None = ``max(sigma_px, perp_floor_px)``.
    sigma_floor_px : float
        Lower bound of the along-line sigma (px).
    perp_floor_px : float
        Lower bound of the default across-line sigma (px).
    strain_estimator : {"fit", "chord"}
        ``fit``: least-squares scale over all markers (module docstring); ``chord``: outermost pair.
    band_correction : bool
        Remove the perspective bias of the band centres (needs ``marker_lengths_px`` in the observations).
    calibration_sigma_px : float
        Extra isotropic pixel sigma for calibration error, added in quadrature (px).
    model_sigma_px : float
        Prior per-marker model error, isotropic, added in quadrature (px): what the tracker's random ``sigma_px``
        does not hold (the band-centre correction's residual, clutter biases); the data-driven scale
        (``adaptive_noise``) scales the whole model where the residuals say it is too small or too large.
    epipolar_n_sigma, epipolar_floor_px : float
        Correspondence gate: ``floor + n_sigma * hypot(sigma_left, sigma_right)`` px.
    max_sigma_strain : float
        Frames whose strain sigma exceeds this (fraction) are ``lost`` ("strain too uncertain"), not ``ok``.
        The library's default (1 %) only rejects nonsense; ``measure`` and ``serve`` pass
        :data:`MAX_SIGMA_STRAIN` (0.05 % strain, ``--max-strain-sigma``): an ``ok`` strain then promises an error
        below 0.2 % strain at 4 of its sigma (issue 10: a wrong number presented as right is worse than none).
    segment_gate_n_sigma : float or None
        Uniform-spacing gate (module docstring), as a two-sided normal level; None disables it (a suture with
        knots / non-uniform material).
    n_iter : int
        Most steps of the line solver (one Gauss-Newton step from the Lindstrom seed, then chord steps with
        the same gain; it stops when a step is below 1e-5 mm / rad; two are typical).
    markers : (int, int), optional
        Measure between the left tracker's markers I..J only (``--markers I,J``): the strain, ``length_mm``,
        ``reference_length_mm`` (a given ``reference_length_mm`` is then the I..J length), ``segment_strains``,
        the markers and the visible strains of the record are those of the span; the 3D line is still fitted
        to every matched marker (it fixes the span's abscissae better). Frames without both I and J matched
        are ``lost``. None: between the outermost matched markers.
    plausible_strain : (float, float)
        A strain outside this window (fractions; default :data:`mono_core.strain.PLAUSIBLE_STRAIN`, -5 % ..
        +30 %) is not physically possible: the frame is ``lost`` with a reason naming the reference and the
        measured length (a given reference that disagrees with the suture, or misidentified markers), never
        ``ok``. Checked on the chord first, so an absurd reference (1e308 mm) never reaches the fit.
    adaptive_noise : bool
        Scale the modelled covariance from the data (module docstring, :mod:`stereo.noise`); False: the prior
        model alone.
    noise_window : int
        Frames in the sliding window of that estimate.
    max_remap_gap_s : float
        When the left tracker re-assigns its identities (a new ``epoch``), the new markers are matched to the
        previous ones by their 3D positions (same reference, no re-tare) if the markers were measured at most
        this long before and the match is unambiguous; otherwise ``lost`` until a tare, with the reason.
    auto_retare : bool
        On a new left ``epoch`` the tare reference is dropped and a new tare collected from the next frames
        (``--auto-retare``; status ``tare``), instead of the 3D match above and, failing it, ``lost`` until a tare.
    tare_spacing_tolerance : float or None
        Markers whose tare reference is off the regular spacing by more than this fraction of it are left out
        (a false marker), or the tare is retried; None: no spacing test (irregularly marked sutures).
    tare_n_sigma : float
        Level of the tare's steadiness tests (:func:`mono_core.strain.check_tare`: chi-square, trend, one
        outlier, on each tare frame's outermost chord and its propagated sigma). An unsteady tare is not
        taken: collection goes on (status ``tare``, the reason says why).
    """

    def __init__(self, rig: Rig, *, tare_frames: int = 10, reference_length_mm: float | None = None,
                 method: str = "auto", perp_sigma_px: float | None = None, sigma_floor_px: float = 0.005,
                 perp_floor_px: float = 0.03, calibration_sigma_px: float = 0.0, model_sigma_px: float = 0.008,
                 strain_estimator: str = "fit", band_correction: bool = True,
                 epipolar_n_sigma: float = 4.0, epipolar_floor_px: float = 1.0,
                 max_sigma_strain: float = 0.01, segment_gate_n_sigma: float | None = 3.5,
                 n_iter: int = 3, auto_retare: bool = False, markers: tuple[int, int] | None = None,
                 plausible_strain: tuple[float, float] = PLAUSIBLE_STRAIN, tare_n_sigma: float = TARE_N_SIGMA,
                 adaptive_noise: bool = True, noise_window: int = 60, max_remap_gap_s: float = 2.0,
                 tare_spacing_tolerance: float | None = 0.05) -> None:
        if not isinstance(rig, Rig):
            raise InputError(f"rig must be a stereo.rig.Rig, got {type(rig).__name__}")
        if int(tare_frames) < 1 and reference_length_mm is None:
            raise InputError(f"tare_frames must be >= 1 without reference_length_mm, got {tare_frames!r}")
        if reference_length_mm is not None and not (math.isfinite(reference_length_mm) and reference_length_mm > 0):
            raise InputError(f"reference_length_mm must be a finite length > 0, got {reference_length_mm!r}")
        if method not in METHODS:
            raise InputError(f"method must be one of {METHODS}, got {method!r}")
        if perp_sigma_px is not None and not perp_sigma_px > 0:
            raise InputError(f"perp_sigma_px must be > 0, got {perp_sigma_px!r}")
        if not calibration_sigma_px >= 0:
            raise InputError(f"calibration_sigma_px must be >= 0, got {calibration_sigma_px!r}")
        if not model_sigma_px >= 0:
            raise InputError(f"model_sigma_px must be >= 0, got {model_sigma_px!r}")
        self.model_sigma_px = float(model_sigma_px)
        if strain_estimator not in STRAIN_ESTIMATORS:
            raise InputError(f"strain_estimator must be one of {STRAIN_ESTIMATORS}, got {strain_estimator!r}")
        if not perp_floor_px >= 0:
            raise InputError(f"perp_floor_px must be >= 0, got {perp_floor_px!r}")
        self.rig = rig
        self.strain_estimator = strain_estimator
        self.band_correction = bool(band_correction)
        self.perp_floor_px = float(perp_floor_px)
        self._R = np.ascontiguousarray(rig.T_right_left[:3, :3])
        self._t = np.ascontiguousarray(rig.T_right_left[:3, 3])
        self._c_right = np.ascontiguousarray(rig.T_left_right[:3, 3])  # right camera centre, left frame
        self._lens_l, self._lens_r = Lens.of(rig.left), Lens.right_of(rig)  # the rig's right pixel shear
        self._Rt01 = np.concatenate([rig.T_left_right[:3, :3], rig.T_left_right[None, :3, 3]], axis=0)
        self.tare_frames = max(int(tare_frames), 1)
        self.reference_length_mm = None if reference_length_mm is None else float(reference_length_mm)
        self.method = method
        self.perp_sigma_px = perp_sigma_px
        if not sigma_floor_px >= 0:
            raise InputError(f"sigma_floor_px must be >= 0, got {sigma_floor_px!r}")
        self.sigma_floor_px = float(sigma_floor_px)
        self.calibration_sigma_px = float(calibration_sigma_px)
        self.epipolar_n_sigma = float(epipolar_n_sigma)
        self.epipolar_floor_px = float(epipolar_floor_px)
        self.max_sigma_strain = float(max_sigma_strain)
        self.n_iter = int(n_iter)
        self.segment_gate_n_sigma = None if segment_gate_n_sigma is None else float(segment_gate_n_sigma)
        self.auto_retare = bool(auto_retare)
        self.markers = None if markers is None else check_marker_pair(markers)
        self.plausible_strain = check_strain_window(plausible_strain)
        if not tare_n_sigma > 0:
            raise InputError(f"tare_n_sigma must be > 0, got {tare_n_sigma!r}")
        self.tare_n_sigma = float(tare_n_sigma)
        if tare_spacing_tolerance is not None and not tare_spacing_tolerance > 0:
            raise InputError(f"tare_spacing_tolerance must be > 0 or None, got {tare_spacing_tolerance!r}")
        self.tare_spacing_tolerance = None if tare_spacing_tolerance is None else float(tare_spacing_tolerance)
        if int(noise_window) < 1:
            raise InputError(f"noise_window must be >= 1, got {noise_window!r}")
        self.noise = ExcessNoise(window=int(noise_window), fixed=not adaptive_noise)      # uniform-strain fit
        self.noise_adj = ExcessNoise(window=int(noise_window), fixed=not adaptive_noise)  # the 3D adjustment
        self._retare_needed: str | None = None
        self._remap_pending: tuple[float, int, int] | None = None  # (t, old epoch, new epoch) to match
        self._id_rule: tuple[int, int] | None = None   # reference id = sign * left tracker id + delta
        self._remap_note = ""
        self._last_X: dict[int, NDArray[np.float64]] = {}  # the last solved frame's markers (reference ids)
        self._last_t = -math.inf
        self.max_remap_gap_s = float(max_remap_gap_s)
        self._use_given = self.reference_length_mm is not None
        self._prior_pairs: NDArray[np.int64] | None = None  # (M, 2) (left id, right id) of the last frame
        self._epochs: tuple[int, int] | None = None
        self._given_intervals: int | None = None
        self._fit_cache: tuple | None = None  # (solution, its affine fit): see _affine_fit
        self.tare()
        self._use_given = self.reference_length_mm is not None

    # ------------------------------------------------------------------ reference
    def tare(self) -> None:
        """Re-zero (a tare request): collect a new reference from the next ``tare_frames`` usable frames, a given
        ``reference_length_mm`` dropped (as ``mono_core.strain.VisibleStrainMeter.tare``)."""
        self._use_given = False
        self._retare_needed = None
        self._id_rule = None
        self._remap_pending = None
        self._clear_reference()

    def _clear_reference(self) -> None:
        self._tare_buf: list[_TareFrame] = []
        self._tare_done = False
        self._tare_note = ""     # what the last steadiness check said
        self._n_ref = 0          # frames behind the tare reference
        self._implausible_logged = False
        self._ref_abs: dict[int, float] = {}   # marker id -> reference abscissa (mm; the smallest id at 0)
        self._ref_n: dict[int, int] = {}       # marker id -> tare frames behind it
        self._ref_ids: list[int] = []          # sorted(self._ref_abs)
        self._ref_cache: dict[bytes, NDArray[np.float64]] = {}  # ids -> their reference abscissae
        self._ref_l: dict[tuple[int, int], float] = {}
        self._ref_r: dict[tuple[int, int], float] = {}
        self._ref_count: dict[tuple[int, int], int] = {}
        self._given_span: tuple[int, int] | None = None
        self._curve_ref = CurveReference(self.tare_frames, self.tare_n_sigma)  # a curved suture's (stereo.curve)

    def _collect_tare(self, frame: _TareFrame) -> None:
        """Add a tare frame; once ``tare_frames`` are in, take the reference if they are steady and consistent,
        else drop the oldest and collect on.

        1. A robust per-marker reference over the buffered frames (:meth:`_robust_reference`: each frame's
           abscissae = an offset + the reference; single (frame, marker) entries off by more than
           ``tare_n_sigma`` of their propagated sigma, widened by the residuals' own robust scale, are
           rejected: a highlight on a marker in some frames).
        2. Steadiness (:func:`mono_core.strain.check_tare`) of each frame's scale against that reference (its
           generalised least-squares slope over its accepted markers, times the reference span): one outlying
           frame dropped, a drift cut off, otherwise collection goes on.
        3. The reference again from the kept frames; markers that are inconsistent in most of their frames are
           left out (named); with ``tare_spacing_tolerance``, markers off the regular spacing (a false marker, a
           marker hidden under a highlight throughout) are left out when at least 3 regular ones remain, else
           the tare is inconsistent and collection goes on.
        """
        buf = self._tare_buf
        buf.append(frame)
        if len(buf) < self.tare_frames:
            return
        was_unsteady = self._tare_note.startswith(("tare not steady", "tare inconsistent"))
        level = logging.DEBUG if self._use_given else logging.WARNING
        got = self._robust_reference(buf)
        if not isinstance(got, str) and any(got[6]):
            # a rejected marker also moved the frame's line (a disparity error tilts it in depth): those frames
            # are solved again without it
            frames = [self._without(f, bad) if bad else f for f, bad in zip(buf, got[6])]
            got = self._robust_reference(frames)
            if not isinstance(got, str):
                buf[:] = frames
        if isinstance(got, str):
            self._tare_note = got
            if not was_unsteady:
                log.log(level, "%s; collecting again", got)
            buf.pop(0)
            return
        ref, _, _, scale, scale_sig, _, _ = got
        tested = np.isfinite(scale)
        if tested.sum() < min(2, len(buf)):
            self._tare_note = (f"tare inconsistent: {int((~tested).sum())} of {len(buf)} tare frames have fewer than "
                               "2 markers consistent with the others")
            if not was_unsteady:
                log.log(level, "%s; collecting again", self._tare_note)
            buf.pop(0)
            return
        chk = check_tare(scale[tested], scale_sig[tested], n_sigma=self.tare_n_sigma, unit="mm")
        untested = [f"tare frame {i + 1}/{len(buf)} dropped (its markers inconsistent with the other frames)"
                    for i in np.flatnonzero(~tested)]
        if chk.reason and (~tested).any():  # the check's frame numbers are among the tested frames
            chk = dataclasses.replace(chk, reason=chk.reason + " (among the frames tested)")
        chk = dataclasses.replace(chk, reason="; ".join(untested + ([chk.reason] if chk.reason else [])))
        self._tare_note = chk.reason
        if not chk.steady:
            if not was_unsteady:
                log.log(level, "%s; collecting again", chk.reason)
            buf.pop(0)
            return
        it = iter(chk.keep.tolist())
        kept = [f for f, t in zip(buf, tested) if t and next(it)]
        got = self._robust_reference(kept)
        if isinstance(got, str):
            self._tare_note = got
            if not was_unsteady:
                log.log(level, "%s; collecting again", got)
            buf.pop(0)
            return
        ref, n_by, note, _, _, chi2, _ = got
        reason = "; ".join(r for r in (chk.reason, note) if r)
        self._tare_note = reason
        if reason or was_unsteady:
            log.log(level, "tare taken from %d frames%s", len(kept), f": {reason}" if reason else
                    " after an unsteady start: strains are relative to the suture's state then")
        for f in kept:
            m = len(f.ids)
            dl = np.linalg.norm(f.ql[:, None] - f.ql[None], axis=-1)
            dr = np.linalg.norm(f.qr[:, None] - f.qr[None], axis=-1)
            for i in range(m):
                for j in range(i + 1, m):
                    key = (int(f.ids[i]), int(f.ids[j]))
                    self._ref_l[key] = self._ref_l.get(key, 0.0) + float(dl[i, j])
                    self._ref_r[key] = self._ref_r.get(key, 0.0) + float(dr[i, j])
                    self._ref_count[key] = self._ref_count.get(key, 0) + 1
        if not self._use_given:
            self._ref_abs, self._ref_n = ref, n_by
            self._ref_ids = sorted(ref)
            self._ref_cache = {}
            # the tare frames' own uniformity residuals seed the noise window (the reference is their mean:
            # residuals smaller by ~(1 - 1/n))
            n = len(kept)
            if n >= 3:
                for c2, dof in chi2:
                    self.noise.add(c2 / (1.0 - 1.0 / n), dof)
        self._n_ref = len(kept)
        self._tare_buf = []
        self._tare_done = True

    def _robust_reference(self, frames: list[_TareFrame]):
        """Per-marker reference abscissae from tare frames, robust to single bad (frame, marker) entries.

        Returns ``(ref, n_by_id, note, scale, scale_sigma, chi2, rejected)``: ``ref`` {id: abscissa mm, smallest id 0},
        ``n_by_id`` {id: frames behind it}, what was left out, each frame's scale against the reference (its
        fitted span length, mm; NaN with fewer than 2 accepted markers) and its sigma, and each frame's
        uniformity ``(chi2, dof)`` (dof >= 1 only), each frame's rejected marker ids; or a reason (str) when the frames are inconsistent.
        """
        ids_all = sorted({int(k) for f in frames for k in f.ids})
        col = {k: i for i, k in enumerate(ids_all)}
        F, K = len(frames), len(ids_all)
        S = np.full((F, K), np.nan)
        V = np.full((F, K), np.nan)
        for fi, f in enumerate(frames):
            cols = [col[int(k)] for k in f.ids]
            S[fi, cols] = f.s
            V[fi, cols] = np.maximum(np.diag(f.cov_s), 1e-12) * self.noise.scale2
        present = np.isfinite(S)
        anchor = int(np.argmax(present.sum(axis=0)))
        has = present[:, anchor]
        D = (S - S[:, anchor:anchor + 1])[has]
        r = np.full(K, np.nan)
        seen = np.isfinite(D).any(axis=0)
        if seen.any():
            r[seen] = np.nanmedian(D[:, seen], axis=0)
        use = present & np.isfinite(r)[None, :]
        n_sig = self.tare_n_sigma
        # each frame's abscissae = a_f + b_f r (an offset and a scale: a marker's disparity error also tilts the
        # frame's line in depth, which scales the others); alternating weighted least squares, entries off by
        # more than n_sig of their sigma (widened by the residuals' robust scale) rejected
        a = np.zeros(F)
        b = np.ones(F)
        for it in range(6):
            W = np.where(use, 1.0 / np.where(present, V, 1.0), 0.0)
            Sz = np.where(use, S, 0.0)
            rz = np.where(np.isfinite(r), r, 0.0)
            sw, swr, swrr = W.sum(1), (W * rz).sum(1), (W * rz * rz).sum(1)
            sws, swrs = (W * Sz).sum(1), (W * rz * Sz).sum(1)
            det = sw * swrr - swr * swr
            affine = (use.sum(1) >= 3) & (det > 1e-12 * np.maximum(sw * swrr, 1e-300))
            with np.errstate(all="ignore"):
                b = np.where(affine, (sw * swrs - swr * sws) / np.where(affine, det, 1.0), 1.0)
                a = np.where(sw > 0, (sws - b * swr) / np.where(sw > 0, sw, 1.0), 0.0)
                b = b / np.median(b[affine]) if affine.any() else b
                r_new = (W * b[:, None] * (Sz - a[:, None])).sum(0) / (W * b[:, None] ** 2).sum(0)
            r = np.where(W.sum(axis=0) > 0, r_new, np.nan)
            r = r - (r[anchor] if np.isfinite(r[anchor]) else np.nanmin(r))
            if it >= 1 and F >= 3:
                with np.errstate(all="ignore"):
                    z = (S - a[:, None] - b[:, None] * r[None, :]) / np.sqrt(V)
                ok_z = present & np.isfinite(z)
                if not ok_z.any():
                    break
                c = max(1.0, 1.4826 * float(np.median(np.abs(z[ok_z]))))
                use = ok_z & (np.abs(z) <= n_sig * c)
        notes = []
        n_use = use.sum(axis=0)
        n_pres = present.sum(axis=0)
        good = (n_use >= np.maximum(min(2, F), np.ceil(0.5 * n_pres))) & np.isfinite(r)
        for k in np.flatnonzero(~good & (n_pres > 0)):
            notes.append(f"marker id {ids_all[k]} left out of the reference (consistent in {n_use[k]} of its "
                         f"{n_pres[k]} tare frames: a highlight or a false marker?)")
        n_bad_entries = int((present & good[None, :] & ~use).sum())
        if n_bad_entries:
            notes.insert(0, f"{n_bad_entries} inconsistent marker positions in the tare frames rejected")
        gi = np.flatnonzero(good)
        if len(gi) < 2:
            return (f"tare inconsistent: fewer than 2 markers with a consistent reference (ids "
                    f"{[ids_all[k] for k in gi]})")
        if self.tare_spacing_tolerance is not None and len(gi) >= 3:
            idv = np.asarray([ids_all[k] for k in gi], dtype=np.float64)
            rv = r[gi]
            b = float(np.median(np.diff(rv) / np.diff(idv)))
            a0 = float(np.median(rv - b * idv))
            dev = rv - a0 - b * idv
            off = np.abs(dev) > self.tare_spacing_tolerance * abs(b)
            if off.any():
                if (~off).sum() >= 3 and (~off).sum() >= 2 * off.sum():
                    for k, d in zip(gi[off], dev[off]):
                        notes.append(f"marker id {ids_all[k]} left out of the reference: {d:+.2f} mm off the "
                                     f"regular spacing ({abs(b):.2f} mm; a false marker?)")
                    good[gi[off]] = False
                    gi = gi[~off]
                else:
                    worst = int(np.argmax(np.abs(dev)))
                    return (f"tare inconsistent: markers not regularly spaced (marker id {ids_all[gi[worst]]} "
                            f"{dev[worst]:+.2f} mm off a spacing of {abs(b):.2f} mm; "
                            f"{int(off.sum())} of {len(gi)} markers off by > {100 * self.tare_spacing_tolerance:g} %)")
        r0 = r[gi[0]]
        ref = {ids_all[k]: float(r[k] - r0) for k in gi}
        n_by = {ids_all[k]: int(n_use[k]) for k in gi}
        span = ref[ids_all[gi[-1]]]
        scale = np.full(F, np.nan)
        scale_sig = np.full(F, np.nan)
        chi2 = []
        for fi, f in enumerate(frames):
            sel = [j for j, k in enumerate(f.ids) if int(k) in ref and use[fi, col[int(k)]]]
            if len(sel) < 2:
                continue
            sel = np.asarray(sel)
            rr = np.asarray([ref[int(k)] for k in f.ids[sel]])
            beta, cov_beta, _, c2 = _k.affine_gls(np.ascontiguousarray(f.s[sel]), rr,
                                                   np.ascontiguousarray(f.cov_s[np.ix_(sel, sel)]))
            scale[fi] = float(beta[1]) * span
            scale_sig[fi] = math.sqrt(max(float(cov_beta[1, 1]) * self.noise.scale2, 1e-30)) * span
            if len(sel) >= 3:
                chi2.append((float(c2), len(sel) - 2))
        rejected = [{int(ids_all[k]) for k in np.flatnonzero(present[fi] & ~use[fi] & good)} for fi in range(F)]
        return ref, n_by, "; ".join(notes), scale, scale_sig, chi2, rejected

    def _without(self, f: _TareFrame, bad: set[int]) -> _TareFrame:
        """Tare frame ``f`` solved again without markers ``bad`` (as it is when that fails)."""
        if f.fr is None:
            return f
        ids_m = f.fr.ids_l[f.fr.corr.idx_left]
        sel = np.flatnonzero(~np.isin(ids_m, list(bad)))
        if len(sel) < 2:
            return f
        g = self._geometry(f.fr, sel)
        if isinstance(g, str) or g.span_sol is None:
            return f
        sp = g.span_sol
        return _TareFrame(g.span_ids, sp.X, g.span_ql, g.span_qr, sp.length_mm, sp.length_sigma_mm, np.array(sp.s),
                          np.array(sp.cov_s), None)

    def _ref_of(self, ids) -> NDArray[np.float64]:
        """Reference abscissae (mm) of marker ``ids``; NaN for a marker without one."""
        if self._use_given:
            a0, b0 = self._given_span
            step = self.reference_length_mm / (b0 - a0)  # no overflow at 1e308 mm
            return np.asarray([(int(k) - a0) * step for k in ids], dtype=np.float64)
        key = ids.tobytes()
        got = self._ref_cache.get(key)
        if got is None:
            if len(self._ref_cache) > 64:
                self._ref_cache.clear()
            got = self._ref_cache[key] = np.asarray([self._ref_abs.get(int(k), math.nan) for k in ids.tolist()])
        return got

    def _ref_frames(self, ids) -> int:
        """Tare frames behind the reference of ``ids`` (the fewest; 0 = exact, a given length)."""
        if self._use_given:
            return 0
        return min(self._ref_n.get(int(k), 0) for k in ids)

    def _ref(self, table: dict, key: tuple[int, int]) -> float | None:
        c = self._ref_count.get(key, 0)
        return table[key] / c if c else None
    # ------------------------------------------------------------------ solvers
    def _whitening(self, dq_dxy, direction_px, sigma_px) -> NDArray[np.float64]:
        """Whitening matrices of the markers' normalised coordinates (``adjust.whitening``): along the suture the
        tracker's ``sigma_px`` (not below ``sigma_floor_px``), across it ``perp_sigma_px`` or
        ``max(sigma, perp_floor_px)``, each with ``calibration_sigma_px`` and ``model_sigma_px`` in
        quadrature."""
        extra = math.hypot(self.calibration_sigma_px, self.model_sigma_px)
        perp = -1.0 if self.perp_sigma_px is None else float(self.perp_sigma_px)
        return _k.marker_whitening(dq_dxy, np.ascontiguousarray(direction_px, dtype=np.float64), sigma_px,
                                   self.sigma_floor_px, self.perp_floor_px, perp, extra)

    def _solve(self, method: str, xyl, xyr, Sl, Sr, X_seed, *, n_iter: int,
               line: tuple | None = None, done: _Solution | None = None) -> _Solution | None:
        """Markers by ``method`` from a seed (points: per-point GN; line: joint line + abscissae GN, started
        from ``line`` = (P0, D, s) when given, else from the two image-line planes)."""
        R, t = self._R, self._t
        if method == "points":
            if done is None:
                X, C, G = adj.adjust_points(R, t, X_seed, xyl, xyr, Sl, Sr, n_iter=n_iter)
            else:  # X_seed already updated to first order; keep the covariance and gain
                X, C, G = X_seed, done.cov_X, done.gain
            if not (float(X[:, 2].min()) > 0 and float((X @ R[2]).min()) + t[2] > 0):  # NaN fails too
                return None
            u = X[-1] - X[0]
            D = u / np.linalg.norm(u)  # abscissae along the chord (collinear markers)
            s = X @ D
            cov_s = np.diag(np.einsum("i,kij,j->k", D, C, D))
            uc = u / np.linalg.norm(u)
            var_chord = float(uc @ (C[0] + C[-1]) @ uc)
            seg_var = np.einsum("i,kij,j->k", D, C, D)
            seg_var = seg_var[:-1] + seg_var[1:]
            return _Solution("points", X, float(np.linalg.norm(u)), math.sqrt(var_chord), D, float("nan"), s,
                             cov_s, seg_var, gain=G, cov_X=C)
        if line is None:
            # seed: the points' chord (the joint adjustment does not need the two image-line planes to intersect
            # well: the markers' along-line disparities fix the depth where the planes nearly coincide); then
            # the sine of the angle between the planes (line, camera centre): the conditioning of their
            # intersection
            P0, D, s, cov, gain, sin_a, X, in_front, var_chord, seg_var = _k.line_from_points(
                R, t, self._c_right, np.ascontiguousarray(X_seed, dtype=np.float64), xyl, xyr, Sl, Sr,
                int(n_iter), 1e-5, 0.1)
        else:  # line = (P0, D, s, cov, gain, sin_angle): the same covariance at new observations
            P0, D, s, cov, gain, sin_a = line
            X, in_front, var_chord, seg_var = _k.line_summary(R, t, P0, D, s, cov)
        if not in_front:
            return None
        ls = adj.LineSolution(P0, D, s, cov[4:, 4:], cov, gain)
        return _Solution("line", X, float(abs(s[-1] - s[0])), math.sqrt(max(float(var_chord), 0.0)), D,
                         float(sin_a), s, ls.cov_s, seg_var, P0, gain=ls)

    def _band_corrections(self, sol: _Solution, len_l, len_r, Jql, Jqr):
        """xy corrections (band image centre -> projection of the 3D centre) for both views, or None."""
        X, D = sol.X, sol.direction
        # the 3D band length: image length / local scale (px per mm along the suture), median over markers/views
        h, Xr, Dr = _k.band_half_length(self._R, self._t, X, D, Jql, Jqr, np.ascontiguousarray(len_l),
                                        np.ascontiguousarray(len_r))
        if not math.isfinite(h):
            return None
        # the exact bias (q(X - h D) + q(X + h D)) / 2 - q(X) through each full lens model
        cl = _k.band_xy(self._lens_l.project(_k.band_points(X, D, h)), Jql)
        cr = _k.band_xy(self._lens_r.project(_k.band_points(Xr, Dr, h)), Jqr)
        return cl, cr, 2.0 * float(h)

    def _residual_px(self, X, xyl, xyr, Jql, Jqr) -> float:
        """RMS reprojection residual (px) of the markers in both views."""
        return float(_k.residual_rms_px(self._R, self._t, *(np.ascontiguousarray(a) for a in (X, xyl, xyr, Jql, Jqr))))

    @staticmethod
    def _fit(sol: _Solution, sel, r) -> tuple:
        """The generalised least-squares fit ``s ~ a + b r`` of the abscissae ``sol.s[sel]`` on their reference
        ``r`` with their covariance: ``(beta, cov_beta, e, chi2)``."""
        if len(sel) == len(sol.s):  # all of them (the usual case): no copies
            return _k.affine_gls(sol.s, r, sol.cov_s)
        return _k.affine_gls(np.ascontiguousarray(sol.s[sel]), np.ascontiguousarray(r, dtype=np.float64),
                             np.ascontiguousarray(sol.cov_s[np.ix_(sel, sel)]))

    def _gate_limit(self, dof: int) -> float:
        return chi2_limit(dof, self.segment_gate_n_sigma) if self.segment_gate_n_sigma is not None else math.inf
    def _implausible(self, strain: float, length_mm: float, reference_mm: float) -> str | None:
        """The reason when ``strain`` is outside :attr:`plausible_strain` (logged once per reference), else None."""
        bad = plausibility_reason(strain, length=length_mm, reference=reference_mm, unit="mm", given=self._use_given,
                                  window=self.plausible_strain)
        if bad is not None and not self._implausible_logged:
            log.warning("%s", bad)
            self._implausible_logged = True
        return bad

    @staticmethod
    def _span(sol: _Solution, sel) -> _Solution:
        """The solution of markers ``sel`` (sorted indices) only (their abscissae, covariance, chord and segments)."""
        sel = np.asarray(sel)
        cov = sol.cov_s[np.ix_(sel, sel)]
        X = sol.X[sel]
        length = float(abs(sol.s[sel[-1]] - sol.s[sel[0]])) if sol.method == "line" else float(np.linalg.norm(X[-1] - X[0]))
        var = float(cov[0, 0] + cov[-1, -1] - 2.0 * cov[0, -1])
        seg_var = np.diag(cov)[:-1] + np.diag(cov)[1:] - 2.0 * np.diag(cov, 1)
        return dataclasses.replace(sol, X=X, s=sol.s[sel], cov_s=cov, length_mm=length,
                                   length_sigma_mm=math.sqrt(max(var, 0.0)), seg_var=seg_var,
                                   cov_X=None if sol.cov_X is None else sol.cov_X[sel])

    def _swap_hint(self, ql, qr, sig_l, sig_r) -> str:
        """A hint when the markers fit the rig with the two views exchanged (left and right swapped in the
        source or the rig), else ``""``. Only computed on a mismatch."""
        xl, _ = self._lens_l.undistort(qr)  # the right view's markers as the left camera's
        xr, _ = self._lens_r.undistort(ql)
        if not (np.isfinite(xl).all() and np.isfinite(xr).all()):
            return ""
        c = match_markers(self.rig, xl, xr, sig_r, sig_l, n_sigma=self.epipolar_n_sigma,
                          floor_px=self.epipolar_floor_px)
        if c.status != "ok":
            return ""
        return (f"; the views look swapped: with left and right exchanged, {len(c.idx_left)} marker pairs fit the "
                f"rig (median epipolar distance {float(np.median(c.epipolar_px)):.2f} px): check which view is the "
                "left camera (the halves of a side-by-side source, --left/--right, or the rig's cameras)")

    # ------------------------------------------------------------------ main entry
    def update(self, obs_left: Any, obs_right: Any, t_s: float) -> StereoMeasurement:
        """Process one stereo pair of mono observations.

        Parameters
        ----------
        obs_left, obs_right : mono_core.tracker.MonoObservation
            The two views' observations (fields ``status``, ``reason``, ``markers_px``, ``marker_ids``,
            ``sigma_px``, ``direction_px``; optionally ``marker_lengths_px``, ``epoch``).
        t_s : float
            Time of the frame (s).

        Returns
        -------
        StereoMeasurement
        """
        t_s = float(t_s)
        epochs = (int(getattr(obs_left, "epoch", 0)), int(getattr(obs_right, "epoch", 0)))
        note = ""
        if self._epochs is not None and epochs != self._epochs:
            self._prior_pairs = None  # identities were reassigned
            had_reference = self._n_ref or self._tare_buf or self._given_span is not None
            if (epochs[0] != self._epochs[0] and self._tare_done and not self._use_given and not self.auto_retare
                    and self._last_X):
                # the left tracker re-assigned its identities: they are matched to the previous ones by the markers'
                # 3D positions on the next solved frame (same reference, no re-tare), unless that is ambiguous
                self._remap_pending = (t_s, self._epochs[0], epochs[0])
                self._id_rule = None
                log.info("left tracker epoch %d -> %d: matching the new marker identities to the previous ones",
                         self._epochs[0], epochs[0])
            elif epochs[0] != self._epochs[0] and had_reference:
                # the reference is keyed by left identities: it no longer applies. A given length is re-derived;
                # a tare reference is NOT silently re-taken (the suture may be loaded now, and a strain relative
                # to that state would be shown as the strain) unless auto_retare: the caller must tare again.
                self._clear_reference()
                self._id_rule = None
                if retake_on_new_identities(given_reference=self._use_given, auto_retare=self.auto_retare):
                    note = "left tracker re-acquired the markers: reference restarted"
                else:
                    self._retare_needed = identities_changed_reason(t_s)
                    note = self._retare_needed
                log.warning("left tracker epoch %d -> %d: %s", self._epochs[0], epochs[0], note)
        self._epochs = epochs
        if self._retare_needed is not None:
            return StereoMeasurement("lost", self._retare_needed, t_s)
        st_l, st_r = obs_left.status, obs_right.status
        if st_l != "ok" or st_r != "ok":
            if "slack" in (st_l, st_r):
                side = "left" if st_l == "slack" else "right"
                return StereoMeasurement("slack", f"{side} view: {obs_left.reason if side == 'left' else obs_right.reason}",
                                         t_s)
            if st_l != "ok" and st_r != "ok":
                return StereoMeasurement("lost", f"left: {st_l} ({obs_left.reason}); right: {st_r} "
                                         f"({obs_right.reason})", t_s)
            side, st, why = ("left", st_l, obs_left.reason) if st_l != "ok" else ("right", st_r, obs_right.reason)
            return StereoMeasurement("one_view", f"suture seen in one view only: {side} view {st} ({why})", t_s)

        raw_left = obs_left
        if self._id_rule is not None and self._id_rule[0] < 0:
            obs_left = _Reversed(obs_left)  # the tracker now orders the markers the other way: the reference's order
        ql_all = geo.check_points("obs_left.markers_px", obs_left.markers_px)
        qr_all = geo.check_points("obs_right.markers_px", obs_right.markers_px)
        ids_l = np.asarray(obs_left.marker_ids, dtype=np.int64)
        if self._id_rule is not None:  # the left tracker's identities since a re-acquisition -> the reference's
            ids_l = self._id_rule[0] * ids_l + self._id_rule[1]
        ids_r = np.asarray(obs_right.marker_ids, dtype=np.int64)
        sig_l = np.asarray(obs_left.sigma_px, dtype=np.float64)
        sig_r = np.asarray(obs_right.sigma_px, dtype=np.float64)
        for name, a, n in (("obs_left.marker_ids", ids_l, len(ql_all)), ("obs_right.marker_ids", ids_r, len(qr_all)),
                           ("obs_left.sigma_px", sig_l, len(ql_all)), ("obs_right.sigma_px", sig_r, len(qr_all))):
            if a.shape != (n,):
                raise InputError(f"{name} must have shape ({n},), got {a.shape}")
        if not ((sig_l > 0).all() and (sig_r > 0).all()):  # NaN fails too
            raise InputError("sigma_px must be finite and > 0 for every marker")
        if len(ql_all) < 2 or len(qr_all) < 2:
            return StereoMeasurement("lost", f"fewer than 2 markers (left {len(ql_all)}, right {len(qr_all)})", t_s)

        xyl_all, Jql_all = self._lens_l.undistort(ql_all)
        xyr_all, Jqr_all = self._lens_r.undistort(qr_all)
        for side, xy, q in (("left", xyl_all, ql_all), ("right", xyr_all, qr_all)):
            if not np.isfinite(xy).all():  # the lens model has no inverse there (e.g. past its fold-over radius)
                k = int(np.flatnonzero(~np.isfinite(xy).all(axis=1))[0])
                return StereoMeasurement("mismatch", f"{side} marker {k} at ({q[k, 0]:.1f}, {q[k, 1]:.1f}) px cannot "
                                         "be undistorted: outside the valid region of the lens model", t_s)
        corr = match_markers(self.rig, xyl_all, xyr_all, sig_l, sig_r, n_sigma=self.epipolar_n_sigma,
                             floor_px=self.epipolar_floor_px, prior_pairs=self._prior_pairs,
                             ids_left=ids_l, ids_right=ids_r)
        if corr.status == "lost":  # too few markers in both views (their identities still pair)
            return StereoMeasurement("lost", corr.reason, t_s)
        if corr.status != "ok":
            return StereoMeasurement("mismatch", corr.reason + self._swap_hint(ql_all, qr_all, sig_l, sig_r), t_s)
        view_rej = self._view_rejections(raw_left, obs_right)  # named with the previous frame's pairs
        self._prior_pairs = np.stack([ids_l[corr.idx_left], ids_r[corr.idx_right]], axis=1)
        if curved_view(obs_left) or curved_view(obs_right):  # a curved thread: arc lengths (stereo.curve)
            return self._update_curved(obs_left, obs_right, ql_all, qr_all, xyl_all, xyr_all, Jql_all, Jqr_all,
                                       sig_l, sig_r, ids_l, corr, t_s, note)
        fr = _FrameInput(obs_left, obs_right, ql_all, qr_all, xyl_all, xyr_all, Jql_all, Jqr_all, sig_l, sig_r, ids_l,
                         corr)
        sel = np.arange(len(corr.idx_left))
        g = self._geometry(fr, sel)
        if isinstance(g, str):
            return StereoMeasurement("mismatch", g, t_s)
        reason_extra = [r for r in (note, corr.reason, view_rej) if r]
        if self._remap_pending is not None:
            why = self._match_identities(g, t_s)
            if why is None:
                return self.update(raw_left, obs_right, t_s)  # with the identities matched
            t0, e0, e1 = self._remap_pending
            self._remap_pending = None
            self._clear_reference()
            self._retare_needed = (f"marker identities changed at t = {t0:.3f} s (re-acquisition, left epoch {e0} -> "
                                   f"{e1}) and cannot be matched to the previous ones: {why}; tare again to measure")
            log.warning("%s", self._retare_needed)
            return StereoMeasurement("lost", self._retare_needed, t_s)
        g, dropped = self._consistent(fr, g)
        if isinstance(dropped, str):
            return StereoMeasurement("mismatch", "; ".join([dropped] + reason_extra), **self._common(g, t_s))
        self._last_X = dict(zip(g.ids.tolist(), g.sol.X))
        self._last_t = t_s
        if self._remap_note:
            reason_extra.append(self._remap_note)
            self._remap_note = ""
        if self.markers is not None:
            a, b = self.markers
            ids = g.ids
            if not (a in ids and b in ids):
                return StereoMeasurement("lost", f"markers {a} and {b} (the chosen span) are not both matched in "
                                         f"the two views (matched left marker ids {ids.tolist()})", t_s)
        common = self._common(g, t_s)

        # reference collection (tare frames; also the visible-strain references)
        collecting = not self._tare_done
        if collecting:
            sp = g.span_sol
            self._collect_tare(_TareFrame(g.span_ids, sp.X, g.span_ql, g.span_qr, sp.length_mm, sp.length_sigma_mm,
                                          np.array(sp.s), np.array(sp.cov_s), fr))
        if self._use_given and self._given_span is None:
            span = (int(g.span_ids[0]), int(g.span_ids[-1]))
            if self._given_intervals is not None and span[1] - span[0] != self._given_intervals:
                return StereoMeasurement("lost", f"reference_length_mm spans {self._given_intervals} marker intervals "
                                         f"but the re-acquired markers span {span[1] - span[0]}; re-tare", **common)
            self._given_span = span
            self._given_intervals = span[1] - span[0]
        key = (int(g.span_ids[0]), int(g.span_ids[-1]))
        vis_l = vis_r = None
        if not collecting and self._ref_count.get(key, 0):
            (xl0, yl0), (xl1, yl1) = g.span_ql[0].tolist(), g.span_ql[-1].tolist()
            (xr0, yr0), (xr1, yr1) = g.span_qr[0].tolist(), g.span_qr[-1].tolist()
            vis_l = math.hypot(xl1 - xl0, yl1 - yl0) / self._ref(self._ref_l, key) - 1.0
            vis_r = math.hypot(xr1 - xr0, yr1 - yr0) / self._ref(self._ref_r, key) - 1.0
        common.update(visible_strain_left=vis_l, visible_strain_right=vis_r)
        if collecting and not self._use_given:
            n = self._n_ref if self._tare_done else len(self._tare_buf)
            tare_note = self._tare_note + ("; collecting again" if not self._tare_done and self._tare_note else "")
            return StereoMeasurement("tare", "; ".join(r for r in (f"collecting reference {n}/{self.tare_frames}",
                                                                   tare_note, *reason_extra,
                                                                   dropped[1] if dropped else "") if r), **common)
        return self._measure(fr, g, common, reason_extra, dropped=dropped)

    def _update_curved(self, obs_left, obs_right, ql_all, qr_all, xyl_all, xyr_all, Jql_all, Jqr_all, sig_l, sig_r,
                       ids_l, corr, t_s: float, note: str) -> StereoMeasurement:
        """A curved thread's frame: :func:`stereo.curve.measure_curved` on the matched markers."""
        il, ir = corr.idx_left, corr.idx_right
        xyl, xyr = xyl_all[il], xyr_all[ir]
        X0 = corr.points_mm
        if X0 is None:
            v0 = np.concatenate([xyl, np.ones((len(xyl), 1))], axis=1)
            v1 = np.concatenate([xyr, np.ones((len(xyr), 1))], axis=1)
            X0 = mrcal.triangulate_lindstrom(v0, v1, Rt01=self._Rt01)
        if not (np.isfinite(X0).all() and (X0[:, 2] > 0).all()):
            return StereoMeasurement("mismatch", _BEHIND, t_s)
        len_l = np.asarray(getattr(obs_left, "marker_lengths_px", ()), dtype=np.float64)
        len_r = np.asarray(getattr(obs_right, "marker_lengths_px", ()), dtype=np.float64)
        acr_l = np.asarray(getattr(obs_left, "across_sigma_px", ()), dtype=np.float64)
        acr_r = np.asarray(getattr(obs_right, "across_sigma_px", ()), dtype=np.float64)
        return measure_curved(self, xyl=xyl, xyr=xyr, Jql=Jql_all[il], Jqr=Jqr_all[ir], ql=ql_all[il], qr=qr_all[ir],
                              sig_l=sig_l[il], sig_r=sig_r[ir], ids=ids_l[il], pairs=self._prior_pairs, X0=X0,
                              obs_left=obs_left, obs_right=obs_right, t_s=t_s, note=note, corr_reason=corr.reason,
                              len_l=len_l[il] if len_l.shape == (len(ql_all),) else None,
                              len_r=len_r[ir] if len_r.shape == (len(qr_all),) else None,
                              across_l=acr_l[il] if acr_l.shape == (len(ql_all),) else None,
                              across_r=acr_r[ir] if acr_r.shape == (len(qr_all),) else None)

    def _geometry(self, fr: _FrameInput, sel) -> _Geometry | str:
        """The 3D markers of the matched pairs ``sel`` (indices into the correspondence): whitening, the joint line
        (or points), the band-centre correction; the span's sub-solution. A reason (str) when they do not
        triangulate."""
        corr = fr.corr
        il, ir = corr.idx_left[sel], corr.idx_right[sel]
        ql, qr = fr.ql_all[il], fr.qr_all[ir]
        xyl, xyr = fr.xyl_all[il], fr.xyr_all[ir]
        Jql, Jqr = fr.Jql_all[il], fr.Jqr_all[ir]
        ids = fr.ids_l[il]
        dl = _direction(fr.obs_left, ql)
        dr = _direction(None if corr.reversed else fr.obs_right, qr)  # right markers are in left order now
        Sl = self._whitening(Jql, dl, fr.sig_l[il])
        Sr = self._whitening(Jqr, dr, fr.sig_r[ir])
        X0 = None if corr.points_mm is None else corr.points_mm[sel]  # the matcher's Lindstrom triangulation
        if X0 is None:
            v0 = np.concatenate([xyl, np.ones((len(xyl), 1))], axis=1)
            v1 = np.concatenate([xyr, np.ones((len(xyr), 1))], axis=1)
            X0 = mrcal.triangulate_lindstrom(v0, v1, Rt01=self._Rt01)
        if not (np.isfinite(X0).all() and (X0[:, 2] > 0).all()):
            return _BEHIND
        sol = None
        if self.method != "points" and len(xyl) >= 3:
            # seeded by the Lindstrom points directly (the points' own Gauss-Newton is not needed)
            sol = self._solve("line", xyl, xyr, Sl, Sr, np.ascontiguousarray(X0), n_iter=self.n_iter)
            if sol is None:
                log.debug("line solution failed; using points")
        if sol is None:
            sol = self._solve("points", xyl, xyr, Sl, Sr, X0, n_iter=1)
            if sol is None:
                return _BEHIND
        band_mm = None
        len_l = np.asarray(getattr(fr.obs_left, "marker_lengths_px", ()), dtype=np.float64)
        len_r = np.asarray(getattr(fr.obs_right, "marker_lengths_px", ()), dtype=np.float64)
        if self.band_correction and len_l.shape == (len(fr.ql_all),) and len_r.shape == (len(fr.qr_all),):
            corr_xy = self._band_corrections(sol, len_l[il], len_r[ir], Jql, Jqr)
            if corr_xy is not None:
                # first-order update of the solution (the correction is ~0.1 px; the gain is dtheta/dobs)
                xyl, xyr = xyl - corr_xy[0], xyr - corr_xy[1]
                band_mm = corr_xy[2]
                if sol.method == "line":
                    lg = sol.gain
                    P0, D, s = _k.line_shifted(lg.P0, lg.D, lg.s, lg.gain, -corr_xy[0], -corr_xy[1])
                    sol = self._solve("line", xyl, xyr, Sl, Sr, None, n_iter=0,
                                      line=(P0, D, s, lg.cov, lg.gain, sol.sin_angle))
                else:
                    dX = -(sol.gain @ np.concatenate([corr_xy[0], corr_xy[1]], axis=1)[..., None])[..., 0]
                    sol = self._solve("points", xyl, xyr, Sl, Sr, sol.X + dX, n_iter=0, done=sol)
                if sol is None:
                    return _BEHIND
        residual = self._residual_px(sol.X, xyl, xyr, Jql, Jqr)  # of every matched marker (the solution's fit)
        adj_chi2, _ = _k.whitened_chi2(self._R, self._t, np.ascontiguousarray(sol.X), xyl, xyr, Sl, Sr)
        m = len(ids)
        adj_dof = 3 * m - 4 if sol.method == "line" else m  # 4 observations per marker; line: 4 + M unknowns
        span = np.arange(len(ids))
        if self.markers is not None:
            a, b = self.markers
            span = np.flatnonzero((ids >= a) & (ids <= b))
        span_sol = sol if len(span) == len(ids) else self._span(sol, span) if len(span) >= 2 else None
        return _Geometry(sol, ids, ql, qr, residual, band_mm, span, span_sol, ids[span], ql[span], qr[span],
                         float(adj_chi2), int(adj_dof))

    def _view_rejections(self, obs_left: Any, obs_right: Any) -> str:
        """The markers each tracker did not measure this frame and why (``rejected_ids``/``rejected_reasons``), in
        the reference's identities (a right marker by the left id it was paired with; ``right #k`` if never)."""
        out = []
        pairs = None
        for side, obs in (("left", obs_left), ("right", obs_right)):
            rej = getattr(obs, "rejected_ids", ())
            if not len(rej):
                continue
            rej = np.asarray(rej, dtype=np.int64)
            if pairs is None:
                pairs = {} if self._prior_pairs is None else {int(b): int(a) for a, b in self._prior_pairs.tolist()}
            why = tuple(getattr(obs, "rejected_reasons", ())) + ("",) * rej.size
            items = []
            for k, w in zip(rej.tolist(), why):
                if side == "left":
                    name = str(k if self._id_rule is None else self._id_rule[0] * k + self._id_rule[1])
                else:
                    name = str(pairs[k]) if k in pairs else f"right #{k}"
                items.append(f"{name} ({w})" if w else name)
            out.append(f"{side} view: marker ids {', '.join(items)} not measured")
        return "; ".join(out)

    def _match_identities(self, g: _Geometry, t_s: float) -> str | None:
        """After the left tracker re-assigned its identities: the rule ``old = sign * new + delta`` that puts this
        frame's markers (new ids) where the previous frame's were (3D, the same reference), set in
        :attr:`_id_rule`; or why not (the reason). Unambiguous only when the best rule is within 0.3 of the marker
        spacing and every other one at least twice as far (and 0.6 spacings), within ``max_remap_gap_s``."""
        ref = np.asarray([self._ref_abs[k] for k in self._ref_ids])
        idv = np.asarray(self._ref_ids, dtype=np.float64)
        spacing = float(np.median(np.diff(ref) / np.diff(idv))) if len(ref) >= 2 else math.nan
        gap = t_s - self._last_t
        if not gap <= self.max_remap_gap_s:
            return f"the markers were last measured {gap:.2f} s before (more than {self.max_remap_gap_s:g} s)"
        new = g.ids.tolist()
        old = self._last_X
        costs = []
        for sign in (1, -1):
            for d in sorted({o - sign * n for o in old for n in new}):
                pairs = [(k, sign * n + d) for k, n in enumerate(new) if sign * n + d in old]
                if len(pairs) < 2:
                    continue
                dist = [float(np.linalg.norm(g.sol.X[k] - old[o])) for k, o in pairs]
                costs.append((float(np.median(dist)), sign, d, len(pairs)))
        if not costs:
            return "no overlap with the previously measured markers"
        costs.sort()
        best = costs[0]
        second = costs[1][0] if len(costs) > 1 else math.inf
        if not (best[0] <= 0.3 * spacing and second >= max(2.0 * best[0], 0.6 * spacing)):
            return (f"ambiguous: the best match is {best[0]:.2f} mm from the previous positions, the next "
                    f"{second:.2f} mm (marker spacing {spacing:.2f} mm)")
        _, sign, d, n = best
        self._id_rule = (sign, d)
        self._remap_pending = None
        self._prior_pairs = None
        self._remap_note = (f"left tracker re-assigned its marker identities: matched to the previous ones by their 3D "
                            f"positions ({n} markers, median {1e3 * best[0]:.0f} um; next best {second:.2f} mm)")
        log.info("%s", self._remap_note)
        return None

    def _consistent(self, fr: _FrameInput, g: _Geometry):
        """The adjustment's own gate: its whitened reprojection chi-square (``3 M - 4`` dof for the line), scaled by
        the data-driven :attr:`noise_adj`, within the ``segment_gate_n_sigma`` quantile. A marker at odds with the
        others in one view (a highlight, a vessel under it) fails it even when the line absorbs most of its
        error (a disparity error tilts the line in depth and scales the abscissae: the uniformity gate alone
        would not see it). Then the single marker whose removal makes the rest consistent is dropped (the line
        solved again without it). Returns ``(geometry, None | (id, reason) | reason_str)``; a reason string is
        a mismatch."""
        if self.segment_gate_n_sigma is None or g.adj_dof < 1:
            self.noise_adj.add(g.adj_chi2, g.adj_dof)
            return g, None
        k2 = self.noise_adj.gate_scale2
        lim = self._gate_limit(g.adj_dof)
        if g.adj_chi2 / k2 <= lim:
            self.noise_adj.add(g.adj_chi2, g.adj_dof)
            return g, None
        ids_m = fr.ids_l[fr.corr.idx_left]
        best = None
        if len(ids_m) >= 4:
            for j in range(len(ids_m)):
                g2 = self._geometry(fr, np.delete(np.arange(len(ids_m)), j))
                if isinstance(g2, str) or g2.span_sol is None:
                    continue
                if best is None or g2.adj_chi2 / max(self._gate_limit(g2.adj_dof), 1e-9) < best[0]:
                    best = (g2.adj_chi2 / max(self._gate_limit(g2.adj_dof), 1e-9), j, g2)
        if best is not None and best[2].adj_chi2 / k2 <= self._gate_limit(best[2].adj_dof):
            _, j, g2 = best
            self.noise_adj.add(g2.adj_chi2, g2.adj_dof)
            bad = int(ids_m[j])
            return g2, (bad, f"marker id {bad} dropped: inconsistent between the views (reprojection chi-square "
                             f"{g.adj_chi2 / k2:.1f} > {lim:.1f} with it, {g2.adj_chi2 / k2:.1f} without; a highlight "
                             "or a crossing vessel?)")
        self.noise_adj.add(g.adj_chi2, g.adj_dof)
        return g, (f"markers inconsistent between the views: reprojection chi-square {g.adj_chi2 / k2:.1f} > "
                   f"{lim:.1f} ({g.adj_dof} dof, {self.segment_gate_n_sigma:g} sigma; modelled noise x "
                   f"{math.sqrt(k2):.2f}) and no single marker explains it")

    @staticmethod
    def _common(g: _Geometry, t_s: float) -> dict:
        X = g.span_sol.X
        seg, poly = _k.segment_lengths(X)
        sol = g.span_sol
        angle = math.degrees(math.asin(min(1.0, abs(float(sol.direction[2])))))
        return dict(t_s=t_s, length_mm=sol.length_mm, chord_mm=sol.length_mm, angle_deg=angle, markers_mm=X,
                    markers_px_left=g.span_ql,
                    markers_px_right=g.span_qr, residual_px=g.residual, method=sol.method, marker_ids=g.span_ids,
                    polyline_length_mm=poly, segment_lengths_mm=seg, line_sin_angle=sol.sin_angle,
                    length_sigma_mm=sol.length_sigma_mm, band_length_mm=g.band_mm)

    def _measure(self, fr: _FrameInput, g: _Geometry, common: dict, reason_extra: list[str],
                 dropped: tuple[int, str] | None = None, raw_chi2: tuple[float, int] | None = None) -> StereoMeasurement:
        """Strain, sigma and the gates of a solved frame once the reference is known (module docstring)."""
        sol, ids = g.span_sol, g.span_ids
        r_all = self._ref_of(ids)
        fin = np.isfinite(r_all)
        if fin.all():
            known = np.arange(len(ids))
            unref = ids[:0]
        else:
            known = np.flatnonzero(fin)
            unref = ids[~fin]
        reasons = list(reason_extra)
        if dropped is not None:
            reasons.append(dropped[1])
        if len(unref):
            reasons.append(f"marker ids {unref.tolist()} have no reference abscissa (not in the tare): not used for "
                           "the strain")
        rejected = () if dropped is None else (dropped[0],)
        common.update(rejected_ids=rejected, noise_scale=self.noise.scale)
        if len(known) < 2:
            return StereoMeasurement("lost", "; ".join([f"fewer than 2 matched markers with a reference abscissa "
                                                        f"(matched ids {ids.tolist()}, reference ids "
                                                        f"{sorted(self._ref_abs) if not self._use_given else 'all'})"]
                                                       + reasons), **common)
        ra = r_all[known]
        a, b = known[0], known[-1]
        L0 = float(ra[-1] - ra[0])
        cov = sol.cov_s
        if sol.method == "line":
            length = float(abs(sol.s[b] - sol.s[a]))
        else:
            length = float(np.linalg.norm(sol.X[b] - sol.X[a]))
        length_var = float(cov[a, a] + cov[b, b] - 2.0 * cov[a, b])
        n0 = self._ref_frames(ids[known])
        inflate = 1.0 + (1.0 / n0 if n0 else 0.0)  # the tare reference is a mean of n0 such measurements
        common.update(length_mm=length, reference_length_mm=L0, length_sigma_mm=math.sqrt(max(length_var, 0.0)))
        bad = self._implausible(length / L0 - 1.0, length, L0)  # the chord first: no fit on 1e308
        if bad is not None:
            return StereoMeasurement("lost", bad, **common)
        beta, cov_beta, e, chi2 = self._fit(sol, known, ra)
        chi2 /= inflate
        dof = len(known) - 2
        k2 = self.noise.gate_scale2  # the gates: never tighter than the modelled noise
        if dof >= 1 and self.segment_gate_n_sigma is not None and chi2 / k2 > self._gate_limit(dof):
            if dropped is None and len(known) >= 4:
                got = self._drop_one(fr, g, known, ra, inflate, k2)
                if got is not None:
                    g2, why = got
                    common2 = self._common(g2, common["t_s"])
                    common2.update(visible_strain_left=common.get("visible_strain_left"),
                                   visible_strain_right=common.get("visible_strain_right"))
                    return self._measure(fr, g2, common2, reason_extra, dropped=why, raw_chi2=(chi2, dof))
            self.noise.add(*(raw_chi2 or (chi2, dof)))
            lim = self._gate_limit(dof)
            sd = np.sqrt(np.maximum(np.diag(cov)[known] * inflate * k2, 1e-30))
            k = int(np.argmax(np.abs(e) / sd))
            return StereoMeasurement("mismatch", "; ".join([
                f"markers not uniformly spaced: chi-square {chi2 / k2:.1f} > {lim:.1f} ({dof} dof, "
                f"{self.segment_gate_n_sigma:g} sigma; modelled noise x {math.sqrt(k2):.2f}); worst marker id "
                f"{int(ids[known[k]])} off by {1e3 * e[k]:+.1f} um along the suture: a marker mislocalised in one "
                "view?"] + reasons), **common)
        if dof >= 1:
            self.noise.add(chi2, dof)  # the accepted fit's (a dropped marker's frame: without it)
        kf2 = max(self.noise.frame_scale2(chi2, dof) if dof >= 1 else self.noise.scale2, self.noise_adj.scale2)
        common["noise_scale"] = math.sqrt(kf2)
        if self.strain_estimator == "chord":
            strain = length / L0 - 1.0
            var = length_var / L0 ** 2
        else:
            strain = float(beta[1]) - 1.0
            var = float(cov_beta[1, 1])
        sigma = math.sqrt(var * inflate * kf2)
        bad = self._implausible(strain, length, L0)
        if bad is not None:
            return StereoMeasurement("lost", bad, **common)
        if not sigma <= self.max_sigma_strain:
            return StereoMeasurement("lost", "; ".join([f"strain too uncertain (sigma {sigma:.4g} > "
                                                        f"{self.max_sigma_strain:.4g})"] + reasons), **common)
        seg_ids, seg_strains = self._segment_strains(sol, ids, known, ra)
        return StereoMeasurement("ok", "; ".join(reasons), strain=float(strain), strain_sigma=float(sigma),
                                 segment_strains=seg_strains, segment_ids=seg_ids, **common)

    def _drop_one(self, fr, g, known, ra, inflate, k2):
        """The frame without its single inconsistent marker, when dropping one makes the rest uniform:
        ``(geometry without it, (id, reason))``, else None. The line is solved again without it (a highlight
        also shifts a marker across the suture, which tilts the line)."""
        sol, ids = g.span_sol, g.span_ids
        best = None
        for j in range(len(known)):
            keep = np.delete(known, j)
            c2 = self._fit(sol, keep, np.delete(ra, j))[3] / inflate
            if best is None or c2 < best[0]:
                best = (c2, j)
        c2, j = best
        if not c2 / k2 <= self._gate_limit(len(known) - 3):
            return None
        bad_id = int(ids[known[j]])
        # its deletion residual: how far it is from where the others put it
        keep = np.delete(known, j)
        beta = self._fit(sol, keep, np.delete(ra, j))[0]
        off = float(sol.s[known[j]] - beta[0] - beta[1] * ra[j])
        sd = math.sqrt(max(float(sol.cov_s[known[j], known[j]]) * inflate * k2, 1e-30))
        sel = np.flatnonzero(fr.ids_l[fr.corr.idx_left] != bad_id)
        g2 = self._geometry(fr, sel)
        if isinstance(g2, str):
            return None
        why = (f"marker id {bad_id} dropped: {1e3 * off:+.1f} um off the uniform stretch of the others along the "
               f"suture ({abs(off) / sd:.1f} sigma; a highlight or a crossing vessel?)")
        return g2, (bad_id, why)

    def _segment_strains(self, sol, ids, known, ra):
        """Per segment between consecutive reference markers of the span: ``(segment_ids, strains)``, a strain
        None where a segment's markers are not both measured (hidden, dropped, outside the view)."""
        if self._use_given:
            a0, b0 = self._given_span
            lo, hi = min(a0, int(ids[known[0]])), max(b0, int(ids[known[-1]]))
            ref_ids = list(range(lo, hi + 1))
        else:
            ref_ids = self._ref_ids
        if self.markers is not None:
            ref_ids = [k for k in ref_ids if self.markers[0] <= k <= self.markers[1]]
        kl = known.tolist()
        idl = ids.tolist()
        pos = {idl[i]: i for i in kl}
        rr = dict(zip((idl[i] for i in kl), ra.tolist()))
        X = sol.X.tolist()
        seg_ids, out = [], []
        for a, b in zip(ref_ids[:-1], ref_ids[1:]):
            seg_ids.append((a, b))
            if a in pos and b in pos:
                (xa, ya, za), (xb, yb, zb) = X[pos[a]], X[pos[b]]
                d = math.sqrt((xb - xa) ** 2 + (yb - ya) ** 2 + (zb - za) ** 2)
                out.append(d / (rr[b] - rr[a]) - 1.0)
            else:
                out.append(None)
        return tuple(seg_ids), tuple(out)
