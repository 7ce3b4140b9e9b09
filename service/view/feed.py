"""The view's Zenoh side: subscribe to one rig (or all) and feed :class:`service.view.hub.Hub`.

Subscriptions under ``suture_strain/<rig>/v1`` (``<rig>`` may be ``*``): ``strain`` through zenoh-ext's
advanced subscriber with history and recovery (a view opened late gets the samples still in the service's
cache, ``serve --history-s``, and a sample lost on the way is recovered from it, as ``listen`` does),
``status``, ``preview`` and the liveliness tokens ``alive`` (with history: rigs already up are reported at
once). Queries: ``latest`` :data:`LATEST_DELAY_S` after the session opens, for the rigs whose history brought
nothing (``--history-s 0``, or a publisher without a cache), ``calibration`` when a rig appears or comes
back, ``control/tare`` on the page's Zero button.

The session is opened in the background and retried until it works, so the page can say what is wrong
(an unreachable endpoint, a rig that never appears) instead of the command failing; once open, Zenoh
reconnects by itself, and the connection state is polled and shown. Zenoh callbacks only hand data to
the hub (non-blocking); queries run on a worker thread of their own.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext as zext

from service.view.hub import Hub
from service.zenoh_config import build_config

log = logging.getLogger(__name__)

#: Seconds between attempts to open the Zenoh session while the endpoint cannot be reached.
RETRY_S = 2.0
#: Seconds after which a rig that has not appeared is reported on the command line.
ABSENT_WARNING_S = 5.0
QUERY_TIMEOUT_S = 3.0
TARE_TIMEOUT_S = 5.0
#: Seconds after the subscription before the ``latest`` query: the advanced subscriber's history comes first
#: (a ``latest`` sample arriving before older history samples would look like a restarted service to the hub).
LATEST_DELAY_S = 1.0


class TareError(Exception):
    """The tare request got no reply or an error reply."""


def _rig_of(key: str) -> str | None:
    parts = str(key).split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == "suture_strain" and parts[2] == "v1" else None


def _decode_json(payload: bytes) -> Any:
    return json.loads(payload.decode("utf-8"))


class ZenohFeed:
    """Subscribe, query and keep the hub up to date.

    Parameters
    ----------
    hub : Hub
    rig_id : str
        A rig name or ``'*'``.
    connect : sequence of str
        Endpoints (a ``serve`` peer or a router).
    mode : str
        Zenoh session mode (``client`` by default).
    zenoh_config : str or Path, optional
        A full Zenoh configuration file.
    """

    def __init__(self, hub: Hub, *, rig_id: str, connect: Sequence[str], mode: str = "client",
                 zenoh_config: str | Path | None = None) -> None:
        self.hub = hub
        self.rig_id = rig_id
        self.connect = list(connect)
        self.prefix = f"suture_strain/{rig_id}/v1"
        # validated now (a bad file or endpoint is a command-line error); opening is retried later
        self._conf_args = {"mode": mode, "connect": self.connect, "config_file": zenoh_config,
                           "connect_timeout_s": RETRY_S}
        build_config(**self._conf_args)
        self._session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._jobs: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self._seen: set[str] = set()
        self._sampled: set[str] = set()  # rigs of which a strain sample (live or history) arrived
        self._thread = threading.Thread(target=self._run, name="view-zenoh", daemon=True)
        self._worker = threading.Thread(target=self._work, name="view-queries", daemon=True)

    def start(self) -> ZenohFeed:
        self._thread.start()
        self._worker.start()
        return self

    # ------------------------------------------------------------------ session
    def _run(self) -> None:
        where = ", ".join(self.connect)
        warned = False
        self.hub.on_feed("connecting", f"connecting to Zenoh at {where}")
        while not self._stop.is_set():
            try:
                self._session = zenoh.open(build_config(**self._conf_args))
                break
            except zenoh.ZError as exc:
                why = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()  # Zenoh's own source location
                msg = (f"cannot reach the Zenoh endpoint {where} ({why}); is 'suture-strain serve' running there? "
                       f"retrying every {RETRY_S:g} s")
                if not warned:  # logged before it is shown: whoever sees the state finds the log line
                    log.warning("%s", msg)
                    warned = True
                self.hub.on_feed("error", msg)
                self._stop.wait(RETRY_S)
        if self._session is None:
            return
        log.info("connected to Zenoh at %s; watching %s", where, self.prefix)
        try:
            self._declare(self._session)
        except zenoh.ZError as exc:
            self.hub.on_feed("error", f"cannot subscribe to {self.prefix}: {exc}")
            log.error("cannot subscribe to %s: %s", self.prefix, exc)
            return
        self.hub.on_feed("connected", f"connected to {where}")
        t_open = time.monotonic()
        latest_due = True
        absent_warned = False
        while not self._stop.wait(min(0.5, LATEST_DELAY_S)):
            if latest_due and time.monotonic() - t_open >= LATEST_DELAY_S:
                latest_due = False
                self._jobs.put(("latest", self.rig_id))
            try:
                info = self._session.info
                n = len(list(info.peers_zid())) + len(list(info.routers_zid()))
            except zenoh.ZError:
                n = 0
            if n:
                self.hub.on_feed("connected", f"connected to {where}")
            else:
                self.hub.on_feed("disconnected", f"lost the connection to {where}; reconnecting")
            if not absent_warned and not self.hub.rigs() and time.monotonic() - t_open > ABSENT_WARNING_S:
                absent_warned = True
                what = "no rig" if self.rig_id == "*" else f"rig {self.rig_id!r}"
                log.warning("%s seen under %s within %g s (no liveliness token, no sample)", what, self.prefix,
                            ABSENT_WARNING_S)

    def _declare(self, s: zenoh.Session) -> None:
        p = self.prefix
        strain = zext.declare_advanced_subscriber(
            s, f"{p}/strain", self._on_strain,
            history=zext.HistoryConfig(detect_late_publishers=True),
            recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        )
        self._subs = [
            strain,
            s.declare_subscriber(f"{p}/status", self._on_status),
            s.declare_subscriber(f"{p}/preview", self._on_preview),
            s.liveliness().declare_subscriber(f"{p}/alive", self._on_alive, history=True),
        ]

    def _new_rig(self, rig: str) -> None:
        if rig not in self._seen:
            self._seen.add(rig)
            self._jobs.put(("calibration", rig))

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_strain(self, sample: zenoh.Sample) -> None:
        rig = _rig_of(sample.key_expr)
        try:
            data = _decode_json(sample.payload.to_bytes())
        except ValueError as exc:
            log.warning("undecodable sample on %s: %s", sample.key_expr, exc)
            return
        if rig is None or not isinstance(data, dict):
            return
        data["t_receive_ns"] = time.time_ns()
        self._sampled.add(rig)
        self.hub.on_sample(rig, data)
        self._new_rig(rig)

    def _on_status(self, sample: zenoh.Sample) -> None:
        rig = _rig_of(sample.key_expr)
        try:
            event = _decode_json(sample.payload.to_bytes())
        except ValueError:
            return
        if rig is None or not isinstance(event, dict):
            return
        self.hub.on_status(rig, event)
        if event.get("event") == "started":  # a (re)started service: its calibration may have changed
            self._jobs.put(("calibration", rig))
        self._new_rig(rig)

    def _on_preview(self, sample: zenoh.Sample) -> None:
        rig = _rig_of(sample.key_expr)
        if rig is None:
            return
        jpeg = sample.payload.to_bytes()
        meta: dict[str, Any] = {}
        if sample.attachment is not None:
            try:
                meta = _decode_json(sample.attachment.to_bytes())
            except ValueError:
                meta = {}
        if not jpeg.startswith(b"\xff\xd8\xff"):
            self.hub.on_preview(rig, None, None, error=f"the preview on {sample.key_expr} is not a JPEG image "
                                                       f"({len(jpeg)} bytes starting {jpeg[:4].hex()})")
            return
        meta["t_receive_ns"] = time.time_ns()
        meta["bytes"] = len(jpeg)
        self.hub.on_preview(rig, jpeg, meta)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rig = _rig_of(sample.key_expr)
        if rig is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.hub.on_alive(rig, alive)
        if alive:
            self._jobs.put(("calibration", rig))
            self._seen.add(rig)

    # ------------------------------------------------------------------ queries (worker thread)
    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            kind, rig = job
            try:
                if kind == "calibration":
                    self._fetch_calibration(rig)
                elif kind == "latest":
                    self._fetch_latest()
            except Exception:  # noqa: BLE001 - a failed query must not end the view
                log.exception("query %s for %s failed", kind, rig)

    def _get(self, key: str, timeout_s: float) -> tuple[list[tuple[str, Any]], list[str]]:
        s = self._session
        if s is None:
            return [], ["not connected to Zenoh"]
        ok, errors = [], []
        for reply in s.get(key, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    ok.append((str(reply.ok.key_expr), _decode_json(reply.ok.payload.to_bytes())))
                except ValueError as exc:
                    errors.append(f"undecodable reply: {exc}")
            else:
                try:
                    err = _decode_json(reply.err.payload.to_bytes())
                    errors.append(str(err.get("error", err)) if isinstance(err, dict) else str(err))
                except ValueError:
                    errors.append(reply.err.payload.to_string())
        return ok, errors

    def _fetch_calibration(self, rig: str) -> None:
        ok, errors = self._get(f"suture_strain/{rig}/v1/calibration", QUERY_TIMEOUT_S)
        if ok and isinstance(ok[0][1], dict):
            self.hub.on_calibration(rig, ok[0][1])
        else:
            self.hub.on_calibration(rig, None, "; ".join(errors) or f"no reply within {QUERY_TIMEOUT_S:g} s")

    def _fetch_latest(self) -> None:
        ok, _ = self._get(f"{self.prefix}/latest", QUERY_TIMEOUT_S)
        for key, data in ok:
            rig = _rig_of(key)
            if rig is not None and rig not in self._sampled and isinstance(data, dict):  # history came first
                data["t_receive_ns"] = time.time_ns()
                self.hub.on_sample(rig, data, from_latest=True)
                self._new_rig(rig)

    def tare(self, rig: str) -> dict[str, Any]:
        """Ask the rig to re-zero its reference (blocks up to :data:`TARE_TIMEOUT_S`).

        Raises
        ------
        TareError
            No reply, or the rig replied with an error (the message says which).
        """
        ok, errors = self._get(f"suture_strain/{rig}/v1/control/tare", TARE_TIMEOUT_S)
        if ok:
            return ok[0][1]
        raise TareError("; ".join(errors) or f"rig {rig!r} did not answer within {TARE_TIMEOUT_S:g} s")

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        """Undeclare and close the session. Idempotent."""
        self._stop.set()
        self._jobs.put(None)
        self._thread.join(timeout=RETRY_S + 1.0)
        self._worker.join(timeout=QUERY_TIMEOUT_S + 1.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subs = []
        if self._session is not None:
            self._session.close()
            self._session = None
