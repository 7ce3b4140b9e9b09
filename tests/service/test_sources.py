"""Frame sources: videos, image globs, side-by-side and two-stream stereo, and their faults."""

import logging
import os
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from mono_core.errors import InputError, SourceError
from service.sources import Frame, open_source, parse_src

W, H = 64, 48


def _img(i, w=W, h=H):
    """Frame i: grey level 8*i, a bright column at x = i (decodable ground truth)."""
    img = np.full((h, w, 3), 8 * i, np.uint8)
    img[:, i % w] = 255
    return img


def _write_video(path, n, *, codec="FFV1", fps=25.0, w=W, h=H):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (w, h))
    assert vw.isOpened()
    for i in range(n):
        vw.write(_img(i, w, h))
    vw.release()
    return str(path)


def _write_pngs(d, n, *, w=W, h=H, prefix="f"):
    d.mkdir(exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(d / f"{prefix}{i:04d}.png"), _img(i, w, h))
    return str(d / f"{prefix}*.png")


def _bright_column(img):
    return int(np.argmax(img[:, :, 1].astype(int).sum(axis=0)))


def test_parse_src_kinds(tmp_path):
    assert parse_src("0") == ("camera", 0)
    assert parse_src(3) == ("camera", 3)
    assert parse_src(str(tmp_path / "*.png"))[0] == "glob"
    with pytest.raises(SourceError, match="no such file"):
        parse_src(str(tmp_path / "missing.avi"))
    with pytest.raises(SourceError, match="is a directory"):
        parse_src(str(tmp_path))
    with pytest.raises(SourceError, match="camera index"):
        parse_src(-1)


@pytest.mark.parametrize("codec", ["FFV1", "MJPG"])
def test_video_mono_frames_in_order_with_times(tmp_path, codec):
    path = _write_video(tmp_path / "v.avi", 12, codec=codec, fps=25.0)
    with open_source(left=path) as src:
        assert src.fps == pytest.approx(25.0)
        assert src.frame_size == (W, H) and not src.stereo
        assert src.frame_count == 12
        assert "v.avi" in src.describe() and "25 frames/s" in src.describe()
        frames = list(src)
    assert [f.index for f in frames] == list(range(12))
    assert [f.t_s for f in frames] == pytest.approx([i / 25.0 for i in range(12)])
    for f in frames:
        assert isinstance(f, Frame) and f.error is None and f.right is None
        assert f.left.shape == (H, W, 3) and f.left.dtype == np.uint8
        assert _bright_column(f.left) == f.index
    assert src.end_reason is None


def test_glob_sorted_default_fps_and_given_fps(tmp_path):
    pattern = _write_pngs(tmp_path / "imgs", 5)
    with open_source(left=pattern) as src:
        frames = list(src)
        assert src.fps == pytest.approx(30.0)
    assert [_bright_column(f.left) for f in frames] == [0, 1, 2, 3, 4]
    assert frames[3].t_s == pytest.approx(3 / 30.0)
    with open_source(left=pattern, fps=10.0) as src:
        assert [f.t_s for f in src] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])


def test_sbs_split_into_views(tmp_path):
    d = tmp_path / "sbs"
    d.mkdir()
    for i in range(4):
        cv2.imwrite(str(d / f"{i}.png"), np.hstack([_img(i), _img(i + 10)]))
    with open_source(sbs=str(d / "*.png")) as src:
        assert src.stereo and src.frame_size == (W, H)
        frames = list(src)
    assert len(frames) == 4
    for f in frames:
        assert f.left.shape == f.right.shape == (H, W, 3)
        assert _bright_column(f.left) == f.index and _bright_column(f.right) == f.index + 10


def test_sbs_odd_width_is_an_error(tmp_path):
    # (OpenCV's video writers round odd widths down, so an image sequence carries the odd width)
    pattern = _write_pngs(tmp_path / "odd", 3, w=W + 1)
    with pytest.raises(SourceError, match=r"odd.*width 65 px is odd"):
        open_source(sbs=pattern)


def test_two_streams_same_rate(tmp_path):
    left = _write_video(tmp_path / "l.avi", 6)
    right = _write_pngs(tmp_path / "r", 6)
    with pytest.raises(SourceError, match=r"25 frames/s.*30 frames/s"):
        open_source(left=left, right=right)
    with open_source(left=left, right=right, fps=25.0) as src:
        frames = list(src)
    assert len(frames) == 6 and src.end_reason is None
    assert all(_bright_column(f.left) == _bright_column(f.right) == f.index for f in frames)


def test_two_streams_different_sizes(tmp_path):
    with pytest.raises(SourceError, match=r"64x48 px but right.*32x48 px"):
        open_source(left=_write_pngs(tmp_path / "l", 2), right=_write_pngs(tmp_path / "r", 2, w=32))


def test_two_streams_different_lengths_end_at_shorter(tmp_path, caplog):
    left = _write_video(tmp_path / "l.avi", 8)
    right = _write_video(tmp_path / "r.avi", 5)
    with caplog.at_level(logging.WARNING, logger="service.sources"):
        with open_source(left=left, right=right) as src:
            assert src.frame_count == 5
            frames = list(src)
    assert len(frames) == 5
    assert "right source ended after 5 frames" in src.end_reason
    assert any("8 frames" in r.message for r in caplog.records)


def test_missing_unreadable_empty(tmp_path):
    with pytest.raises(SourceError, match=r"nope\.avi.*no such file"):
        open_source(left=str(tmp_path / "nope.avi"))
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"this is not a video" * 50)
    with pytest.raises(SourceError, match=r"junk\.avi"):
        open_source(left=str(junk))
    with pytest.raises(SourceError, match=r"\*\.png.*matches no file"):
        open_source(left=str(tmp_path / "empty" / "*.png"))
    with pytest.raises(SourceError, match="right source needs a left"):
        open_source(right=str(junk))
    with pytest.raises(SourceError, match="excludes"):
        open_source(left="0", sbs=str(junk))
    with pytest.raises(InputError, match="fps"):
        open_source(left="0", fps=0.0)


def test_truncated_video_keeps_frames_before(tmp_path):
    data = Path(_write_video(tmp_path / "full.mkv", 20)).read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 2])
    with open_source(left=str(cut)) as src:
        frames = list(src)
    assert 0 < len(frames) < 20
    assert all(f.error is None and _bright_column(f.left) == f.index for f in frames)
    assert "ended early" in src.end_reason and f"{len(frames)} of 20" in src.end_reason


def test_corrupt_and_wrong_size_images_are_error_frames(tmp_path):
    d = tmp_path / "imgs"
    _write_pngs(d, 6)
    (d / "f0002.png").write_bytes(b"\x89PNG garbage")
    cv2.imwrite(str(d / "f0004.png"), _img(4, w=32))
    with open_source(left=str(d / "*.png")) as src:
        frames = list(src)
    assert [f.index for f in frames] == list(range(6))
    assert [f.error is None for f in frames] == [True, True, False, True, False, True]
    assert "f0002.png" in frames[2].error and "cannot decode" in frames[2].error
    assert "32x48" in frames[4].error and frames[4].left is None
    assert _bright_column(frames[5].left) == 5


def test_realtime_paces_files(tmp_path):
    import time
    pattern = _write_pngs(tmp_path / "imgs", 4)
    t0 = time.monotonic()
    with open_source(left=pattern, fps=40.0, realtime=True) as src:
        n = sum(1 for _ in src)
    dt = time.monotonic() - t0
    assert n == 4 and dt >= 3 / 40.0 - 0.005


def test_camera_arguments(tmp_path):
    # index 57 does not exist on any test machine: opening fails with the camera named
    with pytest.raises(SourceError, match="camera 57: cannot be opened"):
        open_source(camera=57)                    # one side-by-side stereo camera
    with pytest.raises(SourceError, match="camera 57: cannot be opened"):
        open_source(camera=57, camera_right=58)  # two cameras
    with pytest.raises(SourceError, match="right camera index needs a left"):
        open_source(camera_right=3)
    with pytest.raises(SourceError, match="not both"):
        open_source(camera=1, left=_write_pngs(tmp_path / "a", 1))


class _FlakyCapture:
    """A real cv2.VideoCapture whose reads fail at the given 0-based read numbers (a decoder hiccup)."""

    def __init__(self, real, fail_at):
        self._real, self._fail_at, self._n = real, set(fail_at), 0

    def read(self):
        n = self._n
        self._n += 1
        ok, img = self._real.read()
        return (False, None) if n in self._fail_at else (ok, img)

    def __getattr__(self, name):
        return getattr(self._real, name)


def test_video_frame_that_fails_to_decode_is_an_error_frame(tmp_path, monkeypatch):
    import service.sources as sources
    path = _write_video(tmp_path / "v.avi", 10)
    real = cv2.VideoCapture
    monkeypatch.setattr(sources.cv2, "VideoCapture", lambda p: _FlakyCapture(real(p), fail_at={4, 5}))
    with open_source(left=path) as src:
        frames = list(src)
    assert [f.index for f in frames] == list(range(10))
    assert [f.error is not None for f in frames] == [i in (4, 5) for i in range(10)]
    assert "frame 4 cannot be decoded" in frames[4].error
    assert all(_bright_column(f.left) == f.index for f in frames if f.error is None)
    assert src.end_reason is None


class _FakeCamera:
    """A camera that delivers `good` frames, then stops."""

    def __init__(self, index, good):
        self.index, self.good, self.n = index, good, 0

    def isOpened(self):
        return True

    def get(self, prop):
        return 60.0 if prop == cv2.CAP_PROP_FPS else 0.0

    def read(self):
        self.n += 1
        if self.n <= self.good:
            return True, np.hstack([_img(self.n), _img(self.n + 1)])
        return False, None

    def release(self):
        pass


def test_camera_that_stops_delivering_ends_with_a_reason(monkeypatch):
    import service.sources as sources
    monkeypatch.setattr(sources.cv2, "VideoCapture", lambda i: _FakeCamera(i, good=6))
    with open_source(camera=2) as src:                 # one side-by-side stereo camera
        assert src.stereo and src.live and src.fps == 60.0 and src.frame_size == (W, H)
        frames = list(src)
    good = [f for f in frames if f.error is None]
    # the frame peeked at open is dropped (stale): 5 fresh frames, then failed reads reported as errors
    assert len(good) == 5 and _bright_column(good[0].left) == 2
    assert all(f.left.shape == f.right.shape == (H, W, 3) for f in good)
    errors = [f for f in frames if f.error is not None]
    assert len(errors) == sources.CAMERA_MAX_FAILURES - 1 and "camera 2" in errors[0].error
    ts = [f.t_s for f in frames]
    assert all(b >= a for a, b in zip(ts, ts[1:]))   # wall-clock source time, monotonic
    assert "camera 2 stopped delivering" in src.end_reason


def _reader_threads():
    import threading
    return [t for t in threading.enumerate() if t.name == "suture-strain-decode"]


def test_file_sources_decode_ahead_in_a_thread_and_stop_it(tmp_path):
    """A file source decodes the next frames in a reader thread (bounded); the frames are those of the
    sequential read; a caller that stops early, or closes, leaves no reader behind."""
    import service.sources as sources
    path = _write_video(tmp_path / "v.avi", 30)
    with open_source(left=path) as src:
        it = iter(src)
        first = next(it)
        assert len(_reader_threads()) == 1
        rest = [f for _, f in zip(range(4), it)]
    assert not _reader_threads()  # closed while the reader was ahead
    assert [f.index for f in [first] + rest] == list(range(5))
    assert all(_bright_column(f.left) == f.index for f in [first] + rest)
    with open_source(left=path) as src:
        ahead = [(f.index, _bright_column(f.left)) for f in src]
    with sources.Source([sources._open_stream(path, None)], sbs=False, realtime=False, prefetch=0) as seq:
        plain = []
        for f in seq:
            assert not _reader_threads()  # prefetch=0: decoded in the caller's thread
            plain.append((f.index, _bright_column(f.left)))
    assert ahead == plain == [(i, i) for i in range(30)]
    assert not _reader_threads()


def test_reader_thread_exception_is_raised_in_the_caller(tmp_path, monkeypatch):
    path = _write_video(tmp_path / "v.avi", 10)

    class Boom(RuntimeError):
        pass

    with open_source(left=path) as src:
        real = src._streams[0].read
        n = {"k": 0}

        def read():
            n["k"] += 1
            if n["k"] == 4:
                raise Boom("decoder crashed")
            return real()

        monkeypatch.setattr(src._streams[0], "read", read)
        got = []
        with pytest.raises(Boom, match="decoder crashed"):
            for f in src:
                got.append(f.index)
    assert got == [0, 1, 2]
    assert not _reader_threads()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="thread scheduling policies are Linux-only")
def test_the_decode_ahead_thread_runs_at_the_requested_priority(tmp_path):
    """``decoder_priority="idle"`` (what ``serve``'s worker uses): the decode-ahead thread, and only it, runs at
    SCHED_IDLE; ``nice``: +5; ``normal``: unchanged; the frames are the same in every case."""
    from service.sources import DECODER_NICE, lower_thread_priority

    path = _write_video(tmp_path / "v.avi", 12)
    caller = threading.get_native_id()
    policy0, nice0 = os.sched_getscheduler(caller), os.getpriority(os.PRIO_PROCESS, caller)
    seen = {}
    for priority in ("idle", "nice", "normal"):
        with open_source(left=path, decoder_priority=priority) as src:
            frames = []
            for f in src:
                frames.append(_bright_column(f.left))
                if f.index == 2:  # the reader thread is alive (decoding ahead)
                    seen[priority] = [(os.sched_getscheduler(t.native_id), os.getpriority(os.PRIO_PROCESS, t.native_id))
                                      for t in _reader_threads()]
        assert frames == list(range(12))
    assert seen["idle"] == [(os.SCHED_IDLE, nice0)]
    assert seen["nice"] == [(policy0, nice0 + DECODER_NICE)]
    assert seen["normal"] == [(policy0, nice0)]
    assert (os.sched_getscheduler(caller), os.getpriority(os.PRIO_PROCESS, caller)) == (policy0, nice0)
    with pytest.raises(InputError, match="decoder priority"):
        lower_thread_priority("realtime")
