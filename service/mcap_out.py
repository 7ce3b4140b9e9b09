"""MCAP recording (``measure --mcap``, ``serve --mcap``) and live Foxglove viewing (``serve --foxglove-port``).

One channel layout for both sinks, JSON-encoded, so that Foxglove and PlotJuggler open it directly and any
JSON reader can read it:

``/suture_strain/<rig>/strain``
    Every ``suture_strain/v1`` record (JSON schema ``suture_strain/v1``; with ``serve`` also ``seq`` and
    ``t_capture_ns``). Strain values are fractions, as everywhere in files (``docs/conventions.md``).
``/suture_strain/<rig>/status``
    The status events (schema ``suture_strain/status/v1``): with ``serve`` the events it publishes;
    with ``measure`` the ones derived from the records the same way (``started``, ``tracking_acquired``,
    ``tracking_lost``, ``tare_done``, ``source_ended``).
``/suture_strain/<rig>/preview``
    With ``serve --preview-hz``: ``foxglove.CompressedImage`` (the left view, reduced, JPEG, line and
    numbered markers drawn in).
``/suture_strain/<rig>/preview/annotations``
    ``foxglove.ImageAnnotations`` of that image (same timestamp): the markers as circles with their
    number and the line through them, in the image's pixels (Foxglove's Image panel draws them on top).

Log time: the capture time of the frame (``serve``: wall clock, ns), or the start of the run plus the
frame's ``t_s`` (``measure``: the timeline of the recording). The file is written on a thread of its own
(a bounded number of records in flight is never a reason to drop one: the queue is unbounded, the
writer is fast), chunked and zstd-compressed; :meth:`LiveRecorder.close` writes the summary.

Why the ``mcap`` package for files: pure Python, small, the same package is the reader that checks the
files in the tests, and it writes exactly the schemas and encodings chosen here. The ``foxglove-sdk``
package (a compiled wheel) is used only for the live WebSocket server, which ``mcap`` does not have.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import queue
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mono_core.errors import InputError
from service.schema import SCHEMA as STRAIN_SCHEMA
from service.schema import STATUSES, StrainRecord

log = logging.getLogger(__name__)

STATUS_SCHEMA = "suture_strain/status/v1"
LIBRARY = "suture-strain"

_NUM = {"type": ["number", "null"]}
_POINTS = {"type": ["array", "null"], "items": {"type": "array", "items": {"type": "number"}}}

#: JSON schema of the strain channel (the record ``suture_strain/v2`` plus the Zenoh fields).
STRAIN_JSON_SCHEMA: dict[str, Any] = {
    "title": STRAIN_SCHEMA,
    "description": "One frame's suture strain measurement; strain values are fractions (0.002 = 0.2 %), "
                   "lengths mm, angles deg, pixels (x, y) with (0, 0) the centre of the top-left pixel",
    "type": "object",
    "properties": {
        "schema": {"type": "string", "const": STRAIN_SCHEMA},
        "frame": {"type": "integer", "minimum": 0},
        "t_s": {"type": "number"},
        "status": {"type": "string", "enum": sorted(STATUSES)},
        "reason": {"type": "string"},
        "strain": _NUM,
        "strain_sigma": _NUM,
        "segment_strains": {"type": ["array", "null"], "items": _NUM},
        "length_mm": _NUM,
        "reference_length_mm": _NUM,
        "angle_deg": _NUM,
        "markers_mm": _POINTS,
        "markers_px": _POINTS,
        "markers_px_left": _POINTS,
        "markers_px_right": _POINTS,
        "visible_strain": _NUM,
        "visible_strain_left": _NUM,
        "visible_strain_right": _NUM,
        "residual_px": _NUM,
        "chord_mm": _NUM,
        "curvature_max_per_mm": _NUM,
        "centreline_mm": _POINTS,
        "seq": {"type": "integer", "minimum": 0},
        "t_capture_ns": {"type": "integer"},
        "t_publish_ns": {"type": "integer"},
        "received": {"type": ["object", "null"], "description": "added by a subscriber: where and when received",
                     "properties": {"key": {"type": "string"}, "rig_id": {"type": ["string", "null"]},
                                    "t_receive_ns": {"type": "integer", "minimum": 0}}},
    },
    "required": ["schema", "frame", "t_s", "status", "reason"],
}

#: JSON schema of the status channel (events carry extra fields by event).
STATUS_JSON_SCHEMA: dict[str, Any] = {
    "title": STATUS_SCHEMA,
    "description": "A status event of the suture-strain service (started, tracking_acquired, tracking_lost, "
                   "tare_done, source_ended, stopped, ...)",
    "type": "object",
    "properties": {
        "schema": {"type": "string"},
        "event": {"type": "string"},
        "rig_id": {"type": ["string", "null"]},
        "status_seq": {"type": "integer"},
        "t_ns": {"type": "integer"},
        "frame": {"type": "integer"},
        "reason": {"type": "string"},
        "reference_length_mm": _NUM,
    },
    "required": ["event"],
    "additionalProperties": True,
}

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_POINT2 = {"type": "object", "title": "foxglove.Point2",
           "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_COLOR = {"type": "object", "title": "foxglove.Color",
          "properties": {c: {"type": "number"} for c in "rgba"}}

#: ``foxglove.CompressedImage`` in its JSON form (``data``: base64).
COMPRESSED_IMAGE_JSON_SCHEMA: dict[str, Any] = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}

#: ``foxglove.ImageAnnotations`` in its JSON form.
IMAGE_ANNOTATIONS_JSON_SCHEMA: dict[str, Any] = {
    "title": "foxglove.ImageAnnotations",
    "description": "Array of annotations for a 2D image",
    "type": "object",
    "properties": {
        "circles": {"type": "array", "items": {"type": "object", "title": "foxglove.CircleAnnotation", "properties": {
            "timestamp": _TIME, "position": _POINT2, "diameter": {"type": "number"},
            "thickness": {"type": "number"}, "fill_color": _COLOR, "outline_color": _COLOR}}},
        "points": {"type": "array", "items": {"type": "object", "title": "foxglove.PointsAnnotation", "properties": {
            "timestamp": _TIME,
            "type": {"type": "integer", "oneOf": [{"title": t, "const": i} for i, t in enumerate(
                ("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))]},
            "points": {"type": "array", "items": _POINT2}, "outline_color": _COLOR,
            "outline_colors": {"type": "array", "items": _COLOR}, "fill_color": _COLOR,
            "thickness": {"type": "number"}}}},
        "texts": {"type": "array", "items": {"type": "object", "title": "foxglove.TextAnnotation", "properties": {
            "timestamp": _TIME, "position": _POINT2, "text": {"type": "string"}, "font_size": {"type": "number"},
            "text_color": _COLOR, "background_color": _COLOR}}},
    },
}

_SCHEMAS = {s["title"]: s for s in (STRAIN_JSON_SCHEMA, STATUS_JSON_SCHEMA, COMPRESSED_IMAGE_JSON_SCHEMA,
                                    IMAGE_ANNOTATIONS_JSON_SCHEMA)}
_LINE_STRIP = 3


def topic_of(rig_id: str, kind: str) -> str:
    """``/suture_strain/<rig>/<kind>`` (kind: ``strain``, ``status``, ``preview``, ``preview/annotations``)."""
    return f"/suture_strain/{rig_id}/{kind}"


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _colour(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def compressed_image(jpeg: bytes, *, t_ns: int, frame_id: str) -> dict[str, Any]:
    """A ``foxglove.CompressedImage`` message (JSON form) of a JPEG."""
    return {"timestamp": _stamp(t_ns), "frame_id": frame_id, "data": base64.b64encode(jpeg).decode("ascii"),
            "format": "jpeg"}


def image_annotations(markers_px: list[list[float]], *, t_ns: int, ok: bool) -> dict[str, Any]:
    """A ``foxglove.ImageAnnotations`` message: numbered marker circles and the line through them.

    Parameters
    ----------
    markers_px : (N, 2) list of [x, y]
        Markers in the image's pixels, ordered along the suture (numbered 1..N).
    t_ns : int
        The image's timestamp (ns), so that Foxglove pairs them.
    ok : bool
        The record's status is ``ok`` (green line; amber otherwise).
    """
    ts = _stamp(t_ns)
    yellow, clear = _colour(1.0, 0.85, 0.1), _colour(0.0, 0.0, 0.0, 0.0)
    line = _colour(0.1, 0.8, 0.2) if ok else _colour(1.0, 0.6, 0.0)
    circles = [{"timestamp": ts, "position": {"x": x, "y": y}, "diameter": 9.0, "thickness": 1.5,
                "fill_color": clear, "outline_color": yellow} for x, y in markers_px]
    texts = [{"timestamp": ts, "position": {"x": x + 6.0, "y": y - 6.0}, "text": str(i + 1), "font_size": 12.0,
              "text_color": yellow, "background_color": _colour(0.0, 0.0, 0.0, 0.5)}
             for i, (x, y) in enumerate(markers_px)]
    points = [] if len(markers_px) < 2 else [{
        "timestamp": ts, "type": _LINE_STRIP, "points": [{"x": x, "y": y} for x, y in markers_px],
        "outline_color": line, "outline_colors": [], "fill_color": clear, "thickness": 1.5}]
    return {"circles": circles, "points": points, "texts": texts}


def _json_bytes(message: Mapping[str, Any]) -> bytes:
    from service.publisher import encode_json  # strict JSON: numpy values converted, NaN -> null

    return encode_json(message)


# ------------------------------------------------------------------------------------------- sinks
class McapFileSink:
    """An MCAP file (``mcap`` writer): one JSON-schema channel per topic, zstd chunks."""

    def __init__(self, path: str | Path) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = str(path)
        try:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise InputError(f"--mcap {self.path!r}: cannot be written ({exc.strerror})") from None
        self._w = Writer(self._f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}

    def write(self, topic: str, schema_name: str, data: bytes, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._w.register_schema(name=schema_name, encoding="jsonschema",
                                              data=json.dumps(_SCHEMAS[schema_name]).encode("utf-8"))
                self._schemas[schema_name] = sid
            ch = self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        self._w.add_message(channel_id=ch, log_time=int(t_ns), data=data, publish_time=int(t_ns), sequence=seq)

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._w.finish()
            finally:
                self._f.close()


class FoxgloveLiveSink:
    """A Foxglove WebSocket server (``foxglove-sdk``) with the same channels, for live viewing."""

    def __init__(self, port: int, *, host: str = "127.0.0.1", name: str = "suture-strain") -> None:
        import foxglove

        self._fg = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port), context=self._ctx)
        except Exception as exc:  # the SDK raises its own error types (e.g. the port is taken)
            raise InputError(f"--foxglove-port {port}: cannot start the Foxglove server on {host}:{port} "
                             f"({exc})") from None
        self.port = self._server.port
        self._channels: dict[str, Any] = {}

    def write(self, topic: str, schema_name: str, data: bytes, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            schema = self._fg.Schema(name=schema_name, encoding="jsonschema",
                                     data=json.dumps(_SCHEMAS[schema_name]).encode("utf-8"))
            ch = self._channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="json",
                                                          context=self._ctx)
        ch.log(data, log_time=int(t_ns))

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._server.stop()


# ------------------------------------------------------------------------------------------- recorder
@dataclasses.dataclass
class RecorderCounts:
    """Messages written by a :class:`LiveRecorder`, by kind."""

    records: int = 0
    status: int = 0
    previews: int = 0
    failed: int = 0


_STOP = object()


class LiveRecorder:
    """Fan-out of records, status events and previews to MCAP / Foxglove sinks, on a thread of its own.

    Every method returns at once (an unbounded queue: nothing is dropped); a sink that fails is logged
    once and the others go on: a recording never stops the measurement.

    Parameters
    ----------
    mcap_path : str or Path, optional
        Write an MCAP file there.
    foxglove_port : int, optional
        Serve the channels live on a Foxglove WebSocket server on ``foxglove_host:foxglove_port``.
    foxglove_host : str
        Loopback by default; exposing it is explicit.

    Raises
    ------
    InputError
        When the file cannot be created or the server cannot listen.
    """

    def __init__(self, *, mcap_path: str | Path | None = None, foxglove_port: int | None = None,
                 foxglove_host: str = "127.0.0.1") -> None:
        self.sinks: list[Any] = []
        if mcap_path is not None:
            self.sinks.append(McapFileSink(mcap_path))
        if foxglove_port is not None:
            try:
                self.sinks.append(FoxgloveLiveSink(foxglove_port, host=foxglove_host))
            except BaseException:
                for s in self.sinks:
                    s.close()
                raise
        self.counts = RecorderCounts()
        self.error: str | None = None
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._broken: set[int] = set()
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()
        self._closed = False

    @property
    def foxglove_port(self) -> int | None:
        """The port of the live server (the one bound when 0 was asked), or ``None``."""
        return next((s.port for s in self.sinks if isinstance(s, FoxgloveLiveSink)), None)

    def record(self, rig_id: str, record: Mapping[str, Any], *, t_ns: int) -> None:
        """A ``suture_strain/v1`` record (a mapping) at log time ``t_ns``."""
        self._queue.put(("records", topic_of(rig_id, "strain"), STRAIN_SCHEMA, dict(record), int(t_ns)))

    def status(self, rig_id: str, event: Mapping[str, Any], *, t_ns: int) -> None:
        """A status event (a mapping with ``event``)."""
        self._queue.put(("status", topic_of(rig_id, "status"), STATUS_SCHEMA, dict(event), int(t_ns)))

    def preview(self, rig_id: str, jpeg: bytes, meta: Mapping[str, Any], *, t_ns: int) -> None:
        """A preview JPEG and its metadata (``markers_px`` in the JPEG's pixels, ``status``)."""
        self._queue.put(("previews", rig_id, None, (jpeg, dict(meta)), int(t_ns)))

    def close(self, timeout_s: float = 10.0) -> RecorderCounts:
        """Write everything queued, close the sinks (the MCAP summary). Idempotent."""
        if not self._closed:
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join(timeout=timeout_s)
            if self._thread.is_alive():
                log.warning("the MCAP/Foxglove writer did not finish within %g s", timeout_s)
            for s in self.sinks:
                try:
                    s.close()
                except Exception as exc:  # noqa: BLE001 - report, keep closing the others
                    self._fail(s, exc)
        return self.counts

    def _fail(self, sink: Any, exc: BaseException) -> None:
        self.counts.failed += 1
        if id(sink) not in self._broken:
            self._broken.add(id(sink))
            self.error = f"{type(sink).__name__}: {type(exc).__name__}: {exc}"
            log.error("recording failed (%s); the measurement goes on", self.error)

    def _emit(self, topic: str, schema_name: str, data: bytes, t_ns: int) -> None:
        for s in self.sinks:
            if id(s) in self._broken:
                continue
            try:
                s.write(topic, schema_name, data, t_ns)
            except Exception as exc:  # noqa: BLE001 - a full disk must not stop the service
                self._fail(s, exc)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            kind, topic, schema_name, payload, t_ns = item
            try:
                if kind == "previews":
                    rig_id, (jpeg, meta) = topic, payload
                    self._emit(topic_of(rig_id, "preview"), "foxglove.CompressedImage",
                               _json_bytes(compressed_image(jpeg, t_ns=t_ns, frame_id=f"{rig_id}/left")), t_ns)
                    self._emit(topic_of(rig_id, "preview/annotations"), "foxglove.ImageAnnotations",
                               _json_bytes(image_annotations(meta.get("markers_px") or [], t_ns=t_ns,
                                                             ok=meta.get("status") == "ok")), t_ns)
                else:
                    self._emit(topic, schema_name, _json_bytes(payload), t_ns)
                setattr(self.counts, kind, getattr(self.counts, kind) + 1)
            except Exception:  # noqa: BLE001 - one bad message must not end the recording
                self.counts.failed += 1
                log.exception("recording a %s message failed", kind)


# ------------------------------------------------------------------------------------------- measure
class RecordEvents:
    """The status events ``serve`` publishes, derived from the records alone (for ``measure --mcap``).

    ``tracking_acquired`` when the status enters ``ok``, ``tracking_lost`` when it leaves it (not for
    ``error`` frames), ``tare_done`` when the reference length changes (the same rules as
    ``service.serve.serve_frames``).
    """

    def __init__(self) -> None:
        self._was_ok: bool | None = None
        self._ref: float | None = None

    def update(self, record: Mapping[str, Any]) -> list[dict[str, Any]]:
        """The events a record causes (possibly none)."""
        out: list[dict[str, Any]] = []
        status, frame = record.get("status"), int(record.get("frame", -1))
        ok = status == "ok"
        if ok and self._was_ok is not True:
            out.append({"event": "tracking_acquired", "frame": frame})
        elif not ok and self._was_ok is True and status != "error":
            out.append({"event": "tracking_lost", "frame": frame, "status": status, "reason": record.get("reason", "")})
        if status != "error":
            self._was_ok = ok
        ref = record.get("reference_length_mm")
        if ref is not None and ref != self._ref:
            out.append({"event": "tare_done", "frame": frame, "reference_length_mm": ref})
            self._ref = ref
        return out


class McapMeasureOutput:
    """``measure --mcap``: the records and their derived status events, on the recording's timeline.

    Parameters
    ----------
    path : str
        The MCAP file.
    rig_id : str
        The rig name in the topics.
    source : str
        Described in the ``started`` event.
    """

    def __init__(self, path: str, *, rig_id: str = "measure", source: str = "") -> None:
        self.rig_id = rig_id
        self._rec = LiveRecorder(mcap_path=path)
        self._events = RecordEvents()
        self._t0_ns = time.time_ns()
        self._status_seq = 0
        self._last_t_ns = self._t0_ns
        self._closed = False
        self._event("started", self._t0_ns, source=source)

    def _event(self, event: str, t_ns: int, **fields: Any) -> None:
        self._rec.status(self.rig_id, {"schema": STATUS_SCHEMA, "event": event, "rig_id": self.rig_id,
                                       "status_seq": self._status_seq, "t_ns": int(t_ns), **fields}, t_ns=t_ns)
        self._status_seq += 1

    def write(self, record: StrainRecord | Mapping[str, Any]) -> None:
        """One record (and the events it causes)."""
        data = record.to_dict() if hasattr(record, "to_dict") else dict(record)
        t_ns = self._t0_ns + round(float(data.get("t_s", 0.0)) * 1e9)
        self._last_t_ns = max(self._last_t_ns, t_ns)
        self._rec.record(self.rig_id, data, t_ns=t_ns)
        for ev in self._events.update(data):
            self._event(ev.pop("event"), t_ns, **ev)

    def close(self, *, end: str = "source_ended", reason: str | None = None) -> RecorderCounts:
        """The closing event, then the file's summary. Idempotent.

        Raises
        ------
        InputError
            When writing the file failed (the records before the failure are in it).
        """
        if not self._closed:
            self._closed = True
            self._event(end, self._last_t_ns, **({"reason": reason} if reason else {}))
        counts = self._rec.close()
        if self._rec.error:
            raise InputError(f"--mcap: recording failed: {self._rec.error}")
        return counts

    def __enter__(self) -> McapMeasureOutput:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.close(end="stopped", reason=f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__)
