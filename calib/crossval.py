"""Cross-validation of a stereo calibration in strain units: held-out boards triangulated through a rig solved
without them.

The board is the ground truth: every row, column and square has a known length, and it is rigid, so its size
must not change from one pose to another. For each fold the rig is solved from the other captures
(:func:`calib.solve.calibrate_stereo`, same options); each held-out capture's corners seen in both views are
triangulated through it (:func:`calib.quality.triangulate`) and

- the **board scale** ``s``: the similarity (Umeyama) fit of the triangulated corners to the board; ``s - 1`` is
  what a length measured there is off by (corner noise averages out over the board);
- per **row / column**: the distance between its first and last corner seen over the true one, minus 1.

Summaries: ``scale_error_rms`` = RMS of ``s - 1`` over every held-out capture (the absolute length error);
``pose_to_pose_spread`` = the standard deviation of ``s`` between the held-out captures of a fold, pooled over
the folds (a tare at one pose and a measurement at another read a false strain of this size; the fold's own
offset cancels as it does after a tare). Predicted beside them from each fold's own uncertainty: ``s``'s
1-sigma through :func:`calib.quality.gradient` and the fold's covariance, plus the held-out corners' own noise
(Monte-Carlo, the fold's corner noise).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import CalibrationError, InputError

from .quality import gradient, of_solution, triangulate
from .solve import SolveOptions, calibrate_stereo, view_present

logger = logging.getLogger(__name__)


def similarity_scale(p_mm: NDArray, ref_mm: NDArray) -> tuple[float, float]:
    """Scale of the least-squares similarity ``p ~ s R ref + t`` (Umeyama) and the RMS residual, mm."""
    p = np.asarray(p_mm, dtype=np.float64)
    r = np.asarray(ref_mm, dtype=np.float64)
    pc, rc = p - p.mean(axis=0), r - r.mean(axis=0)
    H = rc.T @ pc / len(p)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    var_r = np.mean(np.sum(rc ** 2, axis=1))
    s = float(np.trace(np.diag(S) @ D) / var_r)
    R = Vt.T @ D @ U.T
    res = pc - s * (R @ rc.T).T
    return s, float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))


def _rows_cols_errors(p: NDArray, mask: NDArray, obj: NDArray, min_fraction: float = 0.5) -> NDArray[np.float64]:
    """Relative length errors of the rows and columns seen over at least ``min_fraction`` of their length."""
    rows, cols = mask.shape
    out = []
    for axis, n_lines, n_along in ((0, rows, cols), (1, cols, rows)):
        for k in range(n_lines):
            m = mask[k] if axis == 0 else mask[:, k]
            idx = np.flatnonzero(m)
            if idx.size < 2 or (idx[-1] - idx[0]) < min_fraction * (n_along - 1):
                continue
            a, b = ((k, idx[0]), (k, idx[-1])) if axis == 0 else ((idx[0], k), (idx[-1], k))
            true = np.linalg.norm(obj[b] - obj[a])
            out.append(np.linalg.norm(p[b] - p[a]) / true - 1.0)
    return np.array(out)


@dataclass(frozen=True)
class HeldOut:
    """One held-out capture's figures."""

    index: int
    fold: int
    n_corners: int
    depth_mm: float
    scale: float
    residual_mm: float
    predicted_scale_sigma: float
    rows_cols_errors: NDArray[np.float64]

    def to_dict(self) -> dict:
        e = self.rows_cols_errors
        return {"index": self.index, "fold": self.fold, "n_corners": self.n_corners, "depth_mm": self.depth_mm,
                "scale_error": self.scale - 1.0, "predicted_scale_error_1sigma": self.predicted_scale_sigma,
                "fit_residual_mm": self.residual_mm,
                "rows_cols_error_rms": float(np.sqrt(np.mean(e ** 2))) if e.size else None}


def _pooled_spread(values: NDArray, folds: NDArray) -> float:
    num, dof = 0.0, 0
    for f in np.unique(folds):
        v = values[folds == f]
        if v.size >= 2:
            num += float(np.sum((v - v.mean()) ** 2))
            dof += v.size - 1
    return float(np.sqrt(num / dof)) if dof else float("nan")


def evaluate_held_out(sol, corners_left: NDArray, corners_right: NDArray, obj_mm: NDArray, *, indices, fold: int,
                      n_noise_draws: int = 30, rng: np.random.Generator | None = None):
    """The held-out captures' figures through a solved rig ``sol``, and the covariance of their scales.

    Returns
    -------
    held : list of HeldOut
    cov_scale : (n, n) float64
        Predicted covariance of the held-out scales (calibration + corner noise).
    """
    rng = rng or np.random.default_rng(0)
    # the rig as measure uses it: a kept right pixel shear is applied to the observed right pixels in
    # triangulate(), and its uncertainty is in ru's covariance
    ru = of_solution(sol)
    held, grads, noise_var = [], [], []
    for k, i in enumerate(indices):
        mask = (corners_left[k][..., 2] > 0) & (corners_right[k][..., 2] > 0)
        ql = corners_left[k][mask][:, :2]
        qr = corners_right[k][mask][:, :2]
        ref = obj_mm[mask]

        def scale_of(theta, ql=ql, qr=qr, ref=ref):
            return similarity_scale(triangulate(ru, ql, qr, theta), ref)[0]

        p = triangulate(ru, ql, qr)
        if not np.all(np.isfinite(p)):
            raise CalibrationError(f"cross-validation: held-out capture #{i}: rays that do not meet in front")
        s, res = similarity_scale(p, ref)
        g = gradient(ru, lambda th: np.array([scale_of(th)]))[0]
        draws = [scale_of(ru.theta, ql + ru.sigma_px * rng.standard_normal(ql.shape),
                          qr + ru.sigma_px * rng.standard_normal(qr.shape)) for _ in range(n_noise_draws)]
        nv = float(np.var(draws, ddof=1))
        full = np.full(mask.shape + (3,), np.nan)
        full[mask] = p
        rc = _rows_cols_errors(full, mask, obj_mm)
        held.append(HeldOut(int(i), fold, int(mask.sum()), float(np.mean(p[:, 2])), s, res,
                            float(np.sqrt(g @ ru.cov @ g + nv)), rc))
        grads.append(g)
        noise_var.append(nv)
    G = np.array(grads)
    cov_scale = G @ ru.cov @ G.T + np.diag(noise_var)
    return held, cov_scale


def cross_validate(corners_left: NDArray, corners_right: NDArray, *, k: int, imagersize: tuple[int, int],
                   square_mm: float, obj_mm: NDArray, options: SolveOptions) -> dict:
    """``calibration.json`` ``cross_validation``: K folds over the captures seen in both views.

    Captures seen in one view only stay in every fold's training set. Folds interleave the captures (capture
    ``j`` of the stereo ones in fold ``j % k``).

    Raises
    ------
    InputError
        ``k < 2``, or fewer than ``k`` (or than 2 per fold's training set) stereo captures.
    CalibrationError
        A fold's solve fails.
    """
    cl, cr = np.asarray(corners_left), np.asarray(corners_right)
    stereo = np.flatnonzero(view_present(cl) & view_present(cr))
    if k < 2:
        raise InputError(f"--cross-validate: K must be >= 2, got {k}")
    if stereo.size < k or stereo.size - int(np.ceil(stereo.size / k)) < 2:
        raise InputError(f"--cross-validate {k}: {stereo.size} captures seen in both views are too few "
                         f"for {k} folds")
    folds = np.full(len(cl), -1)
    folds[stereo] = np.arange(stereo.size) % k
    held: list[HeldOut] = []
    pred_spread_num, pred_spread_dof = 0.0, 0
    per_fold = []
    for f in range(k):
        test = np.flatnonzero(folds == f)
        train = np.flatnonzero(folds != f)
        sol = calibrate_stereo(cl[train], cr[train], imagersize=imagersize, square_mm=square_mm, options=options)
        h, C = evaluate_held_out(sol, cl[test], cr[test], obj_mm, indices=test, fold=f,
                                 rng=np.random.default_rng(1000 + f))
        held += h
        n = len(h)
        if n >= 2:
            M = np.eye(n) - np.ones((n, n)) / n
            pred_spread_num += float(np.trace(M @ C @ M))
            pred_spread_dof += n - 1
        per_fold.append({"fold": f, "held_out": test.tolist(), "n_train": int(train.size),
                         "rms_per_point_px": float(np.sqrt(np.mean(np.concatenate(
                             [np.sum(st.residuals_px ** 2, axis=1) for st in sol.stats])))),
                         "baseline_mm": sol.baseline_mm, "fx_left_px": float(sol.left.intrinsics()[1][0]),
                         "pixel_shear_right": float(getattr(sol, "pixel_shear_right", 0.0))})
        logger.info("cross-validation fold %d/%d: held out %s, scales %s", f + 1, k, test.tolist(),
                    [round(x.scale - 1.0, 5) for x in h])
    s = np.array([x.scale for x in held])
    fo = np.array([x.fold for x in held])
    pred = np.array([x.predicted_scale_sigma for x in held])
    rc = np.concatenate([x.rows_cols_errors for x in held]) if held else np.zeros(0)
    rc_board = np.array([np.mean(x.rows_cols_errors) for x in held if x.rows_cols_errors.size])
    rc_folds = np.array([x.fold for x in held if x.rows_cols_errors.size])
    return {
        "k": int(k),
        "folds": per_fold,
        "held_out": [x.to_dict() for x in held],
        "measured": {
            "scale_error_rms": float(np.sqrt(np.mean((s - 1.0) ** 2))),
            "scale_error_mean": float(np.mean(s - 1.0)),
            "pose_to_pose_spread": _pooled_spread(s, fo),
            "rows_cols_error_rms": float(np.sqrt(np.mean(rc ** 2))) if rc.size else None,
            "rows_cols_pose_to_pose_spread": _pooled_spread(rc_board, rc_folds) if rc_board.size else None,
        },
        "predicted": {
            "scale_error_rms": float(np.sqrt(np.mean(pred ** 2))),
            "pose_to_pose_spread": float(np.sqrt(pred_spread_num / pred_spread_dof)) if pred_spread_dof else None,
        },
        "meaning": (
            "fractions; folds interleave the captures seen in both views; each held-out board's corners seen in "
            "both views are triangulated through the rig solved without it; scale = similarity fit of them to "
            "the board; scale_error_rms = RMS(scale - 1) over the held-out boards (absolute length error); "
            "pose_to_pose_spread = std of scale between the held-out boards of a fold, pooled (false strain "
            "between two poses after a tare); rows_cols = first-to-last corner distance of every row and column "
            "seen over half its length, relative; predicted = from each fold's own covariance + corner noise"
        ),
    }
