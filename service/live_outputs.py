"""What ``serve`` adds besides the strain samples: previews (``--preview-hz``), MCAP (``--mcap``), Foxglove.

:class:`ServeExtras` hangs off the frame loop by one call per frame, :meth:`ServeExtras.on_record`,
which only queues (the MCAP writer and the preview encoder have threads of their own) and never raises:
neither a recording nor a preview can slow or stop the measurement.

- ``--preview-hz R``: a reduced JPEG of the left view with the line and numbered markers
  (:mod:`service.preview`) on ``<prefix>/preview`` at most R times a second (payload JPEG, encoding
  ``image/jpeg``, attachment the metadata as JSON; congestion control DROP: a slow subscriber loses
  previews, never delays anything). A frame that cannot be encoded is a ``preview_error`` status event.
- ``--mcap FILE.mcap`` / ``--foxglove-port P``: every record, the status events exactly as published
  (a subscriber of ``<prefix>/status`` in the service's own session) and the previews with their
  markers as annotations (:mod:`service.mcap_out`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from service.mcap_out import LiveRecorder
from service.preview import PreviewEncoder, encode_meta

log = logging.getLogger(__name__)

#: Seconds :meth:`ServeExtras.close` waits for the ``stopped`` event to reach the recording.
STATUS_DRAIN_TIMEOUT_S = 2.0


class ServeExtras:
    """Previews, MCAP recording and the Foxglove server of one ``serve`` run.

    Parameters
    ----------
    session : zenoh.Session
        The service's open session.
    key_prefix : str
        The rig's key prefix (``suture_strain/<rig>/v1``).
    rig_id : str
        The rig name (MCAP topics ``/suture_strain/<rig>/...``).
    status : callable
        ``status(event, **fields)`` of the service's publisher (for ``preview_error``).
    preview_hz : float, optional
    mcap_path : str, optional
    foxglove_port : int, optional
    foxglove_host : str

    Raises
    ------
    InputError
        When the MCAP file cannot be created or the Foxglove port is taken.
    """

    def __init__(self, session: zenoh.Session, key_prefix: str, *, rig_id: str,
                 status: Callable[..., None], preview_hz: float | None = None, mcap_path: str | None = None,
                 foxglove_port: int | None = None, foxglove_host: str = "127.0.0.1") -> None:
        self.rig_id = rig_id
        self._status = status
        self._warned = False
        self._stopped_seen = threading.Event()
        self.recorder: LiveRecorder | None = None
        self._status_sub = self._pub_preview = None
        self.preview: PreviewEncoder | None = None
        if mcap_path is not None or foxglove_port is not None:
            self.recorder = LiveRecorder(mcap_path=mcap_path, foxglove_port=foxglove_port, foxglove_host=foxglove_host)
            if self.recorder.foxglove_port is not None:
                log.info("Foxglove: open a 'Foxglove WebSocket' connection to ws://%s:%d",
                         foxglove_host, self.recorder.foxglove_port)
            self._status_sub = session.declare_subscriber(f"{key_prefix}/status", self._on_status)
        if preview_hz is not None:
            self._pub_preview = session.declare_publisher(
                f"{key_prefix}/preview", encoding=zenoh.Encoding.IMAGE_JPEG,
                congestion_control=zenoh.CongestionControl.DROP, express=True)
            sinks = [self._put_preview] + ([self._record_preview] if self.recorder is not None else [])
            self.preview = PreviewEncoder(preview_hz, sinks, on_error=self._preview_failed)

    @property
    def active(self) -> bool:
        """Whether anything is on (otherwise :meth:`on_record` does nothing)."""
        return self.recorder is not None or self.preview is not None

    # -------------------------------------------------------------------- frame loop
    def on_record(self, frame: Any, record: Mapping[str, Any], seq: int) -> None:
        """Queue a frame's record for the recording and offer its left view for a preview; never raises."""
        try:
            t_ns = int(getattr(frame, "t_capture_ns", 0) or time.time_ns())
            if self.recorder is not None:
                self.recorder.record(self.rig_id, {**record, "seq": seq, "t_capture_ns": t_ns}, t_ns=t_ns)
            if self.preview is not None:
                self.preview.offer(getattr(frame, "left", None), record, seq=seq, t_capture_ns=t_ns)
        except Exception:  # noqa: BLE001 - extras never stop the frame loop
            if not self._warned:
                self._warned = True
                log.exception("recording/preview of frame %s failed; the measurement goes on",
                              getattr(frame, "index", "?"))

    # -------------------------------------------------------------------- threads
    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(event, dict) or self.recorder is None:
            return
        self.recorder.status(self.rig_id, event, t_ns=int(event.get("t_ns") or time.time_ns()))
        if event.get("event") == "stopped":
            self._stopped_seen.set()

    def _put_preview(self, jpeg: bytes, meta: dict[str, Any]) -> None:
        if self._pub_preview is not None:
            self._pub_preview.put(jpeg, attachment=encode_meta(meta))

    def _record_preview(self, jpeg: bytes, meta: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.preview(self.rig_id, jpeg, meta, t_ns=int(meta.get("t_capture_ns") or time.time_ns()))

    def _preview_failed(self, reason: str) -> None:
        self._status("preview_error", reason=f"the preview cannot be encoded: {reason}")

    # -------------------------------------------------------------------- end
    def close(self) -> None:
        """Stop the previews; after the ``stopped`` event reached the recording, close it. Idempotent."""
        if self.preview is not None:
            self.preview.close()
            log.info("previews: %d made, %d skipped while encoding, %d failed", self.preview.made,
                     self.preview.skipped_busy, self.preview.failed)
            self.preview = None
        if self._pub_preview is not None:
            self._pub_preview.undeclare()
            self._pub_preview = None
        if self.recorder is not None:
            if not self._stopped_seen.wait(STATUS_DRAIN_TIMEOUT_S):
                log.warning("recording: the 'stopped' event did not arrive within %g s", STATUS_DRAIN_TIMEOUT_S)
            if self._status_sub is not None:
                self._status_sub.undeclare()
                self._status_sub = None
            counts = self.recorder.close()
            log.info("recorded %d samples, %d status events, %d previews%s", counts.records, counts.status,
                     counts.previews, f"; {counts.failed} failed" if counts.failed else "")
            self.recorder = None
