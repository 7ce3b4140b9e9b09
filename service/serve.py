"""``suture-strain serve``: measure from a stereo source and publish over Zenoh, surviving faults.

The frame loop (:func:`serve_frames`) runs in the calling thread; frames are read by a reader thread
(so a camera that hangs cannot freeze the loop or the shutdown), each record is published at once by the
frame loop itself through a :class:`service.publisher.StrainPublisher` (an advanced publisher with a
history cache; the put never waits on the network for more than Zenoh's ``wait_before_drop``), then
written to ``--record`` (flushed per frame: measured samples are never lost).

Latency (``docs/zenoh.md``, ``bench/bench_latency.py``): by default (:func:`run_serve`) the source is decoded
and measured in a worker process of its own session (:mod:`service.serve_worker`); the frame loop here gets
each frame's record through a pipe and only stamps, puts, records and reports. A process that spends 8-13 ms
of CPU per frame before its put has used up its scheduler slice and its scheduling group's share just then,
and the put and Zenoh's I/O threads wait for other tasks (p99 5-35 ms measured; a few ms with the worker).
On 2 or more CPUs the worker runs on all CPUs but the lowest-numbered one, at ``SCHED_IDLE``, and this process
(the frame loop, Zenoh's I/O threads) on that one (``--compute-cpus``, ``--service-cpus``,
``--compute-priority``; :mod:`service.compute_sched`): a Zenoh thread woken by the put then never waits behind
the decoding or the measurement, and a woken subscriber preempts the worker.
In-process (``--measure-in-process``, ``--preview-hz``, or :func:`serve_frames` called directly), the reader
decodes the next frame only once the current one is published (or after 50 ms at most), at nice +5.

``--wait-subscriber`` holds the first frame until a subscriber matches ``<prefix>/strain`` (Zenoh
matching status; at most ``--wait-timeout-s``, then ``no_subscriber`` and the run goes on): a
subscriber started together with the service then receives every sample.

Status events (``<prefix>/status``): ``no_subscriber``, ``started``, ``tracking_acquired`` / ``tracking_lost`` (the record
status enters / leaves ``ok``), ``tare_done`` (a reference length is set), ``frame_error`` (first corrupt
or wrong-size frame of a run), ``source_stalled`` (no frame for ``--stall-timeout-s``), ``source_ended``
(with the source's reason), ``error`` (the pipeline raised on a frame: the frame is recorded as
``error``, the loop goes on), ``dropped`` (samples whose put failed so far), ``stopped``.

SIGINT / SIGTERM stop the loop after the current frame: the status ``stopped`` is published, files are
flushed and closed, the session is closed, exit code 130 (as ``measure``). A second signal aborts waiting
for the reader. A failed start (the listen port taken, no router within ``--connect-timeout-s``) exits
with 2 and leaves an existing ``--record`` file untouched: it is opened only once the session is up.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, TimeoutError as FutureTimeout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from mono_core.errors import InputError, SutureStrainError
from service.compute_sched import ComputeSched, apply_to_process, format_cpu_list, resolve_cpus
from service.live_outputs import ServeExtras
from service.outputs import JsonlWriter, check_output_paths
from service.publisher import DEFAULT_HISTORY_SAMPLES, StrainPublisher, key_prefix_for
from service.serve_args import (  # the options of serve: service.serve_args (light)
    DEFAULT_COMPUTE_CPUS,
    DEFAULT_COMPUTE_PRIORITY,
    DEFAULT_SERVICE_CPUS,
    DEFAULT_STALL_TIMEOUT_S,
)
from service.sources import DECODER_NICE, lower_thread_priority, put_until_stopped
from service.warmup import warm_up
from service.zenoh_config import DEFAULT_LISTEN, _get, config_from_args

log = logging.getLogger(__name__)

#: Seconds a tare request waits for the frame loop.
TARE_TIMEOUT_S = 3.0
#: Exit code of a run stopped by SIGINT / SIGTERM (everything measured so far is recorded).
EXIT_INTERRUPTED = 130
_DROPPED_REPORT_PERIOD_S = 1.0


@dataclass(frozen=True)
class ServeSummary:
    """What a :func:`serve_frames` run did."""

    frames: int
    frames_ok: int
    frames_error: int
    published: int
    dropped: int
    recorded: int
    end: str  # "source_ended" | "stopped"
    end_reason: str | None


# ------------------------------------------------------------------------------------- helpers
def _as_dict(record: Any) -> dict[str, Any]:
    return dict(record.to_dict()) if hasattr(record, "to_dict") else dict(record)


def _error_record(frame: Any, reason: str) -> Any:
    """A ``status: error`` record for a frame (a :class:`service.schema.StrainRecord`)."""
    from service.schema import StrainRecord

    return StrainRecord(frame=int(frame.index), t_s=float(frame.t_s), status="error", reason=reason)


class _TareBridge:
    """Runs tare requests (from a Zenoh thread) on the frame-loop thread."""

    def __init__(self, pipeline: Any) -> None:
        self._pipeline = pipeline
        self._requests: queue.SimpleQueue[Future] = queue.SimpleQueue()
        self.active = True

    def request(self) -> float | None:  # called on a Zenoh thread
        if not self.active:
            raise SutureStrainError("the service is not measuring")
        fut: Future = Future()
        self._requests.put(fut)
        try:
            return fut.result(timeout=TARE_TIMEOUT_S)
        except FutureTimeout:
            raise SutureStrainError(f"the frame loop did not answer within {TARE_TIMEOUT_S} s") from None

    def service(self) -> list[float | None]:  # called on the frame-loop thread
        done = []
        while True:
            try:
                fut = self._requests.get_nowait()
            except queue.Empty:
                return done
            try:
                ref = self._pipeline.tare()
                ref = None if ref is None else float(ref)
                fut.set_result(ref)
                done.append(ref)
            except Exception as exc:
                fut.set_exception(exc)

    def fail_pending(self, why: str) -> None:
        self.active = False
        while True:
            try:
                self._requests.get_nowait().set_exception(SutureStrainError(why))
            except queue.Empty:
                return


_END = object()
#: Seconds the reader waits for the frame loop to publish the previous frame before reading the next one.
_GATE_TIMEOUT_S = 0.05
#: Nice increment of the in-process reader (decoder) thread with ``decoder_priority="nice"`` (Linux).
READER_NICE = DECODER_NICE


def _gated(frames: Iterable[Any], gate: threading.Event | None, stop: threading.Event) -> Iterable[Any]:
    """``frames``, each next one read only once ``gate`` is set (the previous frame was published).

    The wait is bounded (:data:`_GATE_TIMEOUT_S`): a frame loop slower than the source does not hold the
    reader back for longer than that (a live camera keeps delivering its newest frame).
    """
    it = iter(frames)
    while not stop.is_set():
        if gate is not None:
            gate.wait(timeout=_GATE_TIMEOUT_S)
            gate.clear()
        try:
            frame = next(it)
        except StopIteration:
            return
        yield frame


def _reader(frames: Iterable[Any], out: queue.Queue, stop: threading.Event, live: bool,
            gate: threading.Event | None = None, priority: str = "nice") -> None:
    """Feed frames into ``out`` (drop the oldest when ``live`` and full); ``_END`` at the end.

    With ``gate``, the next frame is read (decoded) only once the frame loop set it, after publishing the
    previous one (see the module docstring), or after :data:`_GATE_TIMEOUT_S`; the thread runs at a lower
    priority (``priority``: :func:`service.sources.lower_thread_priority`).
    """
    why_not = lower_thread_priority(priority)
    if why_not:
        log.debug("could not lower the reader thread's priority (%s): %s", priority, why_not)
    try:
        for frame in _gated(frames, gate, stop):
            while not stop.is_set():
                try:
                    out.put(frame, timeout=0.1)
                    break
                except queue.Full:
                    if live:  # a live camera: the newest frame matters, skip the oldest
                        try:
                            out.get_nowait()
                        except queue.Empty:
                            pass
            if stop.is_set():
                break
    except Exception as exc:  # a source failing mid-way: end the run with a reason
        log.warning("source failed: %s", exc)
        put_until_stopped(out, ("__source_failed__", f"{type(exc).__name__}: {exc}"), stop, timeout_s=0.1)
    put_until_stopped(out, _END, stop, timeout_s=0.1)


# ------------------------------------------------------------------------------------- the loop
def serve_frames(
    frames: Iterable[Any],
    pipeline: Any,
    publisher: StrainPublisher,
    *,
    recorder: JsonlWriter | None = None,
    stop: threading.Event | None = None,
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
    live: bool = False,
    source_end_reason: Callable[[], str | None] | None = None,
    started_info: Mapping[str, Any] | None = None,
    wait_subscriber_s: float | None = None,
    on_record: Callable[[Any, dict[str, Any], int], None] | None = None,
    latency_trace: list[dict[str, int]] | None = None,
    decoder_priority: str = "nice",
) -> ServeSummary:
    """Process frames, record and publish each record, publish status events.

    Parameters
    ----------
    frames : iterable of Frame
        ``service.sources.Frame``-like objects (``index``, ``t_s``, ``t_capture_ns``, ``left``,
        ``right``, ``error``).
    pipeline : object
        ``process(frame) -> StrainRecord`` (or dict with the schema fields) and ``tare() -> float | None``.
    publisher : StrainPublisher
        Its tare callback should be :meth:`tare_callback` of the bridge this function installs; pass
        a publisher created with ``tare_callback=None`` and this function wires it.
    recorder : optional
        Every record is written (and flushed) with the ``seq`` of its sample.
    stop : threading.Event, optional
        Set it (e.g. from a signal handler) to end the run after the current frame.
    stall_timeout_s : float
        Seconds without a frame before ``source_stalled`` (s).
    live : bool
        A live camera: when the loop is slower than the camera, the oldest unread frame is skipped.
    source_end_reason : callable, optional
        Returns why the source ended (``Source.end_reason``), read at the end.
    started_info : mapping, optional
        Extra fields of the ``started`` event (source description, ...).
    wait_subscriber_s : float, optional
        Before the first frame, wait up to this long (s) for a subscriber of ``<prefix>/strain``
        (:meth:`StrainPublisher.wait_for_subscriber`); on timeout publish ``no_subscriber`` and go on.
    on_record : callable, optional
        ``on_record(frame, record_dict, seq)`` after each sample is handed to the publisher (previews,
        MCAP: :meth:`service.live_outputs.ServeExtras.on_record`); must return at once and never raise.
    latency_trace : list, optional
        Gets one dict per published sample with the wall-clock times (ns) of each hand-off: ``seq``,
        ``t_capture_ns``, ``t_sent_ns`` (the worker sent the record; 0 in-process), ``t_received_ns`` (read from
        the worker's pipe; 0 in-process), ``t_loop_ns`` (the frame loop got the frame), ``t_publish_ns`` (the
        stamp, just before the put) and ``t_put_returned_ns`` (``serve --latency-trace``, ``bench_latency.py``).
    decoder_priority : str
        CPU priority of the reader thread that pulls (decodes) the frames: ``idle``, ``nice`` (+5) or ``normal``
        (:func:`service.sources.lower_thread_priority`).

    Returns
    -------
    ServeSummary
    """
    stop = stop or threading.Event()
    bridge = _TareBridge(pipeline)
    publisher._tare_callback = bridge.request  # noqa: SLF001 - the loop owns the pipeline
    inbox: queue.Queue = queue.Queue(maxsize=2)
    reader_stop = threading.Event()
    gate = threading.Event()  # set after each published frame: the reader decodes the next one then
    gate.set()
    reader = threading.Thread(target=_reader, args=(frames, inbox, reader_stop, live, gate, decoder_priority),
                              name="frame-reader", daemon=True)

    n = n_ok = n_err = 0
    was_ok: bool | None = None
    in_error_run = False
    ref_seen: float | None = None
    stalled = False
    last_frame_t = time.monotonic()
    last_drop_report = (time.monotonic(), 0)
    end, end_reason = "stopped", None

    info = dict(started_info or {})
    if wait_subscriber_s is not None:
        t_wait = time.monotonic()
        matched = publisher.wait_for_subscriber(wait_subscriber_s, stop=stop)
        info["waited_for_subscriber_s"] = round(time.monotonic() - t_wait, 3)
        if not matched and not stop.is_set():
            log.warning("no subscriber within %g s: starting anyway", wait_subscriber_s)
            publisher.status("no_subscriber", reason=f"no subscriber of {publisher.key_prefix}/strain within "
                                                     f"{wait_subscriber_s:g} s")
    publisher.status("started", **info)
    last_frame_t = time.monotonic()
    reader.start()
    try:
        while True:
            if stop.is_set():
                break
            for ref in bridge.service():
                publisher.status("tare_requested", reference_length_mm=ref)
            try:
                item = inbox.get(timeout=0.05)
            except queue.Empty:
                if not stalled and time.monotonic() - last_frame_t > stall_timeout_s:
                    stalled = True
                    publisher.status("source_stalled", reason=f"no frame for {stall_timeout_s:g} s", frames=n)
                continue
            if item is _END:
                end = "source_ended"
                if end_reason is None and source_end_reason is not None:  # a source failure's reason stays
                    end_reason = source_end_reason()
                break
            if isinstance(item, tuple) and item and item[0] == "__source_failed__":
                end_reason = item[1]
                gate.set()
                continue
            frame = item
            t_loop_ns = time.time_ns()
            last_frame_t = time.monotonic()
            if stalled:
                stalled = False
                publisher.status("source_resumed", frame=int(frame.index))
            n += 1
            if getattr(frame, "error", None):
                record = _error_record(frame, str(frame.error))
            else:
                try:
                    record = pipeline.process(frame)
                except Exception as exc:  # a bug or a bad frame must not stop the service
                    log.exception("pipeline failed on frame %s", frame.index)
                    publisher.status("error", frame=int(frame.index), reason=f"{type(exc).__name__}: {exc}")
                    record = _error_record(frame, f"processing failed: {type(exc).__name__}: {exc}")
            data = _as_dict(record)
            status = data.get("status")
            if status == "error":
                n_err += 1
                if not in_error_run:
                    publisher.status("frame_error", frame=int(frame.index), reason=data.get("reason", ""),
                                     frames_error=n_err)
                in_error_run = True
            else:
                in_error_run = False
            is_ok = status == "ok"
            n_ok += is_ok
            if is_ok and was_ok is not True:
                publisher.status("tracking_acquired", frame=int(frame.index))
            elif not is_ok and was_ok is True and status != "error":
                publisher.status("tracking_lost", frame=int(frame.index), status=status, reason=data.get("reason", ""))
            if status != "error":
                was_ok = is_ok
            ref = data.get("reference_length_mm")
            if ref is not None and ref != ref_seen:
                publisher.status("tare_done", frame=int(frame.index), reference_length_mm=ref)
            ref_seen = ref if ref is not None else ref_seen
            seq, line = publisher.publish_line(data, t_capture_ns=int(frame.t_capture_ns))
            gate.set()  # published: the reader may decode the next frame now
            if latency_trace is not None:
                t_publish_ns, t_put_returned_ns = publisher.last_put_ns
                latency_trace.append({
                    "seq": seq, "t_capture_ns": int(frame.t_capture_ns), "t_sent_ns": getattr(frame, "t_sent_ns", 0),
                    "t_received_ns": getattr(frame, "t_received_ns", 0), "t_loop_ns": t_loop_ns,
                    "t_publish_ns": t_publish_ns, "t_put_returned_ns": t_put_returned_ns})
            if on_record is not None:
                on_record(frame, data, seq)
            if recorder is not None:
                recorder.write(line.decode("utf-8"))  # the sample as published, without t_publish_ns
            now = time.monotonic()
            if now - last_drop_report[0] > _DROPPED_REPORT_PERIOD_S:
                dropped = publisher.stats.dropped
                if dropped > last_drop_report[1]:
                    publisher.status("dropped", dropped_samples=dropped)
                last_drop_report = (now, dropped)
    finally:
        reader_stop.set()
        bridge.fail_pending("the service is stopping")
        while True:  # unblock a reader waiting on a full inbox
            try:
                inbox.get_nowait()
            except queue.Empty:
                break
        reader.join(timeout=1.0)
        if reader.is_alive():
            log.warning("frame reader did not stop within 1 s (blocked in the source); leaving it")
    if end == "source_ended":  # after the source's last sample, so that it counts every one of them
        publisher.flush(timeout_s=2.0)
        publisher.status("source_ended", reason=end_reason or "end of source", frames=n)
    stats = publisher.stats
    summary = ServeSummary(frames=n, frames_ok=n_ok, frames_error=n_err, published=stats.published,
                           dropped=stats.dropped, recorded=recorder.count if recorder else 0, end=end,
                           end_reason=end_reason)
    return summary


def install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    """SIGINT/SIGTERM set ``stop``; a second one raises ``KeyboardInterrupt``. Returns a restorer."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, _frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        log.info("signal %d: stopping", signum)
        stop.set()

    for s in old:
        signal.signal(s, handler)

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore


def run_service(
    frames: Iterable[Any],
    pipeline: Any,
    *,
    conf: zenoh.Config,
    key_prefix: str,
    rig_id: str,
    calibration: Mapping[str, Any] | None = None,
    record_path: str | Path | None = None,
    stop: threading.Event | None = None,
    history_samples: int = DEFAULT_HISTORY_SAMPLES,
    connect_timeout_s: float | None = None,
    extras_options: Mapping[str, Any] | None = None,
    warm_up_kernels: bool = True,
    before_frames: Callable[[], None] | None = None,
    **loop_options: Any,
) -> ServeSummary:
    """Open the session, publish, run :func:`serve_frames`, then shut everything down cleanly.

    Status ``stopped`` is always published last (with the summary), the record file is closed and
    the session is closed, also when the loop raises. The record file is opened (an existing one
    replaced) only once the session is open and the extras started: a failed start leaves it as it was.

    Parameters
    ----------
    history_samples : int
        Strain samples kept by the advanced publisher's cache (:class:`StrainPublisher`).
    connect_timeout_s : float, optional
        The connect timeout ``conf`` was built with (only used in the error message).
    extras_options : mapping, optional
        The keyword arguments of :class:`service.live_outputs.ServeExtras` (previews, MCAP, Foxglove).
    warm_up_kernels : bool
        Warm the numba kernels up in this process before the first frame (``False`` when the measurement
        runs in a :class:`service.serve_worker.MeasurementProcess`, which warms up its own).
    before_frames : callable, optional
        Called once the session is open and the publisher declared, before the record file is opened (e.g.
        :meth:`service.serve_worker.MeasurementProcess.wait_ready`); an exception it raises ends the start
        with the record file untouched.
    **loop_options
        Passed to :func:`serve_frames`.

    Raises
    ------
    InputError
        When the Zenoh session cannot be opened (the listen port is taken, no router answered).
    """
    recorder = None
    try:
        session = _open_session(conf, stop, connect_timeout_s=connect_timeout_s)
        if session is None:  # stopped while waiting for a router
            return ServeSummary(0, 0, 0, 0, 0, 0, "stopped", "stopped before the Zenoh session was open")
        try:
            # first (it may refuse: a taken port, an unwritable file); its status events go to the publisher below
            extras = ServeExtras(session, key_prefix, rig_id=rig_id,
                                 status=lambda event, **f: publisher.status(event, **f), **(extras_options or {}))
            publisher = StrainPublisher(session, key_prefix, rig_id=rig_id, calibration=calibration,
                                        history_samples=history_samples)
            try:  # a measurement process getting ready (peers see the rig meanwhile); then the record file
                if before_frames is not None:
                    before_frames()
                recorder = JsonlWriter(str(record_path), option="--record") if record_path else None
            except BaseException:
                publisher.close(timeout_s=0.5)
                extras.close()
                raise
            # the kernels before the first frame (with the session already open: peers can connect meanwhile)
            if warm_up_kernels:
                warm_up(stereo=bool(getattr(frames, "stereo", True)))
            summary = None
            try:
                summary = serve_frames(frames, pipeline, publisher, recorder=recorder, stop=stop,
                                       on_record=extras.on_record if extras.active else None, **loop_options)
            finally:
                fields = {} if summary is None else {
                    "frames": summary.frames, "frames_ok": summary.frames_ok, "frames_error": summary.frames_error,
                    "end": summary.end}
                publisher.flush(timeout_s=2.0)  # 'stopped' follows the last sample and counts it
                publisher.status("stopped", **fields)
                publisher.close(timeout_s=2.0)
                extras.close()  # after 'stopped': the recording ends with it
        finally:
            session.close()
    finally:
        if recorder is not None:
            recorder.close()
    stats = publisher.stats
    return ServeSummary(**{**summary.__dict__, "published": stats.published, "dropped": stats.dropped})


def _open_session(conf: zenoh.Config, stop: threading.Event | None, *,
                  connect_timeout_s: float | None = None) -> zenoh.Session | None:
    """Open a session in a helper thread so that a signal can interrupt waiting for a router.

    Returns ``None`` when ``stop`` was set first. In client mode Zenoh itself bounds the wait for the
    router (``connect/timeout_ms``, from ``--connect-timeout-s``).

    Raises
    ------
    InputError
        When Zenoh refuses the configuration (the listen port is taken) or no router answered in time.
    """
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:  # reported below
            box["error"] = exc

    th = threading.Thread(target=target, name="zenoh-open", daemon=True)
    th.start()
    warned = False
    t_start = time.monotonic()
    while th.is_alive():
        th.join(timeout=0.1)
        if stop is not None and stop.is_set() and th.is_alive():
            return None
        if th.is_alive() and not warned and time.monotonic() - t_start > 1.0:
            warned = True
            log.info("waiting for the Zenoh router (connect endpoints)...")
    if "error" in box:
        error = str(box["error"]).split(" at /", 1)[0]  # Zenoh appends its source location
        connect = _get(conf, "connect/endpoints") or []
        if "Unable to connect" in error and connect:
            waited = "" if connect_timeout_s is None else f" within {connect_timeout_s:g} s"
            raise InputError(f"no Zenoh router answered at {', '.join(connect)}{waited} (--connect; raise "
                             f"--connect-timeout-s, -1 waits forever): {error}") from None
        raise InputError(f"cannot open the Zenoh session (listen/connect endpoints): {error}") from None
    return box["session"]


def load_calibration_summary(rigdir: str | Path) -> dict[str, Any] | None:
    """The rig summary for ``<prefix>/calibration``: ``calibration.json`` if present, else ``None``."""
    path = Path(rigdir) / "calibration.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"--rig: {str(path)!r} is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"--rig: {str(path)!r} must hold a JSON object")
    return data


def _compute_sched(args: argparse.Namespace, in_process: bool
                   ) -> tuple[ComputeSched | None, frozenset[int] | None]:
    """The measurement worker's :class:`service.compute_sched.ComputeSched` and the service's own CPUs.

    Returns ``(None, None)`` in-process (nothing changed).

    Raises
    ------
    InputError
        An invalid ``--compute-cpus`` / ``--service-cpus``, or one of the three options given with an in-process
        measurement (``--measure-in-process``, ``--preview-hz``): there the frame loop that puts the samples is
        itself a compute thread.
    """
    given = {opt: getattr(args, attr, None) for opt, attr in (("--compute-priority", "compute_priority"),
                                                              ("--compute-cpus", "compute_cpus"),
                                                              ("--service-cpus", "service_cpus"))}
    if in_process:
        if any(v is not None for v in given.values()):
            raise InputError(f"{' / '.join(k for k, v in given.items() if v is not None)}: only with the measurement "
                             "worker, not with --measure-in-process or --preview-hz (use --decoder-priority there)")
        return None, None
    compute_cpus, service_cpus = resolve_cpus(given["--compute-cpus"] or DEFAULT_COMPUTE_CPUS,
                                              given["--service-cpus"] or DEFAULT_SERVICE_CPUS)
    return ComputeSched(given["--compute-priority"] or DEFAULT_COMPUTE_PRIORITY, compute_cpus), service_cpus


def run_serve(args: argparse.Namespace) -> int:
    """Run ``suture-strain serve`` from parsed arguments.

    Returns
    -------
    int
        0 when the source ended, :data:`EXIT_INTERRUPTED` (130) when a signal stopped it.
    """
    from service.pipeline import pipeline_from_args
    from service.sources import open_source
    from stereo.rig import Rig

    key_prefix = key_prefix_for(args.rig_id, args.key_prefix)
    # as a client of a router: wait for it at most --connect-timeout-s (interruptible, see _open_session),
    # then reconnect on restarts without limit
    conf = config_from_args(args, default_listen=DEFAULT_LISTEN, connect_timeout_s=args.connect_timeout_s)
    if (args.right is not None) != (args.left is not None):
        raise InputError("--left and --right go together")
    # nothing is opened (or truncated) before the session is up; a bad path is refused before anything starts
    check_output_paths([("--record", "jsonl", args.record), ("--mcap", "mcap", getattr(args, "mcap", None))],
                       inputs=(args.left, args.right, args.sbs))
    in_process = bool(getattr(args, "measure_in_process", False) or getattr(args, "preview_hz", None))
    compute, service_cpus = _compute_sched(args, in_process)  # before anything is opened
    rig = Rig.load(args.rig)
    calibration = load_calibration_summary(args.rig) or {}
    calibration.setdefault("rig_id", args.rig_id)
    calibration.setdefault("baseline_mm", getattr(rig, "baseline_mm", None))
    calibration.setdefault("imagersize", list(getattr(rig, "imagersize", ()) or ()))
    source = open_source(left=args.left, right=args.right, sbs=args.sbs, camera=args.camera,
                         camera_right=args.camera_right, realtime=args.realtime, fps=args.fps,
                         prefetch=0)  # the frame loop runs its own reader thread (_reader)
    try:
        pipeline = pipeline_from_args(args, source, rig=rig)  # checks the rig's image size against the source
    except BaseException:
        source.close()
        raise
    stop = threading.Event()
    restore = install_signal_handlers(stop)
    history_samples = math.ceil(args.history_s * float(source.fps)) if args.history_s > 0 else 0
    if service_cpus is not None:  # before the worker and the Zenoh session start: their threads inherit it
        problems = apply_to_process(ComputeSched(cpus=service_cpus))
        if problems:
            log.warning("service threads: could not restrict them to CPUs %s: %s", format_cpu_list(service_cpus),
                        "; ".join(problems))
    log.info("serving %s as %s (history %d samples; measuring %s)", source.describe(), key_prefix,
             history_samples, "in this process" if in_process else
             f"in a worker process, {compute.describe()}; the service on "
             f"{'all CPUs' if service_cpus is None else 'CPUs ' + format_cpu_list(service_cpus)}")
    describe = source.describe()
    frames: Any = source
    if not in_process:  # the worker opens the source itself (a camera cannot be opened twice)
        from service.serve_worker import MeasurementProcess

        source.close()
        frames = pipeline = MeasurementProcess(
            {"left": args.left, "right": args.right, "sbs": args.sbs, "camera": args.camera,
             "camera_right": args.camera_right, "realtime": args.realtime, "fps": args.fps,
             "decoder_priority": args.decoder_priority or "normal"},
            {k: v for k, v in vars(args).items() if not callable(v)}, args.rig,  # what pipeline_from_args reads
            stereo=bool(source.stereo), live=bool(source.live), fps=float(source.fps), compute=compute)
    trace: list[dict[str, int]] | None = [] if getattr(args, "latency_trace", None) else None
    try:
        with frames:
            summary = run_service(
                frames, pipeline, conf=conf, key_prefix=key_prefix, rig_id=args.rig_id, warm_up_kernels=in_process,
                before_frames=None if in_process else lambda: frames.wait_ready(stop=stop),
                calibration=calibration, record_path=args.record, stop=stop, history_samples=history_samples,
                connect_timeout_s=args.connect_timeout_s,
                extras_options={"preview_hz": args.preview_hz, "mcap_path": args.mcap,
                                "foxglove_port": args.foxglove_port, "foxglove_host": args.foxglove_host},
                stall_timeout_s=args.stall_timeout_s, live=source.live,
                wait_subscriber_s=args.wait_timeout_s if args.wait_subscriber else None,
                source_end_reason=lambda: frames.end_reason,
                started_info={"source": describe, "key_prefix": key_prefix,
                              "measurement": "in-process" if in_process else "worker-process"},
                latency_trace=trace,
                # in-process the reader thread decodes; with the worker it only relays the records (no CPU to
                # yield: normal, as in the figures of docs/zenoh.md; nice +5 before: relay p99 0.1-8 vs 2.4-4.5 ms)
                decoder_priority=(args.decoder_priority or "nice") if in_process else "normal")
    except KeyboardInterrupt:
        log.warning("interrupted twice: exiting")
        return EXIT_INTERRUPTED
    finally:
        restore()
        if trace is not None:
            Path(args.latency_trace).write_text(json.dumps(trace), encoding="utf-8")
    log.info("%s: %d frames (%d ok, %d error), %d published, %d dropped%s", summary.end, summary.frames,
             summary.frames_ok, summary.frames_error, summary.published, summary.dropped,
             f"; {summary.end_reason}" if summary.end_reason else "")
    return EXIT_INTERRUPTED if stop.is_set() else 0
