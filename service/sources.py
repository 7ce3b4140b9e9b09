"""Frame sources: video files, image globs and cameras; mono, side-by-side stereo or two streams.

A *SRC* string is one of

- a camera index (an integer string such as ``"0"``, when no file of that name exists),
- an image glob (contains ``*``, ``?`` or ``[``; files taken in sorted order; ``t_s = index / fps``),
- a video file (anything OpenCV's ``cv2.VideoCapture`` decodes; ``t_s = index / fps`` of the container).

Stereo comes either side by side (one stream of width ``2W``: left view in columns ``[0, W)``, right view
in ``[W, 2W)``, see ``docs/conventions.md``) or as two streams that must have the same frame rate and
view size. Frames are BGR ``uint8`` ``(H, W, 3)`` arrays in each view's own pixel coordinates.

Faults are reported, not raised, once a source is open: a frame that cannot be decoded or has the wrong
size becomes a :class:`Frame` with ``error`` set (the caller writes a record with status ``error``);
a video that ends before its announced length, a camera that stops delivering, or two streams of
different lengths end the iteration with :attr:`Source.end_reason` saying why (and a logged warning).
What cannot be opened at all (missing file, unreadable video, empty glob, odd side-by-side width,
different frame rates or sizes) raises :class:`mono_core.errors.SourceError` naming the path.
"""

from __future__ import annotations

import glob as globmod
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError, SourceError
from service.serve_args import DECODER_PRIORITIES  # CPU priorities of a decoding thread (serve --decoder-priority)

__all__ = ["DECODER_PRIORITIES", "DEFAULT_FPS", "Frame", "Source", "lower_thread_priority", "open_source", "parse_src",
           "put_until_stopped"]

log = logging.getLogger(__name__)

#: Frame rate assumed for image globs (and videos that state none) unless given (frames/s).
DEFAULT_FPS = 30.0
#: Consecutive failed reads after which a camera counts as stopped.
CAMERA_MAX_FAILURES = 30
#: Extra reads tried after a failed video read before deciding the file has ended.
VIDEO_RETRIES = 2
#: Frames a file source decodes ahead in its reader thread (0: decode in the caller's thread).
PREFETCH_FRAMES = 2
#: Nice increment of the ``nice`` decoder priority.
DECODER_NICE = 5


def lower_thread_priority(priority: str) -> str | None:
    """Lower the CPU priority of the calling thread (a decoder), so that a woken thread of any process runs first.

    ``idle``: Linux ``SCHED_IDLE`` for this thread only: any woken ordinary thread (Zenoh's I/O threads, another
    process's subscriber) preempts it at once; under CPU load it may get less CPU (measured in ``serve``'s worker at
    a load average of 13-16: 20-25 instead of 30 frames/s in one run, no difference in another; ``docs/zenoh.md``).
    ``nice``: nice +:data:`DECODER_NICE` (relative to the threads of its own scheduling group only).
    ``normal``: unchanged.

    Returns
    -------
    str or None
        ``None`` when done (or ``normal``); otherwise why not (not Linux, not permitted).
    """
    if priority not in DECODER_PRIORITIES:
        raise InputError(f"decoder priority: expected one of {', '.join(DECODER_PRIORITIES)}, got {priority!r}")
    if priority == "normal":
        return None
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_IDLE"):
        return "thread scheduling policies are Linux-only"
    tid = threading.get_native_id()  # on Linux these calls with a thread id change that thread only
    try:
        if priority == "idle":
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        else:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + DECODER_NICE)
    except OSError as exc:  # e.g. not permitted in a container: latency suffers, nothing else
        return f"{type(exc).__name__}: {exc}"
    return None


@dataclass(frozen=True)
class Frame:
    """One frame (or stereo pair) from a :class:`Source`.

    Attributes
    ----------
    index : int
        0-based index of the frame in the source.
    t_s : float
        Source time of the frame (s): ``index / fps`` for files, time since the first frame for cameras.
    t_capture_ns : int
        Wall-clock time (``time.time_ns()``) when a camera frame was read, or when a file frame was delivered
        (after ``realtime`` pacing).
    left : (H, W, 3) uint8 BGR array or None
        The left (or only) view; ``None`` when ``error`` is set.
    right : (H, W, 3) uint8 BGR array or None
        The right view in stereo; ``None`` in mono or when ``error`` is set.
    error : str or None
        Why this frame is unusable (corrupt, wrong size); the frame must be reported, not processed.
    """

    index: int
    t_s: float
    t_capture_ns: int
    left: NDArray[np.uint8] | None = field(repr=False)
    right: NDArray[np.uint8] | None = field(default=None, repr=False)
    error: str | None = None


# ---------------------------------------------------------------------------------------- parsing
def parse_src(src: str | int) -> tuple[str, str | int]:
    """Classify a SRC string.

    Returns
    -------
    kind, value : ("camera", int) or ("glob", pattern) or ("video", path)

    Raises
    ------
    SourceError
        For an empty string, or a video path that does not exist.
    """
    if isinstance(src, (int, np.integer)) and not isinstance(src, bool):
        if src < 0:
            raise SourceError(f"camera index must be >= 0, got {src}")
        return "camera", int(src)
    if not isinstance(src, str) or not src.strip():
        raise SourceError(f"source must be a video file, an image glob or a camera index, got {src!r}")
    if src.strip().isdigit() and not os.path.exists(src):
        return "camera", int(src)
    if any(c in src for c in "*?[") and not os.path.isfile(src):
        return "glob", src
    if not os.path.exists(src):
        raise SourceError(f"source {src!r}: no such file")
    if os.path.isdir(src):
        raise SourceError(f"source {src!r}: is a directory (give a video file or an image glob such as "
                          f"'{os.path.join(src, '*.png')}')")
    return "video", src


def put_until_stopped(q: queue.Queue, item, stop: threading.Event, *, timeout_s: float = 0.05) -> bool:
    """``q.put(item)`` that gives up when ``stop`` is set (a bounded queue between threads); True if put."""
    while not stop.is_set():
        try:
            q.put(item, timeout=timeout_s)
            return True
        except queue.Full:
            continue
    return False


# ---------------------------------------------------------------------------------------- streams
class _Stream:
    """One decoded stream.

    ``read()`` -> ``("frame", img, t_capture_ns)`` | ``("error", msg, ns)`` | ``("end", reason or None, ns)``.
    """

    kind = ""
    name = ""
    fps = DEFAULT_FPS
    count: int | None = None
    size: tuple[int, int] = (0, 0)   # (W, H) of the decoded image

    def close(self) -> None:
        pass

    def _read(self):  # pragma: no cover - implemented by each stream kind
        raise NotImplementedError

    def _init_size(self) -> None:
        """Peek the first frame so the size is known and an undecodable source fails at open."""
        self._pending: deque = deque()
        while True:
            item = self._read()
            self._pending.append(item)
            if item[0] == "frame":
                h, w = item[1].shape[:2]
                self.size = (w, h)
                return
            if item[0] == "end":
                raise SourceError(f"source {self.name!r}: no frame could be decoded"
                                  + (f" ({item[1]})" if item[1] else ""))

    def _check(self, item):
        if item[0] == "frame":
            h, w = item[1].shape[:2]
            if (w, h) != self.size:
                return ("error", f"{self.name}: frame size {w}x{h} differs from {self.size[0]}x{self.size[1]}",
                        item[2])
        return item

    def read(self):
        item = self._pending.popleft() if self._pending else self._read()
        return self._check(item)


def _as_bgr(img: NDArray) -> NDArray[np.uint8]:
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(np.iinfo(img.dtype).max), 1.0)) \
            if np.issubdtype(img.dtype, np.integer) else np.clip(img, 0, 255).astype(np.uint8)
    return img


class _GlobStream(_Stream):
    kind = "glob"

    def __init__(self, pattern: str, fps: float) -> None:
        self.name = pattern
        self.paths = sorted(p for p in globmod.glob(pattern) if os.path.isfile(p))
        if not self.paths:
            raise SourceError(f"source {pattern!r}: the image glob matches no file")
        self.fps = fps
        self.count = len(self.paths)
        self._i = 0
        self._init_size()

    def _read(self):
        if self._i >= len(self.paths):
            return ("end", None, time.time_ns())
        path = self.paths[self._i]
        self._i += 1
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        ns = time.time_ns()
        if img is None or img.size == 0:
            return ("error", f"{path}: cannot decode image", ns)
        return ("frame", _as_bgr(img), ns)


class _VideoStream(_Stream):
    kind = "video"

    def __init__(self, path: str, fps: float | None) -> None:
        self.name = path
        self.cap = cv2.VideoCapture(path)
        if not self.cap.isOpened():
            raise SourceError(f"source {path!r}: not a readable video (OpenCV cannot open it)")
        container_fps = self.cap.get(cv2.CAP_PROP_FPS)
        if math.isfinite(container_fps) and container_fps > 0:
            self.fps = float(container_fps)
        else:
            self.fps = fps or DEFAULT_FPS
            log.warning("%s states no frame rate; assuming %.3g frames/s", path, self.fps)
        n = self.cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.count = int(n) if math.isfinite(n) and n > 0 else None
        self._done = 0
        self._ended = False
        self._init_size()

    def _read(self):
        if self._ended:
            return ("end", self._end_reason, time.time_ns())
        ok, img = self.cap.read()
        if ok and img is not None:
            self._done += 1
            return ("frame", _as_bgr(img), time.time_ns())
        # A failed read: a corrupt frame in the middle, or the end (possibly early).
        failures = 1
        for _ in range(VIDEO_RETRIES):
            ok, img = self.cap.read()
            if ok and img is not None:
                # Report the undecodable frames as errors, then the good one.
                first_bad = self._done
                for k in range(failures):
                    self._pending.append(("error", f"{self.name}: frame {first_bad + k} cannot be decoded",
                                          time.time_ns()))
                self._done += failures + 1
                self._pending.append(("frame", _as_bgr(img), time.time_ns()))
                return self._pending.popleft()
            failures += 1
        self._ended = True
        self._end_reason = None
        if self.count is not None and self._done < self.count:
            self._end_reason = (f"{self.name}: video ended early after {self._done} of {self.count} frames "
                                f"(truncated or corrupt)")
        return ("end", self._end_reason, time.time_ns())

    def close(self) -> None:
        self.cap.release()


class _CameraStream(_Stream):
    kind = "camera"

    def __init__(self, index: int, fps: float | None) -> None:
        self.name = f"camera {index}"
        self.cap = cv2.VideoCapture(index)
        if not self.cap.isOpened():
            raise SourceError(f"source camera {index}: cannot be opened")
        cam_fps = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps or (float(cam_fps) if math.isfinite(cam_fps) and cam_fps > 0 else DEFAULT_FPS)
        self.count = None
        self._failures = 0
        self._init_size()
        self._pending.clear()  # the peeked frame is stale by the time frames are consumed: deliver fresh ones

    def _read(self):
        ok, img = self.cap.read()
        ns = time.time_ns()
        if ok and img is not None:
            self._failures = 0
            return ("frame", _as_bgr(img), ns)
        self._failures += 1
        if self._failures >= CAMERA_MAX_FAILURES:
            return ("end", f"{self.name} stopped delivering frames ({self._failures} failed reads)", ns)
        return ("error", f"{self.name}: failed to deliver a frame", ns)

    def close(self) -> None:
        self.cap.release()


def _open_stream(src: str | int, fps: float | None) -> _Stream:
    kind, value = parse_src(src)
    if kind == "camera":
        return _CameraStream(value, fps)
    if kind == "glob":
        return _GlobStream(value, fps or DEFAULT_FPS)
    return _VideoStream(value, fps)


# ---------------------------------------------------------------------------------------- source
class Source:
    """A context-managed, single-pass iterable of :class:`Frame`.

    Built by :func:`open_source`. Attributes: ``fps`` (frames/s), ``frame_size`` ((W, H) px per view),
    ``stereo`` (bool), ``frame_count`` (announced number of frames, or ``None``), ``end_reason``
    (``None`` while running or after a normal end; a sentence when the source ended abnormally: early,
    shorter stream, camera stopped).
    """

    def __init__(self, streams: list[_Stream], *, sbs: bool, realtime: bool,
                 prefetch: int = PREFETCH_FRAMES, decoder_priority: str = "normal") -> None:
        self._streams = streams
        self._prefetch = max(0, int(prefetch))
        self._decoder_priority = decoder_priority
        self._reader: tuple[threading.Thread, threading.Event, queue.Queue] | None = None
        self._sbs = sbs
        self.realtime = realtime
        self.stereo = sbs or len(streams) == 2
        self.fps = streams[0].fps
        w, h = streams[0].size
        self.frame_size = (w // 2, h) if sbs else (w, h)
        counts = [s.count for s in streams]
        self.frame_count = None if any(c is None for c in counts) else min(counts)
        self.end_reason: str | None = None
        self._index = 0
        self._t0_mono = time.monotonic()
        self._closed = False

    def describe(self) -> str:
        """One line: kind, path(s), view size, frame rate, announced length."""
        what = {1: "mono", 2: "stereo pair"}[len(self._streams)]
        if self._sbs:
            what = "side-by-side stereo"
        names = " + ".join(f"{s.kind} {s.name!r}" for s in self._streams)
        n = f", {self.frame_count} frames" if self.frame_count is not None else ""
        return f"{what}: {names}, {self.frame_size[0]}x{self.frame_size[1]} px per view, {self.fps:.6g} frames/s{n}"

    @property
    def live(self) -> bool:
        """True for cameras (time is wall-clock; no pacing)."""
        return self._streams[0].kind == "camera"

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the reader thread, release the decoders (idempotent)."""
        if not self._closed:
            self._closed = True
            self._stop_reader()
            for s in self._streams:
                s.close()

    # ------------------------------------------------------------------ decoding
    def _read_all(self) -> list:
        return [s.read() for s in self._streams]

    def _reader_loop(self, stop: threading.Event, q: queue.Queue) -> None:
        """Reader thread (file sources): decode ahead into the bounded queue ``q``; OpenCV releases the GIL
        while decoding, so the next frame is decoded on the other core while the caller measures this one."""
        why_not = lower_thread_priority(self._decoder_priority)
        if why_not:
            log.info("decoder thread left at its priority (%s requested): %s", self._decoder_priority, why_not)
        try:
            while not stop.is_set():
                items = self._read_all()
                put_until_stopped(q, items, stop)
                if any(it[0] == "end" for it in items):
                    return
        except BaseException as e:  # handed to the caller, raised there
            put_until_stopped(q, ("exception", e), stop)

    def _items(self) -> Iterator[list]:
        """The streams' read() results, one list per frame (decoded ahead in a thread for file sources)."""
        if self.live or self._prefetch == 0:  # a camera: always its newest frame, nothing buffered
            while True:
                yield self._read_all()
        q: queue.Queue = queue.Queue(maxsize=self._prefetch)
        stop = threading.Event()
        th = threading.Thread(target=self._reader_loop, args=(stop, q), name="suture-strain-decode", daemon=True)
        self._reader = (th, stop, q)
        th.start()
        try:
            while True:
                got = q.get()
                if isinstance(got, tuple) and got[0] == "exception":
                    raise got[1]
                yield got
        finally:
            self._stop_reader()

    def _stop_reader(self) -> None:
        """Stop and join the reader thread (before the decoders are released: it may be inside a read)."""
        if self._reader is None:
            return
        th, stop, q = self._reader
        self._reader = None
        stop.set()
        while th.is_alive():
            try:  # unblock a put
                while True:
                    q.get_nowait()
            except queue.Empty:
                pass
            th.join(timeout=0.05)

    def __iter__(self) -> Iterator[Frame]:
        # time and pacing start with the first frame delivered (not when the source was opened: a caller may
        # build its pipeline or wait for subscribers in between)
        self._t0_mono = time.monotonic()
        reads = self._items()
        try:
            yield from self._frames(reads)
        finally:
            reads.close()

    def _frames(self, reads: Iterator[list]) -> Iterator[Frame]:
        for items in reads:
            if self._closed:
                return
            ends = [it for it in items if it[0] == "end"]
            if ends:
                self._finish(items)
                return
            i = self._index
            self._index += 1
            if self.live:
                t_s = time.monotonic() - self._t0_mono
            else:
                t_s = i / self.fps
                if self.realtime:
                    delay = self._t0_mono + t_s - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
            # a camera frame was captured when read; a file frame is "captured" when delivered (after pacing)
            ns = max(it[2] for it in items) if self.live else time.time_ns()
            errors = [it[1] for it in items if it[0] == "error"]
            if errors:
                yield Frame(index=i, t_s=t_s, t_capture_ns=ns, left=None, right=None, error="; ".join(errors))
                continue
            if self._sbs:
                img = items[0][1]
                w = self.frame_size[0]
                yield Frame(index=i, t_s=t_s, t_capture_ns=ns, left=img[:, :w], right=img[:, w:])
            elif len(items) == 2:
                yield Frame(index=i, t_s=t_s, t_capture_ns=ns, left=items[0][1], right=items[1][1])
            else:
                yield Frame(index=i, t_s=t_s, t_capture_ns=ns, left=items[0][1])

    def _finish(self, items) -> None:
        reasons = [it[1] for it in items if it[0] == "end" and it[1]]
        if len(self._streams) == 2 and sum(it[0] == "end" for it in items) == 1:
            which = "left" if items[0][0] == "end" else "right"
            other = "right" if which == "left" else "left"
            reasons.append(f"the {which} source ended after {self._index} frames while the {other} "
                           f"source has more; stopped at the shorter one")
        self.end_reason = "; ".join(reasons) or None
        if self.end_reason:
            log.warning("source ended: %s", self.end_reason)


def open_source(*, left: str | int | None = None, right: str | int | None = None, sbs: str | int | None = None,
                camera: int | None = None, camera_right: int | None = None, realtime: bool = False,
                fps: float | None = None, prefetch: int = PREFETCH_FRAMES, decoder_priority: str = "normal") -> Source:
    """Open a mono or stereo frame source.

    Parameters
    ----------
    left, right : str or int, optional
        SRC of the left (or only) view and of the right view (see the module docstring).
    sbs : str, optional
        SRC of a side-by-side stereo stream (width ``2W``); exclusive with ``left``/``right``.
    camera, camera_right : int, optional
        Camera indices of a stereo source: ``camera`` alone is one side-by-side stereo camera
        (``sbs=camera``); with ``camera_right`` they are two cameras (``left=camera, right=camera_right``).
        A mono camera is ``left="0"`` (or ``left=0``).
    realtime : bool
        Pace file sources at their frame rate (cameras are always live).
    fps : float, optional
        Frame rate of image globs (default :data:`DEFAULT_FPS`) and of videos that state none (frames/s).
    prefetch : int
        Frames a file source decodes ahead in a reader thread (0: in the caller's thread, e.g. when the
        caller runs its own reader thread). Cameras never buffer.
    decoder_priority : str
        CPU priority of that reader thread, one of :data:`DECODER_PRIORITIES` (:func:`lower_thread_priority`).

    Returns
    -------
    Source

    Raises
    ------
    SourceError
        Missing file, unreadable video, empty glob, odd side-by-side width, stereo streams with
        different frame rates or view sizes, or an inconsistent combination of arguments.
    """
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number of frames/s, got {fps!r}")
    if camera_right is not None and camera is None:
        raise SourceError("a right camera index needs a left camera index (camera)")
    if camera is not None:
        if left is not None or sbs is not None:
            raise SourceError("give either a source or a camera index, not both")
        if camera_right is not None:
            if right is not None:
                raise SourceError("give either a right source or a right camera index, not both")
            left, right = int(camera), int(camera_right)
        else:
            sbs = int(camera)  # a single stereo-endoscope camera delivers side-by-side frames
    if sbs is not None and (left is not None or right is not None):
        raise SourceError("a side-by-side source excludes separate left/right sources")
    if right is not None and left is None:
        raise SourceError("a right source needs a left source")
    if sbs is None and left is None:
        raise SourceError("no source given (need a left source, a side-by-side source or a camera)")

    streams: list[_Stream] = []
    try:
        if sbs is not None:
            streams.append(_open_stream(sbs, fps))
            w, h = streams[0].size
            if w % 2:
                raise SourceError(f"side-by-side source {streams[0].name!r}: width {w} px is odd, "
                                  f"cannot split into two equal views")
        else:
            streams.append(_open_stream(left, fps))
            if right is not None:
                streams.append(_open_stream(right, fps))
                sl, sr = streams
                if not math.isclose(sl.fps, sr.fps, rel_tol=1e-3):
                    raise SourceError(f"left source {sl.name!r} runs at {sl.fps:.6g} frames/s but right source "
                                      f"{sr.name!r} at {sr.fps:.6g} frames/s")
                if sl.size != sr.size:
                    raise SourceError(f"left source {sl.name!r} is {sl.size[0]}x{sl.size[1]} px but right source "
                                      f"{sr.name!r} is {sr.size[0]}x{sr.size[1]} px")
                if sl.count is not None and sr.count is not None and sl.count != sr.count:
                    log.warning("left source %r has %d frames, right source %r has %d: measuring the first %d",
                                sl.name, sl.count, sr.name, sr.count, min(sl.count, sr.count))
    except BaseException:
        for s in streams:
            s.close()
        raise
    src = Source(streams, sbs=sbs is not None, realtime=realtime, prefetch=prefetch, decoder_priority=decoder_priority)
    log.info("opened %s", src.describe())
    return src
