"""A small client for other processes: subscribe to strain, get the latest sample, send tare.

Example (a running ``suture-strain serve --rig-id rig1`` on this machine)::

    from service.client import StrainClient

    with StrainClient(rig_id="rig1", connect=["tcp/127.0.0.1:7447"]) as client:
        print(client.alive_rigs())                 # ['rig1']
        print(client.latest())                     # the last sample (dict) or None
        for sample in client.samples(timeout_s=5.0):
            if sample["status"] == "ok":
                print(f"{sample['frame']}: strain {100 * sample['strain']:.3f} %")

Samples are the ``suture_strain/v1`` records (strain is a *fraction*; ``None`` unless
``status == "ok"``) plus ``seq``, ``t_capture_ns``, ``t_publish_ns``; the client adds ``received``
(``{"key", "rig_id", "t_receive_ns"}``, a field the schema knows) and, for convenience, ``rig_id`` (from
the key) and ``t_receive_ns`` at the top level (:func:`record_of` drops those two: a valid record).

History and gaps (default ``history=True``): strain samples are received through a zenoh-ext
``AdvancedSubscriber`` with history (a late joiner first gets the samples still in the publisher's cache,
``serve --history-s``, then the live ones) and recovery (a sample missed while a router restarted is
fetched from the cache), each ``seq`` once, in order. A sample that could not be recovered (older than
the cache) is counted in :attr:`StrainClient.missed` and reported to ``on_miss``. ``history=False``: a
plain subscriber (live samples only). See ``docs/zenoh.md``.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext as zext

from mono_core.errors import InputError, SutureStrainError
from service.publisher import _RIG_ID_RE
from service.zenoh_config import DEFAULT_CONNECT, build_config

log = logging.getLogger(__name__)

Sample = dict[str, Any]


#: Fields a client adds to a received sample at the top level, for convenience (not in the schema).
CONVENIENCE_FIELDS = ("rig_id", "t_receive_ns")


class ClientError(SutureStrainError):
    """A request to a rig failed (no reply, or the rig replied with an error)."""


def record_of(sample: Sample) -> Sample:
    """A received strain sample as a valid ``suture_strain/v1`` record (without :data:`CONVENIENCE_FIELDS`)."""
    return {k: v for k, v in sample.items() if k not in CONVENIENCE_FIELDS}


def _rig_from_key(key: str, root: str) -> str | None:
    """``suture_strain/<rig>/v1/...`` -> ``<rig>`` (``None`` for custom prefixes)."""
    parts = key.split("/")
    if root == "suture_strain" and len(parts) >= 3 and parts[0] == "suture_strain" and parts[2] == "v1":
        return parts[1]
    return None


class StrainClient:
    """Connect to one rig (or all: ``rig_id='*'``) of the suture-strain service.

    Parameters
    ----------
    rig_id : str
        The rig name, or ``'*'`` for every rig under ``suture_strain/*/v1``.
    connect : sequence of str
        Endpoints of a router or a ``serve`` peer (default ``tcp/127.0.0.1:7447``).
    key_prefix : str, optional
        A custom prefix used by ``serve --key-prefix`` (then ``rig_id`` is informative only).
    mode : {"client", "peer"}
        Session mode; ``client`` (default) works with a router or a ``serve`` peer in between.
    connect_timeout_s : float
        How long :meth:`open` waits for the endpoint (s); then :class:`ClientError`.
    zenoh_config : str or Path, optional
        A full Zenoh configuration (e.g. TLS ``root_ca_certificate``), options layered on top.
    queue_size : int
        Samples buffered for :meth:`samples`; when full, the oldest are dropped.
    history : bool
        Strain through an advanced subscriber with history and recovery (see the module docstring);
        ``False``: a plain subscriber, live samples only.
    on_miss : callable, optional
        ``on_miss(rig_id, n)``: ``n`` strain samples of ``rig_id`` were missed and could not be recovered
        (called on a Zenoh thread; with ``history`` only).
    """

    def __init__(
        self,
        rig_id: str = "*",
        connect: Sequence[str] = DEFAULT_CONNECT,
        *,
        key_prefix: str | None = None,
        mode: str = "client",
        zenoh_config: str | Path | None = None,
        queue_size: int = 4096,
        connect_timeout_s: float = 5.0,
        history: bool = True,
        on_miss: Callable[[str | None, int], None] | None = None,
    ) -> None:
        if rig_id != "*" and not _RIG_ID_RE.match(rig_id):
            raise InputError(f"rig_id: expected a rig name or '*', got {rig_id!r}")
        self.rig_id = rig_id
        self.prefix = key_prefix.strip("/") if key_prefix else f"suture_strain/{rig_id}/v1"
        self._root = "custom" if key_prefix else "suture_strain"
        self._conf = build_config(mode=mode, connect=list(connect), config_file=zenoh_config,
                                  connect_timeout_s=connect_timeout_s)
        self._session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self._queue: queue.Queue[Sample] = queue.Queue(maxsize=queue_size)
        self._iter_sub: Any = None
        self._lock = threading.Lock()
        self.history = bool(history)
        self._on_miss = on_miss
        self._missed: dict[str | None, int] = {}
        self._sources: dict[tuple[str, int], str | None] = {}  # advanced publisher id -> rig

    # ------------------------------------------------------------------ lifetime
    def open(self) -> StrainClient:
        """Open the Zenoh session (done by ``with``)."""
        if self._session is None:
            try:
                self._session = zenoh.open(self._conf)
            except zenoh.ZError as exc:
                raise ClientError(f"cannot open a Zenoh session: {exc}") from exc
        return self

    def close(self) -> None:
        """Undeclare subscribers and close the session. Idempotent."""
        with self._lock:
            subs, self._subs, self._iter_sub = self._subs, [], None
        for sub in subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> StrainClient:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The open session."""
        if self._session is None:
            raise ClientError("the client is not open (use 'with StrainClient(...) as c:')")
        return self._session

    @property
    def missed(self) -> dict[str | None, int]:
        """Strain samples missed and not recovered so far, per rig (advanced subscribers only)."""
        with self._lock:
            return dict(self._missed)

    # ------------------------------------------------------------------ decoding
    def _decode(self, sample: zenoh.Sample, *, record: bool = False) -> Sample | None:
        t_receive_ns = time.time_ns()
        key = str(sample.key_expr)
        try:
            data = json.loads(sample.payload.to_bytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            log.warning("undecodable sample on %s: %s", key, exc)
            return None
        if not isinstance(data, dict):
            log.warning("sample on %s is not a JSON object", key)
            return None
        rig = _rig_from_key(key, self._root)
        data["t_receive_ns"] = t_receive_ns
        data.setdefault("rig_id", rig)
        if record:
            data["received"] = {"key": key, "rig_id": rig, "t_receive_ns": t_receive_ns}
            info = sample.source_info
            if info is not None:  # an advanced publisher: remember whose misses are whose
                sid = info.source_id
                self._sources[(str(sid.zid), int(sid.eid))] = data["rig_id"]
        return data

    def _miss(self, miss: Any) -> None:  # on a Zenoh thread
        sid = miss.source
        rig = self._sources.get((str(sid.zid), int(sid.eid)))
        with self._lock:
            self._missed[rig] = self._missed.get(rig, 0) + int(miss.nb)
        log.warning("%d strain sample(s) of rig %s missed and not recoverable (older than its history)",
                    miss.nb, rig or "?")
        if self._on_miss is not None:
            try:
                self._on_miss(rig, int(miss.nb))
            except Exception:  # a user bug must not kill the Zenoh thread silently
                log.exception("on_miss callback raised")

    def _declare(self, topic: str, handler: Callable[[zenoh.Sample], None]) -> list[Any]:
        """Declare a subscriber of ``<prefix>/<topic>``; returns what to undeclare, in order."""
        key = f"{self.prefix}/{topic}"
        if topic == "strain" and self.history:
            sub = zext.declare_advanced_subscriber(
                self.session, key, handler,
                history=zext.HistoryConfig(detect_late_publishers=True),
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            )
            return [sub.sample_miss_listener(self._miss), sub]
        return [self.session.declare_subscriber(key, handler)]

    # ------------------------------------------------------------------ subscribe
    def subscribe(self, callback: Callable[[Sample], None], *, topic: str = "strain") -> None:
        """Call ``callback(sample)`` for every sample on ``<prefix>/<topic>`` (from a Zenoh thread).

        Parameters
        ----------
        callback : callable
            Receives a dict; must return quickly (it runs on a Zenoh thread).
        topic : {"strain", "status"}
        """

        def on_sample(sample: zenoh.Sample) -> None:
            data = self._decode(sample, record=topic == "strain")
            if data is not None:
                try:
                    callback(data)
                except Exception:  # a user bug must not kill the Zenoh thread silently
                    log.exception("strain callback raised")

        declared = self._declare(topic, on_sample)
        with self._lock:
            self._subs.extend(declared)

    def _enqueue(self, data: Sample) -> None:
        while True:
            try:
                self._queue.put_nowait(data)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass

    def samples(self, *, timeout_s: float | None = None, topic: str = "strain") -> Iterator[Sample]:
        """Iterate over arriving samples; stops when none arrives for ``timeout_s`` seconds.

        The subscription is declared by the (first) call itself, not by the first ``next``, and
        stays for the client's lifetime, so a second call resumes where the first one stopped.

        Parameters
        ----------
        timeout_s : float, optional
            ``None``: wait forever.
        topic : {"strain", "status"}
            Only on the first call.
        """
        with self._lock:
            need = self._iter_sub is None
        if need:
            declared = self._declare(
                topic, lambda s: (d := self._decode(s, record=topic == "strain")) is not None and self._enqueue(d))
            with self._lock:
                self._iter_sub = declared[-1]
                self._subs.extend(declared)
        return self._drain(timeout_s)

    def _drain(self, timeout_s: float | None) -> Iterator[Sample]:
        while True:
            try:
                yield self._queue.get(timeout=timeout_s)
            except queue.Empty:
                return

    # ------------------------------------------------------------------ queries
    def _get(self, suffix: str, *, timeout_s: float) -> list[Sample]:
        replies = self.session.get(f"{self.prefix}/{suffix}", timeout=timeout_s)
        out, errors = [], []
        for reply in replies:
            if reply.ok is not None:
                data = self._decode(reply.ok, record=suffix == "latest")
                if data is not None:
                    out.append(data)
            else:
                try:
                    errors.append(reply.err.payload.to_string())
                except Exception:  # noqa: BLE001 - keep what we can
                    errors.append("error")
        if not out and errors:
            raise ClientError(f"{self.prefix}/{suffix}: {'; '.join(errors)}")
        return out

    def latest(self, *, timeout_s: float = 2.0) -> Sample | None:
        """The last sample of the rig (the newest ``t_publish_ns`` when several rigs answer).

        Returns ``None`` when no rig answers or none has published yet.
        """
        try:
            got = self._get("latest", timeout_s=timeout_s)
        except ClientError:
            return None
        return max(got, key=lambda d: d.get("t_publish_ns") or 0) if got else None

    def latest_all(self, *, timeout_s: float = 2.0) -> list[Sample]:
        """The last sample of every answering rig."""
        try:
            return self._get("latest", timeout_s=timeout_s)
        except ClientError:
            return []

    def calibration(self, *, timeout_s: float = 2.0) -> dict[str, Any]:
        """The rig summary (from its ``calibration.json``).

        Raises
        ------
        ClientError
            If no rig answers or it has no summary.
        """
        got = self._get("calibration", timeout_s=timeout_s)
        if not got:
            raise ClientError(f"{self.prefix}/calibration: no rig answered within {timeout_s} s")
        return got[0]

    def tare(self, *, timeout_s: float = 5.0) -> dict[str, Any]:
        """Re-zero the reference of the rig (a surgeon's "zero" button).

        Returns
        -------
        dict
            ``reference_length_mm`` (mm; ``None`` while the reference is collected from the next
            frames) and ``state`` (``done`` or ``collecting``).

        Raises
        ------
        ClientError
            If ``rig_id`` is ``'*'`` (tare one rig at a time), no rig answers, or the rig failed.
        """
        if self.rig_id == "*" and self._root == "suture_strain":
            raise ClientError("tare: choose one rig (rig_id='*' would re-zero every rig)")
        got = self._get("control/tare", timeout_s=timeout_s)
        if not got:
            raise ClientError(f"{self.prefix}/control/tare: no rig answered within {timeout_s} s")
        return got[0]

    def alive_rigs(self, *, timeout_s: float = 1.0) -> list[str]:
        """Names of the rigs whose liveliness token is present (sorted)."""
        replies = self.session.liveliness().get(f"{self.prefix}/alive", timeout=timeout_s)
        rigs = set()
        for reply in replies:
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                rigs.add(_rig_from_key(key, self._root) or key.removesuffix("/alive"))
        return sorted(rigs)

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(rig, alive)`` when a rig appears (``True``) or disappears (``False``).

        Rigs present at the time of the call are reported at once; each change is reported once (a token
        declared while the subscriber's history query runs is delivered by both: the second is dropped).
        """
        alive: set[str] = set()

        def on_token(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            rig = _rig_from_key(key, self._root) or key.removesuffix("/alive")
            up = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                if (key in alive) == up:
                    return
                if up:
                    alive.add(key)
                else:
                    alive.discard(key)
            try:
                callback(rig, up)
            except Exception:
                log.exception("liveliness callback raised")

        sub = self.session.liveliness().declare_subscriber(f"{self.prefix}/alive", on_token, history=True)
        with self._lock:
            self._subs.append(sub)
