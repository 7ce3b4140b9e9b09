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
    """One capture pair and what happened to it (``reason`` empty when used; ``views``: which views the used
    capture contributes, ``both``, ``left`` or ``right``, with ``note`` saying why the other one is left out)."""

    index: int
    left: str
    right: str
    reason: str = ""
    views: str = "both"
    note: str = ""

    def to_dict(self) -> dict:
        d = {"index": self.index, "left": self.left, "right": self.right}
        if self.reason:
            d["reason"] = self.reason
        else:
            d["views"] = self.views
            if self.note:
                d["note"] = self.note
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
    span_mm: float = 40.0
    max_false_strain: float | None = None
    board_spec: dict | None = None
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


PIXEL_SHEAR_MEANING = (
    "the right camera's observed pixels go through x' = x + k (y - y0_px), y' = y, BEFORE right.cameramodel's lens "
    "model (an mrcal .cameramodel cannot hold a shear); projecting, the inverse x = x' - k (y' - y0_px). Left pixels "
    "unchanged. stereo.rig (measure, serve) applies it; a tool reading right.cameramodel alone must too. k = 0: "
    "none. Kept when |fitted k| > z_keep x sigma_used = max(sigma, sigma_robust: capture-clustered), docs/calibration.md")


def pixel_shear_dict(sol: StereoSolution) -> dict:
    """``calibration.json`` ``pixel_shear_right``: the shear of the right pixels that the rig applies (``k``, 0 when
    none was kept) and the test that decided it (``PIXEL_SHEAR_MEANING``)."""
    t = sol.model_tests.get("pixel_shear")
    h = int(sol.right.imagersize()[1])
    d = {"k": float(sol.pixel_shear_right), "y0_px": (h - 1) / 2.0, "meaning": PIXEL_SHEAR_MEANING}
    if t is None:
        d.update({"tested": False})
    else:
        d.update({"tested": True, "kept": bool(t["kept"]), "fitted_k": float(t["shear"]),
                  "sigma": float(t["sigma"]), "sigma_robust": float(t["sigma_robust"]),
                  "sigma_used": float(t["sigma_used"]), "z": float(t["z"]), "z_keep": float(t["z_keep"]), "forced": bool(t["forced"])})
    return d


def calibration_dict(sol: StereoSolution, info: RunInfo) -> dict:
    """Everything ``calibration.json`` holds, for a solved calibration."""
    unc = {}
    for name, m in (("left", sol.left), ("right", sol.right)):
        try:
            unc[name] = projection_uncertainty_px(m, distance_mm=info.working_distance_mm)
        except Exception as e:  # an uncertainty that cannot be computed is reported, not invented
            logger.warning("projection uncertainty of %s not computed: %s", name, e)
            unc[name] = None
    try:
        from .quality import of_solution, strain_quality

        quality = strain_quality(of_solution(sol), distance_mm=info.working_distance_mm,
                                 span_mm=info.span_mm)
    except Exception as e:  # reported, not invented; the CLI refuses such a rig
        logger.warning("strain quality not computed: %s", e)
        quality = None
    fx = float(sol.left.intrinsics()[1][0])
    n_pts = sol.stats[0].n_points + sol.stats[1].n_points
    r2 = sum(float(np.sum(s.residuals_px**2)) for s in sol.stats)
    return {
        "schema": SCHEMA,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source": info.source,
        "imagersize": [int(v) for v in sol.left.imagersize()],
        "board": info.board_spec or {"kind": "chessboard", "cols": info.board[0], "rows": info.board[1],
                                     "square_mm": info.square_mm},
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
        "pixel_shear_right": pixel_shear_dict(sol),
        "model_tests": sol.model_tests,
        "model_tests_meaning": "likelihood-ratio tests of the optional terms (board warp; with --lensmodel auto the OPENCV8 rational terms): kept when chi2_drop > threshold (chi^2 quantile, n_extra_params dof); pixel_shear: kept by its own rule (see pixel_shear_right), chi2_drop reported only",
        "working_distance_mm": info.working_distance_mm,
        "projection_uncertainty_meaning": "mrcal.projection_uncertainty, worst-direction 1-sigma px, points at z = working_distance_mm behind the image centre and corners (5 % inset)",
        "depth_sigma_mm": depth_sigma_mm(
            distance_mm=info.working_distance_mm, focal_px=fx, baseline_mm=sol.baseline_mm,
            disparity_sigma_px=info.disparity_sigma_px,
        ),
        "depth_sigma_meaning": "Z^2 / (fx_left * baseline) * disparity_sigma_px at Z = working_distance_mm",
        "disparity_sigma_px": info.disparity_sigma_px,
        "strain_quality": quality,
        "gate": {"min_pairs": info.min_pairs, "max_rms_per_point_px": info.max_rms_per_point_px,
                 "max_false_strain": info.max_false_strain, "passed": True},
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
        "pixel_shear_right": None,
        "board_warp_mm": None,
        "model_tests": None,
        "working_distance_mm": working_distance_mm,
        "depth_sigma_mm": (
            float(working_distance_mm**2 / (fx * baseline) * 0.1) if baseline > 0 else None
        ),
        "disparity_sigma_px": 0.1,
        "strain_quality": None,
        "gate": None,
    }


def write_json(path: Path, d: dict) -> None:
    """Write a calibration dict as indented JSON (NaN/inf are refused)."""
    try:
        Path(path).write_text(json.dumps(d, indent=2, allow_nan=False) + "\n")
    except ValueError as e:
        raise InputError(f"calibration.json: non-finite value ({e})") from e


def write_report_png(path: Path, sol: StereoSolution, *, grid: tuple[int, int] = (8, 6),
                     calibration: dict | None = None) -> None:
    """The calibration report: coverage, residuals, and the quality in strain units.

    Rows: (1) per camera, the count of observed corners per image cell (empty cells = where to add captures)
    with the corners on top; (2) per camera, the residual vectors (dx, dy) px; (3) the predicted absolute
    length error and rigid-motion false strain of the span over the field of view (span centres at the
    working distance; blank where the moved span leaves a view); (4) both figures over depth, with the
    cross-validation's held-out boards (measured |scale - 1| and predicted 1-sigma) when run, and the
    ``--max-false-strain`` gate.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = sol.left.imagersize()
    q = (calibration or {}).get("strain_quality")
    rows = 4 if q else 2
    fig, axes = plt.subplots(rows, 2, figsize=(11, 4.25 * rows))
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
            f"{name}: residuals, RMS {st.rms_per_point_px:.3f} px/point\n"
            f"({st.rms_per_coord_px:.3f} px/coord), {st.n_outliers} outliers", fontsize=10
        )
        ax.set_xlabel("dx [px]")
        ax.set_ylabel("dy [px]")
    if q:
        _quality_panels(fig, axes[2:], sol, calibration)
    fig.suptitle(
        f"stereo calibration: baseline {sol.baseline_mm:.3f} mm, rotation {sol.rotation_deg:.3f} deg, "
        f"{sol.left.intrinsics()[0]}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _quality_panels(fig, axes, sol: StereoSolution, d: dict) -> None:
    """Rows 3-4 of the report (see :func:`write_report_png`)."""
    from .quality import of_solution, quality_maps

    q = d["strain_quality"]
    wd, span = q["working_distance_mm"], q["span_mm"]
    cv = d.get("cross_validation")
    depths = np.linspace(0.5, 2.0, 10) * wd
    if cv:
        zs = [x["depth_mm"] for x in cv["held_out"]]
        depths = np.linspace(min(0.5 * wd, 0.9 * min(zs)), max(2.0 * wd, 1.1 * max(zs)), 12)
    maps = quality_maps(of_solution(sol), distance_mm=wd, span_mm=span, depths_mm=depths)
    w, h = sol.left.imagersize()
    xs, ys = maps["fov_x_px"], maps["fov_y_px"]
    dx, dy = (xs[1] - xs[0]) / 2, (ys[1] - ys[0]) / 2
    for k, (key, title) in enumerate((("abs_length_error_1sigma", "absolute length error"),
                                      ("rigid_false_strain_1sigma", "rigid-motion false strain"))):
        ax = axes[0, k]
        v = np.where(maps["fov"]["in_view"], 100 * maps["fov"][key], np.nan)
        im = ax.imshow(v, extent=(xs[0] - dx, xs[-1] + dx, ys[-1] + dy, ys[0] - dy), cmap="magma_r",
                       aspect="equal", vmin=0)
        vmax = float(np.nanmax(v)) if np.any(np.isfinite(v)) else 1.0
        for (j, i), val in np.ndenumerate(v):
            if np.isfinite(val):
                ax.text(xs[i], ys[j], f"{val:.3f}", ha="center", va="center", fontsize=6,
                        color="w" if val > 0.6 * vmax else "k")
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        fig.colorbar(im, ax=ax, fraction=0.035, label="% (1-sigma)")
        ax.set_title(f"{title}, {maps['fov_span_mm']:.3g} mm span (along x, y) at {wd:g} mm\n"
                     "centred at each cell of the left image; blank: it leaves a view", fontsize=8)
        ax.set_xlabel("span centre x [px]")
        ax.set_ylabel("span centre y [px]")
    ax = axes[1, 0]
    z = maps["depths_mm"]
    inv = maps["depth"]["in_view"]
    for key, mk, label in (("abs_length_error_1sigma", "o", "absolute length error (predicted)"),
                           ("rigid_false_strain_1sigma", "s", "rigid-motion false strain (predicted)")):
        v = 100 * maps["depth"][key]
        line, = ax.plot(z[inv], v[inv], mk + "-", label=label)
        if np.any(~inv):
            ax.plot(z[~inv], v[~inv], mk, mfc="none", color=line.get_color())
    if np.any(~inv):
        ax.plot([], [], "o", mfc="none", color="grey", label="hollow: the moved span leaves a view")
    gate = (d.get("gate") or {}).get("max_false_strain")
    if gate:
        ax.axhline(100 * gate, color="r", ls="--", lw=1, label=f"--max-false-strain {100 * gate:g} %")
    ax.axvline(wd, color="k", lw=0.5)
    if cv:
        hz = np.array([x["depth_mm"] for x in cv["held_out"]])
        ax.plot(hz, [100 * abs(x["scale_error"]) for x in cv["held_out"]], "kx", ms=8,
                label="held-out boards: measured |scale - 1|")
        ax.plot(hz, [100 * x["predicted_scale_error_1sigma"] for x in cv["held_out"]], "k_", ms=12,
                label="held-out boards: predicted 1-sigma")
    ax.set_xlabel("depth [mm]")
    ax.set_ylabel("% (1-sigma)")
    ax.set_yscale("log")
    ax.set_title(f"over depth ({span:g} mm span between the cameras' axes)", fontsize=9)
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    ax = axes[1, 1]
    ax.axis("off")
    lines = [f"strain quality ({span:g} mm span at {wd:g} mm, 1-sigma, predicted from the calibration's",
             "own uncertainty):",
             f"  absolute length error      {100 * q['abs_length_error_1sigma']:.4f} %",
             f"  rigid-motion false strain  {100 * q['rigid_false_strain_1sigma']:.4f} %",
             "  (tare, then +-5 mm along x, y, z and +-15 deg about x, y, z)"]
    if cv:
        m, p = cv["measured"], cv["predicted"]
        lines += ["", f"cross-validation, {cv['k']} folds, {len(cv['held_out'])} held-out boards (board scale):",
                  f"  scale error RMS        measured {100 * m['scale_error_rms']:.3f} %   predicted "
                  f"{100 * p['scale_error_rms']:.3f} %",
                  f"  pose-to-pose spread    measured {100 * m['pose_to_pose_spread']:.3f} %   predicted "
                  f"{100 * p['pose_to_pose_spread']:.3f} %"]
        if m.get("rows_cols_error_rms") is not None:
            lines.append(f"  rows/columns length error RMS {100 * m['rows_cols_error_rms']:.3f} %")
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=8, transform=ax.transAxes)
