"""The serve loop with a fake pipeline: status events, faults, tare, record file, SIGINT of a subprocess."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.client import StrainClient
from service.publisher import key_prefix_for
from service.schema import StrainRecord
from service.serve import run_service
from service.zenoh_config import build_config

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class FakeFrame:
    index: int
    t_s: float
    t_capture_ns: int
    left: np.ndarray | None
    right: np.ndarray | None
    error: str | None = None


class FakePipeline:
    """Strain from a 1-pixel code in the image: status lost when the pixel is 0; raises on 255."""

    def __init__(self, reference_length_mm: float = 20.0) -> None:
        self.ref = reference_length_mm
        self.tares = 0

    def process(self, frame):
        code = int(frame.left[0, 0, 0])
        if code == 255:
            raise RuntimeError("boom")
        if code == 0:
            return StrainRecord(frame=frame.index, t_s=frame.t_s, status="lost", reason="no line")
        strain = code * 1e-4
        return StrainRecord(frame=frame.index, t_s=frame.t_s, status="ok", strain=strain,
                            length_mm=self.ref * (1 + strain), reference_length_mm=self.ref)

    def tare(self):
        self.tares += 1
        self.ref = 21.0
        return self.ref


def frames(codes, *, sleep_s=0.0, stall_at=None, stall_s=0.0):
    for i, c in enumerate(codes):
        if stall_at is not None and i == stall_at:
            time.sleep(stall_s)
        if sleep_s:
            time.sleep(sleep_s)
        if c is None:
            yield FakeFrame(i, i / 30, time.time_ns(), None, None, error="corrupt frame")
        else:
            img = np.full((2, 2, 3), c, np.uint8)
            yield FakeFrame(i, i / 30, time.time_ns(), img, img)


def test_serve_events_faults_record_and_tare(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    codes = [10] * 5 + [0] * 3 + [None] * 2 + [255] + [20] * 30
    pipeline = FakePipeline()
    status, samples, tare_reply = [], [], {}
    ready = threading.Event()

    def gen():
        ready.wait(10)
        yield from frames(codes, sleep_s=0.005, stall_at=20, stall_s=0.4)

    def listener():
        with StrainClient("rig1", [ep], connect_timeout_s=10) as c:
            c.subscribe(status.append, topic="status")
            c.subscribe(samples.append)
            deadline = time.monotonic() + 60  # the kernels' warm-up comes first: seconds on a loaded machine
            while c.alive_rigs() != ["rig1"] and time.monotonic() < deadline:
                time.sleep(0.02)
            ready.set()
            while len(samples) < 25 and time.monotonic() < deadline:
                time.sleep(0.01)
            tare_reply.update(c.tare())
            while not any(s["event"] == "stopped" for s in status) and time.monotonic() < deadline:
                time.sleep(0.02)

    th = threading.Thread(target=listener)
    th.start()
    summary = run_service(gen(), pipeline, conf=build_config(listen=[ep]), key_prefix=key_prefix_for("rig1"),
                          rig_id="rig1", calibration={"baseline_mm": 5.5}, record_path=tmp_path / "r.jsonl",
                          stall_timeout_s=0.2)
    th.join(60)
    assert not th.is_alive()
    n = len(codes)
    assert summary.frames == n and summary.recorded == n and summary.end == "source_ended"
    assert summary.frames_error == 3 and summary.frames_ok == 35 and summary.dropped == 0
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines] == list(range(n)) and [x["seq"] for x in lines] == list(range(n))
    assert [x["status"] for x in lines[8:11]] == ["error"] * 3
    assert "processing failed: RuntimeError: boom" in lines[10]["reason"]
    assert all(x["strain"] is None for x in lines if x["status"] != "ok")
    assert [s["seq"] for s in samples] == list(range(n))
    events = [s["event"] for s in status]
    assert events[-1] == "stopped"
    for ev in ("tracking_acquired", "tracking_lost", "frame_error", "error", "source_stalled", "source_resumed",
               "tare_requested", "tare_done", "source_ended"):
        assert ev in events, ev
    assert events.count("tracking_acquired") == 2 and events.count("frame_error") == 1
    assert tare_reply["reference_length_mm"] == 21.0 and pipeline.tares == 1
    assert status[-1]["frames"] == n and status[-1]["dropped_samples"] == 0


SERVE_SCRIPT = textwrap.dedent("""
    import logging, sys, threading, time
    import numpy as np
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {here!r})
    from test_serve_loop import FakePipeline, frames
    from service.publisher import key_prefix_for
    from service.serve import install_signal_handlers, run_service
    from service.zenoh_config import build_config
    logging.basicConfig(level=logging.INFO)
    stop = threading.Event()
    install_signal_handlers(stop)
    summary = run_service(frames([10] * 100000, sleep_s=1 / 100), FakePipeline(), conf=build_config(listen=[{ep!r}]),
                          key_prefix=key_prefix_for("rig1"), rig_id="rig1", record_path={rec!r}, stop=stop)
    print("SUMMARY", summary.frames, summary.recorded, summary.end, flush=True)
""")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_serve_subprocess_cleanly(tmp_path, sig):
    ep = f"tcp/127.0.0.1:{free_port()}"
    rec = tmp_path / "r.jsonl"
    script = tmp_path / "serve_fake.py"
    script.write_text(SERVE_SCRIPT.format(root=str(ROOT), here=str(Path(__file__).parent), ep=ep, rec=str(rec)))
    status = []
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + 60  # start-up (imports, kernels) takes long on a loaded machine
        while not (rec.exists() and len(rec.read_text().splitlines()) >= 20) and time.monotonic() < deadline:
            time.sleep(0.05)
        with StrainClient("rig1", [ep]) as c:
            c.subscribe(status.append, topic="status")
            while c.alive_rigs() != ["rig1"] and time.monotonic() < deadline:
                time.sleep(0.05)
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=30)
            while not any(s["event"] == "stopped" for s in status) and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    _, frames_n, recorded, end = next(x for x in out.splitlines() if x.startswith("SUMMARY")).split()
    lines = rec.read_text().splitlines()
    assert end == "stopped" and int(recorded) == int(frames_n) == len(lines) >= 20
    assert [json.loads(x)["seq"] for x in lines] == list(range(len(lines)))  # complete, every line whole
    assert [s["event"] for s in status][-1] == "stopped"


def test_wait_subscriber_late_listener_gets_every_sample():
    """``--wait-subscriber`` holds the first frame until a listener that joins later matches; it then gets every
    sample from seq 0.

    Synchronisation (the test used to fail under CPU load, seq 0-1 missing or ``waited_for_subscriber_s`` 0): the
    frames come at 30 frames/s, as from a camera or ``--realtime`` (a burst of 40 puts in a few ms overflows the
    16-batch transmission queue when Zenoh's I/O thread waits for a CPU, and congestion control DROP drops samples:
    dropped first samples cannot be recovered, the first sample an advanced subscriber gets starts its sequence;
    docs/zenoh.md); the kernel warm-up is skipped (a fake pipeline; a first warm-up in the process outlasted the
    listener's head start under load, so it had subscribed before the wait began); the listener joins 0.5 s after
    the service's liveliness token is up, i.e. while the service is waiting.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    samples, status = [], []

    def late_listener():
        with StrainClient("rig1", [ep], connect_timeout_s=10) as c:
            deadline = time.monotonic() + 10
            while "rig1" not in c.alive_rigs(timeout_s=0.5) and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.5)  # joins after the service is up and waiting
            c.subscribe(status.append, topic="status")
            c.subscribe(samples.append)
            deadline = time.monotonic() + 15
            while not any(s["event"] == "stopped" for s in status) and time.monotonic() < deadline:
                time.sleep(0.02)

    th = threading.Thread(target=late_listener)
    th.start()
    summary = run_service(frames([10] * 40, sleep_s=1 / 30), FakePipeline(), conf=build_config(listen=[ep]),
                          key_prefix=key_prefix_for("rig1"), rig_id="rig1", wait_subscriber_s=10.0,
                          warm_up_kernels=False)
    th.join(20)
    assert summary.published == 40
    assert [s["seq"] for s in samples] == list(range(40))
    events = [s["event"] for s in status]
    assert events[0] == "started" and events[-1] == "stopped" and "no_subscriber" not in events
    assert status[0]["waited_for_subscriber_s"] >= 0.3
    assert status[-1]["published_samples"] == 40  # 'stopped' comes after the last sample and counts it


def test_latency_trace_has_every_hand_off_of_every_sample_in_order():
    """``serve --latency-trace`` (``bench_latency.py`` reads it): one entry per published sample with the hand-off
    times in causal order; in-process there is no worker, so its two stamps are 0."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    trace: list[dict] = []
    t0 = time.time_ns()
    summary = run_service(frames([10] * 6), FakePipeline(), conf=build_config(listen=[ep]),
                          key_prefix=key_prefix_for("rig1"), rig_id="rig1", warm_up_kernels=False,
                          latency_trace=trace)
    assert summary.published == 6 and [t["seq"] for t in trace] == list(range(6))
    for t in trace:
        assert t["t_sent_ns"] == t["t_received_ns"] == 0
        stamps = [t0, t["t_capture_ns"], t["t_loop_ns"], t["t_publish_ns"], t["t_put_returned_ns"], time.time_ns()]
        assert stamps == sorted(stamps)


def test_wait_subscriber_times_out_with_a_status_event():
    ep = f"tcp/127.0.0.1:{free_port()}"
    status = []
    ready = threading.Event()

    def status_only():  # subscribes to status, not to strain: the strain publisher never matches
        with StrainClient("rig1", [ep], connect_timeout_s=10) as c:
            c.subscribe(status.append, topic="status")
            ready.set()
            deadline = time.monotonic() + 10
            while not any(s["event"] == "stopped" for s in status) and time.monotonic() < deadline:
                time.sleep(0.02)

    th = threading.Thread(target=status_only)
    th.start()
    t0 = time.monotonic()
    summary = run_service(frames([10] * 5), FakePipeline(), conf=build_config(listen=[ep]),
                          key_prefix=key_prefix_for("rig1"), rig_id="rig1", wait_subscriber_s=1.5)
    th.join(15)
    assert ready.is_set() and time.monotonic() - t0 >= 1.5 and summary.frames == 5 and summary.published == 5
    events = [s["event"] for s in status]
    assert events[:2] == ["no_subscriber", "started"] and events[-1] == "stopped"
    assert "no subscriber of suture_strain/rig1/v1/strain within 1.5 s" in status[0]["reason"]


def test_the_reader_decodes_the_next_frame_only_after_the_current_one_is_published():
    """A decode running while the frame loop put its sample delayed the put by 2-5 ms (docs/zenoh.md): the
    reader pulls frame i+1 from the source only once frame i was published, at a lower priority (Linux)."""
    import service.serve as serve_mod

    ep = f"tcp/127.0.0.1:{free_port()}"
    pulled, published, reader_nice = {}, {}, []

    def source():
        for f in frames([10] * 30, sleep_s=0.002):
            if not reader_nice:
                reader_nice.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
            pulled[f.index] = time.monotonic_ns()
            yield f

    class Timed(FakePipeline):
        def process(self, frame):
            time.sleep(0.003)  # the measurement takes a while: a reader running ahead would pull meanwhile
            return super().process(frame)

    orig = serve_mod.StrainPublisher.publish_line

    def publish_line(self, record, *, t_capture_ns):
        out = orig(self, record, t_capture_ns=t_capture_ns)
        published[record["frame"]] = time.monotonic_ns()
        return out

    serve_mod.StrainPublisher.publish_line = publish_line
    try:
        summary = run_service(source(), Timed(), conf=build_config(listen=[ep]), key_prefix=key_prefix_for("rig1"),
                              rig_id="rig1")
    finally:
        serve_mod.StrainPublisher.publish_line = orig
    assert summary.published == 30
    assert all(pulled[i + 1] > published[i] for i in range(29)), "the reader read ahead of the publish"
    if sys.platform.startswith("linux"):
        assert reader_nice[0] == os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + serve_mod.READER_NICE


def test_a_source_that_raises_mid_run_ends_with_its_reason():
    """A source raising mid-run ends the run with ``source_ended`` carrying the exception, not "end of source"
    (the reason used to be overwritten by the source's ``end_reason``, ``None`` after an exception)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    status = []

    def source():
        yield from frames([10] * 5)
        raise OSError("camera unplugged")

    def listener():
        with StrainClient("rig1", [ep], connect_timeout_s=10) as c:
            c.subscribe(status.append, topic="status")
            c.subscribe(lambda _s: None)  # the strain subscriber that --wait-subscriber waits for
            deadline = time.monotonic() + 15
            while not any(s["event"] == "stopped" for s in status) and time.monotonic() < deadline:
                time.sleep(0.02)

    th = threading.Thread(target=listener)
    th.start()
    summary = run_service(source(), FakePipeline(), conf=build_config(listen=[ep]),
                          key_prefix=key_prefix_for("rig1"), rig_id="rig1", source_end_reason=lambda: None,
                          wait_subscriber_s=10)
    th.join(20)
    assert not th.is_alive()
    assert summary.frames == 5 and summary.end == "source_ended"
    assert summary.end_reason == "OSError: camera unplugged"
    ended = [s for s in status if s["event"] == "source_ended"]
    assert len(ended) == 1 and ended[0]["reason"] == "OSError: camera unplugged" and ended[0]["frames"] == 5
