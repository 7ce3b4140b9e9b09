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
reference abscissa ``r_k`` (mm, relative to the first marker present): from the tare frames (mean pairwise
3D distances) or, with ``reference_length_mm``, ``(id_k - id_0) * reference_length_mm / intervals``.
With ``strain_estimator="fit"`` (default) the strain is the generalised least-squares scale of the markers'
positions against their reference positions, ``s_k ~ a + (1 + strain) r_k`` over ALL matched markers, weighted
by the full covariance of the abscissae (the joint adjustment's, strongly correlated through the line's own
uncertainty): exact for a uniformly stretched thread (the same tension all along, which the gate below
checks); on the rendered presets 2-2.7x less noisy than an equal-weight fit or the outermost pair alone. With
``"chord"`` it is ``length_mm / reference_length_mm - 1`` (the outermost pair only). ``length_mm`` is always the
3D chord between the two outermost matched markers and ``reference_length_mm`` its reference; ``segment_strains``
are per consecutive pair. With ``markers=(I, J)`` all of this is of the span I..J (left tracker ids) only; the
3D line is still fitted to every matched marker.

Trust. A strain outside ``plausible_strain`` (-5 % .. +30 %) is not a suture's: the frame is ``lost`` with a
reason naming the reference and the measured length (a given reference length that disagrees with the suture,
misidentified markers). The tare reference is taken only from steady frames (:func:`mono_core.strain.check_tare`
on each frame's outermost chord and its propagated sigma: one outlier dropped, a drift cut off, otherwise
collection goes on). A correspondence failure whose markers fit the rig with the views exchanged says the views
look swapped.

Uniformity gate. The residuals of that fit must be consistent with their propagated covariance (chi-square,
``M - 2`` dof, at the two-sided ``segment_gate_n_sigma`` level), else the frame is a ``mismatch``: a marker
mislocalised along the epipolar direction passes the epipolar test but not this one.

Uncertainty. ``strain_sigma`` is the linear propagation of the observation covariances through the solver
(the Gauss-Newton covariance ``H^-1`` of the abscissae; analytic Jacobians, checked against finite differences
and Monte-Carlo in ``tests/stereo/test_adjust.py``): along the suture ``sigma_px`` of the tracker (honest on
rendered oblique frames: RMS of error / sigma ~1.05 against the band centres), not below ``sigma_floor_px``;
across it ``perp_sigma_px``, or by default ``max(sigma_px, perp_floor_px = 0.03 px)`` (the tracker does not
report its across-line precision; measured 0.015-0.03 px RMS on the rendered ``oblique`` preset, correlated
between neighbouring markers); plus, in quadrature, ``model_sigma_px`` (a per-marker model error, 0.008 px)
and ``calibration_sigma_px`` (0 by default; the service pipeline sets the calibration report's projection
uncertainty at the working distance, ``Rig.projection_sigma_px``: with a tare a fixed calibration error
largely, but at this precision not entirely, cancels in the ratio). The tare reference's own noise (a mean
of N frames) is included.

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
                              chi2_limit, plausibility_reason)

from stereo import _kernels as _k
from stereo import adjust as adj
from stereo import geometry as geo
from stereo.correspondence import match_markers
from stereo.curve import CurveReference, curved_view, measure_curved
from stereo.lens import Lens
from stereo.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["StereoMeasurement", "StereoStrainEstimator", "METHODS", "STRAIN_ESTIMATORS"]

METHODS = ("auto", "points", "line")
STRAIN_ESTIMATORS = ("fit", "chord")


@dataclass(frozen=True, eq=False)
class StereoMeasurement:
    """One stereo frame's result. Fields match the record ``suture_strain/v1`` (docs/architecture.md).

    ``strain``, ``strain_sigma`` and ``segment_strains`` are None unless ``status == "ok"``. Arrays are
    in LEFT marker order; ``markers_mm`` in the left camera frame (mm); pixels in each view's own
    coordinates. Extra fields (not in the record): ``t_s``, ``method`` (``"points"`` or ``"line"``),
    ``marker_ids`` (left tracker ids), ``polyline_length_mm``, ``segment_lengths_mm``,
    ``line_sin_angle`` (conditioning of the line method; NaN for points), ``length_sigma_mm`` (1-sigma of
    ``length_mm``), ``band_length_mm`` (3D marker band length behind the band-centre correction; None when not
    applied). ``strain`` is defined in the module docstring (least-squares scale over all markers by default).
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
    length_mm: float                # outermost chord, and its 1-sigma: the steadiness test
    length_sigma_mm: float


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
        Per-marker model error, isotropic, added in quadrature (px): what the tracker's random ``sigma_px``
        does not hold (the band-centre correction's residual, clutter biases). Set, on rendered scenes, so
        that the strain's sigma covers its errors: 0 gives 90 % within 2 sigma on ``oblique``, 0.008 px
        gives 96 % (``rigid`` 98 %, the demo's calibrated rig 93 %).
    epipolar_n_sigma, epipolar_floor_px : float
        Correspondence gate: ``floor + n_sigma * hypot(sigma_left, sigma_right)`` px.
    min_line_sin : float
        Unused (kept for compatibility): the joint line adjustment does not need the planes to intersect.
    max_sigma_strain : float
        Frames whose strain sigma exceeds this (fraction) are ``lost`` (untrustworthy), not ``ok``.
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
    tare_n_sigma : float
        Level of the tare's steadiness tests (:func:`mono_core.strain.check_tare`: chi-square, trend, one
        outlier, on each tare frame's outermost chord and its propagated sigma). An unsteady tare is not
        taken: collection goes on (status ``tare``, the reason says why).
    """

    def __init__(self, rig: Rig, *, tare_frames: int = 10, reference_length_mm: float | None = None,
                 method: str = "auto", perp_sigma_px: float | None = None, sigma_floor_px: float = 0.005,
                 perp_floor_px: float = 0.03, calibration_sigma_px: float = 0.0, model_sigma_px: float = 0.008,
                 strain_estimator: str = "fit", band_correction: bool = True,
                 epipolar_n_sigma: float = 4.0, epipolar_floor_px: float = 1.0, min_line_sin: float = 0.01,
                 max_sigma_strain: float = 0.01, segment_gate_n_sigma: float | None = 3.5,
                 n_iter: int = 3, auto_retare: bool = False, markers: tuple[int, int] | None = None,
                 plausible_strain: tuple[float, float] = PLAUSIBLE_STRAIN, tare_n_sigma: float = TARE_N_SIGMA) -> None:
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
        self._lens_l, self._lens_r = Lens.of(rig.left), Lens.of(rig.right)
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
        self.min_line_sin = float(min_line_sin)
        self.max_sigma_strain = float(max_sigma_strain)
        self.n_iter = int(n_iter)
        self.segment_gate_n_sigma = None if segment_gate_n_sigma is None else float(segment_gate_n_sigma)
        self.auto_retare = bool(auto_retare)
        self.markers = None if markers is None else check_marker_pair(markers)
        self.plausible_strain = check_strain_window(plausible_strain)
        if not tare_n_sigma > 0:
            raise InputError(f"tare_n_sigma must be > 0, got {tare_n_sigma!r}")
        self.tare_n_sigma = float(tare_n_sigma)
        self._retare_needed: str | None = None
        self._use_given = self.reference_length_mm is not None
        self._prior_pairs: NDArray[np.int64] | None = None  # (M, 2) (left id, right id) of the last frame
        self._epochs: tuple[int, int] | None = None
        self._given_intervals: int | None = None
        self._fit_cache: tuple | None = None  # (solution, its affine fit): see _affine_fit
        self.tare()
        self._use_given = self.reference_length_mm is not None

    # ------------------------------------------------------------------ reference
    def tare(self) -> None:
        """Re-zero: collect a new reference from the next ``tare_frames`` usable frames."""
        self._use_given = False
        self._retare_needed = None
        self._clear_reference()

    def _clear_reference(self) -> None:
        self._tare_buf: list[_TareFrame] = []
        self._tare_done = False
        self._tare_note = ""     # what the last steadiness check said
        self._n_ref = 0          # frames behind the tare reference
        self._implausible_logged = False
        self._ref3d: dict[tuple[int, int], float] = {}
        self._ref_l: dict[tuple[int, int], float] = {}
        self._ref_r: dict[tuple[int, int], float] = {}
        self._ref_count: dict[tuple[int, int], int] = {}
        self._given_span: tuple[int, int] | None = None
        self._curve_ref = CurveReference(self.tare_frames, self.tare_n_sigma)  # a curved suture's (stereo.curve)

    def _collect_tare(self, frame: _TareFrame) -> None:
        """Add a tare frame; once ``tare_frames`` are in, take the reference if they are steady
        (:func:`mono_core.strain.check_tare`), else drop the oldest and collect on."""
        buf = self._tare_buf
        buf.append(frame)
        if len(buf) < self.tare_frames:
            return
        keys = [(int(f.ids[0]), int(f.ids[-1])) for f in buf]
        modal = max(set(keys), key=keys.count)  # frames spanning other markers are not comparable: not tested
        tested = [k == modal for k in keys]
        sub = [f for f, t in zip(buf, tested) if t]
        chk = check_tare(np.array([f.length_mm for f in sub]), np.array([f.length_sigma_mm for f in sub]),
                         n_sigma=self.tare_n_sigma, unit="mm")
        was_unsteady = self._tare_note.startswith("tare not steady")
        self._tare_note = chk.reason
        # with a given reference length the tare frames only serve the visible strains: no warning
        level = logging.DEBUG if self._use_given else logging.WARNING
        if not chk.steady:
            if not was_unsteady:
                log.log(level, "%s; collecting again", chk.reason)
            buf.pop(0)
            return
        it = iter(chk.keep.tolist())
        kept = [f for f, t in zip(buf, tested) if not t or next(it)]
        if chk.reason or was_unsteady:
            log.log(level, "tare taken from %d frames%s", len(kept), f": {chk.reason}" if chk.reason else
                    " after an unsteady start: strains are relative to the suture's state then")
        for f in kept:
            m = len(f.ids)
            d3 = np.linalg.norm(f.X[:, None] - f.X[None], axis=-1)
            dl = np.linalg.norm(f.ql[:, None] - f.ql[None], axis=-1)
            dr = np.linalg.norm(f.qr[:, None] - f.qr[None], axis=-1)
            for i in range(m):
                for j in range(i + 1, m):
                    key = (int(f.ids[i]), int(f.ids[j]))
                    self._ref3d[key] = self._ref3d.get(key, 0.0) + float(d3[i, j])
                    self._ref_l[key] = self._ref_l.get(key, 0.0) + float(dl[i, j])
                    self._ref_r[key] = self._ref_r.get(key, 0.0) + float(dr[i, j])
                    self._ref_count[key] = self._ref_count.get(key, 0) + 1
        self._n_ref = len(kept)
        self._tare_buf = []
        self._tare_done = True

    def _ref(self, table: dict, key: tuple[int, int]) -> float | None:
        c = self._ref_count.get(key, 0)
        return table[key] / c if c else None

    def _ref_length(self, key: tuple[int, int]) -> tuple[float | None, int]:
        """Reference 3D length of a marker pair (mm) and the number of frames behind it (0 = exact)."""
        if self._use_given:
            a0, b0 = self._given_span
            return self.reference_length_mm * ((key[1] - key[0]) / (b0 - a0)), 0  # no overflow at 1e308 mm
        return self._ref(self._ref3d, key), self._ref_count.get(key, 0)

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

    def _uniformity_gate(self, sol: _Solution, ids, n0: int) -> str | None:
        """Reason when the markers are not uniformly spaced relative to the reference, else None.

        Tension is the same along a free thread, so the abscissae ``s_k`` must be an affine function of the
        reference abscissae ``r_k``. The generalised least-squares residuals ``e`` of that fit (covariance
        ``C_s`` of the abscissae) give ``chi2 = e^T C_s^-1 e`` with ``M - 2`` dof, which must stay below the
        two-sided ``segment_gate_n_sigma`` quantile. A marker mislocalised along the epipolar direction
        passes the epipolar test but fails this one.
        """
        fit = self._affine_fit(sol, ids)
        if fit is None:
            return None
        _, _, e, chi2_s = fit
        m = len(e)
        inflate = 1.0 + (1.0 / n0 if n0 else 0.0)  # C = cov_s * inflate: same fit and residuals, chi2 / inflate
        chi2 = chi2_s / inflate
        lim = chi2_limit(m - 2, self.segment_gate_n_sigma)
        if chi2 <= lim:
            return None
        k = int(np.argmax(np.abs(e) / np.sqrt(np.maximum(np.diag(sol.cov_s) * inflate, 1e-30))))
        return (f"markers not uniformly spaced: chi-square {chi2:.1f} > {lim:.1f} ({m - 2} dof, "
                f"{self.segment_gate_n_sigma:g} sigma); worst marker id {int(ids[k])} off by {1e3 * e[k]:.1f} um "
                "along the suture: a marker mislocalised in one view?")

    def _affine_fit(self, sol: _Solution, ids) -> tuple | None:
        """The generalised least-squares fit ``s ~ a + b r`` of the solution's abscissae on their reference
        (``(beta, cov_beta, e, chi2)`` with covariance ``cov_s``), or None when the reference is incomplete;
        computed once per solution (the strain and the uniformity gate share it)."""
        cached = self._fit_cache
        if cached is not None and cached[0] is sol:
            return cached[1]
        r = self._ref_abscissae(ids)
        fit = None if r is None else _k.affine_gls(np.ascontiguousarray(sol.s), r, np.ascontiguousarray(sol.cov_s))
        self._fit_cache = (sol, fit)
        return fit

    def _ref_abscissae(self, ids) -> NDArray[np.float64] | None:
        """Reference abscissae of markers ``ids`` relative to the first (mm), or None when not all known."""
        r = [0.0]
        for k in ids[1:]:
            v, _ = self._ref_length((int(ids[0]), int(k)))
            if v is None:
                return None
            r.append(v)
        return np.asarray(r)

    def _residual_px(self, X, xyl, xyr, Jql, Jqr) -> float:
        """RMS reprojection residual (px) of the markers in both views."""
        return float(_k.residual_rms_px(self._R, self._t, *(np.ascontiguousarray(a) for a in (X, xyl, xyr, Jql, Jqr))))

    def _strain_of(self, sol: _Solution, ids, L0: float, n0: int) -> tuple[float, float] | None:
        """Strain and its sigma with the configured estimator; None when the reference is incomplete."""
        if self.strain_estimator == "chord":
            strain = sol.length_mm / L0 - 1.0
            var = (sol.length_sigma_mm / L0) ** 2
        else:
            fit = self._affine_fit(sol, ids)
            if fit is None:
                return None
            beta, cov_beta, _, _ = fit
            strain = float(beta[1]) - 1.0
            var = float(cov_beta[1, 1])
        var *= 1.0 + (1.0 / n0 if n0 else 0.0)  # the tare reference is a mean of n0 such measurements
        return float(strain), math.sqrt(var)

    def _implausible(self, strain: float, length_mm: float, reference_mm: float) -> str | None:
        """The reason when ``strain`` is outside :attr:`plausible_strain` (logged once per reference), else None."""
        bad = plausibility_reason(strain, length=length_mm, reference=reference_mm, unit="mm", given=self._use_given,
                                  window=self.plausible_strain)
        if bad is not None and not self._implausible_logged:
            log.warning("%s", bad)
            self._implausible_logged = True
        return bad

    @staticmethod
    def _span(sol: _Solution, i0: int, i1: int) -> _Solution:
        """The solution of markers ``i0 .. i1 - 1`` only (their abscissae, covariance, chord and segments)."""
        cov = sol.cov_s[i0:i1, i0:i1]
        X = sol.X[i0:i1]
        length = float(abs(sol.s[i1 - 1] - sol.s[i0])) if sol.method == "line" else float(np.linalg.norm(X[-1] - X[0]))
        var = float(cov[0, 0] + cov[-1, -1] - 2.0 * cov[0, -1])
        return dataclasses.replace(sol, X=X, s=sol.s[i0:i1], cov_s=cov, length_mm=length,
                                   length_sigma_mm=math.sqrt(max(var, 0.0)), seg_var=sol.seg_var[i0:i1 - 1],
                                   cov_X=None if sol.cov_X is None else sol.cov_X[i0:i1])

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
            ``sigma_px``, ``direction_px``).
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
            if epochs[0] != self._epochs[0] and had_reference:
                # the reference is keyed by left identities: it no longer applies. A given length is re-derived;
                # a tare reference is NOT silently re-taken (the suture may be loaded now, and a strain relative
                # to that state would be shown as the strain) unless auto_retare: the caller must tare again.
                self._clear_reference()
                if self._use_given or self.auto_retare:
                    note = "left tracker re-acquired the markers: reference restarted"
                else:
                    self._retare_needed = (f"marker identities changed at t = {t_s:.3f} s (re-acquisition): the "
                                           f"tare reference no longer applies; tare again to measure")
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

        ql_all = geo.check_points("obs_left.markers_px", obs_left.markers_px)
        qr_all = geo.check_points("obs_right.markers_px", obs_right.markers_px)
        ids_l = np.asarray(obs_left.marker_ids, dtype=np.int64)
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
        if corr.status != "ok":
            return StereoMeasurement("mismatch", corr.reason + self._swap_hint(ql_all, qr_all, sig_l, sig_r), t_s)
        il, ir = corr.idx_left, corr.idx_right
        ql, qr = ql_all[il], qr_all[ir]
        xyl, xyr = xyl_all[il], xyr_all[ir]
        Jql, Jqr = Jql_all[il], Jqr_all[ir]
        ids = ids_l[il]
        dl = _direction(obs_left, ql)
        dr = _direction(obs_right, qr)  # right markers are in left order now
        if corr.reversed:
            dr = _direction(None, qr)
        Sl = self._whitening(Jql, dl, sig_l[il])
        Sr = self._whitening(Jqr, dr, sig_r[ir])
        X0 = corr.points_mm  # the matcher's Lindstrom triangulation of these pairs
        if X0 is None:
            v0 = np.concatenate([xyl, np.ones((len(xyl), 1))], axis=1)
            v1 = np.concatenate([xyr, np.ones((len(xyr), 1))], axis=1)
            X0 = mrcal.triangulate_lindstrom(v0, v1, Rt01=self._Rt01)
        if not (np.isfinite(X0).all() and (X0[:, 2] > 0).all()):
            return StereoMeasurement("mismatch", _BEHIND, t_s)
        if curved_view(obs_left) or curved_view(obs_right):  # a curved thread: arc lengths (stereo.curve)
            return measure_curved(self, xyl=xyl, xyr=xyr, Jql=Jql, Jqr=Jqr, ql=ql, qr=qr, sig_l=sig_l[il],
                                  sig_r=sig_r[ir], ids=ids, pairs=np.stack([ids, ids_r[ir]], axis=1), X0=X0,
                                  obs_left=obs_left, obs_right=obs_right, t_s=t_s, note=note, corr_reason=corr.reason)
        sol = None
        if self.method != "points" and len(xyl) >= 3:
            # seeded by the Lindstrom points directly (the points' own Gauss-Newton is not needed)
            sol = self._solve("line", xyl, xyr, Sl, Sr, X0, n_iter=self.n_iter)
            if sol is None:
                log.debug("line solution failed; using points")
        if sol is None:
            sol = self._solve("points", xyl, xyr, Sl, Sr, X0, n_iter=1)
            if sol is None:
                return StereoMeasurement("mismatch", _BEHIND, t_s)
        band_mm = None
        len_l = np.asarray(getattr(obs_left, "marker_lengths_px", ()), dtype=np.float64)
        len_r = np.asarray(getattr(obs_right, "marker_lengths_px", ()), dtype=np.float64)
        if self.band_correction and len_l.shape == (len(ql_all),) and len_r.shape == (len(qr_all),):
            corr_xy = self._band_corrections(sol, len_l[il], len_r[ir], Jql, Jqr)
            if corr_xy is not None:
                # first-order update of the solution (the correction is ~0.1 px; the gain is dtheta/dobs)
                xyl, xyr = xyl - corr_xy[0], xyr - corr_xy[1]
                band_mm = corr_xy[2]
                if sol.method == "line":
                    g = sol.gain
                    P0, D, s = _k.line_shifted(g.P0, g.D, g.s, g.gain, -corr_xy[0], -corr_xy[1])
                    sol = self._solve("line", xyl, xyr, Sl, Sr, None, n_iter=0,
                                      line=(P0, D, s, g.cov, g.gain, sol.sin_angle))
                else:
                    dX = -(sol.gain @ np.concatenate([corr_xy[0], corr_xy[1]], axis=1)[..., None])[..., 0]
                    sol = self._solve("points", xyl, xyr, Sl, Sr, sol.X + dX, n_iter=0, done=sol)
                if sol is None:
                    return StereoMeasurement("mismatch", _BEHIND, t_s)
        self._prior_pairs = np.stack([ids, ids_r[ir]], axis=1)
        residual = self._residual_px(sol.X, xyl, xyr, Jql, Jqr)  # of every matched marker (the solution's fit)
        if self.markers is not None:
            a, b = self.markers
            i0, i1 = int(np.searchsorted(ids, a)), int(np.searchsorted(ids, b, side="right"))
            if not (i0 < len(ids) and ids[i0] == a and i1 > 0 and ids[i1 - 1] == b):
                return StereoMeasurement("lost", f"markers {a} and {b} (the chosen span) are not both matched in "
                                         f"the two views (matched left marker ids {ids.tolist()})", t_s)
            if i1 - i0 < len(ids):
                sol = self._span(sol, i0, i1)
                ql, qr, ids = ql[i0:i1], qr[i0:i1], ids[i0:i1]

        X = sol.X
        seg, poly = _k.segment_lengths(X)
        angle = math.degrees(math.asin(min(1.0, abs(float(sol.direction[2])))))
        common = dict(t_s=t_s, length_mm=sol.length_mm, chord_mm=sol.length_mm, angle_deg=angle, markers_mm=X,
                      markers_px_left=ql,
                      markers_px_right=qr, residual_px=residual, method=sol.method,
                      marker_ids=ids, polyline_length_mm=poly, segment_lengths_mm=seg,
                      line_sin_angle=sol.sin_angle, length_sigma_mm=sol.length_sigma_mm, band_length_mm=band_mm)
        reason = "; ".join(r for r in (note, corr.reason) if r)

        # reference collection (tare frames; also the visible-strain references)
        collecting = not self._tare_done
        if collecting:
            self._collect_tare(_TareFrame(ids, X, ql, qr, sol.length_mm, sol.length_sigma_mm))
        if self._use_given and self._given_span is None:
            span = (int(ids[0]), int(ids[-1]))
            if self._given_intervals is not None and span[1] - span[0] != self._given_intervals:
                return StereoMeasurement("lost", f"reference_length_mm spans {self._given_intervals} marker intervals "
                                         f"but the re-acquired markers span {span[1] - span[0]}; re-tare", **common)
            self._given_span = span
            self._given_intervals = span[1] - span[0]
        key = (int(ids[0]), int(ids[-1]))
        vis_l = vis_r = None
        if not collecting and self._ref_count.get(key, 0):
            (xl0, yl0), (xl1, yl1) = ql[0].tolist(), ql[-1].tolist()
            (xr0, yr0), (xr1, yr1) = qr[0].tolist(), qr[-1].tolist()
            vis_l = math.hypot(xl1 - xl0, yl1 - yl0) / self._ref(self._ref_l, key) - 1.0
            vis_r = math.hypot(xr1 - xr0, yr1 - yr0) / self._ref(self._ref_r, key) - 1.0
        common.update(visible_strain_left=vis_l, visible_strain_right=vis_r)
        if collecting and not self._use_given:
            n = self._n_ref if self._tare_done else len(self._tare_buf)
            tare_note = self._tare_note + ("; collecting again" if not self._tare_done and self._tare_note else "")
            return StereoMeasurement("tare", "; ".join(r for r in (f"collecting reference {n}/{self.tare_frames}",
                                                                   tare_note, note) if r), **common)

        L0, n0 = self._ref_length(key)
        if L0 is None:
            return StereoMeasurement("lost", f"outermost markers (ids {key[0]}, {key[1]}) are not in the tare "
                                     "reference; re-tare", **common)
        common["reference_length_mm"] = L0
        bad = self._implausible(sol.length_mm / L0 - 1.0, sol.length_mm, L0)  # the chord first: no fit on 1e308
        if bad is not None:
            return StereoMeasurement("lost", bad, **common)
        got = self._strain_of(sol, ids, L0, n0)
        if got is None:
            return StereoMeasurement("lost", f"markers {ids.tolist()} are not all in the tare reference; re-tare",
                                     **common)
        strain, sigma = got
        bad = self._implausible(strain, sol.length_mm, L0)
        if bad is not None:
            return StereoMeasurement("lost", bad, **common)
        if not sigma <= self.max_sigma_strain:
            return StereoMeasurement("lost", f"strain too uncertain (sigma {sigma:.4g} > {self.max_sigma_strain:.4g})",
                                     **common)
        seg_strains = []
        for a, b, s in zip(ids[:-1], ids[1:], seg):
            r, _ = self._ref_length((int(a), int(b)))
            seg_strains.append(None if r is None else float(s / r - 1.0))
        if self.segment_gate_n_sigma is not None and len(ids) >= 3:
            bad = self._uniformity_gate(sol, ids, n0)
            if bad is not None:
                return StereoMeasurement("mismatch", bad, **common)
        return StereoMeasurement("ok", reason, strain=float(strain), strain_sigma=float(sigma),
                                 segment_strains=tuple(seg_strains), **common)
