"""The 1-D projective lattice of the markers along the suture.

The markers are equally spaced in 3D along a straight thread (a uniformly stretched suture), so their image
abscissae ``s_k`` along the image line follow a 1-D projective map of their identity ``k``:

    s(k) = (a k + b) / (c k + 1)

(a pinhole camera maps a 3D line to an image line by a homography; lens distortion bends this a little,
0.1-0.5 px over a 1000 px thread). Three markers fix the map; from it the tracker predicts where a hidden marker
is, checks that a marker that comes back is the one it claims to be, and assigns identities at acquisition
(gaps included: a marker hidden at acquisition leaves a gap of two lattice steps).

Everything here is plain numpy on a handful of markers (microseconds); no compiled kernel.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Lattice:
    """A fitted projective lattice ``s(k) = (a k + b) / (c k + 1)`` (``k`` relative to ``k0``).

    Attributes
    ----------
    a, b, c : float
        Map parameters, with ``k`` measured from ``k0`` (numerically centred).
    k0 : float
    rms_px : float
        RMS residual of the markers it was fitted to, px (0 for an exact fit of 3 markers, NaN for 2).
    """

    a: float
    b: float
    c: float
    k0: float
    rms_px: float = float("nan")

    def __call__(self, ids: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Predicted abscissae of identities ``ids``."""
        k = np.asarray(ids, dtype=np.float64) - self.k0
        return (self.a * k + self.b) / (self.c * k + 1.0)

    def gap(self, ids: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Local lattice step ``s(k + 1/2) - s(k - 1/2)`` at ``ids``, px (signed)."""
        k = np.asarray(ids, dtype=np.float64)
        return self(k + 0.5) - self(k - 0.5)


def fit_lattice(ids: NDArray[np.float64], s: NDArray[np.float64], *, weights: NDArray[np.float64] | None = None,
                c_prior: float | None = None, iterations: int = 2) -> Lattice | None:
    """Weighted least-squares projective lattice through markers ``(ids, s)``.

    Parameters
    ----------
    ids : (n,) int or float
        Marker identities (integers along the suture; gaps allowed).
    s : (n,) float
        Their abscissae along the image line, px.
    weights : (n,) float, optional
        ``1 / sigma^2``; default equal.
    c_prior : float, optional
        With fewer than 3 markers: the perspective term ``c`` to keep (from an earlier fit, per unit of ``k``
        about the same ``k0``... it is re-centred here); without it, 2 markers give an affine lattice.
    iterations : int
        Gauss-Newton steps after the linear (DLT) start.

    Returns
    -------
    Lattice or None
        None with fewer than 2 markers, or when the fit is degenerate.
    """
    k = np.asarray(ids, dtype=np.float64)
    x = np.asarray(s, dtype=np.float64)
    n = k.size
    if n < 2 or np.unique(k).size < 2:
        return None
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    k0 = float(np.average(k, weights=w))
    kk = k - k0
    sw = np.sqrt(w)
    if n == 2 or np.unique(k).size == 2:
        c = 0.0 if c_prior is None else float(c_prior)
        # s (c k + 1) = a k + b, c fixed: linear in (a, b)
        A = np.stack([kk, np.ones(n)], axis=1) * sw[:, None]
        rhs = x * (c * kk + 1.0) * sw
        sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
        return Lattice(float(sol[0]), float(sol[1]), c, k0, float("nan"))
    # DLT: a k + b - c k s = s
    A = np.stack([kk, np.ones(n), -kk * x], axis=1) * sw[:, None]
    sol, *_ = np.linalg.lstsq(A, x * sw, rcond=None)
    a, b, c = (float(v) for v in sol)
    for _ in range(iterations):
        den = c * kk + 1.0
        if np.any(den <= 0.05):
            return None
        pred = (a * kk + b) / den
        J = np.stack([kk / den, 1.0 / den, -pred * kk / den], axis=1)
        r = x - pred
        step, *_ = np.linalg.lstsq(J * sw[:, None], r * sw, rcond=None)
        a, b, c = a + step[0], b + step[1], c + step[2]
    den = c * kk + 1.0
    if np.any(den <= 0.05) or not all(math.isfinite(v) for v in (a, b, c)):
        return None
    r = x - (a * kk + b) / den
    return Lattice(a, b, c, k0, float(np.sqrt(np.mean(r * r))))


def lattice_leverage(lat: Lattice, ids: NDArray[np.float64], weights: NDArray[np.float64]) -> NDArray[np.float64]:
    """Diagonal of the hat matrix of the (linearised) weighted fit at ``ids``: ``1 - h`` is the fraction of a
    marker's noise variance left in its residual."""
    kk = np.asarray(ids, dtype=np.float64) - lat.k0
    den = lat.c * kk + 1.0
    pred = (lat.a * kk + lat.b) / den
    J = np.stack([kk / den, 1.0 / den, -pred * kk / den], axis=1)
    w = np.asarray(weights, dtype=np.float64)
    JtWJ = J.T @ (J * w[:, None])
    try:
        cov = np.linalg.inv(JtWJ)
    except np.linalg.LinAlgError:
        return np.ones(kk.size)
    return np.einsum("ij,jk,ik->i", J, cov, J) * w


@dataclass(frozen=True)
class LatticeAssignment:
    """Result of :func:`assign_lattice`.

    Attributes
    ----------
    ids : (m,) int64
        Identities (0 for the first kept marker; gaps where a marker is missing).
    keep : (n,) bool
        Which of the candidates are markers of the lattice (False: off the lattice, e.g. a highlight or a knot).
    lattice : Lattice
    reason : str
        What was dropped (empty when every candidate fits).
    """

    ids: NDArray[np.int64]
    keep: NDArray[np.bool_]
    lattice: Lattice
    reason: str = ""


def assign_lattice(s: NDArray[np.float64], *, min_markers: int = 3, tol_frac: float = 0.12, max_gap: int = 2,
                   max_drop: int = 2) -> LatticeAssignment | str:
    """Identities of marker candidates at sorted abscissae ``s`` from the projective lattice they must lie on.

    Candidates are dropped (at most ``max_drop``: a false marker such as a highlight's edge, a crossing vessel
    or a knot) and gaps of up to ``max_gap`` lattice steps allowed (a hidden marker) so that every kept
    candidate lies within ``tol_frac`` of its local lattice step of the fitted lattice, with at least
    ``min_markers`` kept, and at least one marker beyond three per gap (three points with a gap always fit some
    projective lattice: a gap must be checked by a redundant marker). Among the consistent assignments: most markers kept, then fewest gaps, then the
    smallest residual. With fewer than 3 candidates nothing can be checked: a reason.

    Returns
    -------
    LatticeAssignment or str (the reason none was found)
    """
    s = np.asarray(s, dtype=np.float64)
    n = s.size
    if n < max(3, min_markers):
        return f"{n} marker candidate(s): at least {max(3, min_markers)} are needed to check their spacing"
    best: tuple | None = None
    for n_drop in range(0, min(max_drop, n - max(3, min_markers)) + 1):
        for drop in itertools.combinations(range(n), n_drop):
            keep = np.ones(n, dtype=bool)
            keep[list(drop)] = False
            sk = s[keep]
            gaps = np.diff(sk)
            if np.any(gaps <= 0):
                continue
            # step candidates from the smallest gap: integer multiples, projective growth tolerated by rounding
            for steps in _step_patterns(gaps, max_gap):
                ids = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
                if ids[-1] + 1 > ids.size and ids.size - 3 < ids[-1] + 1 - ids.size:
                    continue  # each gap needs a redundant marker: 3 points fit some lattice with any gap
                lat = fit_lattice(ids, sk)
                if lat is None:
                    continue
                local = np.abs(lat.gap(ids))
                r = np.abs(sk - lat(ids))
                if not np.all(r <= tol_frac * local):
                    continue
                score = (-int(keep.sum()), int(ids[-1] - (ids.size - 1)), float(np.max(r / local)))
                if best is None or score < best[0]:
                    best = (score, ids, keep, lat)
        if best is not None:
            break
    if best is None:
        return (f"{n} marker candidates are not equally spaced along the suture (no projective lattice within "
                f"{tol_frac:.0%} of a step, dropping up to {max_drop}, gaps up to {max_gap})")
    _, ids, keep, lat = best
    reason = ""
    if not keep.all():
        reason = f"candidate(s) at s = {', '.join(f'{v:.1f}' for v in s[~keep])} px off the marker lattice dropped"
    return LatticeAssignment(ids, keep, lat, reason)


def _step_patterns(gaps: NDArray[np.float64], max_gap: int, max_ratio: float = 1.6):
    """Integer lattice steps (1..max_gap) for consecutive ``gaps`` such that neighbouring gaps per step differ by
    less than ``max_ratio`` (perspective: the image step changes smoothly along the thread) and the smallest step
    is one."""
    m = gaps.size
    for pat in itertools.product(range(1, max_gap + 1), repeat=m):
        if min(pat) != 1:
            continue
        unit = gaps / np.asarray(pat, dtype=np.float64)
        q = unit[1:] / unit[:-1]
        if q.size and (q.max() > max_ratio or q.min() < 1.0 / max_ratio):
            continue
        yield np.asarray(pat, dtype=np.int64)
