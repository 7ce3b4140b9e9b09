"""What ``serve --preview-hz 5 --mcap`` costs the frame loop, against the publisher's own ``publish`` (same run).

The frame loop calls ``StrainPublisher.publish`` (baseline: it encodes the record and puts it on Zenoh, on the
calling thread) and, with previews or a
recording, ``ServeExtras.on_record`` (a queue and a preview offer). Both are timed per call over the same
1280x1024 frames and records on a loopback Zenoh session; the preview's encoding (on its own thread) and the
decoding of one side-by-side MJPG frame (what the loop waits for anyway) are timed for scale.

Run: ``./dev run python bench/bench_view.py``
"""

from __future__ import annotations

import socket
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from service.live_outputs import ServeExtras
from service.preview import render_preview
from service.publisher import StrainPublisher
from service.zenoh_config import build_config

N = 3000


class _Frame:
    def __init__(self, index: int, left: np.ndarray) -> None:
        self.index, self.left, self.t_capture_ns = index, left, time.time_ns()


def _stats(t_s: list[float]) -> str:
    a = 1e6 * np.asarray(t_s)
    return f"median {np.median(a):7.1f} us, p99 {np.percentile(a, 99):7.1f} us, max {a.max():8.1f} us"


def main() -> None:
    rng = np.random.default_rng(1)
    # smooth texture (like the rendered tissue), not white noise, which no JPEG codec meets in practice
    left = cv2.GaussianBlur(rng.integers(0, 255, (1024, 1280, 3), np.uint8), (0, 0), 4)
    markers = [[300.0 + 80 * i, 400.0 + 30 * i] for i in range(6)]
    record = {"schema": "suture_strain/v1", "frame": 0, "t_s": 0.0, "status": "ok", "reason": "", "strain": 0.004,
              "strain_sigma": 0.0002, "segment_strains": [0.004] * 5, "length_mm": 40.1, "reference_length_mm": 40.0,
              "angle_deg": 30.0, "markers_mm": [[1.0, 2.0, 60.0]] * 6, "markers_px_left": markers,
              "markers_px_right": markers, "residual_px": 0.02}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    session = zenoh.open(build_config(listen=[f"tcp/127.0.0.1:{port}"]))
    with tempfile.TemporaryDirectory() as tmp:
        pub = StrainPublisher(session, "bench/v1", rig_id="bench")
        extras = ServeExtras(session, "bench/v1", rig_id="bench", status=pub.status, preview_hz=5.0,
                             mcap_path=str(Path(tmp) / "b.mcap"))
        t_pub, t_extra = [], []
        t0 = time.monotonic()
        for i in range(N):
            rec = {**record, "frame": i, "t_s": i / 30}
            frame = _Frame(i, left)
            a = time.perf_counter()
            seq = pub.publish(rec, t_capture_ns=frame.t_capture_ns)
            b = time.perf_counter()
            extras.on_record(frame, rec, seq)
            c = time.perf_counter()
            t_pub.append(b - a)
            t_extra.append(c - b)
            time.sleep(max(0.0, t0 + (i + 1) / 150 - time.monotonic()))  # 150 frames/s, as the production loop
        pub.status("stopped")
        pub.close()
        previews = extras.preview.made if extras.preview else 0
        extras.close()
    session.close()
    t_enc = []
    for _ in range(30):
        a = time.perf_counter()
        render_preview(left, markers, status="ok")
        t_enc.append(time.perf_counter() - a)
    ok, mjpg = cv2.imencode(".jpg", np.hstack([left, left]), [cv2.IMWRITE_JPEG_QUALITY, 90])
    t_dec = []
    for _ in range(30):
        a = time.perf_counter()
        cv2.imdecode(mjpg, cv2.IMREAD_COLOR)
        t_dec.append(time.perf_counter() - a)
    print(f"{N} frames at 150 frames/s, 1280x1024 left view, {previews} previews made")
    print(f"baseline  publisher.publish      : {_stats(t_pub)}")
    print(f"extras    on_record (preview+mcap): {_stats(t_extra)}")
    print(f"ratio     on_record / publish    : median {np.median(t_extra) / np.median(t_pub):.2f}x, "
          f"p99 {np.percentile(t_extra, 99) / np.percentile(t_pub, 99):.2f}x")
    print(f"for scale: preview encode (its own thread) {_stats(t_enc)}; "
          f"decode of one 2560x1024 frame {_stats(t_dec)}")


if __name__ == "__main__":
    main()
