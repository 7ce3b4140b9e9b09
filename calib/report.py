"""``calibration.json`` (schema ``suture_strain/calibration/v1``) and ``report.png``.

The JSON fields are documented in ``docs/calibration.md``. Directions: ``T_right_left`` maps a
left-camera point into the right camera frame, ``p_right = T_right_left @ p_left`` (mm).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mono_core.errors import InputError

from .solve import StereoSolution, depth_sigma_mm, projection_uncertainty_px

logger = logging.getLogger(__name__)

SCHEMA = "suture_strain/calibration/v1"


@dataclass(frozen=True)
class PairRecord:
    """One capture pair and what happened to it (``reason`` empty when used)."""

    index: int
    left: str
    right: str
    reason: str = ""

    def to_dict(self) -> dict:
        d = {"index": self.index, "left": self.left, "right": self.right}
        if self.reason:
            d["reason"] = self.reason
        return d


@dataclass(frozen=True)
class RunInfo:
    """What the solve does not know: provenance, board, pairs, gate thresholds."""

    source: str
    board: tuple[int, int]
    square_mm: float
    detector: str
    used: tuple[PairRecord, ...]
    rejected: tuple[PairRecord, ...]
    min_pairs: int
    max_rms_per_point_px: float
    working_distance_mm: float = 60.0
    disparity_sigma_px: float = 0.1
    extra: dict = field(default_factory=dict)


def _cam_dict(model, st, unc) -> dict:
    lm, intr = model.intrinsics()
    return {
        "lensmodel": lm,
        "fx_px": float(intr[0]),
        "fy_px": float(intr[1]),
        "cx_px": float(intr[2]),
        "cy_px": float(intr[3]),
        "distortion": [float(v) for v in intr[4:]],
        "rms_per_point_px": None if st is None else st.rms_per_point_px,
        "rms_per_coord_px": None if st is None else st.rms_per_coord_px,
        "worst_residual_px": None if st is None else st.worst_px,
        "n_points": None if st is None else st.n_points,
        "n_outliers": None if st is None else st.n_outliers,
        "projection_uncertainty_px": unc,
    }


def calibration_dict(sol: StereoSolution, info: RunInfo) -> dict:
    """Everything ``calibration.json`` holds, for a solved calibration."""
    unc = {}
    for name, m in (("left", sol.left), ("right", sol.right)):
        try:
            unc[name] = projection_uncertainty_px(m, distance_mm=info.working_distance_mm)
        except Exception as e:  # an uncertainty that cannot be computed is reported, not invented
            logger.warning("projection uncertainty of %s not computed: %s", name, e)
            unc[name] = None
    fx = float(sol.left.intrinsics()[1][0])
    n_pts = sol.stats[0].n_points + sol.stats[1].n_points
    r2 = sum(float(np.sum(s.residuals_px**2)) for s in sol.stats)
    return {
        "schema": SCHEMA,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source": info.source,
        "imagersize": [int(v) for v in sol.left.imagersize()],
        "board": {"cols": info.board[0], "rows": info.board[1], "square_mm": info.square_mm},
        "detector": info.detector,
        "lensmodel": sol.left.intrinsics()[0],
        "files": {"left": "left.cameramodel", "right": "right.cameramodel"},
        "T_right_left": np.asarray(sol.T_right_left).tolist(),
        "T_right_left_meaning": "p_right = T_right_left @ p_left (homogeneous, mm); left camera = reference",
        "baseline_mm": sol.baseline_mm,
        "rotation_deg": sol.rotation_deg,
        "rms_per_point_px": float(np.sqrt(r2 / n_pts)),
        "rms_per_coord_px": float(np.sqrt(r2 / n_pts / 2.0)),
        "rms_conventions": "per_point = sqrt(mean(dx^2+dy^2)) as OpenCV prints; per_coord = per_point/sqrt(2) as mrcal prints; over non-outlier corners",
        "stage_rms_per_coord_px": sol.stage_rms_px,
        "cameras": {
            "left": _cam_dict(sol.left, sol.stats[0], unc["left"]),
            "right": _cam_dict(sol.right, sol.stats[1], unc["right"]),
        },
        "pairs": {
            "n_used": len(info.used),
            "n_rejected": len(info.rejected),
            "used": [p.to_dict() for p in info.used],
            "rejected": [p.to_dict() for p in info.rejected],
        },
        "outliers": {
            "left": sol.stats[0].n_outliers,
            "right": sol.stats[1].n_outliers,
            "total": sol.stats[0].n_outliers + sol.stats[1].n_outliers,
        },
        "board_warp_mm": None if sol.board_warp is None else [float(v) for v in sol.board_warp],
        "model_tests": sol.model_tests,
        "model_tests_meaning": "likelihood-ratio tests of the optional terms (board warp; with --lensmodel auto the OPENCV8 rational terms): kept when chi2_drop > threshold (chi^2 quantile, n_extra_params dof)",
        "working_distance_mm": info.working_distance_mm,
        "projection_uncertainty_meaning": "mrcal.projection_uncertainty, worst-direction 1-sigma px, points at z = working_distance_mm behind the image centre and corners (5 % inset)",
        "depth_sigma_mm": depth_sigma_mm(
            distance_mm=info.working_distance_mm, focal_px=fx, baseline_mm=sol.baseline_mm,
            disparity_sigma_px=info.disparity_sigma_px,
        ),
        "depth_sigma_meaning": "Z^2 / (fx_left * baseline) * disparity_sigma_px at Z = working_distance_mm",
        "disparity_sigma_px": info.disparity_sigma_px,
        "gate": {"min_pairs": info.min_pairs, "max_rms_per_point_px": info.max_rms_per_point_px, "passed": True},
        **info.extra,
    }


def imported_dict(left, right, *, source_files: list[str], working_distance_mm: float = 60.0) -> dict:
    """``calibration.json`` for an imported OpenCV calibration (no solve: no residuals, no uncertainty)."""
    rt = right.rt_cam_ref()
    T = np.eye(4)
    Rt = right.Rt_cam_ref()  # mrcal Rt: rows 0-2 = R, row 3 = t
    T[:3, :3] = Rt[:3, :]
    T[:3, 3] = Rt[3, :]
    baseline = float(np.linalg.norm(rt[3:]))
    fx = float(left.intrinsics()[1][0])
    return {
        "schema": SCHEMA,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source": "opencv-import",
        "source_files": source_files,
        "imagersize": [int(v) for v in left.imagersize()],
        "lensmodel": left.intrinsics()[0],
        "files": {"left": "left.cameramodel", "right": "right.cameramodel"},
        "T_right_left": T.tolist(),
        "T_right_left_meaning": "p_right = T_right_left @ p_left (homogeneous, mm); left camera = reference; = OpenCV stereoCalibrate (R, T)",
        "baseline_mm": baseline,
        "rotation_deg": float(np.degrees(np.linalg.norm(rt[:3]))),
        "rms_per_point_px": None,
        "rms_per_coord_px": None,
        "cameras": {"left": _cam_dict(left, None, None), "right": _cam_dict(right, None, None)},
        "pairs": None,
        "outliers": None,
        "board_warp_mm": None,
        "model_tests": None,
        "working_distance_mm": working_distance_mm,
        "depth_sigma_mm": (
            float(working_distance_mm**2 / (fx * baseline) * 0.1) if baseline > 0 else None
        ),
        "disparity_sigma_px": 0.1,
        "gate": None,
    }


def write_json(path: Path, d: dict) -> None:
    """Write a calibration dict as indented JSON (NaN/inf are refused)."""
    try:
        Path(path).write_text(json.dumps(d, indent=2, allow_nan=False) + "\n")
    except ValueError as e:
        raise InputError(f"calibration.json: non-finite value ({e})") from e


def write_report_png(path: Path, sol: StereoSolution, *, grid: tuple[int, int] = (8, 6)) -> None:
    """Residuals per camera and coverage of each image by the observed corners.

    Top: per camera, the count of observed corners per image cell (empty cells = where to add
    captures) with the corners on top. Bottom: per camera, the residual vectors (dx, dy) px.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = sol.left.imagersize()
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    for k, name in enumerate(("left", "right")):
        st = sol.stats[k]
        ax = axes[0, k]
        H, xe, ye = np.histogram2d(
            st.observed_px[:, 0], st.observed_px[:, 1], bins=grid, range=[[-0.5, w - 0.5], [-0.5, h - 0.5]]
        )
        im = ax.imshow(H.T, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="viridis", aspect="equal")
        ax.plot(st.observed_px[:, 0], st.observed_px[:, 1], ".", ms=1.5, color="w", alpha=0.6)
        for i in range(grid[0]):
            for j in range(grid[1]):
                if H[i, j] == 0:
                    ax.text((xe[i] + xe[i + 1]) / 2, (ye[j] + ye[j + 1]) / 2, "add", color="r",
                            ha="center", va="center", fontsize=7)
        fig.colorbar(im, ax=ax, fraction=0.035, label="corners per cell")
        ax.set_title(f"{name}: coverage by {st.n_points} corners")
        ax.set_xlabel("x [px]")
        ax.set_ylabel("y [px]")
        ax = axes[1, k]
        r = st.residuals_px
        ax.plot(r[:, 0], r[:, 1], ".", ms=2, alpha=0.5)
        lim = max(0.5, float(np.max(np.abs(r))) * 1.1) if r.size else 1.0
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(0, color="k", lw=0.5)
        ax.set_title(
            f"{name}: residuals, RMS {st.rms_per_point_px:.3f} px/point "
            f"({st.rms_per_coord_px:.3f} px/coord), {st.n_outliers} outliers"
        )
        ax.set_xlabel("dx [px]")
        ax.set_ylabel("dy [px]")
    fig.suptitle(
        f"stereo calibration: baseline {sol.baseline_mm:.3f} mm, rotation {sol.rotation_deg:.3f} deg, "
        f"{sol.left.intrinsics()[0]}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
