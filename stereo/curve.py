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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

__all__ = ["CurveFit", "fit_curve", "arc_strain", "ArcStrain", "MAX_TURN_DEG", "MAX_CURVATURE_PER_MM"]

#: Largest angle between consecutive marker chords (deg) for which the thread between them is measured.
MAX_TURN_DEG = 60.0
#: Largest curvature (1/mm) of the interpolated thread (a radius below 2 mm: a knot, a loop, a wrap).
MAX_CURVATURE_PER_MM = 0.5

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


def _arcs_with_knots(X: NDArray[np.float64], tk: NDArray[np.float64]) -> NDArray[np.float64]:
    """Segment arc lengths of the spline through ``X`` with knots ``tk``."""
    cs = CubicSpline(tk, X, bc_type="not-a-knot")
    a, b = tk[:-1], tk[1:]
    half = 0.5 * (b - a)
    nodes = (0.5 * (a + b))[:, None] + half[:, None] * _XG[None, :]
    return (np.linalg.norm(cs(nodes, 1), axis=2) * _WG).sum(axis=1) * half


def _knot_jacobian(X: NDArray[np.float64], tk: NDArray[np.float64], seg: NDArray[np.float64]) -> NDArray[np.float64]:
    """The part of ``d seg / d X`` that goes through the chord-length knots ``tk`` (chain rule: central
    differences in the M - 1 chord lengths, times their analytic derivatives)."""
    M = len(X)
    d = np.diff(X, axis=0)
    c = np.linalg.norm(d, axis=1)
    u = d / c[:, None]
    out = np.zeros((M - 1, M, 3))
    for j in range(M - 1):  # chord j moves knots j+1.. by dc
        h = 1e-5 * c[j]
        tp, tm = tk.copy(), tk.copy()
        tp[j + 1:] += h
        tm[j + 1:] -= h
        dseg_dc = (_arcs_with_knots(X, tp) - _arcs_with_knots(X, tm)) / (2 * h)  # (M-1,)
        out[:, j + 1, :] += dseg_dc[:, None] * u[j][None, :]
        out[:, j, :] -= dseg_dc[:, None] * u[j][None, :]
    return out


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
    basis = CubicSpline(tk, np.eye(M), bc_type="not-a-knot")  # the cardinal basis: B(tau) (M,)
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
    J += _knot_jacobian(X, tk, seg)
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
