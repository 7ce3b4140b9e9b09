"""A suture that is not straight: a smooth 3D curve through the markers, arc lengths, and the arc-length strain.

When the thread bows, makes an S or bends around a tissue edge, the single-line model (one 3D line, the chord
between the outermost markers) cannot measure it: as a bowed thread straightens its chord grows although the
material may not stretch. Here the markers (triangulated one by one, each with its 3x3 covariance) are
interpolated by a C2 cubic spline in 3D (chord-length parametrisation, not-a-knot ends), and the **arc length**
of each segment between consecutive markers is integrated along it (Gauss-Legendre, 8 nodes per segment). The
strain of a segment is its arc length over its reference arc length (the tare's mean) minus 1; the total strain
is the arc length between the outermost markers over its reference minus 1 (sum of the segments).

Interpolation error: on the rendered ``curved`` preset (bow 1.5 mm, S 1 mm, edge of radius 15 mm, markers
every 10 mm) the spline's arc-length strain, with exact markers, is within 0.015 % (total) and 0.037 %
(segments) of the material strain; the chord's error on the bow is 0.1-0.15 %.

Uncertainty: with the parametrisation held fixed the spline is linear in the markers, ``X'(tau) = B'(tau) X``,
so the Jacobian of a segment's arc length is ``dL/dX_k = sum_q w_q B'_k(tau_q) t(tau_q)`` (``t`` the unit
tangent at the quadrature nodes), plus the part through the chord-length knots (a few % where the thread bends;
central differences in the M - 1 chords); the markers' covariances propagate through it to first order.

Refusals (a value with a reason, never a wrong arc length): fewer than 3 markers (a curve is not determined);
a marker order that runs back along the thread (a loop, a crossing); consecutive chords that turn by more than
``max_turn_deg`` (the thread between two markers is not determined by them: too curved); a curvature above
``max_curvature_per_mm``. Frames and units: ``docs/conventions.md``; strain is a fraction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stereo import _curve_kernels as _ck

__all__ = ["CurveFit", "fit_curve", "arc_strain", "ArcStrain", "MAX_TURN_DEG", "MAX_CURVATURE_PER_MM", "CurveReference",
           "curved_view", "measure_curved"]

#: Largest angle between consecutive marker chords (deg) for which the thread between them is measured.
MAX_TURN_DEG = 60.0
#: Largest curvature (1/mm) of the interpolated thread (a radius below 2 mm: a knot, a loop, a wrap).
MAX_CURVATURE_PER_MM = 0.5

#: Across-thread pixel sigma floor of a marker on a CURVED thread (px): the tracker's curve is pinned by ridge
#: centres smoothed over ~24 px, and at the markers it is off the projected thread by 0.01-0.1 px RMS on the
#: rendered ``curved`` preset (0.2-0.6 px where a vessel crosses it: the tracker's ``across_sigma_px`` says so, and
#: the covariance takes it, :func:`_across_covariance`), against 0.015-0.03 px for a straight line.
CURVE_PERP_FLOOR_PX = 0.06

_XG, _WG = np.polynomial.legendre.leggauss(8)
_SAMPLES = 8  # curve samples per segment for the curvature and the reported centreline


@dataclass(frozen=True, eq=False)
class CurveFit:
    """A 3D curve through the markers (left camera frame, mm).

    Attributes
    ----------
    X : (M, 3) float
        The markers, in order along the thread.
    segment_arc_mm : (M - 1,) float
        Arc length between consecutive markers along the curve, mm.
    cov_segments : (M - 1, M - 1) float
        Their covariance, mm^2.
    arc_mm : float
        Arc length between the outermost markers (sum of the segments), mm.
    arc_sigma_mm : float
        Its 1-sigma, mm.
    chord_mm : float
        3D distance between the outermost markers, mm.
    abscissae_mm : (M,) float
        Arc-length abscissae of the markers from the first, mm.
    cov_abscissae : (M, M) float
        Their covariance, mm^2.
    curvature_max_per_mm : float
        Largest curvature of the curve between the outermost markers, 1/mm.
    turn_deg : (M - 2,) float
        Angle between consecutive marker chords, degrees.
    samples_mm : (K, 3) float
        Points of the curve (``_SAMPLES`` per segment and the last marker), mm.
    jacobian : (M - 1, M, 3) float
        ``d segment_arc_mm / d X``.
    """

    X: NDArray[np.float64]
    segment_arc_mm: NDArray[np.float64]
    cov_segments: NDArray[np.float64]
    arc_mm: float
    arc_sigma_mm: float
    chord_mm: float
    abscissae_mm: NDArray[np.float64]
    cov_abscissae: NDArray[np.float64]
    curvature_max_per_mm: float
    turn_deg: NDArray[np.float64]
    samples_mm: NDArray[np.float64]
    jacobian: NDArray[np.float64]


def _check_shape(X: NDArray[np.float64], max_turn_deg: float) -> str | None:
    """Reason when the markers' order or spacing does not describe one thread without loops, else None."""
    d = np.diff(X, axis=0)
    n = np.linalg.norm(d, axis=1)
    if not (n > 1e-6).all():
        k = int(np.argmin(n))
        return f"markers {k} and {k + 1} coincide in 3D: the thread crosses itself or a marker is doubled"
    u = d / n[:, None]
    cosang = np.clip((u[:-1] * u[1:]).sum(axis=1), -1.0, 1.0)
    turn = np.degrees(np.arccos(cosang))
    if turn.size and float(turn.max()) > 90.0:
        k = int(np.argmax(turn))
        return (f"the thread runs back between markers {k} and {k + 2} (turn {turn[k]:.0f} deg): a loop, a crossing "
                "or a knot; no arc length")
    if turn.size and float(turn.max()) > max_turn_deg:
        k = int(np.argmax(turn))
        return (f"too curved to measure: the marker chords turn by {turn[k]:.0f} deg at marker {k + 1} (limit "
                f"{max_turn_deg:g} deg): the thread between the markers is not determined by them")
    # distance from the first marker must grow along the thread (else it folds back on itself)
    r = np.linalg.norm(X - X[0], axis=1)
    if not (np.diff(r) > 0).all():
        k = int(np.flatnonzero(np.diff(r) <= 0)[0])
        return (f"the thread folds back: marker {k + 1} is not farther than marker {k} from marker 0 (a loop or "
                "a wrap); no arc length")
    return None


class _Spline:
    """The not-a-knot cubic spline through ``Y`` (M, D) with knots ``tk`` (M,), M >= 3 (compiled:
    :mod:`stereo._curve_kernels`; scipy's ``CubicSpline(tk, Y, bc_type="not-a-knot")``, the reference)."""

    def __init__(self, tk: NDArray[np.float64], Y: NDArray[np.float64]) -> None:
        self.tk, self.Y = np.ascontiguousarray(tk, dtype=np.float64), np.ascontiguousarray(Y, dtype=np.float64)
        self.m = _ck.second_derivatives(self.tk, self.Y)

    def __call__(self, x: NDArray[np.float64], nu: int = 0) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        out = _ck.evaluate(self.tk, self.Y, self.m, np.ascontiguousarray(x.ravel()), int(nu))
        return out.reshape(x.shape + self.Y.shape[1:])


def _arcs_with_knots(X: NDArray[np.float64], tk: NDArray[np.float64]) -> NDArray[np.float64]:
    """Segment arc lengths of the spline through ``X`` with knots ``tk``."""
    return _ck.segment_arcs(np.ascontiguousarray(tk, dtype=np.float64), np.ascontiguousarray(X, dtype=np.float64),
                            _XG, _WG)


def _knot_jacobian(X: NDArray[np.float64], tk: NDArray[np.float64]) -> NDArray[np.float64]:
    """The part of ``d seg / d X`` that goes through the chord-length knots ``tk`` (chain rule: central
    differences in the M - 1 chord lengths, times their analytic derivatives)."""
    return _ck.knot_jacobian(np.ascontiguousarray(X, dtype=np.float64), np.ascontiguousarray(tk, dtype=np.float64),
                             _XG, _WG)


def fit_curve(X: NDArray[np.float64], cov_X: NDArray[np.float64], *, max_turn_deg: float = MAX_TURN_DEG,
              max_curvature_per_mm: float = MAX_CURVATURE_PER_MM) -> CurveFit | str:
    """A cubic spline through the markers, its arc lengths and their covariance (module docstring).

    Parameters
    ----------
    X : (M, 3) float
        Markers in order along the thread, mm (left camera frame).
    cov_X : (M, 3, 3) float
        Each marker's covariance, mm^2 (markers independent), or (3M, 3M) jointly.
    max_turn_deg, max_curvature_per_mm : float
        Refusal limits (module docstring).

    Returns
    -------
    CurveFit, or a reason (str) when the thread cannot be measured as one smooth curve.
    """
    X = np.asarray(X, dtype=np.float64)
    M = len(X)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must be (M, 3), got {X.shape}")
    if M < 3:
        return f"too short for a curve: {M} markers (a curved thread needs 3 or more to interpolate)"
    if not np.isfinite(X).all():
        return "a marker is not finite"
    bad = _check_shape(X, max_turn_deg)
    if bad is not None:
        return bad
    C = np.asarray(cov_X, dtype=np.float64)
    if C.shape == (M, 3, 3):
        Cfull = np.zeros((3 * M, 3 * M))
        for k in range(M):
            Cfull[3 * k: 3 * k + 3, 3 * k: 3 * k + 3] = C[k]
    elif C.shape == (3 * M, 3 * M):
        Cfull = C
    else:
        raise ValueError(f"cov_X must be ({M}, 3, 3) or ({3 * M}, {3 * M}), got {C.shape}")
    tk = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
    basis = _Spline(tk, np.eye(M))  # the cardinal basis: B(tau) (M,)
    a, b = tk[:-1], tk[1:]
    half = 0.5 * (b - a)
    nodes = (0.5 * (a + b))[:, None] + half[:, None] * _XG[None, :]     # (M-1, 8)
    dB = basis(nodes, 1)                                                # (M-1, 8, M)
    dX = dB @ X                                                         # (M-1, 8, 3)
    speed = np.linalg.norm(dX, axis=2)
    seg = (speed * _WG).sum(axis=1) * half
    tang = dX / speed[..., None]
    # d seg_i / d X_k: with the parametrisation held fixed, sum_q w_q half_i dB_qk t_q; the knots' own
    # dependence on the markers (a few % of it where the thread bends) by central differences of the knots
    J = np.einsum("iq,iqk,iqc->ikc", _WG[None, :] * half[:, None], dB, tang)   # (M-1, M, 3)
    J += _knot_jacobian(X, tk)
    Jf = J.reshape(M - 1, 3 * M)
    cov_seg = Jf @ Cfull @ Jf.T
    # curvature on a grid of samples
    fr = np.linspace(0.0, 1.0, _SAMPLES, endpoint=False)
    grid = np.concatenate([(a[:, None] + (b - a)[:, None] * fr[None, :]).ravel(), tk[-1:]])
    B0, B1, B2 = basis(grid), basis(grid, 1), basis(grid, 2)
    P, d1, d2 = B0 @ X, B1 @ X, B2 @ X
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3
    kmax = float(kappa.max())
    if not kmax <= max_curvature_per_mm:
        k = int(np.argmax(kappa)) // _SAMPLES
        return (f"too curved to measure: radius {1.0 / kmax:.1f} mm between markers {min(k, M - 2)} and "
                f"{min(k, M - 2) + 1} (limit {1.0 / max_curvature_per_mm:.1f} mm): a knot, a loop or a wrap")
    L = np.tril(np.ones((M, M - 1)), -1)  # abscissa_k = sum_{i < k} seg_i
    cov_abs = L @ cov_seg @ L.T
    one = np.ones(M - 1)
    d = np.diff(X, axis=0)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    turn = np.degrees(np.arccos(np.clip((u[:-1] * u[1:]).sum(axis=1), -1.0, 1.0)))
    return CurveFit(X, seg, cov_seg, float(seg.sum()), math.sqrt(max(float(one @ cov_seg @ one), 0.0)),
                    float(np.linalg.norm(X[-1] - X[0])), np.concatenate([[0.0], np.cumsum(seg)]), cov_abs, kmax,
                    turn, P, J)


@dataclass(frozen=True)
class ArcStrain:
    """Arc-length strain of a curve against reference segment arc lengths (fractions)."""

    strain: float
    strain_sigma: float
    segment_strains: NDArray[np.float64]
    segment_sigmas: NDArray[np.float64]
    reference_arc_mm: float
    chi2: float  # uniformity of the segment strains (M - 2 dof), against their covariance


def arc_strain(fit: CurveFit, reference_segments_mm: NDArray[np.float64], *, n_reference: int = 0,
               reference_cov_mm2: NDArray[np.float64] | None = None) -> ArcStrain:
    """Total and per-segment arc-length strain of ``fit`` against its reference.

    Parameters
    ----------
    fit : CurveFit
    reference_segments_mm : (M - 1,) float
        Reference arc length of each segment (the tare's mean, or a given length), mm.
    n_reference : int
        Number of frames behind the reference (0: exact): its noise is ``1 / n_reference`` of one frame's
        (``reference_cov_mm2`` None), added to the variance.
    reference_cov_mm2 : (M - 1, M - 1) float, optional
        The reference's own covariance, when known.

    Returns
    -------
    ArcStrain
        ``strain = sum(arc) / sum(ref) - 1`` and its 1-sigma; ``chi2`` of the segment strains against a common
        strain (a knot or a mislocalised marker makes it large).
    """
    r = np.asarray(reference_segments_mm, dtype=np.float64)
    seg = fit.segment_arc_mm
    if r.shape != seg.shape:
        raise ValueError(f"reference_segments_mm must be {seg.shape}, got {r.shape}")
    R = float(r.sum())
    strain = float(seg.sum()) / R - 1.0
    cov = fit.cov_segments.copy()
    if reference_cov_mm2 is not None:
        cov_ref = np.asarray(reference_cov_mm2, dtype=np.float64)
    elif n_reference > 0:
        cov_ref = cov / n_reference
    else:
        cov_ref = np.zeros_like(cov)
    one = np.ones(len(seg))
    # d strain / d seg = 1 / R; d strain / d r = -(1 + strain) / R
    var = float(one @ cov @ one) / R ** 2 + (1.0 + strain) ** 2 * float(one @ cov_ref @ one) / R ** 2
    seg_strain = seg / r - 1.0
    Jseg = np.diag(1.0 / r)
    Jref = np.diag((1.0 + seg_strain) / r)
    cov_ss = Jseg @ cov @ Jseg.T + Jref @ cov_ref @ Jref.T
    # uniformity: the segment strains against their GLS common value
    chi2 = 0.0
    if len(seg) >= 2:
        try:
            W = np.linalg.inv(cov_ss)
            w1 = W @ one
            c = float(w1 @ seg_strain) / float(w1 @ one)
            e = seg_strain - c
            chi2 = float(e @ W @ e)
        except np.linalg.LinAlgError:
            chi2 = float("inf")
    return ArcStrain(strain, math.sqrt(max(var, 0.0)), seg_strain, np.sqrt(np.maximum(np.diag(cov_ss), 0.0)), R,
                     chi2)


# --------------------------------------------------------------------------------------------------------------
# the estimator's curved path


def curved_view(obs: Any) -> bool:
    """True when a mono observation carries a curved image centreline (``centreline_px``, (K >= 2, 2) finite):
    the tracker found the thread not straight and measured its markers along the curve."""
    c = getattr(obs, "centreline_px", None)
    if c is None:
        return False
    c = np.asarray(c)
    return c.ndim == 2 and c.shape[0] >= 2 and c.shape[1] == 2 and bool(np.isfinite(c).all())


def _local_tangents(q: NDArray[np.float64], centre: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """(M, 2) unit image tangents at the markers ``q`` (M, 2), in marker order: of the centreline polyline's
    nearest segment when given, else of the marker polyline (central differences)."""
    M = len(q)
    order_dir = q[-1] - q[0]
    if centre is not None and len(centre) >= 2:
        c = np.asarray(centre, dtype=np.float64)
        seg = np.diff(c, axis=0)
        mid = 0.5 * (c[1:] + c[:-1])
        j = np.argmin(((q[:, None, :] - mid[None]) ** 2).sum(axis=2), axis=1)
        t = seg[j]
    else:
        t = np.empty((M, 2))
        t[1:-1] = q[2:] - q[:-2]
        t[0], t[-1] = q[1] - q[0], q[-1] - q[-2]
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    flip = (t @ order_dir) < 0
    t[flip] = -t[flip]
    return t


@dataclass
class CurveReference:
    """The arc-length reference of a curved suture: per consecutive marker pair, the tare's mean arc length
    (and of the image chords between the outermost markers, for the visible strains), from steady frames."""

    tare_frames: int
    n_sigma: float
    buf: list = field(default_factory=list)          # (ids, seg_arc, arc, arc_sigma, chord_l, chord_r, ratio)
    seg: dict = field(default_factory=dict)          # (id_a, id_b) -> mean arc mm
    vis: dict = field(default_factory=dict)          # (id_first, id_last) -> (left px, right px)
    ratio: dict = field(default_factory=dict)        # (id_first, id_last) -> (chord / arc, its sigma)
    n: int = 0
    note: str = ""

    @property
    def done(self) -> bool:
        return self.n > 0

    def clear(self) -> None:
        self.buf, self.seg, self.vis, self.ratio, self.n, self.note = [], {}, {}, {}, 0, ""

    def add(self, ids, seg_arc, arc, arc_sigma, chord_l, chord_r, ratio) -> None:
        """Add one frame; once ``tare_frames`` are in, take the reference if they are steady
        (:func:`mono_core.strain.check_tare` on the arc length between the outermost markers)."""
        from mono_core.strain import check_tare
        self.buf.append((tuple(int(i) for i in ids), seg_arc, arc, arc_sigma, chord_l, chord_r, ratio))
        if len(self.buf) < self.tare_frames:
            return
        keys = [b[0] for b in self.buf]
        modal = max(set(keys), key=keys.count)
        sub = [b for b in self.buf if b[0] == modal]
        chk = check_tare(np.array([b[2] for b in sub]), np.array([b[3] for b in sub]), n_sigma=self.n_sigma,
                         unit="mm")
        self.note = chk.reason
        if not chk.steady:
            self.buf.pop(0)
            return
        kept = [b for b, k in zip(sub, chk.keep.tolist()) if k]
        ids = modal
        segs = np.mean([b[1] for b in kept], axis=0)
        for a, b, s in zip(ids[:-1], ids[1:], segs):
            self.seg[(a, b)] = float(s)
        self.vis[(ids[0], ids[-1])] = (float(np.mean([b[4] for b in kept])), float(np.mean([b[5] for b in kept])))
        ratios = np.array([b[6] for b in kept])
        self.ratio[(ids[0], ids[-1])] = (float(ratios.mean()), float(ratios.std(ddof=1)) if len(ratios) > 1 else 0.0)
        self.n = len(kept)
        self.buf = []


def marker_tangents(X: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit 3D tangents (M, 3) at the markers ``X`` (M >= 3, in order) of the spline through them (the
    parametrisation of :func:`fit_curve`)."""
    tk = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
    d = _Spline(tk, X)(tk, 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _image_scale(J: NDArray[np.float64], X: NDArray[np.float64], D: NDArray[np.float64]) -> NDArray[np.float64]:
    """Image px per mm along the unit directions ``D`` (M, 3) at ``X`` (M, 3) of one camera's frame (``J``: the
    lens Jacobians dq/dxy, (M, 2, 2))."""
    iz = 1.0 / X[:, 2]
    g = np.stack([iz * D[:, 0] - X[:, 0] * iz ** 2 * D[:, 2], iz * D[:, 1] - X[:, 1] * iz ** 2 * D[:, 2]], axis=1)
    return np.linalg.norm(np.einsum("kij,kj->ki", J, g), axis=1)


def band_corrections(est: Any, X: NDArray[np.float64], len_l: NDArray[np.float64], len_r: NDArray[np.float64],
                     Jql: NDArray[np.float64], Jqr: NDArray[np.float64]) -> tuple | None:
    """The band centres' perspective bias along a curved thread: as the straight path's
    (``StereoStrainEstimator._band_corrections``, ``(q(X - h D) + q(X + h D)) / 2 - q(X)`` through each full lens
    model) with ``D`` the curve's local tangent at each marker (a band of ~1 mm is straight on any curve the
    stereo stage measures: radius >= 2 mm). ``h`` is half the 3D band length, the median over markers and views
    of the tracker's band lengths (px along the image curve) over the local image scale. Returns the
    normalised-coordinate corrections of both views (M, 2) and the band length (mm), or None without usable
    lengths."""
    len_l = np.asarray(len_l, dtype=np.float64)
    len_r = np.asarray(len_r, dtype=np.float64)
    M = len(X)
    if len_l.shape != (M,) or len_r.shape != (M,):
        return None
    D = marker_tangents(X)
    R, t = est._R, est._t
    Xr, Dr = X @ R.T + t, D @ R.T
    ell = np.concatenate([len_l / _image_scale(Jql, X, D), len_r / _image_scale(Jqr, Xr, Dr)])
    ell = ell[np.isfinite(ell) & (ell > 0)]
    if ell.size == 0:
        return None
    h = 0.5 * float(np.median(ell))
    out = []
    for lens, P, Dv, J in ((est._lens_l, X, D, Jql), (est._lens_r, Xr, Dr, Jqr)):
        q = lens.project(np.concatenate([P - h * Dv, P + h * Dv, P]))
        b = 0.5 * (q[:M] + q[M: 2 * M]) - q[2 * M:]
        out.append(np.linalg.solve(J, b[..., None])[..., 0])
    return out[0], out[1], 2.0 * h


def measure_curved(est: Any, *, xyl, xyr, Jql, Jqr, ql, qr, sig_l, sig_r, ids, pairs, X0, obs_left, obs_right,
                   t_s: float, note: str, corr_reason: str, len_l: NDArray[np.float64] | None = None,
                   len_r: NDArray[np.float64] | None = None, across_l: NDArray[np.float64] | None = None,
                   across_r: NDArray[np.float64] | None = None) -> Any:
    """The curved-suture path of :class:`stereo.estimator.StereoStrainEstimator` (its ``update`` calls it when a
    view's tracker reports a curved centreline): markers triangulated one by one (weighted Gauss-Newton with
    each marker's own along/across-thread pixel sigma, rotated to the curve's local tangent; across, not below
    :data:`CURVE_PERP_FLOOR_PX`; the markers' covariance with the tracker's ``across_sigma_px`` of the matched
    markers, ``across_l``, ``across_r``, where they are larger: a vessel disturbing one view's ridge,
    :func:`_across_covariance`), the band centres' perspective bias removed along the curve's local tangents
    (:func:`band_corrections`, from the tracker's band lengths ``len_l``, ``len_r`` of the matched markers), a
    3D spline through them (:func:`fit_curve`), the arc-length strain against the curved reference
    (:class:`CurveReference`, or a straight tare's consecutive-pair lengths, or ``reference_length_mm``),
    ``slack`` when the thread is not under tension. Returns a ``StereoMeasurement``."""
    from mono_core.strain import chi2_limit
    from stereo import _kernels as _k
    from stereo.estimator import StereoMeasurement

    tl = _local_tangents(ql, getattr(obs_left, "centreline_px", None) if curved_view(obs_left) else None)
    tr = _local_tangents(qr, getattr(obs_right, "centreline_px", None) if curved_view(obs_right) else None)
    extra = math.hypot(est.calibration_sigma_px, est.model_sigma_px)
    perp = -1.0 if est.perp_sigma_px is None else float(est.perp_sigma_px)

    def sigmas(s, across):
        sa = np.hypot(np.maximum(s, est.sigma_floor_px), extra)
        sp = np.maximum(s, max(est.sigma_floor_px, est.perp_floor_px, CURVE_PERP_FLOOR_PX))
        if across is not None:  # the tracker's across-thread sigma where the ridge is disturbed (NaN: unknown)
            sp = np.fmax(sp, across)
        sp = np.hypot(perp if perp > 0 else sp, extra)
        return sa, sp

    def whiten(J, t, s, across=None):
        return _k.whitening(np.ascontiguousarray(J), np.ascontiguousarray(t), *sigmas(s, across))

    Sl, Sr = whiten(Jql, tl, sig_l), whiten(Jqr, tr, sig_r)
    sol = est._solve("points", xyl, xyr, Sl, Sr, X0, n_iter=2)
    if sol is None:
        return StereoMeasurement("mismatch", "markers do not triangulate in front of both cameras", t_s)
    band_mm = None
    if est.band_correction and len_l is not None and len_r is not None and len(sol.X) >= 3:
        corr = band_corrections(est, sol.X, len_l, len_r, Jql, Jqr)
        if corr is not None:  # first-order update of the points (the correction is ~0.1 px)
            xyl, xyr = xyl - corr[0], xyr - corr[1]
            dX = -(sol.gain @ np.concatenate([corr[0], corr[1]], axis=1)[..., None])[..., 0]
            sol = est._solve("points", xyl, xyr, Sl, Sr, sol.X + dX, n_iter=0, done=sol)
            if sol is None:
                return StereoMeasurement("mismatch", "markers do not triangulate in front of both cameras", t_s)
            band_mm = corr[2]
    X, C = sol.X, sol.cov_X
    if across_l is not None or across_r is not None:
        Wl = Sl if across_l is None else whiten(Jql, tl, sig_l, across_l)
        Wr = Sr if across_r is None else whiten(Jqr, tr, sig_r, across_r)
        if not (np.array_equal(Wl, Sl) and np.array_equal(Wr, Sr)):
            C = _across_covariance(sol.gain, Wl, Wr)
    residual = est._residual_px(X, xyl, xyr, Jql, Jqr)
    est._prior_pairs = pairs
    i0, i1 = 0, len(ids)
    if est.markers is not None:
        a, b = est.markers
        i0, i1 = int(np.searchsorted(ids, a)), int(np.searchsorted(ids, b, side="right"))
        if not (i0 < len(ids) and ids[i0] == a and i1 > 0 and ids[i1 - 1] == b):
            return StereoMeasurement("lost", f"markers {a} and {b} (the chosen span) are not both matched in "
                                     f"the two views (matched left marker ids {ids.tolist()})", t_s)
    chord_vec = X[i1 - 1] - X[i0]
    angle = math.degrees(math.asin(min(1.0, abs(float(chord_vec[2])) / float(np.linalg.norm(chord_vec)))))
    common = dict(t_s=t_s, angle_deg=angle, markers_mm=X[i0:i1], markers_px_left=ql[i0:i1],
                  markers_px_right=qr[i0:i1], residual_px=residual, method="curve", marker_ids=ids[i0:i1],
                  chord_mm=float(np.linalg.norm(chord_vec)), band_length_mm=band_mm)
    fit = fit_curve(X, C)
    if isinstance(fit, str):
        return StereoMeasurement("lost", f"curved suture: {fit}", **common)
    seg_all = fit.segment_arc_mm
    sl = slice(i0, i1 - 1)
    span_ids = ids[i0:i1]
    seg = seg_all[sl]
    cov = fit.cov_segments[sl, sl]
    arc = float(seg.sum())
    arc_sigma = math.sqrt(max(float(cov.sum()), 0.0))
    samples = fit.samples_mm[i0 * _SAMPLES: (i1 - 1) * _SAMPLES + 1]
    kmax = fit.curvature_max_per_mm
    common.update(length_mm=arc, length_sigma_mm=arc_sigma, segment_lengths_mm=seg, polyline_length_mm=float(
        np.linalg.norm(np.diff(X[i0:i1], axis=0), axis=1).sum()), curvature_max_per_mm=kmax, centreline_mm=samples)
    ratio = common["chord_mm"] / arc
    key = (int(span_ids[0]), int(span_ids[-1]))
    chord_l = float(np.linalg.norm(ql[i1 - 1] - ql[i0]))
    chord_r = float(np.linalg.norm(qr[i1 - 1] - qr[i0]))
    ref: CurveReference = est._curve_ref
    reason_parts = [r for r in (note, corr_reason) if r]
    if not ref.done and not est._use_given:
        straight = _straight_reference(est, span_ids)
        if straight is None:
            n_before = len(ref.buf)
            ref.add(span_ids, seg, arc, arc_sigma, chord_l, chord_r, ratio)
            if True:  # this frame is a tare frame, also the one that completes the reference (as a straight tare)
                why = f"collecting curved reference {ref.n if ref.done else len(ref.buf)}/{ref.tare_frames}"
                del n_before
                return StereoMeasurement("tare", "; ".join([why] + ([ref.note] if ref.note else []) + reason_parts),
                                         **common)
    vis = ref.vis.get(key)
    if vis is not None:
        common.update(visible_strain_left=chord_l / vis[0] - 1.0, visible_strain_right=chord_r / vis[1] - 1.0)
    r_seg, n0 = _segment_reference(est, ref, span_ids)
    if r_seg is None:
        return StereoMeasurement("lost", f"markers {span_ids.tolist()} are not all in the curved reference; re-tare",
                                 **common)
    sub = CurveFit(X[i0:i1], seg, cov, arc, arc_sigma, common["chord_mm"], fit.abscissae_mm[i0:i1] -
                   fit.abscissae_mm[i0], fit.cov_abscissae[i0:i1, i0:i1], kmax, fit.turn_deg, samples,
                   fit.jacobian[sl])
    st = arc_strain(sub, r_seg, n_reference=n0)
    common["reference_length_mm"] = st.reference_arc_mm
    bad = est._implausible(st.strain, arc, st.reference_arc_mm)
    if bad is not None:
        return StereoMeasurement("lost", bad, **common)
    if not st.strain_sigma <= est.max_sigma_strain:
        return StereoMeasurement("lost", f"strain too uncertain (sigma {st.strain_sigma:.4g} > "
                                 f"{est.max_sigma_strain:.4g})", **common)
    if est.segment_gate_n_sigma is not None and len(seg) >= 2:
        lim = chi2_limit(len(seg) - 1, est.segment_gate_n_sigma)
        if st.chi2 > lim:
            k = int(np.argmax(np.abs(st.segment_strains - st.strain) / np.maximum(st.segment_sigmas, 1e-12)))
            return StereoMeasurement("mismatch", f"curved suture: segment strains not uniform (chi-square "
                                     f"{st.chi2:.1f} > {lim:.1f}, {len(seg) - 1} dof); worst segment {k} "
                                     f"({100 * st.segment_strains[k]:+.3f} % vs {100 * st.strain:+.3f} % in total): a "
                                     "knot, or a marker mislocalised in one view?", **common)
    # slack: not under tension. The arc length at or below the reference (within 2 sigma) while the thread bows
    # more than at the tare (its chord / arc ratio lower by more than 3 sigma): pushed together, not pulled.
    r0 = ref.ratio.get(key)
    if r0 is not None and st.strain <= 2.0 * st.strain_sigma:
        ratio_sigma = math.hypot(r0[1], arc_sigma / arc)
        if ratio < r0[0] - 3.0 * max(ratio_sigma, 1e-5):
            return StereoMeasurement("slack", f"curved suture not under tension: arc length {arc:.3f} mm at or "
                                     f"below its reference {st.reference_arc_mm:.3f} mm (strain "
                                     f"{100 * st.strain:+.3f} +- {100 * st.strain_sigma:.3f} %) while it bows more "
                                     f"than at the tare (chord / arc {ratio:.4f} vs {r0[0]:.4f})", **common)
    reason = "; ".join([f"curved suture under tension: arc-length strain (chord {common['chord_mm']:.2f} mm, arc "
                        f"{arc:.2f} mm, largest curvature {kmax:.3g} /mm)"] + reason_parts)
    return StereoMeasurement("ok", reason, strain=st.strain, strain_sigma=st.strain_sigma,
                             segment_strains=tuple(float(v) for v in st.segment_strains), **common)


def _across_covariance(G: NDArray[np.float64], Wl: NDArray[np.float64], Wr: NDArray[np.float64],
                       ) -> NDArray[np.float64]:
    """The markers' covariance (M, 3, 3) with the tracker's across-thread sigmas: the solution keeps its weights
    (down-weighting a marker's across direction moves its depth onto its along-thread image position, whose bias
    of 0.05-0.1 px is worse: tried, the S's RMSE 0.062 -> 0.071 %) and its gain ``G`` (M, 3, 4) propagates the
    image covariance from the whitening matrices ``Wl``, ``Wr`` (M, 2, 2) with those sigmas:
    ``G diag(Sigma_l, Sigma_r) G^T``, ``Sigma = (W^T W)^-1``."""
    M = len(G)
    Sig = np.zeros((M, 4, 4))
    Sig[:, :2, :2] = np.linalg.inv(np.einsum("kai,kaj->kij", Wl, Wl))
    Sig[:, 2:, 2:] = np.linalg.inv(np.einsum("kai,kaj->kij", Wr, Wr))
    return np.einsum("kia,kab,kjb->kij", G, Sig, G)


def _straight_reference(est: Any, ids) -> dict | None:
    """The straight tare's consecutive-pair lengths (a straight thread's chord is its arc), if it has them all."""
    if not getattr(est, "_tare_done", False) or est._use_given:
        return None
    r = np.asarray(est._ref_of(np.asarray(ids, dtype=np.int64)), dtype=np.float64)
    if not np.isfinite(r).all():
        return None
    return {(int(a), int(b)): float(d) for a, b, d in zip(ids[:-1], ids[1:], np.diff(r))}


def _segment_reference(est: Any, ref: CurveReference, ids) -> tuple[NDArray[np.float64] | None, int]:
    """Reference arc length of each segment of ``ids`` (mm) and the frames behind it (0 = a given length)."""
    pairs = [(int(a), int(b)) for a, b in zip(ids[:-1], ids[1:])]
    if est._use_given:
        if est._given_span is None:
            est._given_span = (int(ids[0]), int(ids[-1]))
            est._given_intervals = est._given_span[1] - est._given_span[0]
        a0, b0 = est._given_span
        per = est.reference_length_mm / (b0 - a0)
        return np.array([per * (b - a) for a, b in pairs]), 0
    if ref.done and all(p in ref.seg for p in pairs):
        return np.array([ref.seg[p] for p in pairs]), ref.n
    straight = _straight_reference(est, ids)
    if straight is not None:
        return np.array([straight[p] for p in pairs]), est._ref_frames(np.asarray(ids, dtype=np.int64))
    return None, 0
