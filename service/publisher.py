"""Publish strain records over Zenoh without ever blocking the frame loop.

Key layout (v1), under a prefix (default ``suture_strain/<rig_id>/v1``, see :func:`key_prefix_for`):

``<prefix>/strain``
    One sample per processed frame: the ``suture_strain/v1`` record plus ``seq`` (0, 1, 2, ...
    per publisher: a gap means a dropped sample), ``t_capture_ns`` (wall clock, ns, when the frame
    was captured) and ``t_publish_ns`` (wall clock, ns, just before it was handed to Zenoh).
    UTF-8 JSON, ``Encoding.APPLICATION_JSON``; reliable, congestion control DROP. Published through a
    zenoh-ext ``AdvancedPublisher``: a cache of the last samples (history for late joiners and recovery of
    missed samples), sample-miss detection (Zenoh's source sequence number equals ``seq``; a sporadic
    heartbeat lets subscribers detect a missed last sample) and publisher detection (a liveliness token
    under ``<prefix>/strain/@adv/pub/...``). Plain subscribers receive the same samples.
``<prefix>/status``
    Events (schema ``suture_strain/status/v1``): ``started``, ``tracking_acquired``,
    ``tracking_lost``, ``tare_done``, ``frame_error``, ``source_stalled``, ``source_ended``,
    ``error``, ``dropped``, ``stopped``; each with ``dropped_samples`` and ``published_samples``
    so far. Reliable, congestion control BLOCK.
``<prefix>/latest`` (queryable)
    The last published strain sample (late joiners get it at once).
``<prefix>/calibration`` (queryable)
    The rig summary (from ``calibration.json``).
``<prefix>/control/tare`` (queryable)
    Calls the tare callback (re-zeros the reference) and replies with the new reference length.
``<prefix>/alive`` (liveliness token)
    Present while the service runs; subscribers discover rigs and notice a dead one.

Latency: the frame loop calls :meth:`StrainPublisher.publish`, which encodes the record, stamps
``t_publish_ns`` and puts it *on the calling thread* (measured: a hand-off to a publishing thread waited
for the GIL, i.e. for the frame loop, 2.6-4.8 ms at p90; ``docs/zenoh.md``). The put never blocks for
long: congestion control DROP waits at most Zenoh's ``wait_before_drop`` (1 ms by default) when the
transmission queue is full, and a dropped sample is a gap in ``seq`` that advanced subscribers recover
from the cache. Status events are rare and must not be lost: a worker thread puts them (BLOCK).
"""

from __future__ import annotations

import collections
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh
import zenoh.ext as zext

from mono_core.errors import InputError
from service.schema import SCHEMA as STRAIN_SCHEMA  # the record's version

log = logging.getLogger(__name__)

STATUS_SCHEMA = "suture_strain/status/v1"
TARE_SCHEMA = "suture_strain/tare/v1"
#: Samples kept for late joiners and recovery when the caller gives no history (10 s at 30 frames/s).
DEFAULT_HISTORY_SAMPLES = 300
#: Period of the sporadic heartbeat that lets advanced subscribers detect a missed last sample (s).
HEARTBEAT_PERIOD_S = 0.5
_RIG_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

#: Status events the service emits (others may be added; consumers must ignore unknown ones).
STATUS_EVENTS = (
    "no_subscriber",
    "started",
    "tracking_acquired",
    "tracking_lost",
    "tare_requested",
    "tare_done",
    "frame_error",
    "source_stalled",
    "source_resumed",
    "source_ended",
    "error",
    "dropped",
    "stopped",
    "preview_error",
)


def key_prefix_for(rig_id: str, key_prefix: str | None = None) -> str:
    """The key prefix of a rig.

    Parameters
    ----------
    rig_id : str
        Rig name: letters, digits, ``_ . -`` (no ``/`` or wildcards).
    key_prefix : str, optional
        An explicit prefix; it replaces the default ``suture_strain/<rig_id>/v1``.

    Returns
    -------
    str

    Raises
    ------
    InputError
        If ``rig_id`` or ``key_prefix`` is not a valid concrete key.
    """
    if not isinstance(rig_id, str) or not _RIG_ID_RE.match(rig_id):
        raise InputError(f"rig_id: expected letters, digits, '_', '.', '-' (no '/', '*'), got {rig_id!r}")
    if key_prefix is None:
        return f"suture_strain/{rig_id}/v1"
    prefix = key_prefix.strip("/")
    if not prefix or any(c in prefix for c in "*$?#") or "//" in prefix:
        raise InputError(f"key_prefix: expected a concrete key like 'lab/rig1', got {key_prefix!r}")
    return prefix


def _json_default(obj: Any) -> Any:
    """JSON fallback for numpy scalars/arrays (records may carry them)."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(value: Any) -> Any:
    """Replace non-finite floats by ``None`` (JSON has no NaN; a NaN is 'no value')."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def encode_json(obj: Mapping[str, Any]) -> bytes:
    """UTF-8 strict JSON (NaN/inf become ``null``) of a mapping.

    One ``json.dumps`` for the usual record (plain floats, ~30 us); only a mapping holding a non-finite
    number takes the slower cleaning path (numpy converted first, then NaN/inf replaced).
    """
    try:
        return json.dumps(obj, default=_json_default, allow_nan=False, separators=(",", ":")).encode("utf-8")
    except ValueError:  # a NaN or inf somewhere
        data = json.loads(json.dumps(obj, default=_json_default))  # numpy -> python first
        return json.dumps(_clean(data), allow_nan=False, separators=(",", ":")).encode("utf-8")


def _finalising(handler: Callable[[zenoh.Query], None]) -> Callable[[zenoh.Query], None]:
    """Wrap a queryable handler so that the query is finalised (``Query.drop``) as soon as it returns.

    A query is otherwise finalised only when the Python object is garbage-collected; while anything
    still refers to it (a traceback, a frame kept by a debugger or a test runner), the querier's
    ``get`` keeps waiting for more replies until its timeout (seen as a 5 s tare under pytest).
    """

    def wrapped(query: zenoh.Query) -> None:
        try:
            handler(query)
        finally:
            query.drop()

    return wrapped


@dataclass(frozen=True)
class PublisherStats:
    """Counts of a :class:`StrainPublisher`.

    ``submitted``: strain samples given a ``seq``; ``published``: handed to Zenoh; ``dropped``: whose put
    failed (a Zenoh error; a sample Zenoh itself drops under congestion is not seen here: subscribers see
    it as a gap in ``seq``, advanced subscribers recover it from the cache); ``pending``: status events not
    put yet; ``status_events``: status events queued so far.
    """

    submitted: int
    published: int
    dropped: int
    pending: int
    status_events: int


class StrainPublisher:
    """Publisher of one rig's strain samples, status events, queryables and liveliness token.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the caller owns it and closes it after :meth:`close`).
    key_prefix : str
        E.g. ``suture_strain/rig1/v1`` (see :func:`key_prefix_for`).
    rig_id : str, optional
        Copied into status events.
    calibration : mapping, optional
        The rig summary served on ``<prefix>/calibration``; ``None`` replies with an error.
    tare_callback : callable, optional
        ``() -> float | None``: re-zeros the reference and returns the new reference length (mm),
        or ``None`` when the reference will be collected from the next frames. May raise
        (the error is sent to the querier). ``None``: the tare control replies with an error.
    history_samples : int
        Strain samples the advanced publisher's cache keeps for late joiners and recovery (``serve``
        passes ``--history-s`` x the source's frame rate); 0: no cache (misses are still detected).
    heartbeat_s : float
        Period of the sporadic heartbeat (s) that lets advanced subscribers detect a missed last sample.

    Notes
    -----
    Thread-safe: :meth:`publish` and :meth:`status` may be called from any thread; samples are put
    in ``seq`` order (a lock spans the numbering and the put).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_prefix: str,
        *,
        rig_id: str | None = None,
        calibration: Mapping[str, Any] | None = None,
        tare_callback: Callable[[], float | None] | None = None,
        history_samples: int = DEFAULT_HISTORY_SAMPLES,
        heartbeat_s: float = HEARTBEAT_PERIOD_S,
    ) -> None:
        if not isinstance(history_samples, int) or history_samples < 0:
            raise InputError(f"history_samples: expected an int >= 0, got {history_samples!r}")
        if not heartbeat_s > 0:
            raise InputError(f"heartbeat_s: expected > 0, got {heartbeat_s!r}")
        self.key_prefix = key_prefix.strip("/")
        self.rig_id = rig_id
        self.history_samples = history_samples
        self._session = session
        self._calibration = dict(calibration) if calibration is not None else None
        self._tare_callback = tare_callback

        self._lock = threading.Lock()  # strain samples: seq numbering, put, counts
        self._cond = threading.Condition()  # status events
        self._status: collections.deque[dict[str, Any]] = collections.deque()
        self._closing = False
        self._closed = False
        self._seq = 0
        self._status_seq = 0
        self._published = 0
        self._dropped = 0
        self._in_flight = 0
        self._latest: bytes | None = None
        #: ``(t_publish_ns, t_returned_ns)`` of the last strain put (wall clock): the put call's duration.
        self.last_put_ns: tuple[int, int] = (0, 0)

        k = self.key_prefix
        self._pub_strain = zext.declare_advanced_publisher(
            session,
            f"{k}/strain",
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
            cache=zext.CacheConfig(history_samples) if history_samples else None,
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=heartbeat_s),
            publisher_detection=True,
        )
        # zenoh-python's AdvancedPublisher has no matching status: a plain publisher declared on the same key,
        # never put on, tells whether a subscriber (plain or advanced) matches
        self._matching = session.declare_publisher(f"{k}/strain")
        self._pub_status = session.declare_publisher(
            f"{k}/status",
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )
        self._q_latest = session.declare_queryable(f"{k}/latest", _finalising(self._on_latest))
        self._q_calibration = session.declare_queryable(f"{k}/calibration", _finalising(self._on_calibration))
        self._q_tare = session.declare_queryable(f"{k}/control/tare", _finalising(self._on_tare))
        self._token = session.liveliness().declare_token(f"{k}/alive")
        self._thread = threading.Thread(target=self._run, name=f"zenoh-status:{k}", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- frame-loop side
    def publish(self, record: Mapping[str, Any], *, t_capture_ns: int) -> int:
        """Put a record on ``<prefix>/strain`` now, on the calling thread (see :meth:`publish_line`).

        Returns
        -------
        int
            The ``seq`` given to the sample.
        """
        return self.publish_line(record, t_capture_ns=t_capture_ns)[0]

    def publish_line(self, record: Mapping[str, Any], *, t_capture_ns: int) -> tuple[int, bytes]:
        """Encode a record, stamp ``t_publish_ns`` and put it, on the calling thread.

        The stamp is spliced into the encoded record just before the put, so that ``t_publish_ns`` is
        the time the sample was handed to Zenoh. The put waits at most Zenoh's ``wait_before_drop``
        (congestion control DROP); a put that fails is counted in ``dropped`` and logged.

        Parameters
        ----------
        record : mapping
            A ``suture_strain/v1`` record (e.g. ``StrainRecord.to_dict()``).
        t_capture_ns : int
            Wall-clock capture time of the frame (``time.time_ns()`` clock), ns.

        Returns
        -------
        seq : int
            The ``seq`` given to the sample.
        line : bytes
            The sample as a JSON object without ``t_publish_ns`` (what ``serve --record`` writes).

        Raises
        ------
        InputError
            After :meth:`close`.
        TypeError
            If the record holds a value JSON cannot represent (no ``seq`` is used up then).
        """
        sample = dict(record)
        sample.setdefault("schema", STRAIN_SCHEMA)
        sample.pop("t_publish_ns", None)
        with self._lock:
            if self._closing:
                raise InputError("publish: the publisher is closed")
            seq = self._seq
            sample["seq"] = seq
            sample["t_capture_ns"] = int(t_capture_ns)
            line = encode_json(sample)
            self._seq += 1
            t_publish_ns = time.time_ns()
            payload = b"".join((line[:-1], b',"t_publish_ns":', str(t_publish_ns).encode(), b"}"))
            try:
                self._pub_strain.put(payload)
            except Exception as exc:  # a failed put must not stop the frame loop
                self._dropped += 1
                log.warning("zenoh put on %s/strain failed (seq %d): %s", self.key_prefix, seq, exc)
            else:
                self._published += 1
                self._latest = payload
            self.last_put_ns = (t_publish_ns, time.time_ns())
        return seq, line

    def status(self, event: str, **fields: Any) -> None:
        """Queue a status event (never dropped, never blocks; a worker thread puts it).

        Parameters
        ----------
        event : str
            One of :data:`STATUS_EVENTS` (others are allowed and logged).
        **fields
            Extra JSON-serialisable fields (``reason``, ``frame``, ...).
        """
        if event not in STATUS_EVENTS:
            log.debug("status event %r is not a standard event", event)
        with self._cond:
            if self._closed:
                raise InputError("status: the publisher is closed")
            msg = {
                "schema": STATUS_SCHEMA,
                "event": event,
                "rig_id": self.rig_id,
                "status_seq": self._status_seq,
                "t_ns": time.time_ns(),
                **fields,
            }
            self._status_seq += 1
            self._status.append(msg)
            self._cond.notify()

    def has_subscriber(self) -> bool:
        """Whether at least one subscriber matches ``<prefix>/strain`` now (Zenoh matching status)."""
        return bool(self._matching.matching_status.matching)

    def wait_for_subscriber(self, timeout_s: float, *, stop: threading.Event | None = None,
                            period_s: float = 0.01) -> bool:
        """Wait until a subscriber matches ``<prefix>/strain`` (Zenoh matching status).

        Zenoh reports *whether* some subscriber matches, not how many. Once it matches, every
        sample put afterwards reaches that subscriber (reliable; one that Zenoh drops under congestion
        is recovered by an advanced subscriber).

        Parameters
        ----------
        timeout_s : float
            Give up after this many seconds (s).
        stop : threading.Event, optional
            Give up when it is set (a signal).
        period_s : float
            Polling period (s).

        Returns
        -------
        bool
            ``True`` when a subscriber matches; ``False`` on timeout or stop.
        """
        deadline = time.monotonic() + timeout_s
        while not self.has_subscriber():
            if (stop is not None and stop.is_set()) or time.monotonic() >= deadline:
                return self.has_subscriber()
            time.sleep(period_s)
        return True

    @property
    def stats(self) -> PublisherStats:
        """Current counts."""
        with self._lock:
            submitted, published, dropped = self._seq, self._published, self._dropped
        with self._cond:
            return PublisherStats(submitted=submitted, published=published, dropped=dropped,
                                  pending=len(self._status) + self._in_flight, status_events=self._status_seq)

    def latest(self) -> dict[str, Any] | None:
        """The last published strain sample (as sent), or ``None``."""
        payload = self._latest
        return None if payload is None else json.loads(payload)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until every status event queued so far has been put (samples are put at once).

        Returns ``True`` if it was within the timeout.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._status or self._in_flight:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def close(self, *, timeout_s: float = 2.0) -> PublisherStats:
        """Flush the status events (up to ``timeout_s``), stop the thread, undeclare everything. Idempotent.

        Returns
        -------
        PublisherStats
            The final counts (``pending`` > 0 means status events were left unsent at the deadline).
        """
        if self._closed:
            return self.stats
        with self._lock:
            self._closing = True
        self.flush(timeout_s)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=max(timeout_s, 0.1))
        for obj in (self._token, self._q_tare, self._q_calibration, self._q_latest, self._pub_status,
                    self._matching, self._pub_strain):
            try:
                obj.undeclare()
            except zenoh.ZError as exc:  # session already closed: nothing left to undeclare
                log.debug("undeclare: %s", exc)
        stats = self.stats
        log.info(
            "publisher %s closed: %d published, %d dropped, %d status events unsent",
            self.key_prefix,
            stats.published,
            stats.dropped,
            stats.pending,
        )
        return stats

    def __enter__(self) -> StrainPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- worker side (status events)
    def _run(self) -> None:
        while True:
            with self._cond:
                while not (self._status or self._closed):
                    self._cond.wait()
                if not self._status:  # closed, nothing left
                    return
                item = self._status.popleft()
                self._in_flight = 1
            with self._lock:
                item["dropped_samples"] = self._dropped
                item["published_samples"] = self._published
            try:
                self._pub_status.put(encode_json(item))
            except Exception as exc:  # a failed put must not kill the thread (and the service)
                log.warning("zenoh put on %s/status failed: %s", self.key_prefix, exc)
            with self._cond:
                self._in_flight = 0
                self._cond.notify_all()

    # ----------------------------------------------------------------- queryables
    def _on_latest(self, query: zenoh.Query) -> None:
        payload = self._latest
        if payload is None:
            query.reply_err(encode_json({"error": "no sample published yet"}), encoding=zenoh.Encoding.APPLICATION_JSON)
        else:
            query.reply(f"{self.key_prefix}/latest", payload, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_calibration(self, query: zenoh.Query) -> None:
        if self._calibration is None:
            query.reply_err(encode_json({"error": "no calibration summary"}), encoding=zenoh.Encoding.APPLICATION_JSON)
        else:
            query.reply(
                f"{self.key_prefix}/calibration",
                encode_json(self._calibration),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )

    def _on_tare(self, query: zenoh.Query) -> None:
        if self._tare_callback is None:
            query.reply_err(encode_json({"error": "tare is not available"}), encoding=zenoh.Encoding.APPLICATION_JSON)
            return
        try:
            ref = self._tare_callback()
        except Exception as exc:  # report to the querier, keep serving
            log.warning("tare failed: %s", exc)
            query.reply_err(encode_json({"error": f"tare failed: {exc}"}), encoding=zenoh.Encoding.APPLICATION_JSON)
            return
        reply = {
            "schema": TARE_SCHEMA,
            "reference_length_mm": None if ref is None else float(ref),
            "state": "collecting" if ref is None else "done",
            "t_ns": time.time_ns(),
        }
        query.reply(f"{self.key_prefix}/control/tare", encode_json(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
