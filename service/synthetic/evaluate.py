"""Run the production measurement on a rendered condition and score it against the ground truth (issue 10).

:func:`run_condition` renders a scenario (a condition of :mod:`service.synthetic.conditions`, ``"random"``: a
``Look.random(seed)`` on ``oblique``, or an existing preset), feeds its frames in memory to the same
:class:`service.pipeline.Pipeline` that ``measure --rig`` builds (the rig loaded with :meth:`stereo.rig.Rig.load`
from the true camera models the renderer writes, ``tare_frames`` 10 as ``measure``'s default), and returns a
:class:`ConditionResult`. For ``compress`` the side-by-side frames go through a real MJPG encode
(OpenCV's MJPEG writer at the condition's quality) and are read back with :func:`service.sources.open_source`,
as ``measure --sbs`` would read them. :func:`check_goals` lists the goals of issue 10 that a result misses.

Definitions
-----------
- frames after the tare: from the first frame whose record carries a reference length (the tare done) on;
- coverage: ok / frames after the tare;
- error: measured strain - true strain over the ok frames after the tare; RMSE, max |error|;
- ``wrong_ok``: ok frames with |error| > 0.2 % strain (:data:`WRONG_STRAIN`);
- within 2 sigma / beyond 4 sigma: fractions of the ok frames with |error| < 2 / > 4 ``strain_sigma``;
- minimum detectable strain (MDS): 3 x the pooled standard deviation of the ok strains within holds (runs of
  >= 10 frames of constant true strain, each hold's mean removed), as ``bench/bench_stereo.py``;
- ``visible3_ok``: among the frames after the tare with >= 3 markers visible in both views (geometric truth),
  the fraction that are ok.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .camera import SyntheticRig
from .conditions import CONDITION_NAMES, DEGRADED, PARTIAL_VISIBILITY, condition_scenario
from .look import Look
from .render import frame_truth, render_view
from .scene import PRESET_NAMES, Scenario, preset

__all__ = ["ConditionResult", "GOALS", "WRONG_STRAIN", "check_goals", "make_scenario", "run_condition",
           "scaled_rig"]

log = logging.getLogger(__name__)

#: an ok frame off by more than this (a fraction: 0.2 % strain) is a wrong number presented as right
WRONG_STRAIN = 0.002

#: the goals of issue 10 (fractions)
GOALS = {
    "within2_lo": 0.90, "within2_hi": 0.98, "rmse": 0.0003, "rmse_bar": 0.0005, "mds": 0.001,
    "beyond4": 0.005, "coverage_full": 0.97, "coverage_degraded": 0.90,
}


@dataclass
class ConditionResult:
    """What :func:`run_condition` measured (strains are fractions).

    Attributes
    ----------
    name : str
        The condition, ``"random"`` or the preset.
    seed, scale : int, float
    look : str
        The look's one-line description.
    condition : str
        The condition's description.
    frames : int
    tare_end : int or None
        First frame after the tare (None: the tare never completed).
    coverage : float
        ok / frames after the tare (0 when the tare never completed).
    rmse, max_error : float
        Over the ok frames after the tare (NaN without any).
    wrong_ok : int
    within_2sigma, beyond_4sigma : float
    mds : float
    visible3_frames : int
        Frames after the tare with >= 3 markers visible in both views.
    visible3_ok : float
        The fraction of those that are ok (NaN if none).
    counts : dict of str to int
        Records per status (all frames).
    processing_fps : float
        Frames per second of the pipeline alone (tracking + stereo).
    render_s : float
        Rendering time, s.
    status, reason : list of str
    strain, truth, sigma : (frames,) float arrays (NaN where no strain)
    n_visible_both : (frames,) int array
    """

    name: str
    seed: int
    scale: float
    look: str
    condition: str
    frames: int
    tare_end: int | None
    coverage: float
    rmse: float
    max_error: float
    wrong_ok: int
    within_2sigma: float
    beyond_4sigma: float
    mds: float
    visible3_frames: int
    visible3_ok: float
    counts: dict[str, int]
    processing_fps: float
    render_s: float
    status: list[str] = field(repr=False)
    reason: list[str] = field(repr=False)
    strain: NDArray[np.float64] = field(repr=False)
    truth: NDArray[np.float64] = field(repr=False)
    sigma: NDArray[np.float64] = field(repr=False)
    n_visible_both: NDArray[np.int64] = field(repr=False)

    @property
    def family(self) -> str:
        """``"partial"`` (occlusion, leave_view), ``"degraded"`` (blur, glare, ...) or ``"full"``."""
        return "partial" if self.name in PARTIAL_VISIBILITY else "degraded" if self.name in DEGRADED else "full"

    def summary(self) -> dict[str, Any]:
        """The scalar figures (JSON-ready)."""
        keys = ("name", "seed", "scale", "look", "condition", "frames", "tare_end", "coverage", "rmse", "max_error",
                "wrong_ok", "within_2sigma", "beyond_4sigma", "mds", "visible3_frames", "visible3_ok", "counts",
                "processing_fps", "render_s")
        return {k: getattr(self, k) for k in keys}


def scaled_rig(scale: float = 1.0) -> SyntheticRig:
    """``SyntheticRig.endoscope()`` at ``scale`` of its size (image and focal length; the same geometry in mm)."""
    if not 0.1 <= scale <= 2.0:
        raise InputError(f"scale must be within 0.1..2, got {scale}")
    if scale == 1.0:
        return SyntheticRig.endoscope()
    w, h = int(round(1280 * scale / 2)) * 2, int(round(1024 * scale / 2)) * 2
    return SyntheticRig.endoscope(width_px=w, height_px=h, f_px=1100.0 * scale)


def make_scenario(name: str, *, seed: int = 0, n_frames: int | None = None, scale: float = 1.0,
                  look: Look | None = None) -> Scenario:
    """The scenario of :func:`run_condition` (see there)."""
    rig = scaled_rig(scale)
    if name in CONDITION_NAMES:
        return condition_scenario(name, seed=seed, n_frames=n_frames, rig=rig, look=look)
    if name in ("random", "random_rigid"):
        return preset("oblique" if name == "random" else "rigid", rig=rig, n_frames=n_frames, seed=seed,
                      look=look or Look.random(seed))
    if name in PRESET_NAMES:
        return preset(name, rig=rig, n_frames=n_frames, seed=seed, look=look)
    raise InputError(f"unknown condition {name!r}; choose one of {', '.join(CONDITION_NAMES)}, random, random_rigid, "
                     f"{', '.join(PRESET_NAMES)}")


def _frames(sc: Scenario, render_time: list[float]):
    from service.sources import Frame

    for i in range(sc.n_frames):
        t0 = time.perf_counter()
        left, right = render_view(sc, i, "left"), render_view(sc, i, "right")
        render_time[0] += time.perf_counter() - t0
        yield Frame(index=i, t_s=sc.t_s(i), t_capture_ns=0, left=left, right=right)


def encode_mjpg(sc: Scenario, path: str | Path, quality: int) -> Path:
    """Write ``sc`` as a side-by-side MJPG AVI of JPEG ``quality`` (OpenCV's own MJPEG writer, which honours
    the quality; the FFmpeg backend ignores it). Returns the path."""
    from .writer import _writer

    W, H = sc.rig.left.width_px, sc.rig.left.height_px
    path = Path(path)
    vw = _writer(path, "MJPG", sc.fps, (2 * W, H), quality)
    try:
        for i in range(sc.n_frames):
            vw.write(np.hstack([render_view(sc, i, "left"), render_view(sc, i, "right")]))
    finally:
        vw.release()
    return path


def holds(true_strain: NDArray[np.float64], min_len: int = 10) -> list[NDArray[np.intp]]:
    """Index arrays of the runs of constant true strain (>= ``min_len`` frames): the holds of the minimum
    detectable strain (also ``bench/bench_stereo.py``'s)."""
    runs, start = [], 0
    for i in range(1, len(true_strain) + 1):
        if i == len(true_strain) or abs(true_strain[i] - true_strain[start]) > 1e-12:
            if i - start >= min_len:
                runs.append(np.arange(start, i))
            start = i
    return runs


def run_condition(name: str, *, seed: int = 0, n_frames: int | None = None, scale: float = 1.0,
                  look: Look | None = None, tare_frames: int = 10,
                  max_strain_sigma: float | None = None) -> ConditionResult:
    """Render condition ``name``, measure it with the production pipeline, score it.

    Parameters
    ----------
    name : str
        A condition (:data:`~service.synthetic.conditions.CONDITION_NAMES`), ``"random"`` (``Look.random(seed)``
        on ``oblique``), ``"random_rigid"`` (on ``rigid``: zero strain under rigid motion) or a preset
        (``oblique``, ``rigid``, ``paper``, ``still``; stereo).
    seed : int
        The scene's (and the condition's, and the random look's) seed.
    n_frames : int, optional
        Default: the scenario's own (421 for the conditions).
    scale : float
        Image size relative to the 1280x1024 rig (the geometry in mm is the same): 0.5 for fast tests.
    look : Look, optional
        A look for the condition or preset (default: the default look; ``random``: ``Look.random(seed)``).
    tare_frames : int
        As ``measure --tare-frames``.
    max_strain_sigma : float, optional
        As ``measure --max-strain-sigma`` (a fraction; default: the production bound,
        :data:`stereo.estimator.MAX_SIGMA_STRAIN`).
    """
    from service.pipeline import Pipeline
    from stereo.rig import Rig

    sc = make_scenario(name, seed=seed, n_frames=n_frames, scale=scale, look=look)
    render_time = [0.0]
    records = []
    with tempfile.TemporaryDirectory(prefix="suture-cond-") as tmp:
        sc.rig.write_cameramodels(Path(tmp) / "rig")
        rig = Rig.load(Path(tmp) / "rig")
        pipe = Pipeline(rig=rig, tare_frames=tare_frames, max_strain_sigma=max_strain_sigma)
        quality = getattr(sc.condition, "jpeg_quality", None)
        if quality is not None:
            from service.sources import open_source

            t0 = time.perf_counter()
            video = encode_mjpg(sc, Path(tmp) / "sbs.avi", quality)
            render_time[0] += time.perf_counter() - t0
            with open_source(sbs=str(video), fps=sc.fps) as src:
                for fr in src:
                    records.append(pipe.process(fr))
        else:
            for fr in _frames(sc, render_time):
                records.append(pipe.process(fr))
    if len(records) != sc.n_frames:
        raise RuntimeError(f"{name}: {len(records)} records for {sc.n_frames} frames")
    truths = [frame_truth(sc, i) for i in range(sc.n_frames)]
    return _score(name, seed, scale, sc, records, truths, pipe.summary().processing_fps, render_time[0])


def _score(name: str, seed: int, scale: float, sc: Scenario, records: list, truths: list,
           processing_fps: float, render_s: float) -> ConditionResult:
    n = len(records)
    tared = [i for i, r in enumerate(records) if r.reference_length_mm is not None]
    tare_end = tared[0] if tared else None
    after = np.zeros(n, dtype=bool)
    if tare_end is not None:
        after[tare_end:] = True
    status = [r.status for r in records]
    return _score_arrays(
        name, seed=seed, scale=scale, look=(sc.look.describe() if sc.look is not None else "default look"),
        condition=(sc.condition.describe() if sc.condition is not None else "none"),
        status=status, reason=[r.reason or "" for r in records],
        strain=np.array([np.nan if r.strain is None else r.strain for r in records], dtype=np.float64),
        sigma=np.array([np.nan if r.strain_sigma is None else r.strain_sigma for r in records], dtype=np.float64),
        truth=np.array([t.strain for t in truths], dtype=np.float64),
        n_visible_both=np.array([t.n_visible_both for t in truths], dtype=np.int64), after=after,
        run_id=np.zeros(n, dtype=np.int64), processing_fps=processing_fps, render_s=render_s, tare_end=tare_end,
        counts=dict(Counter(status)))


def _score_arrays(name: str, *, seed: int, scale: float, look: str, condition: str, status: list[str],
                  reason: list[str], strain: NDArray[np.float64], sigma: NDArray[np.float64],
                  truth: NDArray[np.float64], n_visible_both: NDArray[np.int64], after: NDArray[np.bool_],
                  run_id: NDArray[np.int64], processing_fps: float, render_s: float, tare_end: int | None,
                  counts: dict[str, int]) -> ConditionResult:
    """The figures of per-frame arrays (one run, or several concatenated: ``run_id`` keeps holds apart)."""
    n = len(status)
    ok = np.array([s == "ok" for s in status], dtype=bool) & after & np.isfinite(strain)
    err = strain[ok] - truth[ok]
    sig = sigma[ok]
    nan = float("nan")
    if err.size:
        rmse, mx = float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(err)))
        within = float(np.mean(np.abs(err) < 2 * sig))
        beyond = float(np.mean(np.abs(err) > 4 * sig))
    else:
        rmse = mx = within = beyond = nan
    meas = np.where(ok, strain, np.nan)
    var, dof = 0.0, 0
    for rid in np.unique(run_id):
        idx = np.flatnonzero(run_id == rid)
        for h in holds(truth[idx]):
            v = meas[idx[h]]
            v = v[np.isfinite(v)]
            if v.size >= 5:
                var += float(np.sum((v - v.mean()) ** 2))
                dof += v.size - 1
    mds = 3.0 * math.sqrt(var / dof) if dof else nan
    v3 = after & (n_visible_both >= 3)
    return ConditionResult(
        name=name, seed=seed, scale=scale, look=look, condition=condition, frames=n, tare_end=tare_end,
        coverage=float(ok.sum() / after.sum()) if after.any() else 0.0, rmse=rmse, max_error=mx,
        wrong_ok=int(np.count_nonzero(np.abs(err) > WRONG_STRAIN)), within_2sigma=within, beyond_4sigma=beyond,
        mds=mds, visible3_frames=int(v3.sum()), visible3_ok=float(ok[v3].mean()) if v3.any() else nan,
        counts=counts, processing_fps=processing_fps, render_s=render_s, status=list(status), reason=list(reason),
        strain=strain, truth=truth, sigma=sigma, n_visible_both=n_visible_both)


def check_goals(result: ConditionResult) -> list[str]:
    """The goals of issue 10 that ``result`` misses (empty: all met), one sentence each (strain in %).

    Every row: ``wrong_ok`` = 0; within 2 sigma 90-98 %; beyond 4 sigma < 0.5 %; RMSE <= 0.03 % (the bar:
    0.05 %); minimum detectable strain <= 0.1 %. Coverage: >= 97 % for fully visible scenes (presets and the
    random family), >= 90 % under blur, defocus, glare, exposure, smoke and compression; under occlusion and
    leave_view every frame (after the tare) with >= 3 markers visible in both views is ok.
    """
    g = GOALS
    out = []
    r = result
    if r.tare_end is None:
        return ["the tare never completed: nothing measured"]
    if not np.isfinite(r.rmse):
        out.append("no ok frame after the tare")
        return out
    if r.wrong_ok:
        out.append(f"wrong_ok {r.wrong_ok}: ok frames off by > {100 * WRONG_STRAIN:.1f} % strain "
                   f"(max error {100 * r.max_error:.3f} %)")
    if not g["within2_lo"] <= r.within_2sigma <= g["within2_hi"]:
        out.append(f"within 2 sigma {100 * r.within_2sigma:.1f} % (goal 90-98 %)")
    if r.beyond_4sigma >= g["beyond4"]:
        out.append(f"beyond 4 sigma {100 * r.beyond_4sigma:.2f} % (goal < 0.5 %)")
    if r.rmse > g["rmse"]:
        bar = "within" if r.rmse <= g["rmse_bar"] else "beyond"
        out.append(f"RMSE {100 * r.rmse:.4f} % > 0.03 % ({bar} the 0.05 % bar)")
    if not (np.isfinite(r.mds) and r.mds <= g["mds"]):
        out.append(f"minimum detectable strain {100 * r.mds:.3f} % > 0.1 %" if np.isfinite(r.mds)
                   else "minimum detectable strain unknown (no hold with >= 5 ok frames)")
    if r.family == "partial":
        if not (r.visible3_frames and r.visible3_ok == 1.0):
            missed = int(round((1 - r.visible3_ok) * r.visible3_frames)) if r.visible3_frames else 0
            out.append(f"{missed} of {r.visible3_frames} frames with >= 3 markers visible in both views not ok")
    else:
        goal = g["coverage_degraded"] if r.family == "degraded" else g["coverage_full"]
        if r.coverage < goal:
            out.append(f"coverage {100 * r.coverage:.1f} % < {100 * goal:.0f} %")
    return out
