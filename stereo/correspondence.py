"""Marker correspondence between the two views: order along the suture + the epipolar constraint.

Each tracker reports its markers ordered along the suture, but the two trackers may have acquired
opposite directions, and either may miss markers at the ends. A hypothesis is therefore
(direction: same or reversed, offset k: left marker i <-> right marker i + k). A hypothesis is
admissible when every pair lies within ``n_sigma`` sigma (+ a floor for calibration error) of
its epipolar line and triangulates in front of both cameras. The admissible hypothesis with the most
pairs wins; a tie is resolved by the previous frame's identities when given, otherwise the frame is a
``mismatch`` (e.g. a suture running along the epipolar lines with markers missing at an end).

Frames, units and names: ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mrcal
import numpy as np
from numpy.typing import NDArray

from stereo import _kernels as _k
from stereo.geometry import epipolar_distance_px, rig_constants

__all__ = ["Correspondence", "match_markers"]


@dataclass(frozen=True, eq=False)
class Correspondence:
    """The result of matching the markers of the two views.

    Attributes
    ----------
    status : str
        ``"ok"``, ``"mismatch"``, or ``"lost"``: the previous frame's pairing still holds for this frame's
        identities but fewer than ``min_pairs`` markers are seen in both views (a marker hidden in each view,
        not a contradiction between them).
    reason : str
        Human-readable explanation (empty when nothing to say).
    idx_left, idx_right : (M,) int64
        Indices into each view's marker arrays of the M matched pairs, in LEFT marker order.
    reversed : bool
        True when the right tracker orders the markers in the opposite direction.
    epipolar_px : (M,) float64
        Epipolar distance of each pair (px, right view).
    unmatched_left, unmatched_right : (K,) int64
        Indices of markers seen in that view only.
    points_mm : (M, 3) float64 or None
        Lindstrom triangulation of the matched pairs (left frame, mm), when the matcher computed it.
    """

    status: str
    reason: str
    idx_left: NDArray[np.int64]
    idx_right: NDArray[np.int64]
    reversed: bool
    epipolar_px: NDArray[np.float64]
    unmatched_left: NDArray[np.int64]
    unmatched_right: NDArray[np.int64]
    points_mm: NDArray[np.float64] | None = None


def _others(n: int, idx: NDArray[np.int64]) -> NDArray[np.int64]:
    """Indices in ``range(n)`` not in ``idx`` (``idx`` holds distinct indices)."""
    if len(idx) == n:
        return np.zeros(0, dtype=np.int64)
    keep = np.ones(n, dtype=bool)
    keep[idx] = False
    return np.flatnonzero(keep).astype(np.int64)


def _empty_int() -> NDArray[np.int64]:
    return np.zeros(0, dtype=np.int64)


def _prior_gate(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma, floor_px, prior_pairs, ids_left,
                ids_right):
    """The compiled gate of the previous frame's pairing on this frame's identities
    (:func:`stereo._kernels.prior_pairs_gate`): ``(idx_left, idx_right, monotone, gate_ok, d_px)``."""
    E, f_px = rig_constants(rig)[:2]
    return _k.prior_pairs_gate(
        np.ascontiguousarray(ids_left, dtype=np.int64), np.ascontiguousarray(ids_right, dtype=np.int64),
        np.ascontiguousarray(prior_pairs[:, 0]), np.ascontiguousarray(prior_pairs[:, 1]), E, f_px,
        np.ascontiguousarray(xy_left, dtype=np.float64), np.ascontiguousarray(xy_right, dtype=np.float64),
        np.ascontiguousarray(sigma_left_px, dtype=np.float64), np.ascontiguousarray(sigma_right_px, dtype=np.float64),
        float(n_sigma), float(floor_px))


def _prior_hypothesis(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, *, n_sigma, floor_px, min_pairs,
                      max_depth_mm, prior_pairs, ids_left, ids_right) -> Correspondence | None:
    """The previous frame's pairing applied to this frame's identities, when every pair still holds (epipolar
    gate, in front, in order; gaps allowed: markers hidden in one view keep their identities).

    When it pairs all of the smaller view's markers it is the answer of the full search too (no hypothesis has
    more pairs, and a tie is resolved by the previous frame's identities, which only this hypothesis matches
    entirely), at a fraction of the cost.
    """
    nl, nr = len(xy_left), len(xy_right)
    il_a, ir_a, monotone, gate_ok, d_px = _prior_gate(rig, xy_left, xy_right, sigma_left_px, sigma_right_px,
                                                      n_sigma, floor_px, prior_pairs, ids_left, ids_right)
    if len(il_a) < min_pairs or not monotone or not gate_ok:
        return None
    xl, xr = xy_left[il_a], xy_right[ir_a]
    v0 = np.ones((len(il_a), 3))
    v0[:, :2] = xl
    v1 = np.ones((len(il_a), 3))
    v1[:, :2] = xr
    X = mrcal.triangulate_lindstrom(v0, v1, Rt01=rig_constants(rig)[2])
    z_r = X @ rig.T_right_left[2, :3] + rig.T_right_left[2, 3]
    z = X[:, 2]
    if not ((z > 0) & (z < max_depth_mm) & (z_r > 0) & (z_r < max_depth_mm)).all():
        return None
    ul = _others(nl, il_a)
    ur = _others(nr, ir_a)
    reason = ""
    if len(ul) or len(ur):
        reason = f"markers seen in one view only: left {ul.tolist()}, right {ur.tolist()} (indices)"
    return Correspondence("ok", reason, il_a, ir_a, bool(len(ir_a) > 1 and ir_a[1] < ir_a[0]), d_px, ul, ur,
                          points_mm=X)


def _too_few_common(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, *, n_sigma, floor_px, min_pairs,
                    prior_pairs, ids_left, ids_right) -> Correspondence | None:
    """A ``lost`` correspondence when the previous frame's pairing holds for this frame's identities (epipolar gate,
    in order) but pairs fewer than ``min_pairs`` markers; else None."""
    il, ir, monotone, gate_ok, d_px = _prior_gate(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma,
                                                  floor_px, prior_pairs, ids_left, ids_right)
    if len(il) >= min_pairs or not (monotone and gate_ok):
        return None
    common = [int(ids_left[i]) for i in il]
    return Correspondence("lost", f"{len(il)} marker(s) seen in both views (left ids {[int(k) for k in ids_left]}, "
                          f"right ids {[int(k) for k in ids_right]}, in both {common}; need {min_pairs})",
                          il.astype(np.int64), ir.astype(np.int64), False, d_px, _others(len(xy_left), il),
                          _others(len(xy_right), ir))


def match_markers(rig, xy_left: NDArray[np.float64], xy_right: NDArray[np.float64],
                  sigma_left_px: NDArray[np.float64], sigma_right_px: NDArray[np.float64], *,
                  n_sigma: float = 4.0, floor_px: float = 1.0, min_pairs: int = 2,
                  max_depth_mm: float = 1e4,
                  prior_pairs: NDArray[np.int64] | set[tuple[int, int]] | None = None,
                  ids_left: NDArray[np.int64] | None = None,
                  ids_right: NDArray[np.int64] | None = None) -> Correspondence:
    """Match markers of the two views by order along the suture and the epipolar constraint.

    Parameters
    ----------
    rig : stereo.rig.Rig
    xy_left : (Nl, 2) float64
        Undistorted normalised coordinates of the left markers (``geometry.unproject_xy``), in order.
    xy_right : (Nr, 2) float64
        The same for the right view.
    sigma_left_px, sigma_right_px : (Nl,), (Nr,) float64
        1-sigma localisation of each marker (px).
    n_sigma : float
        Admissible epipolar distance, in combined sigma.
    floor_px : float
        Added to the threshold: calibration and lens-model error (px).
    min_pairs : int
        Fewest pairs a hypothesis needs.
    max_depth_mm : float
        Pairs must triangulate at 0 < z < max_depth_mm in both cameras.
    prior_pairs : (M, 2) int64 array or set of (int, int), optional
        ``(left id, right id)`` pairs accepted in the previous frame: tried first (when they still hold, the
        search's answer at a fraction of its cost), and used to break ties.
    ids_left, ids_right : (Nl,), (Nr,) int64, optional
        Marker identities (needed with ``prior_pairs``).

    Returns
    -------
    Correspondence
    """
    nl, nr = len(xy_left), len(xy_right)
    if nl < min_pairs or nr < min_pairs:
        return Correspondence("mismatch", f"too few markers to match (left {nl}, right {nr}; need {min_pairs})",
                              _empty_int(), _empty_int(), False, np.zeros(0), np.arange(nl), np.arange(nr))
    if prior_pairs is not None and ids_left is not None and ids_right is not None:
        prior_pairs = np.asarray(list(prior_pairs) if isinstance(prior_pairs, (set, frozenset)) else prior_pairs,
                                 dtype=np.int64).reshape(-1, 2)
    else:
        prior_pairs = None
    if prior_pairs is not None and len(prior_pairs):
        fast = _prior_hypothesis(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma=n_sigma,
                                 floor_px=floor_px, min_pairs=min_pairs, max_depth_mm=max_depth_mm,
                                 prior_pairs=prior_pairs, ids_left=ids_left, ids_right=ids_right)
        if fast is not None and not (len(fast.unmatched_left) and len(fast.unmatched_right)):
            return fast
        # markers unpaired in both views (one that came back with a new identity in one tracker): the search
        # may pair more; the previous pairing otherwise (it keeps stable identities through gaps)
        if fast is not None:
            full = match_markers(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma=n_sigma,
                                 floor_px=floor_px, min_pairs=min_pairs, max_depth_mm=max_depth_mm)
            return full if full.status == "ok" and len(full.idx_left) > len(fast.idx_left) else fast
        few = _too_few_common(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma=n_sigma,
                              floor_px=floor_px, min_pairs=min_pairs, prior_pairs=prior_pairs, ids_left=ids_left,
                              ids_right=ids_right)
        if few is not None:
            # the identities still pair consistently, only too few markers are in both views: the search would
            # pair other (shifted) markers, which the epipolar gate refutes; say what is seen instead
            full = match_markers(rig, xy_left, xy_right, sigma_left_px, sigma_right_px, n_sigma=n_sigma,
                                 floor_px=floor_px, min_pairs=min_pairs, max_depth_mm=max_depth_mm)
            return full if full.status == "ok" else few
    # all pairs at once: epipolar distance and depth
    d_px = epipolar_distance_px(rig, xy_left[:, None, :], xy_right[None, :, :])
    thr = floor_px + n_sigma * np.hypot(np.asarray(sigma_left_px)[:, None], np.asarray(sigma_right_px)[None, :])
    v0 = np.concatenate([np.broadcast_to(xy_left[:, None, :], (nl, nr, 2)), np.ones((nl, nr, 1))], axis=-1)
    v1 = np.concatenate([np.broadcast_to(xy_right[None, :, :], (nl, nr, 2)), np.ones((nl, nr, 1))], axis=-1)
    X = mrcal.triangulate_lindstrom(np.ascontiguousarray(v0), np.ascontiguousarray(v1), Rt01=rig_constants(rig)[2])
    z_r = X @ rig.T_right_left[2, :3] + rig.T_right_left[2, 3]
    good_depth = (X[..., 2] > 0) & (X[..., 2] < max_depth_mm) & (z_r > 0) & (z_r < max_depth_mm)
    ok_pair = (d_px < thr) & good_depth

    cands = []  # (n_pairs, cost, reversed, il, ir)
    best_fail = None
    for rev in (False, True):
        for k in range(-(nl - min_pairs), nr - min_pairs + 1):
            il = np.arange(max(0, -k), min(nl, nr - k))
            jr = il + k
            ir = (nr - 1 - jr) if rev else jr
            if len(il) < min_pairs:
                continue
            if np.all(ok_pair[il, ir]):
                cost = float(np.sum((d_px[il, ir] / thr[il, ir]) ** 2))
                cands.append((len(il), cost, rev, il, ir))
            elif len(il) == min(nl, nr):
                med = float(np.median(d_px[il, ir]))
                if best_fail is None or med < best_fail:
                    best_fail = med
    if not cands:
        return Correspondence(
            "mismatch",
            f"no consistent marker correspondence (best median epipolar distance {best_fail:.2f} px, "
            f"threshold ~{float(np.median(thr)):.2f} px)" if best_fail is not None else
            "no consistent marker correspondence", _empty_int(), _empty_int(), False, np.zeros(0),
            np.arange(nl), np.arange(nr))
    n_best = max(c[0] for c in cands)
    top = sorted([c for c in cands if c[0] == n_best], key=lambda c: c[1])
    chosen = top[0]
    if len(top) > 1:
        if prior_pairs is not None and len(prior_pairs):
            prior = {(int(a), int(b)) for a, b in prior_pairs}
            consistent = [c for c in top
                          if all((int(ids_left[a]), int(ids_right[b])) in prior for a, b in zip(c[3], c[4]))]
            if len(consistent) != 1:
                return Correspondence("mismatch", f"{len(top)} marker correspondences fit the epipolar constraint "
                                      "and the previous frame does not single one out (suture along the "
                                      "epipolar lines?)", _empty_int(), _empty_int(), False, np.zeros(0),
                                      np.arange(nl), np.arange(nr))
            chosen = consistent[0]
        else:
            return Correspondence("mismatch", f"{len(top)} marker correspondences fit the epipolar constraint "
                                  "(suture along the epipolar lines?)", _empty_int(), _empty_int(), False,
                                  np.zeros(0), np.arange(nl), np.arange(nr))
    _, _, rev, il, ir = chosen
    order = np.argsort(il)
    il, ir = il[order].astype(np.int64), ir[order].astype(np.int64)
    ul = _others(nl, il)
    ur = _others(nr, ir)
    reason = ""
    if len(ul) or len(ur):
        reason = f"markers seen in one view only: left {ul.tolist()}, right {ur.tolist()} (indices)"
    return Correspondence("ok", reason, il, ir, bool(rev), d_px[il, ir], ul, ur, points_mm=X[il, ir])
