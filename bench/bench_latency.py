"""Latency of the Zenoh layer on loopback, publisher and subscriber in separate processes.

For 30 and 60 frames/s: the publisher process stamps ``t_capture_ns`` (a fake frame is "captured" at the
frame clock), hands the record to :class:`service.publisher.StrainPublisher` (the frame loop's side), the
publishing thread stamps ``t_publish_ns`` and puts; a subscriber process (``StrainClient``) stamps
``t_receive_ns``. Processing time is excluded (the record is ready at capture), so capture -> publish is the
hand-off overhead "beyond the processing time". Reports p50 / p99 / max in ms and lost samples.

    .venv/bin/python bench/bench_latency.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publisher_main(ep: str, fps: float, n: int) -> None:
    import zenoh

    from service.publisher import StrainPublisher, key_prefix_for
    from service.zenoh_config import build_config

    rec = {"schema": "suture_strain/v1", "t_s": 0.0, "status": "ok", "reason": "", "strain": 0.01,
           "length_mm": 20.2, "reference_length_mm": 20.0, "markers_mm": [[0.0, 0.0, 40.0]] * 6,
           "markers_px_left": [[600.0, 500.0]] * 6, "markers_px_right": [[500.0, 500.0]] * 6}
    with zenoh.open(build_config(listen=[ep])) as s:
        pub = StrainPublisher(s, key_prefix_for("bench"), rig_id="bench")
        time.sleep(2.0)  # let the subscriber connect and declare
        t0 = time.monotonic()
        for i in range(n):
            delay = t0 + i / fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.publish({**rec, "frame": i, "t_s": i / fps}, t_capture_ns=time.time_ns())
        pub.flush(5.0)
        time.sleep(0.5)
        pub.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--role", default="main", help=argparse.SUPPRESS)
    p.add_argument("--ep", help=argparse.SUPPRESS)
    p.add_argument("--fps", type=float, default=30.0, help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role == "publisher":
        publisher_main(a.ep, a.fps, a.n)
        return 0
    from service.client import StrainClient

    for fps in (30.0, 60.0):
        n = int(a.seconds * fps)
        ep = f"tcp/127.0.0.1:{_free_port()}"
        proc = subprocess.Popen([sys.executable, __file__, "--role", "publisher", "--ep", ep, "--fps", str(fps),
                                 "--n", str(n)])
        got = []
        with StrainClient("bench", [ep], connect_timeout_s=10) as c:
            for s in c.samples(timeout_s=5.0):
                got.append(s)
                if len(got) == n:
                    break
        proc.wait(timeout=30)
        cap_pub = np.array([(s["t_publish_ns"] - s["t_capture_ns"]) / 1e6 for s in got])
        pub_rx = np.array([(s["t_receive_ns"] - s["t_publish_ns"]) / 1e6 for s in got])
        seqs = [s["seq"] for s in got]
        lost = n - len(set(seqs))
        out = {"fps": fps, "samples": n, "received": len(got), "lost": lost}
        for name, v in (("capture_to_publish_ms", cap_pub), ("publish_to_receive_ms", pub_rx)):
            if len(v):
                out[name] = {"p50": round(float(np.percentile(v, 50)), 3), "p99": round(float(np.percentile(v, 99)), 3),
                             "max": round(float(v.max()), 3)}
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
