"""Writing a synthetic scenario to disk: video (side-by-side or one per camera, or PNG sequences), the rig's
camera models, the scenario parameters and the ground truth as JSONL (one object per frame)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from mono_core.errors import InputError

from .render import frame_truth, render_view
from .scene import Scenario

log = logging.getLogger(__name__)

_CODECS = {"FFV1": ".avi", "MJPG": ".avi", "mp4v": ".mp4", "XVID": ".avi"}


def _writer(path: Path, codec: str, fps: float, size: tuple[int, int],
            jpeg_quality: int | None = None) -> cv2.VideoWriter:
    if jpeg_quality is not None:
        if codec != "MJPG":
            raise InputError(f"a JPEG quality needs the MJPG codec, not {codec}")
        vw = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*codec), fps, size)
        if vw.isOpened() and not vw.set(cv2.VIDEOWRITER_PROP_QUALITY, float(jpeg_quality)):
            vw.release()
            raise InputError(f"the MJPG writer for {path} does not accept a quality")
    else:
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size)
    if not vw.isOpened():
        raise InputError(f"cannot open a {codec} video writer for {path}")
    return vw


def write_scenario(sc: Scenario, out_dir: str | Path, *, layout: str = "sbs", codec: str = "FFV1",
                   frames: range | None = None, views: tuple[str, ...] = ("left", "right"),
                   jpeg_quality: int | None = None) -> dict[str, Path]:
    """Render ``sc`` to ``out_dir``.

    Parameters
    ----------
    layout : {"sbs", "pair", "png"}
        ``sbs``: one side-by-side video (left | right); ``pair``: ``left<ext>`` and ``right<ext>``;
        ``png``: ``left/000000.png ...`` and ``right/...``.
    codec : {"FFV1", "MJPG", "mp4v", "XVID"}
        FFV1 is lossless (use it for measurements); MJPG is lossy but universal.
    frames : range, optional
        Which frames (default all).
    views : tuple of str
        ``("left",)`` for a mono recording (with layout ``pair`` or ``png``).
    jpeg_quality : int, optional
        MJPG only: the JPEG quality (1-100), written with OpenCV's own MJPEG writer (its FFmpeg backend
        ignores the quality). Default: the backend's default.

    Returns
    -------
    dict of Path
        ``"video"`` (sbs) or ``"left"``/``"right"`` (videos or PNG folders), ``"truth"`` (JSONL),
        ``"rig"`` (folder with the true camera models), ``"scene"`` (JSON of the parameters).
    """
    if layout not in ("sbs", "pair", "png"):
        raise InputError(f"layout must be sbs, pair or png, got {layout!r}")
    if codec not in _CODECS:
        raise InputError(f"codec must be one of {', '.join(_CODECS)}, got {codec!r}")
    if layout == "sbs" and tuple(views) != ("left", "right"):
        raise InputError("layout 'sbs' needs both views")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = frames if frames is not None else range(sc.n_frames)
    paths: dict[str, Path] = {"truth": out / "truth.jsonl", "rig": out / "rig", "scene": out / "scene.json"}
    sc.rig.write_cameramodels(paths["rig"])
    spec = sc.spec
    paths["scene"].write_text(json.dumps({
        "schema": "suture_strain/scene/v1", "preset": sc.name, "fps": sc.fps, "n_frames": len(frames),
        "n_markers": spec.n_markers, "spacing_mm": spec.spacing_mm, "marker_length_mm": spec.marker_length_mm,
        "diameter_mm": spec.diameter_mm, "noise_grey": sc.noise_grey, "blur_sigma_px": sc.blur_sigma_px,
        "flicker": sc.flicker, "seed": sc.seed, "baseline_mm": sc.rig.baseline_mm,
        "reference_length_mm": spec.spacing_mm * (spec.n_markers - 1),
        "look": None if sc.look is None else sc.look.to_dict(),
        "condition": None if sc.condition is None else sc.condition.describe(),
        "jpeg_quality": jpeg_quality,
    }, indent=1))
    W, H = sc.rig.left.width_px, sc.rig.left.height_px
    ext = _CODECS[codec]
    writers: dict[str, cv2.VideoWriter] = {}
    try:
        if layout == "sbs":
            paths["video"] = out / f"sbs{ext}"
            writers["sbs"] = _writer(paths["video"], codec, sc.fps, (2 * W, H), jpeg_quality)
        elif layout == "pair":
            for v in views:
                paths[v] = out / f"{v}{ext}"
                writers[v] = _writer(paths[v], codec, sc.fps, (W, H), jpeg_quality)
        else:
            for v in views:
                paths[v] = out / v
                paths[v].mkdir(exist_ok=True)
        with open(paths["truth"], "w") as truth:
            for k, i in enumerate(frames):
                imgs = {v: render_view(sc, i, v) for v in views}
                if layout == "sbs":
                    writers["sbs"].write(np.hstack([imgs["left"], imgs["right"]]))
                elif layout == "pair":
                    for v in views:
                        writers[v].write(imgs[v])
                else:
                    for v in views:
                        cv2.imwrite(str(paths[v] / f"{k:06d}.png"), imgs[v])
                rec = frame_truth(sc, i).to_dict()
                rec["frame"] = k  # index in the written source
                rec["scenario_frame"] = i
                truth.write(json.dumps(rec) + "\n")
                if k and k % 100 == 0:
                    log.info("rendered %d/%d frames", k, len(frames))
    finally:
        for w in writers.values():
            w.release()
    return paths
