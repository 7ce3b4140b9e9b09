"""Per-frame 3D suture geometry and total strain from the two mono observations.

``StereoStrainEstimator.update(obs_left, obs_right, t_s) -> StereoMeasurement``:

1. statuses of the two views (``lost`` / ``one_view`` / ``slack``);
2. marker correspondence (``stereo.correspondence``; ``mismatch`` when the views disagree);
3. 3D markers (left camera frame, mm) by point triangulation and, when the two image-line planes
   meet at a usable angle, on the 3D suture line; the solution with the smaller propagated strain
   sigma is used (``method="auto"``), so the choice follows the conditioning frame by frame;
4. lengths (chord between the outermost markers, polyline, segments), strain against the reference
   (tare frames or a given length), the angle to the left image plane, the visible (2-D) strain of
   each view, the reprojection residual, and ``strain_sigma``.

Uncertainty. ``strain_sigma`` is propagated linearly (finite-difference Jacobian through the very
solver used) from the marker localisation: ``sigma_px`` of the observations along the suture (not
below ``sigma_floor_px``) and ``perp_sigma_px`` across it (default: the same value), independent per
marker and view, plus
``calibration_sigma_px`` added in quadrature to both (a stand-in for calibration / lens-model error;
0 by default). mrcal's projection uncertainty (from optimisation inputs) is NOT propagated: with a
tare reference, a fixed calibration error largely cancels in L / L0; with an absolute
``reference_length_mm`` it does not, and the caller should set ``calibration_sigma_px``. The tare
reference's own noise (mean of N frames) is included.

Frames, units and names: ``docs/conventions.md``. Strain is a fraction.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError
from stereo import geometry as geo
from stereo.correspondence import match_markers
from stereo.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["StereoMeasurement", "StereoStrainEstimator", "METHODS"]

METHODS = ("auto", "points", "line")


@dataclass(frozen=True, eq=False)
class StereoMeasurement:
    """One stereo frame's result. Fields match the record ``suture_strain/v1`` (docs/architecture.md).

    ``strain``, ``strain_sigma`` and ``segment_strains`` are None unless ``status == "ok"``. Arrays are
    in LEFT marker order; ``markers_mm`` in the left camera frame (mm); pixels in each view's own
    coordinates. Extra fields (not in the record): ``t_s``, ``method`` (``"points"`` or ``"line"``),
    ``marker_ids`` (left tracker ids), ``polyline_length_mm``, ``segment_lengths_mm``,
    ``line_sin_angle`` (conditioning of the line method), ``length_sigma_mm``.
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


def _direction(obs: Any, q: NDArray[np.float64]) -> NDArray[np.float64]:
    d = np.asarray(getattr(obs, "direction_px", np.full(2, np.nan)), dtype=np.float64)
    if d.shape != (2,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        d = q[-1] - q[0]
    return d / np.linalg.norm(d)


@dataclass(frozen=True)
class _Solution:
    method: str
    X: NDArray[np.float64]          # (M, 3)
    length_mm: float
    length_sigma_mm: float
    residual_px: float
    direction: NDArray[np.float64]  # (3,)
    sin_angle: float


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
        3D marker solver; ``auto`` picks per frame the one with the smaller strain sigma.
    perp_sigma_px : float, optional
        1-sigma marker localisation across the suture (px); None = the along-line sigma (conservative).
    sigma_floor_px : float
        Lower bound of the along-line sigma (px). The tracker's ``sigma_px`` comes from the profile
        noise only; on rendered sequences its actual along-line error is several times larger
        (blur, vessels, highlights), so the default does not trust values below 0.05 px.
    calibration_sigma_px : float
        Extra isotropic pixel sigma for calibration error, added in quadrature (px).
    epipolar_n_sigma, epipolar_floor_px : float
        Correspondence gate: ``floor + n_sigma * hypot(sigma_left, sigma_right)`` px.
    min_line_sin : float
        The line method is tried only when the sine of the angle between the two image-line planes
        exceeds this.
    max_sigma_strain : float
        Frames whose strain sigma exceeds this (fraction) are ``lost`` (untrustworthy), not ``ok``.
    segment_gate_n_sigma : float or None
        Consistency gate: tension is the same along a free thread, so each segment's strain must agree
        with the median segment strain within this many (approximate) sigma, else the frame is a
        ``mismatch`` (a mislocalised marker: along the epipolar direction it passes the epipolar test
        but corrupts the depth). None disables it (a suture with knots / non-uniform material).
    """

    def __init__(self, rig: Rig, *, tare_frames: int = 10, reference_length_mm: float | None = None,
                 method: str = "auto", perp_sigma_px: float | None = None, sigma_floor_px: float = 0.05,
                 calibration_sigma_px: float = 0.0,
                 epipolar_n_sigma: float = 4.0, epipolar_floor_px: float = 1.0, min_line_sin: float = 0.01,
                 max_sigma_strain: float = 0.01, segment_gate_n_sigma: float | None = 3.5,
                 n_iter: int = 3) -> None:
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
        self.rig = rig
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
        self._use_given = self.reference_length_mm is not None
        self._prior_pairs: set[tuple[int, int]] | None = None
        self._epochs: tuple[int, int] | None = None
        self._given_intervals: int | None = None
        self.tare()
        self._use_given = self.reference_length_mm is not None

    # ------------------------------------------------------------------ reference
    def tare(self) -> None:
        """Re-zero: collect a new reference from the next ``tare_frames`` usable frames."""
        self._use_given = False
        self._clear_reference()

    def _clear_reference(self) -> None:
        self._n_ref = 0
        self._ref3d: dict[tuple[int, int], float] = {}
        self._ref_l: dict[tuple[int, int], float] = {}
        self._ref_r: dict[tuple[int, int], float] = {}
        self._ref_count: dict[tuple[int, int], int] = {}
        self._given_span: tuple[int, int] | None = None

    def _accumulate(self, ids: NDArray[np.int64], X: NDArray[np.float64], ql: NDArray[np.float64],
                    qr: NDArray[np.float64]) -> None:
        m = len(ids)
        d3 = np.linalg.norm(X[:, None] - X[None], axis=-1)
        dl = np.linalg.norm(ql[:, None] - ql[None], axis=-1)
        dr = np.linalg.norm(qr[:, None] - qr[None], axis=-1)
        for i in range(m):
            for j in range(i + 1, m):
                key = (int(ids[i]), int(ids[j]))
                self._ref3d[key] = self._ref3d.get(key, 0.0) + float(d3[i, j])
                self._ref_l[key] = self._ref_l.get(key, 0.0) + float(dl[i, j])
                self._ref_r[key] = self._ref_r.get(key, 0.0) + float(dr[i, j])
                self._ref_count[key] = self._ref_count.get(key, 0) + 1
        self._n_ref += 1

    def _ref(self, table: dict, key: tuple[int, int]) -> float | None:
        c = self._ref_count.get(key, 0)
        return table[key] / c if c else None

    def _ref_length(self, key: tuple[int, int]) -> tuple[float | None, int]:
        """Reference 3D length of a marker pair (mm) and the number of frames behind it (0 = exact)."""
        if self._use_given:
            a0, b0 = self._given_span
            return self.reference_length_mm * (key[1] - key[0]) / (b0 - a0), 0
        return self._ref(self._ref3d, key), self._ref_count.get(key, 0)

    # ------------------------------------------------------------------ solvers
    def _infos(self, obs_sig: NDArray[np.float64], d: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
        obs_sig = np.maximum(obs_sig, self.sigma_floor_px)
        sa = np.hypot(obs_sig, self.calibration_sigma_px)
        sp = np.hypot(obs_sig if self.perp_sigma_px is None else np.full_like(obs_sig, self.perp_sigma_px),
                      self.calibration_sigma_px)
        return geo.information_matrices(np.broadcast_to(d, obs_sig.shape + (2,)), sa, sp), sa, sp

    def _solve_batch(self, method: str, ql, qr, xyl, xyr, infl, infr, X_seed):
        """Markers (B, M, 3) for a batch of observation sets; also the line conditioning (B,)."""
        rig = self.rig
        if method == "points":
            X = geo.triangulate_points(rig, ql, qr, xy_left=xyl, xy_right=xyr, info_left=infl, info_right=infr,
                                       n_iter=self.n_iter)
            return X, np.full(X.shape[0], np.nan), None
        nl = geo.fit_plane_normal(xyl)
        nr = geo.fit_plane_normal(xyr)
        P0, D, sin_a = geo.suture_line_3d(rig, nl, nr)
        s0 = np.sum((X_seed[None] - P0[:, None, :]) * D[:, None, :], axis=-1)
        s = geo.triangulate_on_line(rig, ql, qr, P0=P0, D=D, s0=s0, info_left=infl, info_right=infr,
                                    n_iter=self.n_iter)
        return P0[:, None, :] + s[..., None] * D[:, None, :], sin_a, D

    def _solution(self, method: str, ql, qr, xyl, xyr, dl, dr, sal, spl, sar, spr, infl, infr,
                  X_seed, Jl_xy, Jr_xy) -> _Solution | None:
        """Solve with ``method`` and propagate the chord's sigma (``J*_xy``: (M, 2, 2) d(xy)/d(q))."""
        rig = self.rig
        m = len(ql)
        # perturbation batch: for the points method only the outermost markers move the chord
        movers = [0, m - 1] if method == "points" else list(range(m))
        h = 1e-3
        nl_ = np.array([-dl[1], dl[0]])
        nr_ = np.array([-dr[1], dr[0]])
        pert = [(None, None, None, 0.0)]
        for i in movers:
            pert += [("l", i, dl, sal[i]), ("l", i, nl_, spl[i]), ("r", i, dr, sar[i]), ("r", i, nr_, spr[i])]
        B = len(pert)
        QL = np.repeat(ql[None], B, 0)
        QR = np.repeat(qr[None], B, 0)
        XYL = np.repeat(xyl[None], B, 0)
        XYR = np.repeat(xyr[None], B, 0)
        for b, (view, i, u, _) in enumerate(pert[1:], start=1):
            if view == "l":
                QL[b, i] += h * u
                XYL[b, i] += h * Jl_xy[i] @ u
            else:
                QR[b, i] += h * u
                XYR[b, i] += h * Jr_xy[i] @ u
        INFL = np.broadcast_to(infl, (B,) + infl.shape)
        INFR = np.broadcast_to(infr, (B,) + infr.shape)
        X, sin_a, D = self._solve_batch(method, QL, QR, XYL, XYR, INFL, INFR, X_seed)
        if not np.all(np.isfinite(X)):
            return None
        L = np.linalg.norm(X[:, -1] - X[:, 0], axis=-1)
        sig = np.array([p[3] for p in pert[1:]])
        var_L = float(np.sum(((L[1:] - L[0]) / h * sig) ** 2))
        X0 = X[0]
        # reprojection residual
        R_rl = rig.T_right_left[:3, :3]
        t_rl = rig.T_right_left[:3, 3]
        pl, _ = geo.project(rig.left, X0)
        pr, _ = geo.project(rig.right, X0 @ R_rl.T + t_rl)
        res = float(np.sqrt(np.mean(np.concatenate([np.sum((pl - ql) ** 2, -1), np.sum((pr - qr) ** 2, -1)]))))
        if D is None:
            c = X0 - X0.mean(0)
            direction = np.linalg.svd(c)[2][0]
        else:
            direction = D[0]
        return _Solution(method, X0, float(L[0]), math.sqrt(var_L), res, direction, float(sin_a[0]))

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
            if epochs[0] != self._epochs[0] and (self._n_ref or self._given_span is not None):
                # the reference is keyed by left identities: collect it again (a given length is kept)
                self._clear_reference()
                note = "left tracker re-acquired the markers: reference restarted"
                log.info("left tracker epoch %d -> %d: %s", self._epochs[0], epochs[0], note)
        self._epochs = epochs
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
        if np.any(~(sig_l > 0)) or np.any(~(sig_r > 0)):
            raise InputError("sigma_px must be finite and > 0 for every marker")
        if len(ql_all) < 2 or len(qr_all) < 2:
            return StereoMeasurement("lost", f"fewer than 2 markers (left {len(ql_all)}, right {len(qr_all)})", t_s)

        xyl_all = geo.unproject_xy(self.rig.left, ql_all)
        xyr_all = geo.unproject_xy(self.rig.right, qr_all)
        corr = match_markers(self.rig, xyl_all, xyr_all, sig_l, sig_r, n_sigma=self.epipolar_n_sigma,
                             floor_px=self.epipolar_floor_px, prior_pairs=self._prior_pairs,
                             ids_left=ids_l, ids_right=ids_r)
        if corr.status != "ok":
            return StereoMeasurement("mismatch", corr.reason, t_s)
        il, ir = corr.idx_left, corr.idx_right
        ql, qr = ql_all[il], qr_all[ir]
        xyl, xyr = xyl_all[il], xyr_all[ir]
        ids = ids_l[il]
        dl = _direction(obs_left, ql)
        dr = _direction(obs_right, qr)  # right markers are in left order now
        if corr.reversed:
            dr = _direction(None, qr)
        infl, sal, spl = self._infos(sig_l[il], dl)
        infr, sar, spr = self._infos(sig_r[ir], dr)
        # Jacobians d(xy)/d(q) for first-order undistortion of perturbations
        one = np.ones((len(xyl), 1))
        jl = np.linalg.inv(geo.project(self.rig.left, np.concatenate([xyl, one], 1))[1][..., :2])
        jr = np.linalg.inv(geo.project(self.rig.right, np.concatenate([xyr, one], 1))[1][..., :2])

        sol_pts = self._solution("points", ql, qr, xyl, xyr, dl, dr, sal, spl, sar, spr, infl, infr, None, jl, jr)
        if sol_pts is None:
            return StereoMeasurement("mismatch", "markers do not triangulate in front of both cameras", t_s)
        sol = sol_pts
        if self.method in ("auto", "line") and len(ql) >= 2:
            nl = geo.fit_plane_normal(xyl)
            nr = geo.fit_plane_normal(xyr)
            _, _, sin_a = geo.suture_line_3d(self.rig, nl, nr)
            if float(sin_a) > self.min_line_sin:
                sol_line = self._solution("line", ql, qr, xyl, xyr, dl, dr, sal, spl, sar, spr, infl, infr,
                                          sol_pts.X, jl, jr)
                if sol_line is not None and (self.method == "line" or sol_line.length_sigma_mm < sol_pts.length_sigma_mm):
                    sol = sol_line
            elif self.method == "line":
                log.debug("line method ill-conditioned (sin %.3g); using points", float(sin_a))
        self._prior_pairs = {(int(a), int(b)) for a, b in zip(ids, ids_r[ir])}

        X = sol.X
        seg = np.linalg.norm(np.diff(X, axis=0), axis=-1)
        poly = float(np.sum(seg))
        angle = math.degrees(math.asin(min(1.0, abs(float(sol.direction[2])))))
        common = dict(t_s=t_s, length_mm=sol.length_mm, angle_deg=angle, markers_mm=X, markers_px_left=ql,
                      markers_px_right=qr, residual_px=sol.residual_px, method=sol.method, marker_ids=ids,
                      polyline_length_mm=poly, segment_lengths_mm=seg, line_sin_angle=sol.sin_angle,
                      length_sigma_mm=sol.length_sigma_mm)
        reason = "; ".join(r for r in (note, corr.reason) if r)

        # reference collection (tare frames; also the visible-strain references)
        collecting = self._n_ref < self.tare_frames
        if collecting:
            self._accumulate(ids, X, ql, qr)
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
            vis_l = float(np.linalg.norm(ql[-1] - ql[0]) / self._ref(self._ref_l, key) - 1.0)
            vis_r = float(np.linalg.norm(qr[-1] - qr[0]) / self._ref(self._ref_r, key) - 1.0)
        common.update(visible_strain_left=vis_l, visible_strain_right=vis_r)
        if collecting and not self._use_given:
            return StereoMeasurement("tare", "; ".join(r for r in (f"collecting reference {self._n_ref}/"
                                                                   f"{self.tare_frames}", note) if r), **common)

        L0, n0 = self._ref_length(key)
        if L0 is None:
            return StereoMeasurement("lost", f"outermost markers (ids {key[0]}, {key[1]}) are not in the tare "
                                     "reference; re-tare", **common)
        common["reference_length_mm"] = L0
        strain = sol.length_mm / L0 - 1.0
        var_L0 = sol.length_sigma_mm ** 2 / n0 if n0 else 0.0
        sigma = math.sqrt(sol.length_sigma_mm ** 2 + (sol.length_mm / L0) ** 2 * var_L0) / L0
        if not sigma <= self.max_sigma_strain:
            return StereoMeasurement("lost", f"strain too uncertain (sigma {sigma:.4g} > {self.max_sigma_strain:.4g})",
                                     **common)
        seg_strains = []
        for a, b, s in zip(ids[:-1], ids[1:], seg):
            r, _ = self._ref_length((int(a), int(b)))
            seg_strains.append(None if r is None else float(s / r - 1.0))
        if self.segment_gate_n_sigma is not None and len(seg_strains) >= 2 and None not in seg_strains:
            refs = np.array([self._ref_length((int(a), int(b)))[0] for a, b in zip(ids[:-1], ids[1:])])
            # a segment between two markers each ~sigma_L/sqrt(2) along the line: sigma_seg ~ sigma_L / L_seg
            sig_seg = math.sqrt(2.0) * sol.length_sigma_mm / refs
            dev = np.abs(np.array(seg_strains) - float(np.median(seg_strains)))
            worst = int(np.argmax(dev / sig_seg))
            if dev[worst] > self.segment_gate_n_sigma * sig_seg[worst]:
                return StereoMeasurement("mismatch", f"segment strains inconsistent: segment {worst} (ids "
                                         f"{int(ids[worst])}-{int(ids[worst + 1])}) differs from the median by "
                                         f"{dev[worst]:.4f} (> {self.segment_gate_n_sigma:g} sigma): a marker "
                                         "mislocalised in one view?", **common)
        return StereoMeasurement("ok", reason, strain=float(strain), strain_sigma=float(sigma),
                                 segment_strains=tuple(seg_strains), **common)
