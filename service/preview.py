"""A reduced JPEG preview of the left view with the tracked line and numbered markers, made off the frame loop.

``serve --preview-hz R`` publishes it on ``<prefix>/preview`` (payload: the JPEG bytes, encoding
``image/jpeg``; attachment: the metadata below as UTF-8 JSON) and hands it to the MCAP/Foxglove
recorder. The frame loop only calls :meth:`PreviewEncoder.offer`, which takes a reference to the
frame and returns at once: drawing, resizing and encoding run on the encoder's own thread, and a
frame offered while the previous one is still being encoded is skipped (counted), so a slow encoder
lowers the preview rate, never the frame rate.

Metadata (schema ``suture_strain/preview/v1``): ``frame``, ``t_s``, ``seq`` (of the strain sample of
that frame), ``t_capture_ns``, ``status``, ``width_px``, ``height_px`` (of the JPEG), ``scale`` (JPEG px
per source px), ``markers_px`` (``[[x, y], ...]`` in JPEG pixels, same order and numbering 1..N as
drawn; pixel (0, 0) is the centre of the top-left pixel, ``docs/conventions.md``).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.outputs import _draw_view

log = logging.getLogger(__name__)

PREVIEW_SCHEMA = "suture_strain/preview/v1"
#: Width of the preview JPEG (px); the height keeps the aspect ratio.
DEFAULT_PREVIEW_WIDTH_PX = 640
DEFAULT_JPEG_QUALITY = 80

#: Sink of a preview: ``(jpeg bytes, metadata)``.
PreviewSink = Callable[[bytes, dict[str, Any]], None]


class PreviewError(Exception):
    """A frame could not be turned into a preview JPEG."""


def render_preview(left: NDArray[np.uint8], markers_px: Sequence[Sequence[float]] | None, *, status: str,
                   width_px: int = DEFAULT_PREVIEW_WIDTH_PX,
                   quality: int = DEFAULT_JPEG_QUALITY) -> tuple[bytes, float, list[list[float]], tuple[int, int]]:
    """Reduce the left view, draw the line and numbered markers, encode as JPEG.

    Parameters
    ----------
    left : (H, W, 3) or (H, W) uint8
        The left view (BGR or grey).
    markers_px : (N, 2) sequence of float, optional
        Markers in the left view's pixels, ordered along the suture.
    status : str
        The record's status: the line is green when ``ok``, amber otherwise.
    width_px : int
        Width of the preview (px); never enlarged.
    quality : int
        JPEG quality (1-100).

    Returns
    -------
    jpeg : bytes
    scale : float
        Preview px per source px.
    markers_preview_px : list of [x, y]
        The markers in preview pixels.
    size_px : (int, int)
        Width and height of the preview (px).

    Raises
    ------
    PreviewError
        When the image is not an 8-bit grey or BGR image, or OpenCV cannot encode it.
    """
    img = np.asarray(left)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)) \
            or img.shape[0] < 1 or img.shape[1] < 1:
        raise PreviewError(f"expected an 8-bit grey or BGR image, got shape {img.shape} dtype {img.dtype}")
    if img.ndim == 2 or img.shape[2] == 1:
        img = cv2.cvtColor(img.reshape(img.shape[:2]), cv2.COLOR_GRAY2BGR)
    scale = min(1.0, width_px / img.shape[1])
    if scale < 1.0:
        size = (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    # pixel centres: x_small + 0.5 = scale * (x + 0.5)
    q = [[scale * (x + 0.5) - 0.5, scale * (y + 0.5) - 0.5] for x, y in (markers_px or ())]
    img = _draw_view(img, q, (0, 200, 0) if status == "ok" else (0, 170, 255))
    try:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    except cv2.error as exc:
        raise PreviewError(f"OpenCV cannot encode the preview: {exc}") from None
    if not ok:
        raise PreviewError("OpenCV cannot encode the preview (imencode returned false)")
    return buf.tobytes(), scale, q, (int(img.shape[1]), int(img.shape[0]))


class PreviewEncoder:
    """Makes previews at most ``rate_hz`` times a second on its own thread; never blocks the caller.

    Parameters
    ----------
    rate_hz : float
        Maximum preview rate (previews/s).
    sinks : sequence of callable
        Each gets ``(jpeg, metadata)`` (see the module docstring) on the encoder thread; a sink that
        raises is logged and the others still get the preview.
    on_error : callable, optional
        ``(reason: str) -> None``, called (on the encoder thread) on the first failed preview and on
        the first one after a successful preview (not for every frame of a run of failures).
    width_px, quality : int
        See :func:`render_preview`.
    """

    def __init__(self, rate_hz: float, sinks: Sequence[PreviewSink], *,
                 on_error: Callable[[str], None] | None = None,
                 width_px: int = DEFAULT_PREVIEW_WIDTH_PX, quality: int = DEFAULT_JPEG_QUALITY) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz!r}")
        self.period_s = 1.0 / float(rate_hz)
        self._sinks = list(sinks)
        self._on_error = on_error
        self._width_px, self._quality = int(width_px), int(quality)
        self._cond = threading.Condition()
        self._job: tuple[Any, dict[str, Any]] | None = None
        self._busy = False
        self._closed = False
        self._next_due = 0.0
        self._failing = False
        self.made = self.skipped_busy = self.failed = 0
        self._thread = threading.Thread(target=self._run, name="preview-encoder", daemon=True)
        self._thread.start()

    def offer(self, left: Any, record: Mapping[str, Any], *, seq: int | None, t_capture_ns: int | None) -> bool:
        """Offer a frame's left view and its record; returns whether it was taken (never blocks).

        Parameters
        ----------
        left : (H, W, 3) uint8
            The left view; only a reference is kept (the frame loop does not reuse frame buffers).
        record : mapping
            The ``suture_strain/v1`` record of the frame (``markers_px_left`` or ``markers_px``).
        seq, t_capture_ns : int, optional
            The sample's ``seq`` and capture time (ns), copied into the metadata.
        """
        now = time.monotonic()
        if now < self._next_due or left is None:
            return False
        with self._cond:
            if self._closed:
                return False
            if self._busy or self._job is not None:
                self.skipped_busy += 1
                return False
            meta = {"schema": PREVIEW_SCHEMA, "frame": record.get("frame"), "t_s": record.get("t_s"), "seq": seq,
                    "t_capture_ns": t_capture_ns, "status": record.get("status")}
            markers = record.get("markers_px_left") or record.get("markers_px")
            self._job = (left, {**meta, "_markers": markers})
            self._next_due = now + self.period_s
            self._cond.notify()
        return True

    def close(self, timeout_s: float = 2.0) -> None:
        """Finish the preview being made (up to ``timeout_s``) and stop the thread. Idempotent."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._job is None:
                    return
                (left, meta), self._job = self._job, None
                self._busy = True
            try:
                self._make(left, meta)
            finally:
                with self._cond:
                    self._busy = False

    def _make(self, left: Any, meta: dict[str, Any]) -> None:
        markers = meta.pop("_markers")
        try:
            jpeg, scale, q, size = render_preview(left, markers, status=str(meta.get("status")),
                                            width_px=self._width_px, quality=self._quality)
        except PreviewError as exc:
            self.failed += 1
            reason = f"frame {meta.get('frame')}: {exc}"
            if not self._failing:
                self._failing = True
                log.warning("preview: %s", reason)
                if self._on_error is not None:
                    try:
                        self._on_error(reason)
                    except Exception:  # noqa: BLE001 - the encoder outlives a failing reporter
                        log.exception("preview error callback raised")
            return
        self._failing = False
        meta.update(width_px=size[0], height_px=size[1], scale=scale,
                    markers_px=[[round(x, 2), round(y, 2)] for x, y in q])
        self.made += 1
        for sink in self._sinks:
            try:
                sink(jpeg, dict(meta))
            except Exception:  # noqa: BLE001 - one failing sink must not stop the others
                log.exception("preview sink %r failed", sink)


def encode_meta(meta: Mapping[str, Any]) -> bytes:
    """The metadata as compact UTF-8 JSON (the Zenoh attachment)."""
    return json.dumps(meta, separators=(",", ":")).encode("utf-8")
