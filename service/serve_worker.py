"""``serve``'s measurement (decoding and processing) in a worker process of its own session.

Why (``docs/zenoh.md``, *What delayed the samples*; ``bench/bench_latency.py``): Linux schedules each session's
processes as one group (autogroups) and gives each task a slice of 1.4 ms (EEVDF, 2 cores). A process that
decodes and measures each frame (8-13 ms of CPU per frame) before putting its sample has used up its slice
and its group's share just when the sample is handed to Zenoh: the put and Zenoh's transmission thread then
wait for other tasks' slices (a 4 ms tick, more under load). Measured with a minimal publisher that burns
2 ms of CPU before each put (load 11-12): publish -> receive p99 13-15 ms with the burn in the publishing
process, 0.6-2.0 ms with the same burn in a worker process of its own session. So the service process keeps
the Zenoh session and only stamps, puts, records and reports; the worker (started in a new session, so a
scheduling group of its own) opens the source, builds the pipeline, warms the kernels up and sends each
frame's record through a pipe; tare requests go the other way.

The worker is started by :class:`MeasurementProcess` (``multiprocessing`` spawn), which is the frame source
*and* the pipeline that :func:`service.serve.serve_frames` gets: its frames carry the record computed in the
worker, its ``process`` returns it (or raises the worker's exception, same type name and message), its
``tare`` asks the worker. A source that fails in the worker ends the iteration with the same exception
text; the source's end reason is passed on; frame errors stay frame errors.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

from mono_core.errors import InputError, SutureStrainError
from service.compute_sched import ComputeSched, apply_to_process

log = logging.getLogger(__name__)

#: Seconds the worker may take to open the source, build the pipeline and warm the kernels up.
READY_TIMEOUT_S = 300.0
#: Seconds a tare request waits for the worker's answer.
TARE_TIMEOUT_S = 2.5
#: Seconds :meth:`MeasurementProcess.close` waits for the worker to exit before terminating it.
CLOSE_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class RemoteFrame:
    """A frame measured in the worker: what :func:`service.serve.serve_frames` reads, plus the record."""

    index: int
    t_s: float
    t_capture_ns: int
    error: str | None
    record: dict[str, Any] | None
    failure: tuple[str, str] | None  # (exception type name, message) when the pipeline raised
    t_sent_ns: int = 0  # wall clock: the worker sent the record (its measurement done)
    t_received_ns: int = 0  # wall clock: the service read it from the pipe
    left: Any = None
    right: Any = None


def _remote_exception(type_name: str, message: str) -> Exception:
    """An exception whose ``type(exc).__name__`` and ``str(exc)`` are the worker's."""
    return type(type_name, (RuntimeError,), {})(message)


# ------------------------------------------------------------------------------------------ worker side
def _worker_main(conn: Any, source_kwargs: Mapping[str, Any], pipeline_args: Mapping[str, Any], rig_dir: str,
                 log_level: int, compute: ComputeSched | None = None
                 ) -> None:  # pragma: no cover - runs in the worker process (tested end to end)
    try:
        os.setsid()  # a session, hence a scheduling group (Linux autogroup), of its own
    except OSError:
        pass
    if sys.platform.startswith("linux"):
        try:  # end with the service
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops us (a Ctrl-C reaches it, not us)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(levelname)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(log_level)
    compute = compute or ComputeSched()
    # the CPUs at once (the start-up's threads inherit them); the priority once warmed up, so that the start-up
    # (imports, kernels) does not give way to every other program under CPU load, and before the source's
    # decoder thread starts: it inherits it
    _apply(ComputeSched(cpus=compute.cpus), quiet=True)
    try:
        from service.pipeline import pipeline_from_args
        from service.sources import open_source
        from service.warmup import warm_up
        from stereo.rig import Rig

        source = open_source(**source_kwargs)
        pipeline = pipeline_from_args(SimpleNamespace(**pipeline_args), source, rig=Rig.load(rig_dir))
        warm_up(stereo=bool(source.stereo))
    except BaseException as exc:  # noqa: BLE001 - reported to the service
        conn.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    _apply(compute)
    conn.send(("ready",))
    try:
        if conn.recv()[0] != "go":
            return
        with source:
            _measure(conn, source, pipeline)
    except (EOFError, OSError):  # the service went away
        return


def _apply(compute: ComputeSched, *, quiet: bool = False) -> None:  # pragma: no cover - worker process
    """Apply ``compute`` to every thread of the worker; a thread it cannot be applied to is logged."""
    problems = apply_to_process(compute)
    if problems:
        log.warning("compute threads: could not apply %s to %s", compute.describe(), "; ".join(problems))
    elif not quiet:
        log.info("compute threads: %s", compute.describe())


def _requests(conn: Any, pipeline: Any) -> bool:  # pragma: no cover - worker process
    """Answer pending tare requests; ``False`` when the service asked to stop."""
    while conn.poll():
        msg = conn.recv()
        if msg[0] == "stop":
            return False
        if msg[0] == "tare":
            try:
                ref = pipeline.tare()
                conn.send(("tare", True, None if ref is None else float(ref)))
            except Exception as exc:  # noqa: BLE001 - reported to the querier
                conn.send(("tare", False, str(exc)))
    return True


def _measure(conn: Any, source: Any, pipeline: Any) -> None:  # pragma: no cover - worker process
    it = iter(source)
    while _requests(conn, pipeline):
        try:
            frame = next(it)
        except StopIteration:
            conn.send(("end", getattr(source, "end_reason", None)))
            return
        except Exception as exc:  # noqa: BLE001 - a source failing mid-way ends the run with its reason
            conn.send(("failed", type(exc).__name__, str(exc)))
            return
        record = failure = None
        if not getattr(frame, "error", None):
            try:
                out = pipeline.process(frame)
                record = dict(out.to_dict()) if hasattr(out, "to_dict") else dict(out)
            except Exception as exc:  # noqa: BLE001 - the service records the frame as an error
                failure = (type(exc).__name__, str(exc))
        conn.send(("frame", int(frame.index), float(frame.t_s), int(frame.t_capture_ns), frame.error, record,
                   failure, time.time_ns()))


# ------------------------------------------------------------------------------------------ service side
class MeasurementProcess:
    """The frame source and pipeline of ``serve``, run in a worker process (see the module docstring).

    Parameters
    ----------
    source_kwargs : mapping
        Keyword arguments of :func:`service.sources.open_source` (the worker opens the source itself; the
        caller must have closed its own copy, a camera cannot be opened twice).
    pipeline_args : mapping
        The attributes :func:`service.pipeline.pipeline_from_args` reads.
    rig_dir : str
        The rig directory (``--rig``).
    stereo, live, fps : bool, bool, float
        Of the source (as the caller's copy reported them).
    compute : ComputeSched, optional
        The CPU priority and CPUs of every thread of the worker (``serve --compute-priority/--compute-cpus``,
        :mod:`service.compute_sched`): the CPUs when it starts, the priority once it has warmed up (before it
        reports ready); later threads inherit them. Default: unchanged.
    """

    def __init__(self, source_kwargs: Mapping[str, Any], pipeline_args: Mapping[str, Any], rig_dir: str, *,
                 stereo: bool, live: bool, fps: float, compute: ComputeSched | None = None) -> None:
        self.stereo, self.live, self.fps = bool(stereo), bool(live), float(fps)
        self.end_reason: str | None = None
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._tare_replies: queue.Queue = queue.Queue()
        self._proc = ctx.Process(target=_worker_main, name="suture-strain-measure", daemon=True,
                                 args=(child, dict(source_kwargs), dict(pipeline_args), str(rig_dir),
                                       logging.getLogger().getEffectiveLevel(), compute or ComputeSched()))
        self._proc.start()
        child.close()
        self._closed = False
        self._send_lock = threading.Lock()
        self._inbox: queue.Queue = queue.Queue()  # records only (no images): small even if it grows
        self._pump = threading.Thread(target=self._read_pipe, name="measurement-pipe", daemon=True)

    def _send(self, msg: tuple) -> None:
        with self._send_lock:
            self._conn.send(msg)

    def _read_pipe(self) -> None:
        """Route the worker's messages: tare answers at once, the rest to :meth:`__iter__` (own thread)."""
        try:
            while True:
                msg = self._conn.recv()
                if msg[0] == "frame":
                    msg = (*msg, time.time_ns())
                elif msg[0] == "tare":
                    self._tare_replies.put(msg)
                    continue
                self._inbox.put(msg)
                if msg[0] in ("end", "failed"):
                    return
        except (EOFError, OSError):
            self._inbox.put(("gone",))

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S, *, stop: Any = None) -> None:
        """Wait until the worker has opened the source and warmed the kernels up.

        Raises
        ------
        InputError
            The worker could not open the source or build the pipeline (its message), or did not get ready.
        """
        deadline = time.monotonic() + timeout_s
        while not self._conn.poll(0.1):
            if stop is not None and stop.is_set():
                return
            if not self._proc.is_alive():
                raise InputError(f"the measurement process ended at start (exit code {self._proc.exitcode})")
            if time.monotonic() > deadline:
                raise InputError(f"the measurement process was not ready within {timeout_s:g} s")
        msg = self._conn.recv()
        if msg[0] == "fatal":
            raise InputError(f"the measurement process could not start: {msg[1]}")

    # -------------------------------------------------------------- as the frame source (the reader thread)
    def __iter__(self) -> Iterator[RemoteFrame]:
        try:
            self._send(("go",))
        except OSError:
            self.end_reason = "the measurement process is not running"
            return
        self._pump.start()
        while True:
            msg = self._inbox.get()
            if msg[0] == "frame":
                _, index, t_s, t_ns, error, record, failure, t_sent, t_received = msg
                yield RemoteFrame(index, t_s, t_ns, error, record, failure, t_sent, t_received)
            elif msg[0] == "failed":
                raise _remote_exception(msg[1], msg[2])
            elif msg[0] == "end":
                self.end_reason = msg[1]
                return
            else:  # "gone": the pipe closed without an end
                if not self._closed:
                    self._proc.join(0.5)
                    self.end_reason = f"the measurement process ended (exit code {self._proc.exitcode})"
                return

    # -------------------------------------------------------------- as the pipeline (the frame loop)
    def process(self, frame: RemoteFrame) -> dict[str, Any]:
        """The record the worker computed for ``frame`` (or its exception, raised again here)."""
        if frame.failure is not None:
            raise _remote_exception(*frame.failure)
        if frame.record is None:
            raise SutureStrainError(f"frame {frame.index}: no record from the measurement process")
        return frame.record

    def tare(self) -> float | None:
        """Ask the worker to re-zero the reference; its new reference length (mm) or ``None`` (collecting)."""
        while True:  # a stale answer of a tare that timed out
            try:
                self._tare_replies.get_nowait()
            except queue.Empty:
                break
        if self._closed:
            raise SutureStrainError("the measurement process is not running")
        try:
            self._send(("tare",))
        except OSError:
            raise SutureStrainError("the measurement process is not running") from None
        try:
            _, ok, value = self._tare_replies.get(timeout=TARE_TIMEOUT_S)
        except queue.Empty:
            raise SutureStrainError(f"the measurement process did not answer within {TARE_TIMEOUT_S:g} s") from None
        if not ok:
            raise SutureStrainError(str(value))
        return value

    # -------------------------------------------------------------- end
    def close(self) -> None:
        """Ask the worker to stop, wait :data:`CLOSE_TIMEOUT_S`, then terminate it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send(("stop",))
        except OSError:
            pass
        self._proc.join(CLOSE_TIMEOUT_S)
        if self._proc.is_alive():
            log.warning("the measurement process did not stop within %g s; terminating it", CLOSE_TIMEOUT_S)
            self._proc.terminate()
            self._proc.join(CLOSE_TIMEOUT_S)
        if self._pump.is_alive():  # it sees the end of the pipe now that the worker is gone
            self._pump.join(1.0)
        self._conn.close()
        self._inbox.put(("gone",))  # an iterator still waiting ends

    def __enter__(self) -> MeasurementProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
