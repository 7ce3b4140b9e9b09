"""Fast two-view adjustment with analytic Jacobians: points, the 3D suture line, and the band-centre correction.

All solvers work on UNDISTORTED normalised observations ``xy = (x/z, y/z)`` (``stereo.lens.Lens.undistort``) with
their information (inverse covariance) carried over from pixels through the lens Jacobian ``dq/dxy`` (exact to
first order), so that each Gauss-Newton step is a few small dense products (no projection through the lens
model inside the loop; the line solver's loop is compiled, :mod:`stereo._kernels`). Every solver returns the Gauss-Newton covariance ``H^-1`` of its parameters,
which is the linear propagation of the observation covariances (``tests/stereo/test_adjust.py`` checks the
analytic Jacobians against finite differences and the covariances against Monte-Carlo).

Frames, units and names: ``docs/conventions.md``. ``R, t`` below are ``T_right_left[:3, :3]`` and
``T_right_left[:3, 3]`` (``p_right = R p_left + t``); 3D points are in the LEFT camera frame, mm.

Parametrisation of the line solver (``adjust_line``): the line is ``P0 + s D`` (``|D| = 1``); the 4 line
degrees of freedom are a shift of ``P0`` along two unit vectors ``e1, e2`` orthogonal to ``D`` and a tilt of
``D`` towards them; each marker k has its abscissa ``s_k`` (mm). Marker k is ``X_k = P0 + s_k D``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mrcal
import numpy as np
from numpy.typing import NDArray

from . import _kernels as _k

__all__ = [
    "whitening",
    "point_jacobians",
    "adjust_points",
    "line_jacobian",
    "LineSolution",
    "adjust_line",
    "band_centre_bias_px",
]


def whitening(dq_dxy: NDArray[np.float64], direction_px: NDArray[np.float64], sigma_along_px: NDArray[np.float64],
              sigma_perp_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """Whitening matrices ``S`` (N, 2, 2) of normalised-coordinate residuals: ``S^T S`` = information in xy.

    The pixel observation has 1-sigma ``sigma_along_px`` along the suture (unit ``direction_px``, (N, 2) or (2,))
    and ``sigma_perp_px`` across it; ``S = diag(1/sa, 1/sp) [d; n] dq/dxy`` maps an xy residual to
    independent unit-variance components.
    """
    J = np.ascontiguousarray(dq_dxy, dtype=np.float64)
    shape = J.shape[:-2]
    J = J.reshape(-1, 2, 2)
    m = J.shape[0]
    d = np.empty(shape + (2,))
    d[...] = direction_px  # broadcast, (2,) or per point
    sa = np.empty(shape)
    sa[...] = sigma_along_px
    sp = np.empty(shape)
    sp[...] = sigma_perp_px
    return _k.whitening(J, d.reshape(m, 2), sa.reshape(m), sp.reshape(m)).reshape(shape + (2, 2))


def point_jacobians(R: NDArray[np.float64], t: NDArray[np.float64], X: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Predicted observations of left-frame points ``X`` (N, 3) in both views and their Jacobians.

    Returns
    -------
    pred : (N, 4) float64
        ``(x_l, y_l, x_r, y_r)`` normalised.
    J : (N, 4, 3) float64
        ``d pred / d X``.
    """
    n = X.shape[0]
    Xr = X @ R.T + t
    P = np.concatenate([X, Xr], axis=0)  # both views in one pass
    iz = 1.0 / P[:, 2:3]
    xy = P[:, :2] * iz
    J = np.zeros((2 * n, 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = iz[:, 0]
    J[:, :, 2] = -xy * iz
    Jr = J[n:] @ R
    return (np.concatenate([xy[:n], xy[n:]], axis=1), np.concatenate([J[:n], Jr], axis=1))


def adjust_points(R: NDArray[np.float64], t: NDArray[np.float64], X0: NDArray[np.float64],
                  xy_left: NDArray[np.float64], xy_right: NDArray[np.float64], S_left: NDArray[np.float64],
                  S_right: NDArray[np.float64], *, n_iter: int = 1
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Each point on its own: Gauss-Newton on its whitened reprojection error in both views.

    Parameters
    ----------
    R, t : rotation (3, 3) and translation (3,) of ``T_right_left``.
    X0 : (N, 3) float64
        Start (e.g. ``mrcal.triangulate_lindstrom``, optimal for isotropic noise), left frame, mm.
    xy_left, xy_right : (N, 2) float64
        Undistorted normalised observations.
    S_left, S_right : (N, 2, 2) float64
        Whitening matrices (``whitening``).
    n_iter : int
        Gauss-Newton steps (>= 1). The covariance and gain come from the last linearisation.

    Returns
    -------
    X : (N, 3) float64
    cov : (N, 3, 3) float64
        Gauss-Newton covariance of each point (mm^2): ``H^-1``.
    gain : (N, 3, 4) float64
        ``dX / d(x_l, y_l, x_r, y_r)``: the first-order change of each point per change of its observations.
    """
    obs = np.concatenate([xy_left, xy_right], axis=-1)
    n = len(X0)
    S = np.zeros((n, 4, 4))
    S[:, :2, :2] = S_left
    S[:, 2:, 2:] = S_right
    X = np.array(X0, dtype=np.float64)
    for _ in range(max(n_iter, 1)):
        pred, J = point_jacobians(R, t, X)
        Jw = S @ J
        JwT = np.swapaxes(Jw, -1, -2)
        cov = np.linalg.inv(JwT @ Jw)
        gain = cov @ JwT @ S
        X = X - (gain @ (pred - obs)[..., None])[..., 0]
    return X, cov, gain


def line_jacobian(R: NDArray[np.float64], t: NDArray[np.float64], P0: NDArray[np.float64], D: NDArray[np.float64],
                  s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple]:
    """Predicted observations of the markers ``P0 + s_k D`` and the Jacobian in the line parametrisation.

    Returns
    -------
    pred : (N, 4) float64
        ``(x_l, y_l, x_r, y_r)`` normalised per marker.
    J : (N, 4, 4 + N) float64
        ``d pred_k / d theta`` with ``theta = (c1, c2, a1, a2, s_1 .. s_N)``: ``P0 + c1 e1 + c2 e2`` and
        ``D + a1 e1 + a2 e2`` (module docstring).
    basis : (e1, e2)
    """
    pred, J, e1, e2 = _k.line_jacobian(*_f64(R, t, P0, D, s))
    return pred, J, (e1, e2)


@dataclass(frozen=True, eq=False)
class LineSolution:
    """Result of :func:`adjust_line`.

    Attributes
    ----------
    P0, D : (3,) float64
        The 3D suture line (left frame, mm; unit direction); ``P0`` is its point nearest the left camera centre.
    s : (N,) float64
        Marker abscissae along D (mm): markers ``P0 + s D``.
    cov_s : (N, N) float64
        Covariance of ``s`` (mm^2), marginalised over the line's own uncertainty.
    cov : (4 + N, 4 + N) float64
        Full Gauss-Newton covariance in the parametrisation of :func:`line_jacobian`.
    gain : (4 + N, N, 4) float64
        ``d theta / d(x_l, y_l, x_r, y_r)_k``: first-order change of the parameters per change of marker k's
        observations (``shifted`` applies it).
    """

    P0: NDArray[np.float64]
    D: NDArray[np.float64]
    s: NDArray[np.float64]
    cov_s: NDArray[np.float64]
    cov: NDArray[np.float64]
    gain: NDArray[np.float64]

    def shifted(self, d_left: NDArray[np.float64], d_right: NDArray[np.float64]) -> "LineSolution":
        """The solution for observations moved by ``d_left``, ``d_right`` (N, 2) (first order, same covariance)."""
        d = np.concatenate([d_left, d_right], axis=-1)
        step = self.gain.reshape(self.gain.shape[0], -1) @ d.reshape(-1)
        P0, D, s = _apply_step(self.P0, self.D, self.s, step)
        return LineSolution(P0, D, s, self.cov_s, self.cov, self.gain)


def _apply_step(P0, D, s, step):
    return _k.apply_step(*_f64(P0, D, s, step))


def _f64(*arrays):
    return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrays)


def adjust_line(R: NDArray[np.float64], t: NDArray[np.float64], P0: NDArray[np.float64], D: NDArray[np.float64],
                s0: NDArray[np.float64], xy_left: NDArray[np.float64], xy_right: NDArray[np.float64],
                S_left: NDArray[np.float64], S_right: NDArray[np.float64], *, n_iter: int = 3,
                tol: float = 1e-5) -> LineSolution:
    """Collinear markers: Gauss-Newton on the line (4 dof) and the abscissae jointly.

    Minimises the whitened reprojection error of all markers in both views under the constraint that they lie
    on one 3D line. Across the suture the observations fix the line (two planes); along it they fix each
    ``s_k`` from both views at once.

    Parameters
    ----------
    R, t : ``T_right_left`` rotation and translation.
    P0, D : (3,) float64
        Start line (e.g. ``geometry.suture_line_3d`` of the two image-line planes).
    s0 : (N,) float64
        Start abscissae (mm).
    xy_left, xy_right : (N, 2) float64
    S_left, S_right : (N, 2, 2) float64
        Whitening matrices.
    n_iter : int
        At most this many steps (>= 1): one Gauss-Newton step from the seed, then chord steps (the seed's
        gain applied to the new residual; converge linearly at a rate ~ the seed's relative error). The
        covariance and gain come from the last linearisation (at the seed, or after the last step > 0.1 mm /
        rad).
    tol : float
        Stop after a step whose largest component (mm for shifts and abscissae, rad for the tilt) is below this.

    Returns
    -------
    LineSolution
    """
    P0 = np.array(P0, dtype=np.float64)
    D = np.array(D, dtype=np.float64)
    D = D / math.sqrt(float(D @ D))
    # a full linearisation at the seed, then chord (simplified Gauss-Newton) steps with the same gain: from a
    # Lindstrom seed the first step is ~0.01 mm and the next ~1e-5 mm, so re-linearising would change the
    # Jacobian (and the covariance) by a relative ~1e-4 only, while a chord step costs one projection.
    # After a large step (> relin, a poor seed) the problem is linearised again.
    relin = 0.1
    P0, D, s, cov, gain = _k.adjust_line(*_f64(R, t, P0, D, s0, xy_left, xy_right, S_left, S_right), int(n_iter),
                                         float(tol), relin)
    return LineSolution(P0, D, s, cov[4:, 4:], cov, gain)


def band_centre_bias_px(model: Any, X: NDArray[np.float64], D: NDArray[np.float64], half_length_mm: float
                        ) -> NDArray[np.float64]:
    """Image centre of each marker band minus the projection of its 3D centre (px), in one view.

    A band of 3D length ``2 half_length_mm`` centred at ``X_k`` along ``D`` images as the segment between the
    projections of its ends; the tracker measures the middle of that segment, which under perspective (and,
    to second order, lens distortion) is not the projection of ``X_k``: the near half looks longer.

    Parameters
    ----------
    model : mrcal.cameramodel
    X : (N, 3) float64
        Band centres in THAT camera's frame (mm).
    D : (3,) float64
        Unit direction of the suture in that frame.
    half_length_mm : float

    Returns
    -------
    (N, 2) float64
        ``(q(X - h D) + q(X + h D)) / 2 - q(X)``, px.
    """
    P = np.concatenate([X - half_length_mm * D, X + half_length_mm * D, X], axis=0)
    q = mrcal.project(np.ascontiguousarray(P), *model.intrinsics())
    n = len(X)
    return 0.5 * (q[:n] + q[n:2 * n]) - q[2 * n:]
