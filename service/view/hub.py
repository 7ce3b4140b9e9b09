"""The view's state (per rig) and its fan-out to the open pages (server-sent events).

Everything the Zenoh side receives goes through :class:`Hub`: it keeps, per rig, the recent samples (for a
page that opens later), the status events, the tare moments, the liveliness, the calibration summary and
the latest preview, counts the samples missing from the ``seq`` sequence, and hands each update to every
connected page as one server-sent event. A page that does not keep up is disconnected (its browser
reconnects and starts from a fresh snapshot); it never holds up the others or the Zenoh threads.
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

#: Samples of history kept per rig (for the plot of a page that opens later).
HISTORY_SAMPLES = 3000
#: Status events kept per rig.
EVENTS_KEPT = 40
#: Server-sent events queued per page before it counts as too slow and is disconnected.
CLIENT_QUEUE = 2000
#: The fields of a sample kept in the history sent to a new page.
HISTORY_FIELDS = ("seq", "frame", "t_s", "status", "strain", "strain_sigma", "visible_strain")


def _json(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str)


def sse(event: str, data: Any) -> bytes:
    """One server-sent event (``event:`` and a one-line JSON ``data:``)."""
    return f"event: {event}\ndata: {_json(data)}\n\n".encode()


@dataclass
class RigState:
    """What the view knows of one rig."""

    rig_id: str
    history: collections.deque = field(default_factory=lambda: collections.deque(maxlen=HISTORY_SAMPLES))
    last: dict[str, Any] | None = None
    last_seq: int | None = None
    missing: int = 0  # samples missing from the seq sequence since this run of the service started
    runs: int = 0  # times the seq sequence restarted (the service restarted)
    after_latest: bool = False  # the last sample came from the ``latest`` query (no gap counted after it)
    alive: bool | None = None  # liveliness token: None = not known yet
    calibration: dict[str, Any] | None = None
    calibration_error: str | None = None
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=EVENTS_KEPT))
    tares: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    preview: bytes | None = None
    preview_meta: dict[str, Any] | None = None
    preview_error: str | None = None
    service_dropped: int = 0  # samples the service itself dropped (from its status events)

    def summary(self) -> dict[str, Any]:
        """The rig's state for a new page."""
        return {
            "rig_id": self.rig_id,
            "last": self.last,
            "history": [[s.get(k) for k in HISTORY_FIELDS] for s in self.history],
            "history_fields": list(HISTORY_FIELDS),
            "missing": self.missing,
            "runs": self.runs,
            "alive": self.alive,
            "calibration": self.calibration,
            "calibration_error": self.calibration_error,
            "events": list(self.events),
            "tares": list(self.tares),
            "preview": self.preview_meta,
            "preview_error": self.preview_error,
            "service_dropped": self.service_dropped,
        }


class Client:
    """One connected page: a bounded queue of encoded events."""

    def __init__(self) -> None:
        self.queue: queue.Queue[bytes | None] = queue.Queue(maxsize=CLIENT_QUEUE)
        self.overrun = False

    def push(self, chunk: bytes) -> None:
        if self.overrun:
            return
        try:
            self.queue.put_nowait(chunk)
        except queue.Full:  # too slow: disconnect it (the browser reconnects to a fresh snapshot)
            self.overrun = True
            while True:
                try:
                    self.queue.get_nowait()
                except queue.Empty:
                    break
            self.queue.put_nowait(None)


class Hub:
    """Thread-safe state of every rig seen, and the pages to tell.

    Parameters
    ----------
    rig_id : str
        The rig the view was asked for, or ``'*'``.
    info : dict, optional
        Shown by the page (endpoints, version).
    """

    def __init__(self, rig_id: str = "*", *, info: dict[str, Any] | None = None) -> None:
        self.rig_id = rig_id
        self.info = dict(info or {})
        self._lock = threading.Lock()
        self._rigs: dict[str, RigState] = {}
        self._clients: set[Client] = set()
        self.feed: dict[str, Any] = {"state": "starting", "message": "connecting to Zenoh", "t_ns": time.time_ns()}
        self.t_start_ns = time.time_ns()

    # ------------------------------------------------------------------ pages
    def connect(self) -> tuple[Client, bytes]:
        """A new page: its queue and the snapshot to send first (consistent with the events that follow)."""
        client = Client()
        with self._lock:
            self._clients.add(client)
            hello = sse("hello", self._snapshot_locked())
        return client, hello

    def disconnect(self, client: Client) -> None:
        with self._lock:
            self._clients.discard(client)

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def snapshot(self) -> dict[str, Any]:
        """Everything, as sent to a new page (also ``GET /api/state``)."""
        with self._lock:
            return self._snapshot_locked()

    def _snapshot_locked(self) -> dict[str, Any]:
        return {"rig_id": self.rig_id, "info": self.info, "feed": self.feed, "t_start_ns": self.t_start_ns,
                "t_ns": time.time_ns(), "rigs": {r: s.summary() for r, s in sorted(self._rigs.items())}}

    def _send_locked(self, event: str, data: Any) -> None:
        chunk = sse(event, data)
        for c in self._clients:
            c.push(chunk)

    def _rig_locked(self, rig_id: str) -> tuple[RigState, bool]:
        st = self._rigs.get(rig_id)
        if st is None:
            st = self._rigs[rig_id] = RigState(rig_id)
            return st, True
        return st, False

    def rigs(self) -> list[str]:
        with self._lock:
            return sorted(self._rigs)

    def preview(self, rig_id: str) -> tuple[bytes | None, dict[str, Any] | None]:
        with self._lock:
            st = self._rigs.get(rig_id)
            return (None, None) if st is None else (st.preview, st.preview_meta)

    # ------------------------------------------------------------------ from Zenoh
    def on_feed(self, state: str, message: str) -> None:
        """The Zenoh connection's state (``connecting``, ``connected``, ``error``, ``disconnected``)."""
        with self._lock:
            if self.feed.get("state") == state and self.feed.get("message") == message:
                return
            self.feed = {"state": state, "message": message, "t_ns": time.time_ns()}
            self._send_locked("feed", self.feed)

    def on_sample(self, rig_id: str, sample: dict[str, Any], *, from_latest: bool = False) -> bool:
        """A strain sample; returns whether the rig is new to the view.

        ``seq`` gaps count as missing samples; a ``seq`` that goes back means the service restarted: the
        history of the previous run is cleared (``reset`` in the event). A ``from_latest`` sample (the
        ``latest`` query of a late joiner) starts the sequence without counting a gap before it.
        """
        sample = {**sample, "rig_id": rig_id}
        with self._lock:
            st, new = self._rig_locked(rig_id)
            seq = sample.get("seq")
            gap, reset = 0, False
            if isinstance(seq, int):
                if st.last_seq is not None and seq <= st.last_seq:
                    if seq == st.last_seq or from_latest:
                        return new  # the same sample again (latest and live both delivered it)
                    reset = True
                    st.runs += 1
                    st.missing = 0
                    st.history.clear()
                    st.tares.clear()
                elif st.last_seq is not None and not st.after_latest:
                    gap = seq - st.last_seq - 1
                    st.missing += gap
                st.after_latest = from_latest
                st.last_seq = seq
            st.last = sample
            st.history.append({k: sample.get(k) for k in HISTORY_FIELDS})
            self._send_locked("sample", {"rig_id": rig_id, "sample": sample, "gap": gap, "missing": st.missing,
                                         "reset": reset, "new_rig": new})
        return new

    def on_status(self, rig_id: str, event: dict[str, Any]) -> bool:
        """A status event; ``tare_done`` becomes a tare mark at its frame's ``t_s``."""
        event = {**event, "rig_id": rig_id}
        with self._lock:
            st, new = self._rig_locked(rig_id)
            st.events.append(event)
            if isinstance(event.get("dropped_samples"), int):
                st.service_dropped = event["dropped_samples"]
            tare = None
            if event.get("event") == "tare_done":
                t_s = next((s["t_s"] for s in reversed(st.history) if s.get("frame") == event.get("frame")), None)
                if t_s is None and st.last is not None:
                    t_s = st.last.get("t_s")
                tare = {"t_s": t_s, "frame": event.get("frame"),
                        "reference_length_mm": event.get("reference_length_mm")}
                st.tares.append(tare)
            if event.get("event") == "preview_error":
                st.preview_error = str(event.get("reason") or "the service cannot encode the preview")
            self._send_locked("status", {"rig_id": rig_id, "event": event, "tare": tare,
                                         "service_dropped": st.service_dropped, "new_rig": new,
                                         "preview_error": st.preview_error})
        return new

    def on_alive(self, rig_id: str, alive: bool) -> bool:
        """The rig's liveliness token appeared (``True``) or went (``False``)."""
        with self._lock:
            st, new = self._rig_locked(rig_id)
            st.alive = alive
            self._send_locked("alive", {"rig_id": rig_id, "alive": alive, "new_rig": new})
        return new

    def on_calibration(self, rig_id: str, calibration: dict[str, Any] | None, error: str | None = None) -> None:
        """The rig's calibration summary (or why there is none)."""
        with self._lock:
            st, new = self._rig_locked(rig_id)
            st.calibration, st.calibration_error = calibration, error
            self._send_locked("calibration", {"rig_id": rig_id, "calibration": calibration, "error": error,
                                              "new_rig": new})

    def on_preview(self, rig_id: str, jpeg: bytes | None, meta: dict[str, Any] | None,
                   error: str | None = None) -> None:
        """A preview JPEG (kept; the page fetches it) and its metadata, or why it is unusable."""
        with self._lock:
            st, new = self._rig_locked(rig_id)
            if error is None:
                st.preview, st.preview_meta, st.preview_error = jpeg, meta, None
            else:
                st.preview_error = error
            self._send_locked("preview", {"rig_id": rig_id, "meta": st.preview_meta, "error": st.preview_error,
                                          "new_rig": new})

    def close(self) -> None:
        """Tell every page's stream to end."""
        with self._lock:
            clients, self._clients = list(self._clients), set()
        for c in clients:
            c.overrun = True
            try:
                c.queue.put_nowait(None)
            except queue.Full:
                pass
